"""A lever on and off: the same learner with and without a set of overrides, on training seeds.

The learner is the on-policy batch one (``algorithm=batch``, whatever the env group chooses)
unless the overrides name another (``--off algorithm=sac --on algorithm=sac ...``).

Each (env, setting, seed) is one ``python train.py`` process with one torch thread; the greedy
evaluation return (``eval.episodes`` episodes from ``eval.seed``) is read from its checkpoint at
every evaluated budget. Settings are chosen on these training seeds (0-2 by default) and
reported by ``benchmarks/suite.py`` on its held-out ones. Finished runs are kept under
``<out>/<lever>/`` and reused when the script is run again.

    python -m benchmarks.levers normalize --off policy.normalize=bounds --on policy.normalize=auto \\
        --envs inverted_pendulum,inverted_double_pendulum,cartpole

Writes ``<out>/<lever>.md``: per env, setting and evaluated budget, each seed's return and the mean.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
#: the env steps each run is evaluated at (about: whole iterations of the env group's batch)
BUDGETS = (48_000, 96_000, 144_000)


def schedule(env: str, overrides: Sequence[str] = ()) -> tuple[int, int]:
    """(iterations, eval.every) of a run on the env group ``configs/env/<env>.yaml`` with
    ``overrides`` (which may change the env steps of an iteration): evaluated about every
    ``BUDGETS[0]`` env steps (at least every iteration), ``len(BUDGETS)`` times."""
    from kernel_rl.run.cli import compose_config

    cfg = compose_config([f"env={env}", *with_learner(overrides)])
    every = max(1, BUDGETS[0] // (int(cfg.env.batch_size) * int(cfg.env.max_steps)))
    return every * len(BUDGETS), every


def with_learner(overrides: Sequence[str]) -> list[str]:
    """``overrides`` with ``algorithm=batch`` first unless they name the learner."""
    named = any(o.lstrip("+~").startswith("algorithm=") for o in overrides)
    return list(overrides) if named else ["algorithm=batch", *overrides]


def run_one(
    out: Path, env: str, name: str, overrides: list[str], seed: int, its: int, every: int
) -> Path:
    """Train one run of ``its`` iterations evaluated every ``every`` (unless its summary
    exists); returns its directory."""
    run_dir = out / f"{env}-{name}-{seed}-{its}it"
    if (run_dir / "summary.json").is_file():
        return run_dir
    cmd = [
        sys.executable, str(ROOT / "train.py"), f"env={env}", *with_learner(overrides), f"seed={seed}",
        f"algorithm.iterations={its}", f"eval.every={every}", "eval.episodes=20", "threads=1",
        "logger.progress=false", "plots=false", f"run_dir={run_dir}",
    ]  # fmt: skip
    # the library of this checkout (a worktree's, not an editable install's elsewhere)
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    env_vars = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": path}
    done = subprocess.run(cmd, cwd=ROOT, env=env_vars, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr[-2000:]}")
    return run_dir


def returns(run_dir: Path) -> dict[int, float]:
    """The greedy evaluation return by env steps, from the run's checkpoint history."""
    state = torch.load(run_dir / "checkpoint.pt", weights_only=True)["state"]
    return {
        int(r["train/env_steps"]): r["eval/return"] for r in state["history"] if "eval/return" in r
    }


def main() -> None:
    from benchmarks.suite import code_commit

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("lever", help="a name for the lever (the output's file name)")
    parser.add_argument("--off", nargs="*", default=[], help="overrides of the lever off")
    parser.add_argument("--on", nargs="+", required=True, help="overrides of the lever on")
    parser.add_argument("--envs", required=True, help="comma-separated env groups")
    parser.add_argument("--seeds", default="0,1,2", help="training seeds")
    parser.add_argument(
        "--iterations", type=int, help="train this many iterations, evaluated after the last "
        "(instead of the env-step schedule), e.g. 8 for the default Mountain Car run"
    )  # fmt: skip
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", default=str(ROOT / "reports" / "levers"))
    args = parser.parse_args()
    out = Path(args.out) / args.lever
    out.mkdir(parents=True, exist_ok=True)
    envs, seeds = args.envs.split(","), [int(s) for s in args.seeds.split(",")]
    settings = {"off": args.off, "on": args.on}
    # composed here: Hydra's global state is not thread-safe
    plans = {
        (e, n): (args.iterations,) * 2 if args.iterations else schedule(e, o)
        for e in envs for n, o in settings.items()
    }  # fmt: skip
    jobs = [(e, n, o, s, *plans[e, n]) for e in envs for n, o in settings.items() for s in seeds]
    start = time.perf_counter()
    with ThreadPoolExecutor(args.jobs) as pool:  # each job is its own process
        dirs = list(pool.map(lambda j: run_one(out, *j), jobs))
    lines = [
        f"# Lever `{args.lever}`: on `{' '.join(args.on)}`, off `{' '.join(args.off) or '(defaults)'}`",
        "",
        f"`python -m benchmarks.levers {' '.join(sys.argv[1:])}` ({time.strftime('%Y-%m-%d')}; "
        f"code {code_commit()}; training seeds {args.seeds}; greedy return of 20 episodes; "
        f"{(time.perf_counter() - start) / 60:.1f} min for the runs not already there)",
        "",
        "| env | lever | env steps: each seed's return (mean) |",
        "|---|---|---|",
    ]
    results: dict[tuple[str, str], dict[int, list[float]]] = {}
    to_goal: dict[tuple[str, str], list[int | None]] = {}
    for (env, name, *_), run_dir in zip(jobs, dirs, strict=True):
        for steps, value in returns(run_dir).items():
            results.setdefault((env, name), {}).setdefault(steps, []).append(value)
        summary = json.loads((run_dir / "summary.json").read_text())
        if "optimal_steps" in summary:  # a task that knows its optimum: the greedy steps too
            to_goal.setdefault((env, name), []).append(summary.get("eval_steps_to_goal"))
    for (env, name), by_steps in results.items():
        cells = [
            f"{steps:,}: {' / '.join(f'{v:.0f}' for v in vals)} ({sum(vals) / len(vals):.0f})"
            for steps, vals in sorted(by_steps.items())
        ]
        lines.append(f"| {env} | {name} | {'; '.join(cells)} |")
    if to_goal:
        lines += ["", "| env | lever | greedy steps to the goal after the last iteration, each seed |",
                  "|---|---|---|"]  # fmt: skip
        for (env, name), steps in to_goal.items():
            lines.append(f"| {env} | {name} | {' / '.join(str(s or 'never') for s in steps)} |")
    (Path(args.out) / f"{args.lever}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
