#!/usr/bin/env python3
"""Generate the SB3 / CleanRL checkpoint fixtures under ``tests/fixtures/checkpoints/``.

Run BY HAND (never from cargo or CI); the outputs are committed, so the
Rust tests (``tests/checkpoints.rs``) need no Python:

    python3 -m venv /tmp/venv-sb3
    /tmp/venv-sb3/bin/pip install torch stable-baselines3 sb3-contrib gymnasium
    /tmp/venv-sb3/bin/python scripts/make_checkpoint_fixtures.py

Every model is made by the real library and saved the way it saves
(``model.save`` for SB3, ``torch.save(q_network.state_dict(), ...)`` for
CleanRL), with random weights (no training: parity does not need it). For
each ``NAME`` it writes ``NAME.states.npy`` (observations as the policy
takes them) and ``NAME.q.npy`` (the Q-values the library computes from
them: SB3's ``q_net`` after its own preprocessing, QR-DQN's quantiles
averaged as its ``_predict`` does, CleanRL's ``QNetwork.forward``).
``manifest.json`` says what each file is. The SB3 image zips also get
``NAME.states_hwc.npy`` / ``NAME.q_hwc.npy``: channel-last frames and SB3's
Q-values for them (``--channel-last-only`` writes just those).

The SB3 image fixtures drop ``policy.optimizer.pth`` from the archive to
stay small (legible never reads it); the MLP ones are kept as saved.
"""

from __future__ import annotations

import json
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from sb3_contrib import QRDQN
from stable_baselines3 import DQN
from stable_baselines3.common.save_util import load_from_zip_file

OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "checkpoints"
ROWS = 16
# Channel-last copies of the image states: a few rows keep the fixtures small.
CHANNEL_LAST_ROWS = 3
SB3_CNN_KW = dict(features_extractor_kwargs=dict(features_dim=64))
QRDQN_CNN_KW = dict(n_quantiles=3, net_arch=[32], features_extractor_kwargs=dict(features_dim=32))


class ImageEnv(gym.Env):
    """A uint8 image env, channel-last as Atari wrappers give frames (SB3 transposes it)."""

    def __init__(self, h: int, w: int, c: int, actions: int):
        self.observation_space = gym.spaces.Box(0, 255, (h, w, c), np.uint8)
        self.action_space = gym.spaces.Discrete(actions)

    def reset(self, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class VectorEnv(gym.Env):
    """A Box(-1, 1, (n,)) float env with `actions` discrete actions."""

    def __init__(self, n: int, actions: int):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (n,), np.float32)
        self.action_space = gym.spaces.Discrete(actions)

    def reset(self, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def drop_entry(path: Path, entry: str) -> None:
    src = zipfile.ZipFile(path)
    items = [(i, src.read(i.filename)) for i in src.infolist() if i.filename != entry]
    src.close()
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
        for info, data in items:
            dst.writestr(info, data)


def sb3_case(name: str, model, quantiles: bool, image: bool, manifest: dict, what: str) -> None:
    path = OUT / f"{name}.zip"
    model.save(path)
    if image:
        drop_entry(path, "policy.optimizer.pth")
    space = model.observation_space
    rng = np.random.default_rng(0)
    if image:
        states = rng.integers(0, 256, (ROWS, *space.shape), dtype=np.uint8)
    else:
        states = rng.uniform(-1, 1, (ROWS, *space.shape)).astype(np.float32)
    # The model as saved (its weights are what the archive holds).
    loaded = model
    loaded.policy.set_training_mode(False)
    obs, _ = loaded.policy.obs_to_tensor(states)
    with torch.no_grad():
        if quantiles:
            q = loaded.policy.quantile_net(obs).mean(dim=1)
        else:
            q = loaded.policy.q_net(obs)
        # The library's own greedy action agrees with the Q-values written.
        actions, _ = loaded.predict(states, deterministic=True)
        assert (q.argmax(dim=1).numpy() == actions).all()
    np.save(OUT / f"{name}.states.npy", states)
    np.save(OUT / f"{name}.q.npy", q.numpy().astype(np.float32))
    manifest[f"{name}.zip"] = what


class CleanRLQNetwork(nn.Module):
    """CleanRL's ``dqn.py`` QNetwork, as written there."""

    def __init__(self, obs: int, actions: int):
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(obs, 120),
            nn.ReLU(),
            nn.Linear(120, 84),
            nn.ReLU(),
            nn.Linear(84, actions),
        )

    def forward(self, x):
        return self.network(x)


class CleanRLAtariQNetwork(nn.Module):
    """CleanRL's ``dqn_atari.py`` QNetwork, as written there (frames / 255 inside)."""

    def __init__(self, actions: int):
        super().__init__()
        self.network = nn.Sequential(
            nn.Conv2d(4, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
            nn.Linear(3136, 512),
            nn.ReLU(),
            nn.Linear(512, actions),
        )

    def forward(self, x):
        return self.network(x / 255.0)


def cleanrl_case(name: str, net: nn.Module, states: np.ndarray, manifest: dict, what: str) -> None:
    torch.save(net.state_dict(), OUT / f"{name}.cleanrl_model")
    with torch.no_grad():
        q = net(torch.as_tensor(states).float())
    np.save(OUT / f"{name}.states.npy", states)
    np.save(OUT / f"{name}.q.npy", q.numpy().astype(np.float32))
    manifest[f"{name}.cleanrl_model"] = what


def channel_last_case(name: str, build, quantiles: bool, manifest: dict) -> None:
    """Channel-last frames ``[N, H, W, C]`` (as the image env gives them) for
    a committed SB3 image zip, and the Q-values SB3 computes from them: its
    ``obs_to_tensor`` transposes them back (``maybe_transpose``), and
    ``predict`` on them picks the same greedy actions."""
    # `cls.load` wants the optimizer entry these zips dropped: build the
    # model as `main` does and load the policy's saved weights into it.
    model = build()
    _, params, _ = load_from_zip_file(OUT / f"{name}.zip", device="cpu")
    model.policy.load_state_dict(params["policy"])
    model.policy.set_training_mode(False)
    first = np.load(OUT / f"{name}.states.npy")[:CHANNEL_LAST_ROWS]
    with torch.no_grad():
        obs, _ = model.policy.obs_to_tensor(first)
        net = model.policy.quantile_net(obs).mean(dim=1) if quantiles else model.policy.q_net(obs)
    # The weights loaded are the committed ones.
    assert np.allclose(net.numpy(), np.load(OUT / f"{name}.q.npy")[:CHANNEL_LAST_ROWS], atol=1e-6)
    hwc = np.ascontiguousarray(first.transpose(0, 2, 3, 1))
    assert hwc.shape[1:] != model.observation_space.shape
    obs, _ = model.policy.obs_to_tensor(hwc)
    with torch.no_grad():
        q = model.policy.quantile_net(obs).mean(dim=1) if quantiles else model.policy.q_net(obs)
        actions, _ = model.predict(hwc, deterministic=True)
        assert (q.argmax(dim=1).numpy() == actions).all()
    np.save(OUT / f"{name}.states_hwc.npy", hwc)
    np.save(OUT / f"{name}.q_hwc.npy", q.numpy().astype(np.float32))
    manifest[f"{name}.states_hwc.npy"] = (
        f"the first {CHANNEL_LAST_ROWS} states of {name}.states.npy channel-last, "
        f"Q-values from SB3's own obs_to_tensor/predict in {name}.q_hwc.npy"
    )


def channel_last_cases(manifest: dict) -> None:
    """The channel-last fixtures of both SB3 image zips."""
    kw = dict(learning_starts=0, buffer_size=100, seed=0, device="cpu")
    channel_last_case("sb3_dqn_cnn", lambda: DQN("CnnPolicy", ImageEnv(44, 36, 4, 5), policy_kwargs=SB3_CNN_KW, **kw), False, manifest)
    channel_last_case("sb3_qrdqn_cnn", lambda: QRDQN("CnnPolicy", ImageEnv(36, 36, 3, 4), policy_kwargs=QRDQN_CNN_KW, **kw), True, manifest)


def main() -> None:
    if "--channel-last-only" in sys.argv:
        # Adds the channel-last fixtures to the committed zips without
        # remaking (and so re-randomising) the rest.
        manifest = json.loads((OUT / "manifest.json").read_text())
        channel_last_cases(manifest)
        (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        return
    OUT.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    manifest: dict[str, str] = {}
    kw = dict(learning_starts=0, buffer_size=100, seed=0, device="cpu")
    sb3_case(
        "sb3_dqn_cartpole",
        DQN("MlpPolicy", "CartPole-v1", **kw),
        False,
        False,
        manifest,
        "SB3 DQN MlpPolicy on CartPole-v1 (net_arch default [64, 64]), as saved",
    )
    sb3_case(
        "sb3_dqn_deep_tanh",
        DQN(
            "MlpPolicy",
            VectorEnv(6, 3),
            policy_kwargs=dict(net_arch=[64, 64, 64], activation_fn=nn.Tanh),
            **kw,
        ),
        False,
        False,
        manifest,
        "SB3 DQN MlpPolicy, Box(6) observations, 3 actions, net_arch [64, 64, 64], Tanh",
    )
    sb3_case(
        "sb3_qrdqn_acrobot",
        QRDQN("MlpPolicy", "Acrobot-v1", policy_kwargs=dict(n_quantiles=7), **kw),
        True,
        False,
        manifest,
        "sb3-contrib QR-DQN MlpPolicy on Acrobot-v1 (6 obs, 3 actions), 7 quantiles",
    )
    sb3_case(
        "sb3_dqn_cnn",
        DQN(
            "CnnPolicy",
            ImageEnv(44, 36, 4, 5),
            policy_kwargs=SB3_CNN_KW,
            **kw,
        ),
        False,
        True,
        manifest,
        "SB3 DQN CnnPolicy (NatureCNN, features_dim 64) on uint8 frames 44x36x4 "
        "(channel-last env, SB3 transposes to [4, 44, 36]), 5 actions; optimizer entry dropped",
    )
    sb3_case(
        "sb3_qrdqn_cnn",
        QRDQN(
            "CnnPolicy",
            ImageEnv(36, 36, 3, 4),
            policy_kwargs=QRDQN_CNN_KW,
            **kw,
        ),
        True,
        True,
        manifest,
        "sb3-contrib QR-DQN CnnPolicy on uint8 frames 36x36x3, net_arch [32], features_dim 32, "
        "3 quantiles, 4 actions; optimizer entry dropped",
    )
    rng = np.random.default_rng(1)
    cleanrl_case(
        "cleanrl_dqn_cartpole",
        CleanRLQNetwork(4, 2),
        rng.uniform(-1, 1, (ROWS, 4)).astype(np.float32),
        manifest,
        "CleanRL dqn.py QNetwork (4-120-84-2) state dict",
    )
    cleanrl_case(
        "cleanrl_dqn_atari",
        CleanRLAtariQNetwork(6),
        rng.integers(0, 256, (4, 4, 84, 84), dtype=np.uint8),
        manifest,
        "CleanRL dqn_atari.py QNetwork (Nature CNN on 4x84x84 frames / 255), 6 actions",
    )
    channel_last_cases(manifest)
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
