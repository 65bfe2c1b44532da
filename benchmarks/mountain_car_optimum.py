"""The best mean return reachable on gymnasium's MountainCar-v0 from the report's evaluation starts.

MountainCar-v0 is deterministic once reset, so each start (x0, 0) has a fewest number of steps to
the goal. ``envs.optimal_steps`` finds it by exhaustive search over bang-bang action sequences
(full push back / forward; the third action, no push, never shortens a path) with at most
``--switches`` switches, on gymnasium's dynamics (its left wall, float64). Each figure is reached
by a real action sequence, so the best mean return is at least this; a policy scoring above it
would be an error in the evaluation. The starts are those of the report's gym evaluation:
``envs.make_env("MountainCar-v0", batch_size=100, seed=1000 + seed)`` reset once per seed.

    python benchmarks/mountain_car_optimum.py --seeds 0,1,2,3,4 --json reports/mountain_car_optimum.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from kernel_rl import envs

LIMIT = 200  # MountainCar-v0's TimeLimit


def eval_starts(seed: int) -> list[float]:
    """The 100 start positions of the report's gym evaluation for a training seed."""
    env = envs.make_env("MountainCar-v0", batch_size=100, seed=1000 + seed)
    return env.reset()["observation"][..., 0].double().reshape(-1).tolist()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--switches", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    rows = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        t0 = time.perf_counter()
        steps = [
            envs.optimal_steps((x, 0.0), 3, "wall", args.switches, LIMIT) or LIMIT
            for x in eval_starts(seed)
        ]
        best = -sum(steps) / len(steps)
        rows.append({"seed": seed, "best_mean_return": best, "steps": steps})
        print(f"seed {seed}: best mean return {best:.2f} over {len(steps)} starts "
              f"(fewest steps {min(steps)}-{max(steps)}), {time.perf_counter() - t0:.0f} s",
              flush=True)  # fmt: skip
    overall = sum(r["best_mean_return"] for r in rows) / len(rows)
    print(f"mean over the seeds: {overall:.2f}")
    if args.json:
        out = {"switches": args.switches, "best_mean_return": overall, "seeds": rows}
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
