"""Env steps per second of the batched torch envs against torchrl's GymEnv("MountainCar-v0").

Every env runs the same torchrl ``rollout`` with random actions (auto-reset on done), so the
figures include torchrl's per-step TensorDict overhead, which is what a collector pays.

    python -m benchmarks.env_throughput [--steps 200] [--json PATH] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torchrl.envs import GymEnv

from kernel_rl.envs import make_env


def steps_per_second(env, steps: int) -> float:
    env.rollout(5, break_when_any_done=False)  # warm-up
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    return env.batch_size.numel() * steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="rollout length per measurement")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", help="also write the results to this file")
    args = parser.parse_args()
    torch.manual_seed(0)
    gym_sps = steps_per_second(GymEnv("MountainCar-v0", device=args.device), args.steps)
    rows = [
        {"env": "GymEnv(MountainCar-v0)", "batch": 1, "steps_per_s": gym_sps, "ratio_vs_gym": 1.0}
    ]
    for name in ("mountain_car", "portfolio"):
        for batch in (1, 64, 1024):
            sps = steps_per_second(make_env(name, batch, device=args.device, seed=0), args.steps)
            rows.append(
                {"env": name, "batch": batch, "steps_per_s": sps, "ratio_vs_gym": sps / gym_sps}
            )
    print(f"{'env':<24}{'batch':>7}{'steps/s':>14}{'x GymEnv':>10}")
    for r in rows:
        print(f"{r['env']:<24}{r['batch']:>7}{r['steps_per_s']:>14,.0f}{r['ratio_vs_gym']:>10.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"device": args.device, "steps": args.steps, "rows": rows}, fh, indent=2)


if __name__ == "__main__":
    main()
