#!/usr/bin/env python3
"""Generate the actor-critic fixtures under ``tests/fixtures/actor_critic/``.

Run BY HAND (never from cargo or CI); the outputs are committed, so the
Rust tests (``crates/nets/tests/actor_critic.rs`` and the policy-set
tests) need no Python:

    /work/venv-torch/bin/python scripts/make_actor_critic_fixtures.py

Every model is made by the real library and saved the way it saves:
``model.save`` for SB3 PPO / A2C (trained a few hundred steps, so the
weights are not the initial ones), ``torch.save(agent.state_dict(), ...)``
for CleanRL's ``ppo.py`` / ``ppo_atari.py`` ``Agent`` (the classes as
written there), and ``torch.onnx.export`` of a policy network whose output
is its logits. For each ``NAME`` it writes ``NAME.states.npy``
(observations as the policy takes them), ``NAME.log_probs.npy`` (the
policy's ``log pi(a | s)``: SB3's ``get_distribution(obs).distribution
.logits``, torch's normalised logits; CleanRL's ``Categorical(logits=
actor(x)).logits``), ``NAME.values.npy`` (``predict_values`` /
``get_value``) and ``NAME.actions.npy`` (SB3's ``predict(deterministic=
True)``). ``vecnorm/`` holds a PPO trained inside ``VecNormalize`` with its
``vecnormalize.pkl``, raw states, ``normalize_obs`` of them and the
policy's answers on the normalised states. ``refused/`` holds a PPO with a
``Box`` and one with a ``MultiDiscrete`` action space. ``manifest.json``
says what each file is.

The image zips drop ``policy.optimizer.pth`` to stay small (legible never
reads it).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from torch.distributions.categorical import Categorical
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "actor_critic"
ROWS = 16


class ImageEnv(gym.Env):
    """A uint8 image env, channel-last as Atari wrappers give frames."""

    def __init__(self, h: int, w: int, c: int, actions: int):
        self.observation_space = gym.spaces.Box(0, 255, (h, w, c), np.uint8)
        self.action_space = gym.spaces.Discrete(actions)
        self.t = 0

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        self.t += 1
        reward = float(action == 0)
        return self.observation_space.sample(), reward, self.t >= 20, False, {}


class SpaceEnv(gym.Env):
    """Box(4) observations and the given action space (for the refusals)."""

    def __init__(self, action_space):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.action_space = action_space

    def reset(self, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, True, False, {}


def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    """CleanRL's ``layer_init``, as written there."""
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class CleanRLAgent(nn.Module):
    """CleanRL's ``ppo.py`` Agent, as written there."""

    def __init__(self, obs: int, actions: int):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor = nn.Sequential(
            layer_init(nn.Linear(obs, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, actions), std=0.01),
        )

    def get_value(self, x):
        return self.critic(x)


class CleanRLAtariAgent(nn.Module):
    """CleanRL's ``ppo_atari.py`` Agent, as written there (frames / 255 inside)."""

    def __init__(self, actions: int):
        super().__init__()
        self.network = nn.Sequential(
            layer_init(nn.Conv2d(4, 32, 8, stride=4)),
            nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2)),
            nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1)),
            nn.ReLU(),
            nn.Flatten(),
            layer_init(nn.Linear(64 * 7 * 7, 512)),
            nn.ReLU(),
        )
        self.actor = layer_init(nn.Linear(512, actions), std=0.01)
        self.critic = layer_init(nn.Linear(512, 1), std=1)

    def get_value(self, x):
        return self.critic(self.network(x / 255.0))


def drop_entry(path: Path, entry: str) -> None:
    src = zipfile.ZipFile(path)
    items = [(i, src.read(i.filename)) for i in src.infolist() if i.filename != entry]
    src.close()
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
        for info, data in items:
            dst.writestr(info, data)


def save(name: str, states, log_probs, values, actions=None) -> None:
    np.save(OUT / f"{name}.states.npy", states)
    np.save(OUT / f"{name}.log_probs.npy", np.asarray(log_probs, np.float32))
    np.save(OUT / f"{name}.values.npy", np.asarray(values, np.float32).reshape(-1))
    if actions is not None:
        np.save(OUT / f"{name}.actions.npy", np.asarray(actions, np.int64))


def sb3_answers(model, states):
    """SB3's own log pi, V and greedy actions for ``states``."""
    model.policy.set_training_mode(False)
    obs, _ = model.policy.obs_to_tensor(states)
    with torch.no_grad():
        log_probs = model.policy.get_distribution(obs).distribution.logits
        values = model.policy.predict_values(obs)
    actions, _ = model.predict(states, deterministic=True)
    assert (log_probs.argmax(dim=1).numpy() == actions).all()
    return log_probs.numpy(), values.numpy(), actions


def sb3_case(name: str, model, steps: int, image: bool, manifest: dict, what: str) -> None:
    model.learn(steps)
    path = OUT / f"{name}.zip"
    model.save(path)
    if image:
        drop_entry(path, "policy.optimizer.pth")
    rng = np.random.default_rng(0)
    space = model.observation_space
    if image:
        states = rng.integers(0, 256, (ROWS // 4, *space.shape), dtype=np.uint8)
    else:
        states = (rng.standard_normal((ROWS, *space.shape)) * 0.5).astype(np.float32)
    save(name, states, *sb3_answers(model, states))
    manifest[f"{name}.zip"] = what


def cleanrl_cases(manifest: dict) -> None:
    rng = np.random.default_rng(1)
    agent = CleanRLAgent(4, 2)
    torch.save(agent.state_dict(), OUT / "cleanrl_ppo_cartpole.cleanrl_model")
    states = (rng.standard_normal((ROWS, 4)) * 0.5).astype(np.float32)
    x = torch.as_tensor(states)
    with torch.no_grad():
        logits = agent.actor(x)
        log_probs = Categorical(logits=logits).logits
        values = agent.get_value(x)
    save("cleanrl_ppo_cartpole", states, log_probs.numpy(), values.numpy())
    manifest["cleanrl_ppo_cartpole.cleanrl_model"] = "CleanRL ppo.py Agent (actor and critic 4-64-64, Tanh), 2 actions"
    # The actor alone as ONNX, its output the logits.
    torch.onnx.export(
        agent.actor,
        (x[:1],),
        OUT / "ppo_actor_logits.onnx",
        input_names=["obs"],
        output_names=["logits"],
        dynamic_axes={"obs": {0: "batch"}, "logits": {0: "batch"}},
        dynamo=False,
    )
    save("ppo_actor_logits", states, log_probs.numpy(), values.numpy())
    manifest["ppo_actor_logits.onnx"] = (
        "cleanrl_ppo_cartpole's actor exported with torch.onnx.export, output `logits` (values: its critic's)"
    )

    atari = CleanRLAtariAgent(6)
    torch.save(atari.state_dict(), OUT / "cleanrl_ppo_atari.cleanrl_model")
    frames = rng.integers(0, 256, (3, 4, 84, 84), dtype=np.uint8)
    x = torch.as_tensor(frames).float()
    with torch.no_grad():
        hidden = atari.network(x / 255.0)
        log_probs = Categorical(logits=atari.actor(hidden)).logits
        values = atari.critic(hidden)
    save("cleanrl_ppo_atari", frames, log_probs.numpy(), values.numpy())
    manifest["cleanrl_ppo_atari.cleanrl_model"] = "CleanRL ppo_atari.py Agent (Nature CNN on 4x84x84 frames / 255), 6 actions"


def vecnorm_case(manifest: dict) -> None:
    folder = OUT / "vecnorm"
    folder.mkdir(exist_ok=True)
    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=0), norm_obs=True, norm_reward=True, clip_obs=2.0)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu",
                policy_kwargs=dict(net_arch=[16, 16]))
    model.learn(512)
    model.save(folder / "ppo.zip")
    env.save(folder / "vecnormalize.pkl")
    rng = np.random.default_rng(2)
    raw = (rng.standard_normal((ROWS, 4)) * [1.0, 2.0, 0.2, 3.0]).astype(np.float32)
    normed = env.normalize_obs(raw).astype(np.float32)
    np.save(folder / "raw.npy", raw)
    np.save(folder / "normalized.npy", normed)
    log_probs, values, actions = sb3_answers(model, normed)
    save("vecnorm/ppo", normed, log_probs, values, actions)
    manifest["vecnorm/ppo.zip"] = (
        "SB3 PPO MlpPolicy [16, 16] trained 512 steps inside VecNormalize(clip_obs=2); raw.npy -> "
        "normalize_obs -> normalized.npy; ppo.* the policy on normalized.npy"
    )


def refused_cases(manifest: dict) -> None:
    folder = OUT / "refused"
    folder.mkdir(exist_ok=True)
    kw = dict(n_steps=8, batch_size=8, seed=0, device="cpu", policy_kwargs=dict(net_arch=[4]))
    for name, space in [
        ("ppo_box", gym.spaces.Box(-1.0, 1.0, (2,), np.float32)),
        ("ppo_multidiscrete", gym.spaces.MultiDiscrete([2, 3])),
    ]:
        model = PPO("MlpPolicy", SpaceEnv(space), **kw)
        path = folder / f"{name}.zip"
        model.save(path)
        drop_entry(path, "policy.optimizer.pth")
        manifest[f"refused/{name}.zip"] = f"PPO MlpPolicy with a {type(space).__name__} action space (refused)"


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    manifest: dict[str, str] = {}
    cartpole = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    sb3_case(
        "sb3_ppo_cartpole",
        PPO("MlpPolicy", cartpole, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu",
            policy_kwargs=dict(net_arch=[32, 32])),
        1024, False, manifest,
        "SB3 PPO MlpPolicy on CartPole-v1, net_arch [32, 32] (the same for pi and vf), Tanh, 1024 steps",
    )
    sb3_case(
        "sb3_a2c_separate",
        A2C("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2, seed=1), n_steps=8, seed=0, device="cpu",
            policy_kwargs=dict(net_arch=dict(pi=[24], vf=[16, 8]), activation_fn=nn.ReLU)),
        512, False, manifest,
        "SB3 A2C MlpPolicy on CartPole-v1, net_arch dict(pi=[24], vf=[16, 8]), ReLU, 512 steps",
    )
    sb3_case(
        "sb3_ppo_cnn",
        PPO("CnnPolicy", ImageEnv(36, 40, 3, 4), n_steps=32, batch_size=16, n_epochs=1, seed=0, device="cpu",
            policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=32), net_arch=dict(pi=[16], vf=[]))),
        64, True, manifest,
        "SB3 PPO CnnPolicy (NatureCNN, features_dim 32, shared) on uint8 frames 36x40x3 "
        "(SB3 transposes to [3, 36, 40]), net_arch dict(pi=[16], vf=[]), 4 actions, 64 steps",
    )
    sb3_case(
        "sb3_ppo_cnn_separate",
        PPO("CnnPolicy", ImageEnv(36, 36, 2, 3), n_steps=32, batch_size=16, n_epochs=1, seed=1, device="cpu",
            policy_kwargs=dict(features_extractor_kwargs=dict(features_dim=16), share_features_extractor=False)),
        32, True, manifest,
        "SB3 PPO CnnPolicy with share_features_extractor=False (two NatureCNNs, features_dim 16) "
        "on uint8 frames 36x36x2, 3 actions, 32 steps",
    )
    cleanrl_cases(manifest)
    vecnorm_case(manifest)
    refused_cases(manifest)
    (OUT / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
