"""Two parallel jobs on one machine against one job (issue [scale], item 5).

    python -m benchmarks.parallel_jobs [--json reports/parallel_jobs.json] [--iterations 4]

Times, as whole ``train.py`` processes on this machine's cores:

- ``one job``: ``python train.py seed=0`` (torch takes every core);
- ``one job, 1 thread``: the same with ``threads=1``: (this / one job) is the best a 2-job sweep
  on 2 cores can do, since each of its jobs has one core;
- ``2 jobs, shared``: ``python train.py -m seed=0,1 hydra/launcher=joblib_local``, each job
  sized to its share of the cores (``threads`` null: cores // n_jobs);
- ``2 jobs, oversubscribed``: the same with ``threads=<all cores>`` in each job, the setting
  that made dense kernel sums ~30x slower (cut at ``--limit`` seconds).

Prints and writes each wall time and its ratio to the one job (the target for the shared
sweep: <= 1.3x, i.e. two runs for little more than the price of one).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def wall(args: list[str], limit: float) -> float | None:
    """Seconds of ``train.py args`` in a fresh directory, or None past ``limit``."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, str(ROOT / "train.py"), *args, "logger.progress=false",
               f"hydra.run.dir={tmp}/run", f"hydra.sweep.dir={tmp}/sweep"]  # fmt: skip
        t0 = time.perf_counter()
        try:
            out = subprocess.run(cmd, capture_output=True, text=True, timeout=limit, cwd=tmp)
        except subprocess.TimeoutExpired:
            return None
        if out.returncode != 0:
            raise RuntimeError(out.stderr[-2000:])
        return time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--limit", type=float, default=600.0)
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    common = [f"algorithm.iterations={args.iterations}", "plots=false"]
    sweep = ["-m", "seed=0,1", "hydra/launcher=joblib_local", *common]
    rows = {
        "one job": wall(["seed=0", *common], args.limit),
        "one job, 1 thread": wall(["seed=0", "threads=1", *common], args.limit),
        "2 jobs, shared": wall(sweep, args.limit),
        "2 jobs, oversubscribed": wall([*sweep, f"threads={cores}"], args.limit),
    }
    one = rows["one job"]
    print(f"{cores} cores, default training for {args.iterations} iterations per job")
    print(f"{'':24s} {'wall s':>8s} {'x one job':>10s}")
    result = {"cores": cores, "iterations": args.iterations, "rows": {}}
    for name, seconds in rows.items():
        ratio = None if seconds is None or one is None else seconds / one
        shown = f"> {args.limit:.0f}" if seconds is None else f"{seconds:.1f}"
        print(f"{name:24s} {shown:>8s} {'' if ratio is None else f'{ratio:.2f}x':>10s}")
        result["rows"][name] = {"wall_s": seconds, "ratio": ratio}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
