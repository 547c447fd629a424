#!/usr/bin/env python3
"""Train the pretrained CartPole-v1 Q-network shipped in ``models/cartpole/``.

This script is run BY HAND (never from cargo, build.rs or CI). Its outputs are
committed to the repository, so the Rust crate builds, tests and serves the
model without Python.

Setup (any recent Python 3, CPU-only torch is enough):

    python -m venv /work/venv
    /work/venv/bin/pip install torch onnx onnxruntime numpy gymnasium safetensors

Then, from the repo root:

    /work/venv/bin/python scripts/train_cartpole.py

The algorithm is CleanRL's ``dqn.py`` (https://github.com/vwxyzjn/cleanrl,
``cleanrl/dqn.py``) with its CartPole-v1 defaults, reproduced in one file
without the tensorboard / wandb / video plumbing:

* QNetwork: ``self.network = nn.Sequential(Linear(4, 120), ReLU, Linear(120, 84),
  ReLU, Linear(84, 2))``
* Adam, lr 2.5e-4; replay buffer of 10 000 transitions; gamma 0.99;
  hard target update (tau 1.0) every 500 steps; batch 128;
  epsilon linearly 1.0 -> 0.05 over the first half of the run;
  learning starts after 10 000 steps; one gradient step every 10 env steps;
  500 000 env steps; seed 1.
* As in CleanRL, the TD target bootstraps through time-limit truncations
  (only true terminations stop bootstrapping) and uses the real final
  observation of a truncated episode as its next state.

Differences from CleanRL (none change the learning rule): a single
``gymnasium`` env instead of a 1-env ``SyncVectorEnv``; a small numpy replay
buffer instead of stable-baselines3's; ``torch.set_num_threads(2)``; the final
evaluation is greedy (epsilon 0), not CleanRL's epsilon 0.05.

What it writes to ``models/cartpole/`` (the directory is overwritten):

* ``cartpole.pt``           ``torch.save`` of the state_dict
                            (keys ``network.0.weight``, ``network.0.bias``, ...).
* ``cartpole.safetensors``  the same tensors under the same key names.
* ``cartpole.onnx``         TorchScript exporter (dynamo=False), opset 17, input
                            ``obs`` [batch, 4] -> output ``q`` [batch, 2].
* ``states.npy``            float32 [64, 4]: states visited by the trained greedy
                            policy during evaluation episodes.
* ``qvalues.npy``           float32 [64, 2]: PyTorch Q-values for those states.
* ``README.md``             model card with the measured evaluation return.

The script fails (non-zero exit, nothing written) if the greedy policy's mean
return over 20 evaluation episodes is below 400, or if onnxruntime disagrees
with PyTorch by more than 1e-5 on ``states.npy``.
"""

from __future__ import annotations

import argparse
import os
import random
import time
import warnings
from pathlib import Path

# Idle OpenMP workers must sleep, not spin: with 2 threads on 2 busy cores the
# default spin-wait made each gradient step ~10x slower. Set before torch loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import onnx  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from safetensors.torch import load_file, save_file  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
ENV_ID = "CartPole-v1"
MIN_MEAN_RETURN = 400.0
ORT_TOLERANCE = 1e-5


class QNetwork(nn.Module):
    """CleanRL's QNetwork for a 4-dim observation and 2 actions."""

    def __init__(self, obs_dim: int = 4, n_actions: int = 2) -> None:
        super().__init__()
        self.network = nn.Sequential(
            nn.Linear(obs_dim, 120),
            nn.ReLU(),
            nn.Linear(120, 84),
            nn.ReLU(),
            nn.Linear(84, n_actions),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.network(x)


class ReplayBuffer:
    """Uniform FIFO replay buffer of (obs, next_obs, action, reward, done)."""

    def __init__(self, size: int, obs_dim: int, rng: np.random.Generator) -> None:
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.actions = np.zeros(size, np.int64)
        self.rewards = np.zeros(size, np.float32)
        self.dones = np.zeros(size, np.float32)
        self.size, self.pos, self.full, self.rng = size, 0, False, rng

    def add(self, obs, next_obs, action, reward, done) -> None:
        i = self.pos
        self.obs[i], self.next_obs[i] = obs, next_obs
        self.actions[i], self.rewards[i], self.dones[i] = action, reward, done
        self.pos = (self.pos + 1) % self.size
        self.full = self.full or self.pos == 0

    def sample(self, batch: int):
        idx = self.rng.integers(0, self.size if self.full else self.pos, batch)
        return (
            torch.from_numpy(self.obs[idx]),
            torch.from_numpy(self.next_obs[idx]),
            torch.from_numpy(self.actions[idx]),
            torch.from_numpy(self.rewards[idx]),
            torch.from_numpy(self.dones[idx]),
        )


def linear_schedule(start_e: float, end_e: float, duration: float, t: int) -> float:
    slope = (end_e - start_e) / duration
    return max(slope * t + start_e, end_e)


def greedy_action(q_network: nn.Module, obs: np.ndarray) -> int:
    with torch.no_grad():
        return int(q_network(torch.from_numpy(obs).unsqueeze(0)).argmax(dim=1).item())


def train(args: argparse.Namespace, make_env=lambda: gym.make(ENV_ID)) -> tuple[QNetwork, float]:
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.use_deterministic_algorithms(True)

    env = make_env()
    env.action_space.seed(args.seed)
    obs_dim = env.observation_space.shape[0]
    n_actions = env.action_space.n

    q_network = QNetwork(obs_dim, n_actions)
    target_network = QNetwork(obs_dim, n_actions)
    target_network.load_state_dict(q_network.state_dict())
    optimizer = torch.optim.Adam(q_network.parameters(), lr=args.learning_rate)
    rb = ReplayBuffer(args.buffer_size, obs_dim, np.random.default_rng(args.seed))

    start = time.perf_counter()
    obs, _ = env.reset(seed=args.seed)
    obs = obs.astype(np.float32)
    episode_return, recent_returns = 0.0, []
    for global_step in range(args.total_timesteps):
        epsilon = linear_schedule(
            args.start_e, args.end_e, args.exploration_fraction * args.total_timesteps, global_step
        )
        if random.random() < epsilon:
            action = int(env.action_space.sample())
        else:
            action = greedy_action(q_network, obs)

        next_obs, reward, terminated, truncated, _ = env.step(action)
        next_obs = next_obs.astype(np.float32)
        episode_return += float(reward)
        # `next_obs` is the real final observation even on truncation, and only a
        # true termination stops bootstrapping: CleanRL's `real_next_obs` + `terminations`.
        rb.add(obs, next_obs, action, reward, float(terminated))

        if terminated or truncated:
            recent_returns = (recent_returns + [episode_return])[-20:]
            episode_return = 0.0
            obs, _ = env.reset()
            obs = obs.astype(np.float32)
        else:
            obs = next_obs

        if global_step > args.learning_starts:
            if global_step % args.train_frequency == 0:
                b_obs, b_next, b_act, b_rew, b_done = rb.sample(args.batch_size)
                with torch.no_grad():
                    target_max, _ = target_network(b_next).max(dim=1)
                    td_target = b_rew + args.gamma * target_max * (1 - b_done)
                old_val = q_network(b_obs).gather(1, b_act.unsqueeze(1)).squeeze(1)
                loss = F.mse_loss(td_target, old_val)
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()

            if global_step % args.target_network_frequency == 0:
                for t_param, q_param in zip(target_network.parameters(), q_network.parameters()):
                    t_param.data.copy_(args.tau * q_param.data + (1.0 - args.tau) * t_param.data)

        if (global_step + 1) % 50_000 == 0:
            mean_recent = np.mean(recent_returns) if recent_returns else float("nan")
            print(
                f"step {global_step + 1:>7}  epsilon {epsilon:.3f}  "
                f"mean return (last 20 train episodes) {mean_recent:6.1f}  "
                f"{time.perf_counter() - start:6.1f}s",
                flush=True,
            )
    env.close()
    return q_network, time.perf_counter() - start


def evaluate(q_network: nn.Module, episodes: int, seed: int,
             make_env=lambda: gym.make(ENV_ID)) -> tuple[list[float], list[np.ndarray]]:
    """Greedy rollouts; episode i is reset with seed `seed + i`. Returns returns and visited states."""
    env = make_env()
    returns, trajectories = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        states, done, ep_return = [], False, 0.0
        while not done:
            obs = obs.astype(np.float32)
            states.append(obs)
            obs, reward, terminated, truncated, _ = env.step(greedy_action(q_network, obs))
            ep_return += float(reward)
            done = terminated or truncated
        returns.append(ep_return)
        trajectories.append(np.stack(states))
    env.close()
    return returns, trajectories


def pick_states(trajectories: list[np.ndarray], n: int = 64, episodes: int = 4) -> np.ndarray:
    """`n` states evenly spaced in time over the first `episodes` evaluation episodes."""
    per = [n // episodes + (1 if i < n % episodes else 0) for i in range(episodes)]
    picked = []
    for traj, k in zip(trajectories[:episodes], per):
        idx = np.linspace(0, len(traj) - 1, k).round().astype(int)
        picked.append(traj[idx])
    return np.ascontiguousarray(np.concatenate(picked), dtype=np.float32)


def export_onnx(model: nn.Module, path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            model,
            (torch.zeros(1, 4),),
            str(path),
            dynamo=False,
            opset_version=17,
            input_names=["obs"],
            output_names=["q"],
            dynamic_axes={"obs": {0: "batch"}, "q": {0: "batch"}},
        )
    onnx.checker.check_model(onnx.load(str(path)))


def write_model_card(path: Path, args, mean_return, std_return, min_return, train_seconds, files, ort_diff):
    rows = "\n".join(f"| `{name}` | {size:,} bytes | {what} |" for name, size, what in files)
    path.write_text(
        f"""# CartPole-v1 DQN Q-network

A small MLP Q-network for Gymnasium's `{ENV_ID}` (observation: cart position,
cart velocity, pole angle, pole angular velocity; actions: 0 = push left,
1 = push right), trained with DQN. Acting greedily (`argmax` over the two
Q-values) balances the pole; the episode cap is 500.

## Network

`QNetwork.network = nn.Sequential(Linear(4, 120), ReLU, Linear(120, 84), ReLU, Linear(84, 2))`,
float32, input `obs` [batch, 4] -> output `q` [batch, 2]. Tensor names:
`network.0.weight` [120, 4], `network.0.bias` [120], `network.2.weight` [84, 120],
`network.2.bias` [84], `network.4.weight` [2, 84], `network.4.bias` [2].

## Training

CleanRL's `dqn.py` with its CartPole-v1 defaults, reproduced in
`scripts/train_cartpole.py` (gymnasium {gym.__version__}, torch {torch.__version__}, CPU,
`torch.set_num_threads({args.threads})`):

| hyperparameter | value |
|---|---|
| seed | {args.seed} |
| total_timesteps | {args.total_timesteps:,} |
| learning_rate (Adam) | {args.learning_rate} |
| buffer_size | {args.buffer_size:,} |
| gamma | {args.gamma} |
| tau | {args.tau} |
| target_network_frequency | {args.target_network_frequency} |
| batch_size | {args.batch_size} |
| start_e -> end_e | {args.start_e} -> {args.end_e} |
| exploration_fraction | {args.exploration_fraction} |
| learning_starts | {args.learning_starts:,} |
| train_frequency | {args.train_frequency} |

Training took {train_seconds:.0f} s on 2 CPU threads.

## Evaluation

Greedy policy (epsilon 0), {args.eval_episodes} episodes, episode `i` reset with seed
`{args.eval_seed} + i`: mean return **{mean_return:.1f}** (std {std_return:.1f}, min {min_return:.0f}; max possible 500).

`states.npy` holds 64 states visited by this greedy policy (evenly spaced in time over the
first 4 evaluation episodes) and `qvalues.npy` the PyTorch Q-values for them. onnxruntime
on `cartpole.onnx` matches them to a max abs diff of {ort_diff:.2e}.

## Files

| file | size | contents |
|---|---|---|
{rows}

## Reproduce

```
/work/venv/bin/python scripts/train_cartpole.py
```

(Setup in the script's docstring. Not run in CI; the outputs are committed.)
"""
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--total-timesteps", type=int, default=500_000)
    p.add_argument("--learning-rate", type=float, default=2.5e-4)
    p.add_argument("--buffer-size", type=int, default=10_000)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--tau", type=float, default=1.0)
    p.add_argument("--target-network-frequency", type=int, default=500)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--start-e", type=float, default=1.0)
    p.add_argument("--end-e", type=float, default=0.05)
    p.add_argument("--exploration-fraction", type=float, default=0.5)
    p.add_argument("--learning-starts", type=int, default=10_000)
    p.add_argument("--train-frequency", type=int, default=10)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--eval-seed", type=int, default=1000)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", type=Path, default=REPO / "models" / "cartpole")
    args = p.parse_args()
    torch.set_num_threads(args.threads)

    q_network, train_seconds = train(args)
    q_network.eval()
    print(f"training: {args.total_timesteps:,} steps in {train_seconds:.1f}s")

    returns, trajectories = evaluate(q_network, args.eval_episodes, args.eval_seed)
    mean_return = float(np.mean(returns))
    print(f"greedy evaluation over {len(returns)} episodes (seeds {args.eval_seed}..): "
          f"mean {mean_return:.1f}, std {np.std(returns):.1f}, min {min(returns):.0f}, max {max(returns):.0f}")
    if mean_return < MIN_MEAN_RETURN:
        raise SystemExit(f"mean return {mean_return:.1f} < {MIN_MEAN_RETURN}; nothing written")

    states = pick_states(trajectories)
    with torch.no_grad():
        qvalues = q_network(torch.from_numpy(states)).numpy().astype(np.float32)
    assert states.shape == (64, 4) and qvalues.shape == (64, 2)

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    state_dict = {k: v.detach().contiguous() for k, v in q_network.state_dict().items()}
    torch.save(state_dict, out / "cartpole.pt")
    save_file(state_dict, str(out / "cartpole.safetensors"))
    export_onnx(q_network, out / "cartpole.onnx")
    np.save(out / "states.npy", states)
    np.save(out / "qvalues.npy", qvalues)

    # Round-trip checks: safetensors and .pt reload bit-exactly, onnxruntime matches PyTorch.
    st = load_file(str(out / "cartpole.safetensors"))
    pt = torch.load(out / "cartpole.pt", weights_only=True)
    for k, v in state_dict.items():
        assert torch.equal(st[k], v) and torch.equal(pt[k], v), k
    sess = ort.InferenceSession(str(out / "cartpole.onnx"), providers=["CPUExecutionProvider"])
    ort_q = sess.run(["q"], {"obs": states})[0]
    ort_diff = float(np.abs(ort_q - qvalues).max())
    ort_q1 = sess.run(["q"], {"obs": states[:1]})[0]
    ort_diff = max(ort_diff, float(np.abs(ort_q1 - qvalues[:1]).max()))
    print(f"onnxruntime vs PyTorch on states.npy (batch 64 and 1): max abs diff {ort_diff:.3e}")
    if ort_diff > ORT_TOLERANCE:
        raise SystemExit(f"onnxruntime mismatch {ort_diff:.3e} > {ORT_TOLERANCE}")

    files = [
        ("cartpole.pt", "torch.save of the state_dict"),
        ("cartpole.safetensors", "same tensors, same key names"),
        ("cartpole.onnx", "opset 17, `obs` [batch, 4] -> `q` [batch, 2]"),
        ("states.npy", "float32 [64, 4], states visited by the greedy policy"),
        ("qvalues.npy", "float32 [64, 2], PyTorch Q-values for `states.npy`"),
    ]
    files = [(name, (out / name).stat().st_size, what) for name, what in files]
    write_model_card(out / "README.md", args, mean_return, float(np.std(returns)), min(returns),
                     train_seconds, files, ort_diff)
    for f in sorted(out.iterdir()):
        print(f"wrote {f.relative_to(REPO) if f.is_relative_to(REPO) else f}  {f.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()
