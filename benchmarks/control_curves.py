"""Learning curves on Pendulum-v1 and Acrobot-v1: does the learner get better with more data?

Each variant trains ``--iterations`` iterations per seed with the given overrides (defaults
otherwise: ``python train.py env=<env> algorithm=batch``, the on-policy learner), evaluating greedily every 2 iterations on the env's
seeded evaluation episodes (``eval.seed``). Prints, per env and variant, the mean over seeds of
the first, best and last evaluation and the largest fall of the seed-mean curve below its running
best; writes the curves to ``--json`` and a PNG per env beside it (``--replot``: only the PNGs).

    python -m benchmarks.control_curves --seeds 0,1,2 --json reports/control_curves.json
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.runs import history_of, train_seed  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENVS = ("pendulum", "acrobot")
VARIANTS = {
    "lengthscale 0.1, no step rejection (the defaults before 2026-12-16)": [
        "kernel.lengthscale=0.1", "algorithm.reject_worse=false"],
    "fill lengthscale, no step rejection": ["algorithm.reject_worse=false"],
    "fill lengthscale + step rejection: the defaults": [],
}  # fmt: skip


def curve(run_dir: Path) -> list[tuple[int, float]]:
    """(iteration, greedy evaluation return) of a run."""
    return [(h["iteration"], h["eval/return"]) for h in history_of(run_dir) if "eval/return" in h]


def largest_fall(mean: np.ndarray) -> float:
    """How far the curve ever falls below its running best (0 for a non-decreasing curve)."""
    return float((np.maximum.accumulate(mean) - mean).max())


def plot(results: dict, folder: Path) -> None:
    """One PNG per env: each variant's seed-mean evaluation curve (``control_<env>.png``)."""
    for env, variants in results["envs"].items():
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for name, row in variants.items():
            ax.plot(row["iterations"], np.mean(row["curves"], 0), marker="o", label=name)
        ax.set_xlabel("iteration")
        ax.set_ylabel(f"greedy evaluation return (mean of {len(results['seeds'])} seeds)")
        ax.set_title(f"{env}: learning curves")
        ax.legend(fontsize=7, loc="lower right")
        fig.tight_layout()
        fig.savefig(folder / f"control_{env}.png", dpi=100)
        plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--iterations", type=int, default=20)
    parser.add_argument("--envs", default=",".join(ENVS))
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run")
    parser.add_argument("--json", default=str(ROOT / "reports" / "control_curves.json"))
    parser.add_argument("--replot", action="store_true", help="only redraw the PNGs from --json")
    args = parser.parse_args()
    out, seeds = Path(args.json), [int(s) for s in args.seeds.split(",")]
    if args.replot:
        return plot(json.loads(out.read_text()), out.parent)
    date = f"{time.strftime('%Y-%m-%d')}, `python -m benchmarks.control_curves {' '.join(sys.argv[1:])}`"
    results: dict = {"date": date, "iterations": args.iterations, "seeds": seeds, "envs": {}}
    for env in args.envs.split(","):
        results["envs"][env] = {}
        for name, overrides in VARIANTS.items():
            extra = [f"env={env}", "algorithm=batch", f"algorithm.iterations={args.iterations}",
                     "eval.every=2"]  # fmt: skip
            extra.append(f"threads={args.threads}")
            curves = []
            for seed in seeds:
                tag = f"control/{env}/{re.sub(r'[^A-Za-z0-9]+', '_', name)}"
                d = train_seed(out.parent, tag, seed, [*extra, *overrides], False, "")
                curves.append(curve(d))
            mean = np.array([[r for _, r in c] for c in curves]).mean(0)
            row = {
                "overrides": overrides,
                "iterations": [i for i, _ in curves[0]],
                "curves": [[r for _, r in c] for c in curves],
                "first": float(mean[0]),
                "best": float(mean.max()),
                "last": float(mean[-1]),
                "largest_fall": largest_fall(mean),
            }
            results["envs"][env][name] = row
            print(
                f"{env:9s} {name:28s} first {row['first']:8.1f} best {row['best']:8.1f} "
                f"last {row['last']:8.1f} largest fall {row['largest_fall']:7.1f}",
                flush=True,
            )
    out.write_text(json.dumps(results, indent=1))
    plot(results, out.parent)


if __name__ == "__main__":
    main()
