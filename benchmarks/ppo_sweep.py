"""A fair PPO row on the paper's Mountain Car: a sweep of SB3 PPO settings on training seeds,
the best one reported on held-out seeds.

Every setting is rl-zoo3's ``MountainCar-v0`` entry with the changes in ``SETTINGS`` (batch,
epochs, clip, entropy, gamma, learning rate, parallel envs), trained on the paper's Mountain
Car (its gymnasium view, the suite's ``paper Mountain Car`` task: mixed starts for training, the
fixed start for evaluation) for ``BUDGET`` env steps: the env steps the kernel learner
(``experiment=mountain_car_paper``) needed on its slowest training seed to reach 1.05x the
optimum (``suite.kernel_budget``: the ablation defaults row's cap, 8 iterations), the
suite's largest budget on this task. The suite's evaluation
loop judges each (``suite.evaluate``: the unmodified env, deterministic actions), scored by the
return discounted at ``GAMMA``: gamma^(steps to the top - 1) for a success, so a faster
controller scores higher.

1. ``sweep``: every setting on ``TRAINING_SEEDS``; the best by the mean final score over them.
2. ``held_out``: the best setting on ``HELD_OUT_SEEDS``.

Each run is one process with one torch thread, ``--jobs`` at once; finished runs are kept in
``<out>/ppo_sweep.json`` and skipped when the script runs again (it resumes). Writes
``<out>/ppo_sweep.md``.

    python -m benchmarks.ppo_sweep             # hours per run on 2 cores: run it in the background
    python -m benchmarks.ppo_sweep --quick     # 2 settings, 1 seed, 20k steps (reports/ppo_sweep_quick)
    python -m benchmarks.ppo_sweep --report-only   # redraw ppo_sweep.md from ppo_sweep.json
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from benchmarks import suite  # noqa: E402
from kernel_rl import envs  # noqa: E402
from kernel_rl.envs.mountain_car import NEAR_OPTIMAL  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TASK = "paper Mountain Car"
#: the discount of the score (the paper's learner discounts by 0.98; the suite's Optuna
#: objective, ``eval.gamma``, by 0.99)
GAMMA = 0.99
TRAINING_SEEDS = (0, 1, 2)
HELD_OUT_SEEDS = suite.SEEDS
#: changes to rl-zoo3's MountainCar-v0 entry (normalize, 16 envs x 16 steps, 4 epochs, gamma
#: 0.99, GAE 0.98, no entropy bonus, lr 3e-4, clip 0.2, batch 64)
SETTINGS: dict[str, dict] = {
    "rl-zoo3": {},
    "larger batches (16 x 128 steps, minibatch 256)": {"n_steps": 128, "batch_size": 256},
    "more epochs (16 x 64 steps, 10 epochs, minibatch 256)": {
        "n_steps": 64, "n_epochs": 10, "batch_size": 256},
    "clip 0.1": {"clip_range": 0.1},
    "entropy 0.01": {"ent_coef": 0.01},
    "gamma 0.999": {"gamma": 0.999},
    "lr 1e-3": {"learning_rate": 1e-3},
    "lr 1e-4, 16 x 128 steps, minibatch 256": {
        "learning_rate": 1e-4, "n_steps": 128, "batch_size": 256},
    "wide (64 envs x 32 steps, minibatch 512)": {"n_envs": 64, "n_steps": 32, "batch_size": 512},
}  # fmt: skip


def run_job(job: dict) -> dict:
    """One PPO run (its own process, one torch thread)."""
    import torch

    torch.set_num_threads(1)
    task = suite.tasks()[TASK]
    overrides = SETTINGS[job["setting"]]
    out = suite.train_sb3("ppo", task, job["seed"], job["budget"], task.zoo["ppo"],
                          overrides=overrides, eval_gamma=GAMMA)  # fmt: skip
    return {**job, **out, "date": time.strftime("%Y-%m-%d")}


def final_score(record: dict) -> float:
    """A run's mean discounted return at its last evaluation."""
    return float(np.mean(record["curve"][-1][1]))


def best_setting(runs: dict[str, dict], settings: list[str], seeds: list[int]) -> str | None:
    """The setting with the highest mean final score over ``seeds`` (None until every one of
    its runs is in)."""
    means = {}
    for name in settings:
        scores = [final_score(runs[k]) for s in seeds if (k := f"{name}|{s}") in runs]
        if len(scores) == len(seeds):
            means[name] = float(np.mean(scores))
    return max(means, key=means.__getitem__) if len(means) == len(settings) else None


def steps_of(score: float) -> str:
    """Steps to the top from a discounted success score gamma^(steps - 1) (— for no success)."""
    return "—" if score <= 0 else f"{1 + np.log(score) / np.log(GAMMA):.0f}"


def greedy_steps(returns: list[float]) -> int | None:
    """Steps to the top in an evaluation: its slowest episode's, from the discounted returns
    gamma^(steps - 1) (None when an episode missed the top)."""
    if min(returns) <= 0:
        return None
    return max(round(1 + np.log(r) / np.log(GAMMA)) for r in returns)


def near_optimal_at(record: dict, optimum: int) -> int | None:
    """The env steps of a run's first evaluation within ``NEAR_OPTIMAL`` x ``optimum`` steps of
    the top (None: none was)."""
    for n, returns in record["curve"]:
        steps = greedy_steps(returns)
        if steps is not None and steps <= NEAR_OPTIMAL * optimum:
            return n
    return None


def held_out_rows(runs: dict[str, dict], optimum: int) -> tuple[str, list[dict]] | None:
    """The best setting and its held-out runs as ``reproduce.py``'s peer rows (greedy steps at
    each evaluation; the env steps of the first within ``NEAR_OPTIMAL`` x ``optimum``), or None until the
    sweep and the best setting's held-out runs are all in."""
    best = best_setting(runs, list(SETTINGS), list(TRAINING_SEEDS))
    if best is None or any(f"{best}|{s}" not in runs for s in HELD_OUT_SEEDS):
        return None
    rows = []
    for seed in HELD_OUT_SEEDS:
        record = runs[f"{best}|{seed}"]
        curve = [(n, greedy_steps(returns)) for n, returns in record["curve"]]
        rows.append({"seed": seed, "budget": record["budget"], "curve": curve,
                     "env_steps_to_near_optimal": near_optimal_at(record, optimum),
                     "wall_s_to_near_optimal": None, "final_greedy_steps": curve[-1][1]})  # fmt: skip
    return best, rows


def report(runs: dict[str, dict], settings: list[str], seeds: list[int], held: list[int],
           budget: int, meta: dict, out: Path) -> None:  # fmt: skip
    lines = [
        "# PPO on the paper's Mountain Car: a sweep on training seeds, the best on held-out ones",
        "",
        *(f"- {i['date']}, `{i['command']}` on {i['host']}" for i in meta["invocations"]),
        "",
        f"SB3 PPO, rl-zoo3's `MountainCar-v0` entry with each setting's changes, {budget:,} env "
        f"steps ({meta['budget_is']}), trained with "
        "the paper variant's mixed starts (half the copies at the fixed start, as in the kernel "
        "learner's batch; `batched_vec_env.py`), evaluated greedily from the fixed start by the suite's "
        f"loop. Score: the return discounted at {GAMMA} (gamma^(steps - 1) for reaching the top, "
        "0 for a timeout, < 0 for leaving the back); steps: the steps to the top that score means; "
        f"near-optimal: the env steps of the first evaluation within {NEAR_OPTIMAL}x the optimum's "
        "steps (the greedy policy is evaluated about 20 times a run, so this is a point of that grid).",
        "",
        "## Sweep (training seeds " + ", ".join(map(str, seeds)) + ")",
        "",
        "| setting | changes | " + " | ".join(f"seed {s}" for s in seeds) + " | mean |",
        "|---|---|" + "---|" * (len(seeds) + 1),
    ]
    optimum = envs.optimal_steps()
    assert optimum is not None

    def cell(r: dict) -> str:
        near = near_optimal_at(r, optimum)
        first = "never" if near is None else f"{near / 1e6:.2f}M"
        return f"{final_score(r):.3f} ({steps_of(final_score(r))} steps; near-optimal: {first})"

    for name in settings:
        scores = [runs.get(f"{name}|{s}") for s in seeds]
        cells = [cell(r) if r else "—" for r in scores]
        done = [final_score(r) for r in scores if r]
        mean = f"{np.mean(done):.3f}" if len(done) == len(seeds) else "—"
        lines.append(f"| {name} | `{SETTINGS[name] or 'none'}` | " + " | ".join(cells)
                     + f" | {mean} |")  # fmt: skip
    best = best_setting(runs, settings, seeds)
    lines += [
        "",
        f"Best: {best or 'not known until every sweep run is in'} (ties: the first listed).",
        "",
    ]
    if best is not None:
        lines += ["## The best setting on held-out seeds " + ", ".join(map(str, held)), "",
                  "| seed | score (steps; near-optimal from) | train wall s |", "|---|---|---|"]  # fmt: skip
        for s in held:
            r = runs.get(f"{best}|{s}")
            lines.append(
                f"| {s} | {cell(r)} | {r['train_wall_s']:.0f} |" if r else f"| {s} | — | — |"
            )
        lines.append("")
    (out / "ppo_sweep.md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 settings, 1 seed, 20k steps")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", help="default reports/ (reports/ppo_sweep_quick with --quick)")
    parser.add_argument("--report-only", action="store_true",
                        help="redraw ppo_sweep.md from ppo_sweep.json, running nothing")  # fmt: skip
    args = parser.parse_args(argv)
    out = (
        Path(args.out) if args.out else ROOT / "reports" / ("ppo_sweep_quick" if args.quick else "")
    )
    out.mkdir(parents=True, exist_ok=True)
    settings = list(SETTINGS)[:2] if args.quick else list(SETTINGS)
    seeds = list(TRAINING_SEEDS[:1] if args.quick else TRAINING_SEEDS)
    held = list(HELD_OUT_SEEDS[:1] if args.quick else HELD_OUT_SEEDS)
    budget = 20_000 if args.quick else suite.kernel_budget()
    budget_is = ("--quick's budget" if args.quick else
                 "the kernel learner's slowest training seed to 1.05x the optimum")  # fmt: skip
    store = out / "ppo_sweep.json"
    command = "python -m benchmarks.ppo_sweep " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    with suite.locked(store) as data:
        if not args.report_only:
            data.setdefault("invocations", []).append(
                {"date": time.strftime("%Y-%m-%d %H:%M"), "command": command.strip(),
                 "host": f"{platform.node()} ({os.cpu_count()} cores)",
                 "commit": suite.code_commit()}
            )  # fmt: skip

    def write_report() -> None:
        report(data["runs"], settings, seeds, held, budget, {**data, "budget_is": budget_is}, out)

    def pending(names: list[str], ss: list[int]) -> list[dict]:
        return [{"setting": n, "seed": s, "budget": budget} for n in names for s in ss
                if data["runs"].get(f"{n}|{s}", {}).get("budget") != budget]  # fmt: skip

    def launch(jobs: list[dict]) -> None:
        with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn")) as pool:
            futures = {pool.submit(run_job, j): j for j in jobs}
            for f in as_completed(futures):
                r = f.result()
                with suite.locked(store) as stored:
                    stored["runs"][f"{r['setting']}|{r['seed']}"] = r
                data["runs"][f"{r['setting']}|{r['seed']}"] = r
                write_report()  # after each run: a stopped sweep still shows what it has
                print(f"{r['setting']} seed {r['seed']}: {final_score(r):.3f} "
                      f"({r['train_wall_s']:.0f} s)", flush=True)  # fmt: skip

    if not args.report_only:
        launch(pending(settings, seeds))
        best = best_setting(data["runs"], settings, seeds)
        if best is not None:
            launch(pending([best], held))
    write_report()
    print(f"wrote {out / 'ppo_sweep.md'}")


if __name__ == "__main__":
    main()
