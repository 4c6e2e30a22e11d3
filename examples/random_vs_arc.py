"""A random policy against the paper's ARC baseline on exo_mj/KneeExoMotion-v0 (trains nothing).

    pip install -e '.[gym]'
    python examples/random_vs_arc.py [--episodes 3] [--episode-s 10]

The random policy draws motion references uniformly from the action space; the baseline is
FARC + its reference filter (exo_mj.envs.baseline.ARCPolicy) driving the environment's C3
loop, i.e. ``exo-mj run --experiment set3`` with the same seeds.  Prints the mean reward per
step and the rms interaction torque of each.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np

import exo_mj.envs  # noqa: F401  (registers the ids)
from exo_mj.envs.baseline import ARCPolicy


def run_episode(env: gym.Env, policy: str, seed: int) -> tuple[float, float]:
    """Mean reward per step and rms F_hm [N·m] of one episode."""
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    arc = ARCPolicy.for_env(env) if policy == "arc" else None
    if arc is not None:
        arc.reset(obs)
    rewards = []
    while True:
        action = arc(obs) if arc is not None else env.action_space.sample()
        obs, reward, terminated, truncated, info = env.step(action)
        if arc is not None:
            arc.observe(info)
        rewards.append(reward)
        if terminated or truncated:
            return float(np.mean(rewards)), info["metrics"]["f_hm_rms"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--episode-s", type=float, default=10.0)
    args = ap.parse_args()
    env = gym.make("exo_mj/KneeExoMotion-v0", experiment="set3", episode_s=args.episode_s)
    try:
        for policy in ("random", "arc"):
            results = [run_episode(env, policy, seed) for seed in range(args.episodes)]
            reward, f_rms = np.mean(results, axis=0)
            print(f"{policy:>6s}: mean reward per step {reward:10.4g}, rms F_hm {f_rms:7.3g} N*m")
    finally:
        env.close()


if __name__ == "__main__":
    main()
