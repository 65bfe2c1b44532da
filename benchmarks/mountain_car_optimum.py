"""The best mean return reachable on gymnasium's MountainCar-v0 from the report's evaluation starts.

MountainCar-v0 is deterministic once reset, so each start (x0, 0) has a fewest number of steps to
the goal. ``envs.optimal_steps`` finds it by exhaustive search over bang-bang action sequences
(full push back / forward; the third action, no push, never shortens a path) with at most
``--switches`` switches, on gymnasium's dynamics (its left wall, float64). Each figure is reached
by a real action sequence, so the best mean return is at least this; a policy scoring above it
would be an error in the evaluation. The starts are those of the report's gym evaluation
(``eval_starts``): 100 copies of ``MountainCar-v0`` reset once, copy i with seed
``eval_seed(seed) + i``, so no two seeds share a start.

    python -m benchmarks.mountain_car_optimum --seeds 100,101,102,103,104 --json reports/mountain_car_optimum.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from torchrl.envs import EnvBase

from kernel_rl import envs

LIMIT = 200  # MountainCar-v0's TimeLimit


STARTS = 100  # evaluation episodes per seed


def eval_seed(seed: int) -> int:
    """The reset seed of the first of a training seed's ``STARTS`` evaluation copies (copy i
    takes it + i): blocks of ``STARTS``, disjoint between seeds. (Before 2026-12-22 it was
    1000 + seed, so consecutive seeds shared 99 of their starts.)"""
    return 1000 + STARTS * seed


def eval_env(seed: int) -> EnvBase:
    """The report's gym evaluation env of a training seed: ``STARTS`` seeded copies."""
    return envs.make_env("MountainCar-v0", batch_size=STARTS, seed=eval_seed(seed))


def eval_starts(seed: int) -> list[float]:
    """The start positions of the report's gym evaluation for a training seed."""
    return eval_env(seed).reset()["observation"][..., 0].double().reshape(-1).tolist()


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
