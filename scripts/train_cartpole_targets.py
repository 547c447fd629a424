#!/usr/bin/env python3
"""Train the four-policy CartPole set shipped in ``models/cartpole-targets/``.

Run BY HAND (never from cargo or CI); the outputs are committed.

Four DQN policies for Gymnasium's CartPole-v1 that each keep the pole up
*and* drive the cart to a different target position x* (-1.0, -0.4, 0.4,
1.0): the reward of each step is ``0.5 + 0.5 * exp(-((x - x*) / 0.4)^2)``
instead of CartPole's constant 1, so a policy earns most by balancing near
its own target. All four share CleanRL's CartPole QNetwork (4-120-84-2), so
a policy set stacks them into one pass, and they disagree about which way to
push exactly when the cart is between targets: the situation where acting
legibly tells an observer which target the agent is heading for.

Training is ``scripts/train_cartpole.py``'s CleanRL DQN with its defaults
(500 000 steps, seed 1 + index), one policy after another:

    /work/venv/bin/python scripts/train_cartpole_targets.py [--threads 1]
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

import train_cartpole as tc  # noqa: E402

TARGETS = {"far-left": -1.0, "left": -0.4, "right": 0.4, "far-right": 1.0}
WIDTH = 0.4


class TargetPosition(gym.Wrapper):
    """CartPole whose reward is highest near the cart position `target`."""

    def __init__(self, env: gym.Env, target: float) -> None:
        super().__init__(env)
        self.target = target

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        x = float(obs[0])
        reward = 0.5 + 0.5 * np.exp(-(((x - self.target) / WIDTH) ** 2))
        return obs, reward, terminated, truncated, info


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--total-timesteps", type=int, default=500_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--out", type=Path, default=tc.REPO / "models" / "cartpole-targets")
    p.add_argument("--only", nargs="*", default=list(TARGETS), choices=list(TARGETS),
                   help="retrain only these policies (the others are read back from --out)")
    p.add_argument("--seed", action="append", default=[], metavar="NAME=SEED",
                   help="training seed of a policy (default: 1 + its index)")
    cli = p.parse_args()
    seeds = {name: 1 + i for i, name in enumerate(TARGETS)}
    seeds.update({k: int(v) for k, v in (s.split("=") for s in cli.seed)})
    torch.set_num_threads(cli.threads)
    out: Path = cli.out
    out.mkdir(parents=True, exist_ok=True)

    defaults = dict(
        total_timesteps=cli.total_timesteps, learning_rate=2.5e-4, buffer_size=10_000, gamma=0.99,
        tau=1.0, target_network_frequency=500, batch_size=128, start_e=1.0, end_e=0.05,
        exploration_fraction=0.5, learning_starts=10_000, train_frequency=10,
    )
    report_path = out / "training.json"
    report = json.loads(report_path.read_text()) if report_path.exists() else {}
    visited = []
    for name, target in TARGETS.items():
        make_env = lambda t=target: TargetPosition(gym.make(tc.ENV_ID), t)  # noqa: E731
        if name not in cli.only:
            net = tc.QNetwork()
            net.load_state_dict(torch.load(out / f"{name}.pt", weights_only=True))
            net.eval()
            _, trajs = tc.evaluate(net, cli.eval_episodes, 1000, make_env)
            visited.append(tc.pick_states(trajs, n=16, episodes=2))
            continue
        args = argparse.Namespace(seed=seeds[name], **defaults)
        net, seconds = tc.train(args, make_env)
        net.eval()
        returns, trajs = tc.evaluate(net, cli.eval_episodes, 1000, make_env)
        lengths = [len(t) for t in trajs]
        # Distance to the target over the second half of each episode.
        dist = float(np.mean([np.abs(t[len(t) // 2:, 0] - target).mean() for t in trajs]))
        report[name] = dict(target=target, seed=seeds[name], train_seconds=round(seconds, 1),
                            mean_length=float(np.mean(lengths)), mean_return=float(np.mean(returns)),
                            mean_abs_distance_second_half=dist)
        print(name, report[name], flush=True)
        sd = {k: v.detach().contiguous() for k, v in net.state_dict().items()}
        torch.save(sd, out / f"{name}.pt")
        save_file(sd, str(out / f"{name}.safetensors"))
        tc.export_onnx(net, out / f"{name}.onnx")
        visited.append(tc.pick_states(trajs, n=16, episodes=2))
    np.save(out / "states.npy", np.ascontiguousarray(np.concatenate(visited), dtype=np.float32))
    report = {k: report[k] for k in TARGETS if k in report}
    report_path.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
