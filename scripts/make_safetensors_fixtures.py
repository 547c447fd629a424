#!/usr/bin/env python3
"""Write ``tests/fixtures/onnx/<net>/state_dict.safetensors`` for the
committed network fixtures, without touching their ONNX or .npy files.

Run BY HAND, like make_fixtures.py (same venv, plus ``safetensors``):

    /work/venv/bin/python scripts/make_safetensors_fixtures.py

For every network in make_fixtures.NETWORKS it rebuilds the model with the
seed make_fixtures.py used (BASE_SEED + its index), checks that PyTorch
reproduces the committed ``expected_b{1,5}.npy`` from ``input_b{1,5}.npy``
within 1e-6, checks the renamed key layouts (see
make_fixtures.safetensors_state_dict) against the real modules that use
them, and only then writes the safetensors file. Nothing is written unless
every check passes.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_fixtures as mf  # noqa: E402

PARITY = 1e-6


class CleanRLAtariQNetwork(nn.Module):
    """CleanRL dqn_atari.py's QNetwork (its key names: network.0/2/4/7/9)."""

    def __init__(self, n_actions: int = 6) -> None:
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
            nn.Linear(512, n_actions),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x / 255.0)


# CleanRL Nature CNN keys -> SB3 CnnPolicy keys (tests/models_parity.rs
# renames the fixture with the same table to test the "sb3" layout).
CLEANRL_TO_SB3 = {
    "network.0": "q_net.features_extractor.cnn.0",
    "network.2": "q_net.features_extractor.cnn.2",
    "network.4": "q_net.features_extractor.cnn.4",
    "network.7": "q_net.features_extractor.linear.0",
    "network.9": "q_net.q_net.0",
}


def to_sb3(key: str) -> str:
    layer, param = key.rsplit(".", 1)
    return f"{CLEANRL_TO_SB3[layer]}.{param}"


def sb3_dqn(policy: str, obs_space, n_actions: int):
    import gymnasium as gym
    from gymnasium import spaces
    from stable_baselines3 import DQN

    class DummyEnv(gym.Env):
        observation_space = obs_space
        action_space = spaces.Discrete(n_actions)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return obs_space.sample(), {}

        def step(self, action):
            return obs_space.sample(), 0.0, True, False, {}

    return DQN(policy, DummyEnv(), buffer_size=1, learning_starts=0, seed=mf.BASE_SEED, device="cpu")


def max_diff(model: nn.Module, x: np.ndarray, want: np.ndarray) -> float:
    with torch.no_grad():
        got = model(torch.from_numpy(x)).numpy()
    if got.shape != want.shape:
        raise RuntimeError(f"shape {got.shape}, expected {want.shape}")
    return float(np.max(np.abs(got - want)))


def check_layout(name: str, sd: dict[str, torch.Tensor], x: np.ndarray, want: np.ndarray) -> str:
    """Load the renamed state dict into the module that uses those keys."""
    if name == "nature_cnn":
        cleanrl = CleanRLAtariQNetwork().eval()
        cleanrl.load_state_dict(sd, strict=True)
        d_cleanrl = max_diff(cleanrl, x, want)
        from gymnasium import spaces

        obs = spaces.Box(0, 255, shape=(4, 84, 84), dtype=np.uint8)
        sb3 = sb3_dqn("CnnPolicy", obs, 6).q_net.eval()
        # The policy's keys without its leading "q_net." are the QNetwork's.
        renamed = {to_sb3(k).removeprefix("q_net."): v for k, v in sd.items()}
        sb3.load_state_dict(renamed, strict=True)
        d_sb3 = max_diff(sb3, x, want)
        if max(d_cleanrl, d_sb3) > PARITY:
            raise RuntimeError(f"nature_cnn layouts: cleanrl {d_cleanrl}, sb3 {d_sb3}")
        return f"cleanrl layout {d_cleanrl:.1e}, sb3 CnnPolicy layout {d_sb3:.1e}"
    if name == "sb3_dqn":
        torch.manual_seed(mf.BASE_SEED + list(mf.NETWORKS).index(name))
        from gymnasium import spaces

        obs = spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float32)
        policy = sb3_dqn("MlpPolicy", obs, 4).policy.state_dict()
        if set(policy) != set(sd) or any(not torch.equal(policy[k], sd[k]) for k in sd):
            raise RuntimeError("sb3_dqn: written keys differ from DQN.policy.state_dict()")
        return f"= DQN.policy.state_dict() ({len(sd)} tensors)"
    return "own state_dict()"


def main() -> None:
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    pending = []
    for index, name in enumerate(mf.NETWORKS):
        builder, _, _ = mf.NETWORKS[name]
        torch.manual_seed(mf.BASE_SEED + index)
        model = builder().eval()
        out = mf.OUT_DIR / name
        for b in (1, 5):
            x = np.load(out / f"input_b{b}.npy")
            want = np.load(out / f"expected_b{b}.npy")
            d = max_diff(model, x, want)
            if d > PARITY:
                raise RuntimeError(f"{name} b{b}: rebuilt model differs from the fixture by {d}")
        sd = mf.safetensors_state_dict(name, model)
        layout = check_layout(name, sd, x, want)
        print(f"{name}: rebuilt model matches expected_b1/b5 (<= {PARITY}); keys: {layout}")
        pending.append((name, model, out))
    total = 0
    for name, model, out in pending:
        path = mf.write_state_dict(name, model, out)
        back = load_file(str(path))
        want = mf.safetensors_state_dict(name, model)
        assert set(back) == set(want) and all(torch.equal(back[k], want[k]) for k in want)
        total += path.stat().st_size
        print(f"wrote {path.relative_to(mf.REPO_ROOT)} ({path.stat().st_size} bytes, {len(back)} tensors)")
    print(f"total {total / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
