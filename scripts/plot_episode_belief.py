#!/usr/bin/env python3
"""The README's picture: a policy set's posterior over one episode.

The shipped grid-world set (models/gridworld/set.toml: three Q-tables, one
per goal, Boltzmann observer tau = 0.1) drives one episode of the agent
pursuing goal g1 (top-right) from the empty corner (6, 0), once with
alpha = 0 (the original, greedy policy) and once with the set's alpha = 1
(the legible one). The sequential observer (`PolicySet.episode`) carries
its belief over g0, g1, g2 from step to step; the figure plots it.

    pip install ./python matplotlib
    python3 scripts/plot_episode_belief.py --out docs/figures/episode_belief.png

Prints each run's path and the belief after every step.
"""

import argparse

import numpy as np

import legible

# Actions of the grid world, in the set's index order: up, down, left, right.
MOVES = [(-1, 0), (1, 0), (0, -1), (0, 1)]
ARROWS = "^v<>"
SIZE = 7


def run(policies, goal_cell, start, alpha):
    """One episode under the sequential observer: (path, beliefs [T+1, C])."""
    ep = policies.episode("g1", alpha=alpha)
    r, c = start
    path = ""
    beliefs = [ep.belief.copy()]
    while (r, c) != goal_cell and len(path) < 4 * SIZE:
        a = int(ep.step(np.array(r * SIZE + c, dtype=np.int64)).actions)
        path += ARROWS[a]
        dr, dc = MOVES[a]
        r = min(max(r + dr, 0), SIZE - 1)
        c = min(max(c + dc, 0), SIZE - 1)
        beliefs.append(ep.belief.copy())
    return path, np.array(beliefs)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policies", default="models/gridworld/set.toml")
    p.add_argument("--out", default="runs/episode_belief.png")
    args = p.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    policies = legible.PolicySet.load(args.policies)
    runs = [(0.0, "original (alpha = 0)"), (policies.alpha, f"legible (alpha = {policies.alpha:g})")]
    colours = {"g0": "#1f77b4", "g1": "#d62728", "g2": "#7f7f7f"}
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), sharey=True, dpi=100)
    for ax, (alpha, title) in zip(axes, runs):
        path, beliefs = run(policies, (0, 6), (6, 0), alpha)
        print(f"alpha {alpha:g}: {path}")
        for t, b in enumerate(beliefs):
            print(f"  step {t:2d}  " + "  ".join(f"{n} {x:.3f}" for n, x in zip(policies.names, b)))
        steps = np.arange(len(beliefs))
        for k, name in enumerate(policies.names):
            label = f"{name} (pursued)" if name == "g1" else name
            ax.plot(steps, beliefs[:, k], marker="o", ms=3, color=colours.get(name), label=label,
                    lw=2.2 if name == "g1" else 1.4)
        ax.set_title(f"{title}: {path}", fontsize=10)
        ax.set_xlabel("step")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(r"observer's belief $P_t$(goal)")
    axes[1].legend(loc="center right", fontsize=9)
    fig.suptitle("Grid world, agent pursuing g1 from (6,0): the sequential observer's belief "
                 "(Boltzmann tau = 0.1)", fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
