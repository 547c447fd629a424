#!/usr/bin/env python3
"""A legible CartPole agent in a gymnasium loop, in-process.

    pip install ./python gymnasium
    python examples/gym_cartpole.py [--policy left] [--alpha 1.0] [--episodes 3]

The agent pursues one of the four CartPole policies of
models/cartpole-targets (each balances the pole while driving the cart to
its own target position) and acts legibly: among good actions it prefers
those that let an observer tell which policy it follows. The sequential
observer's belief is printed as the episode goes.
"""

import argparse
import pathlib

import gymnasium as gym
import numpy as np

import legible

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="left")
    ap.add_argument("--alpha", type=float, default=1.0)
    ap.add_argument("--episodes", type=int, default=3)
    args = ap.parse_args()

    policies = legible.PolicySet.load(ROOT / "models" / "cartpole-targets" / "set.toml")
    env = gym.make("CartPole-v1")
    for episode in range(args.episodes):
        observer = policies.episode(args.policy, alpha=args.alpha)
        obs, _ = env.reset(seed=episode)
        done, steps, ret, changed = False, 0, 0.0, 0
        while not done:
            out = observer.step(obs)  # CartPole observations are float32: read in place
            changed += out.actions != out.greedy_actions
            obs, reward, terminated, truncated, _ = env.step(out.actions)
            ret += reward
            steps += 1
            done = terminated or truncated
        belief = ", ".join(f"{n} {p:.3f}" for n, p in zip(policies.names, observer.belief))
        print(f"episode {episode}: return {ret:.0f}, {changed}/{steps} legible actions differ from greedy; "
              f"final belief: {belief}; cart at x = {obs[0]:+.2f}")

    # The same agent through stable-baselines3's call, for code written for SB3:
    agent = policies.agent(args.policy, alpha=args.alpha)
    obs, _ = env.reset(seed=0)
    action, _state = agent.predict(obs, deterministic=True)
    print(f"SB3-style predict: action {int(action)}")


if __name__ == "__main__":
    main()
