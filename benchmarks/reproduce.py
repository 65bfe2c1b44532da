"""Reproduce the paper's experiments (§4) and compare with TorchRL's PPO; writes ``reports/``.

    python -m benchmarks.reproduce [--quick] [--seeds 10] [--sections ablation,ppo,gym,portfolio]

1. ``ablation``: ``experiment=mountain_car_paper`` with each learner of ``ABLATION`` over the
   seeds: iterations, env steps and wall seconds until the greedy policy needs at most 1.05x the
   reference optimum, the greedy steps at the cap and whether the last 3 evaluations stay there.
2. ``ppo``: PPO (``benchmarks/ppo_peer.py``) on the same env, starts and batch, with the env-step
   budget of the ablation's best learner.
3. ``experiment=mountain_car_gym``: the checkpoint loaded with ``load_policy`` and run on
   gymnasium's own ``MountainCar-v0`` (``GymEnv``, 100 seeded resets, its 200-step limit).
4. ``portfolio``: ``experiment=portfolio_paper`` (modified Sharpe) and ``portfolio_log`` (log
   utility) with each learner of ``portfolio_report.LEVERS``: paired gains over buy-and-hold, the
   best fixed level and the capped Merton rule on the same held-out paths, the Merton ceiling
   under each reading of the SDE, and Figures 4-7 (see ``benchmarks/portfolio_report.py``).

Protocol: every setting (the rows, the configs' defaults) was chosen on seeds 0-9
(``TRAINING_SEEDS``); every figure is measured on held-out seeds 100-109 (``REPORT_SEEDS``;
``--seeds N`` takes the first N) and the portfolio on evaluation paths disjoint from those the
settings were chosen on (``portfolio_report.REPORT_EVAL_SEED``). Ablation rows run to their cap
and report the first near-optimal iteration, the greedy steps after the last iteration and the
share of the last 3 evaluations that are near-optimal; portfolio intervals count the noise of the
shared paths (``portfolio_report.seeds_and_paths``). Each row says which seeds it was measured on.
An ablation row measured again on the seeds of its kept measurement is judged against it: its
near-optimal seeds against the kept ones, the 95% interval of the change counting both samples'
noise (``stats.proportion_difference``), and whether it lost, gained or stayed within the noise.

Every figure and number in the report comes from a run of this script; sections not run again are
re-rendered from ``reports/reproduce.json`` under the date and command that measured them.
``--resume`` keeps each ablation, PPO or gym seed that already finished with the same config (an
ablation seed's ``record.json``, a PPO seed's ``summary.json``, committed beside its run), so a
stopped section goes on.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from benchmarks import (
    mountain_car_optimum,  # noqa: E402
    portfolio_report,  # noqa: E402
    ppo_sweep,  # noqa: E402
    stats,  # noqa: E402
)
from benchmarks.ppo_peer import train_ppo  # noqa: E402
from benchmarks.runs import ci95, fmt, history_of, not_kept, summary_of, train_seed  # noqa: E402
from kernel_rl import envs, load_policy  # noqa: E402
from kernel_rl.envs.mountain_car import NEAR_OPTIMAL  # noqa: E402
from kernel_rl.run.cli import compose_config  # noqa: E402
from kernel_rl.run.evaluation import rollout_episodes  # noqa: E402
from kernel_rl.run.validation import validate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: every setting of the experiments (the ablation's rows, the configs' defaults) was chosen on
#: seeds 0-9; every figure this script reports is measured on held-out seeds
TRAINING_SEEDS = tuple(range(10))
REPORT_SEEDS = tuple(range(100, 110))
#: evaluations at the end of a run whose near-optimal share a row reports (does it stay there?)
LAST = 3


#: the ablation of the learner (issue [learn]): each row is experiment=mountain_car_paper with
#: these overrides, over the seeds, until the first near-optimal greedy evaluation or the cap.
ABLATION = {
    "vanilla (the paper's update: g itself, RKHS-norm step, mean baseline, 32 cars)": (
        ["critic=none", "env.batch_size=32", "algorithm/direction=vanilla",
         "algorithm.basis=samples", "algorithm/step=norm", "algorithm.step.delta=10"], 40),
    "wide batch (1024 cars; g projected on the 25 x 25 grid, norm step)": (
        ["critic=none", "algorithm/direction=vanilla", "algorithm.basis=grid",
         "algorithm/step=norm", "algorithm.step.delta=10"], 8),
    "natural (wide batch, natural direction, norm step)": (
        ["critic=none", "algorithm/step=norm", "algorithm.step.delta=10"], 8),
    "natural + KL step (max_kl 0.5)": (["critic=none"], 8),
    "kernel critic alone (GAE, fitted TD(lambda); vanilla direction on the grid, norm step)": (
        ["algorithm/direction=vanilla", "algorithm.basis=grid", "algorithm/step=norm",
         "algorithm.step.delta=10", "critic.basis=fresh"], 8),
    "natural + KL + kernel critic + the previous batch reused, importance-weighted (§5)": (
        ["algorithm.reuse_batches=1", "critic.basis=fresh"], 8),
    "natural + KL + kernel critic (GAE, fitted TD(lambda), its sweeps in one basis): the "
    "defaults": ([], 8),
    "natural + adaptive trust region (kl_adaptive: the KL radius from 0.5, x2 up or down per rise "
    "or fall of the return beyond one standard error) + kernel critic": (
        ["algorithm/step=kl_adaptive", "critic.basis=fresh"], 8),
    "natural + KL + kernel critic, a fresh critic basis per sweep (the defaults before "
    "2026-12-16)": (["critic.basis=fresh"], 8),
}  # fmt: skip


def defaults_row(rows: list[dict]) -> dict:
    """The ablation's row of the experiment's own defaults (the learner the PPO peer and the
    figure are compared with)."""
    return next(r for r in rows if r["name"].endswith("the defaults"))


def ablation(
    out: Path,
    seeds: list[int],
    quick: bool,
    only: set[int] | None,
    previous: list[dict],
    date: str,
    resume: bool = False,
) -> list[dict]:
    """The rows of ``ABLATION`` (those in ``only`` when given; the others from ``previous``);
    ``resume``: each seed's finished run of the same config is read, not trained again."""
    rows: list[dict] = []
    kept = {r["name"]: r for r in previous}
    for i, name in enumerate(ABLATION):  # before any training: a missing row ends the run
        if only is not None and i not in only and name not in kept:
            raise SystemExit(f"row {i} ({name}) was never measured: include it in --rows")
    for name, (overrides, cap) in ABLATION.items():
        if only is not None and len(rows) not in only:
            rows.append(kept[name])
            continue
        per_seed, cap = [], min(cap, 4) if quick else cap
        for seed in seeds:
            extra = [*overrides, f"algorithm.iterations={cap}", "eval.every=1"]
            d = train_seed(
                out,
                f"ablation/{len(rows)}",
                seed,
                extra,
                plots=False,
                experiment="mountain_car_paper",
                reuse=resume,
                needs=(RECORD,),
            )
            per_seed.append({"seed": seed, **recorded(d)})
        row = {"name": name, "overrides": overrides, "cap": cap, "seeds": per_seed, "date": date}
        if (before := measured_again(row, kept.get(name))) is not None:
            row["before"] = before
            print(f"row {len(rows)}: {again_line(row)}", flush=True)
        rows.append(row)
    return rows


def near_optimal_seeds(row: dict) -> int:
    return sum(x["near_optimal_iteration"] is not None for x in row["seeds"])


def measured_again(row: dict, before: dict | None) -> dict | None:
    """A row measured again on the seeds of its previous measurement ``before``: that
    measurement's near-optimal seeds and date, and the 95% interval of the change in the share
    of near-optimal seeds (``stats.proportion_difference``, both samples' noise counted); None
    when there is no previous measurement on the same seeds and cap. A row read back whole
    (``--resume`` over finished seeds) is that measurement, not a new one: it keeps its
    judgement."""
    if before is None or before["cap"] != row["cap"]:
        return None
    if before["seeds"] == row["seeds"]:
        return before.get("before")
    seeds = [x["seed"] for x in row["seeds"]]
    if [x["seed"] for x in before["seeds"]] != seeds:
        return None
    n, k = len(seeds), near_optimal_seeds(before)
    change = stats.proportion_difference(near_optimal_seeds(row), n, k, n)
    return {"near_optimal": k, "date": before.get("date"), "change": list(change)}


def again_line(row: dict) -> str:
    """``k/n near-optimal seeds against k'/n (date): change d, 95% [lo, hi]: verdict``: lost or
    gained where the interval excludes 0, else within the noise of two samples of seeds."""
    before, n = row["before"], len(row["seeds"])
    d, low, high = before["change"]
    verdict = "lost" if high < 0 else "gained" if low > 0 else "within the noise"
    return (
        f"{near_optimal_seeds(row)}/{n} near-optimal seeds against {before['near_optimal']}/{n} "
        f"({before['date']}): change {d:+.2f}, 95% [{low:+.2f}, {high:+.2f}]: {verdict}"
    )


#: a seed's record beside its run (committed, unlike the checkpoint): what ``--resume`` reads
RECORD = "record.json"


def recorded(run_dir: Path) -> dict:
    """The seed record of a finished ablation run: its ``RECORD`` where written, else computed
    from its summary and checkpoint and written there."""
    path = run_dir / RECORD
    if path.is_file():
        return json.loads(path.read_text())
    path.write_text(json.dumps(seed_record(summary_of(run_dir), history_of(run_dir)), indent=1))
    return json.loads(path.read_text())  # as a resumed section reads it


def seed_record(summary: dict, history: list[dict], optimum: int | None = None) -> dict:
    """One seed of an ablation row, trained to its cap with a greedy evaluation per iteration:
    the first near-optimal iteration with the env steps and train wall seconds up to it, the
    greedy steps after the last iteration, and the share of the last ``LAST`` evaluations that
    are near-optimal (<= ``NEAR_OPTIMAL`` x the optimum)."""
    limit = NEAR_OPTIMAL * (envs.optimal_steps() if optimum is None else optimum)
    it = summary["near_optimal_iteration"]
    walls = [x["time/collect_s"] + x["time/update_s"] for x in history]
    upto = history if it is None else history[:it]
    steps = [x.get("eval/steps_to_goal") for x in history]
    last = steps[-LAST:]
    return {
        "near_optimal_iteration": it,
        "env_steps": upto[-1]["train/env_steps"],
        "train_wall_s": sum(walls[: len(upto)]),
        "final_greedy_steps": summary["eval_steps_to_goal"],
        "last_near_optimal_share": sum(x is not None and x <= limit for x in last) / len(last),
        "s_per_iteration": sum(walls) / len(history),
        "curve": [(x["train/env_steps"], x.get("eval/steps_to_goal")) for x in history],
    }


def peer_line(name: str, peer: list[dict], optimum: int) -> str:
    """A PPO row of the ablation table: each seed's first near-optimal evaluation (env steps,
    train wall seconds where recorded), its greedy steps at the end and the share of its last
    ``LAST`` evaluations that are near-optimal."""
    got = [p for p in peer if p["env_steps_to_near_optimal"] is not None]
    walls = [p["wall_s_to_near_optimal"] for p in got if p["wall_s_to_near_optimal"] is not None]
    finals = [p["final_greedy_steps"] for p in peer]
    limit = NEAR_OPTIMAL * optimum
    near = [[s is not None and s <= limit for _, s in p["curve"][-LAST:]] for p in peer]
    return (
        f"| {name} | {seed_range(peer)} | {len(got)}/{len(peer)} | — | — | "
        f"{fmt(statistics.median([p['env_steps_to_near_optimal'] for p in got]) if got else None, 0)} | "
        f"{fmt(statistics.median(walls) if walls else None)} | "
        f"{fmt(statistics.median(finals)) if None not in finals else '—'} | "
        f"{statistics.mean(sum(x) / len(x) for x in near):.0%} | — |"
    )


def ablation_line(r: dict) -> str:
    """One learner's row of the ablation table."""
    got = [x for x in r["seeds"] if x["near_optimal_iteration"] is not None]
    its = [x["near_optimal_iteration"] for x in got]
    per = ", ".join(fmt(x["near_optimal_iteration"]) for x in r["seeds"])
    # rows measured before runs went to their cap stopped at the first near-optimal
    # evaluation: their last policy is not the cap's
    capped = all("last_near_optimal_share" in x for x in r["seeds"])
    finals = [x["final_greedy_steps"] for x in r["seeds"]] if capped else []
    final = fmt(statistics.median(finals)) if finals and None not in finals else "—"
    final = final if capped else "not measured"
    shares = [x["last_near_optimal_share"] for x in r["seeds"]] if capped else []
    held = f"{statistics.mean(shares):.0%}" if capped else "not measured"
    return (
        f"| {r['name']} (cap {r['cap']}) | {seed_range(r['seeds'])} | "
        f"{len(got)}/{len(r['seeds'])} | "
        f"{fmt(statistics.median(its) if its else None)} | {per} | "
        f"{fmt(statistics.median([x['env_steps'] for x in got]) if got else None, 0)} | "
        f"{fmt(statistics.median([x['train_wall_s'] for x in got]) if got else None)} | "
        f"{final} | {held} | "
        f"{statistics.mean(x['s_per_iteration'] for x in r['seeds']):.1f} |"
    )


def held_out(seeds: list[dict]) -> bool:
    return {x["seed"] for x in seeds} <= set(REPORT_SEEDS)


def ablation_lines(
    rows: list[dict], peers: list[tuple[str, list[dict]]], optimum: int
) -> list[str]:
    """The ablation section: a table of the rows measured on the held-out seeds (the reported
    figures), then one of those still on training seeds, where settings were chosen."""
    header = [
        "| learner | seeds | near-optimal seeds | iterations (median) | iterations per seed | env steps (median) | train wall s (median) | final greedy steps (median) | last 3 near-optimal | s / iteration |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    lines = [
        f"## Mountain Car ablation (paper variant; optimum {optimum} steps; near-optimal: <= "
        f"{NEAR_OPTIMAL * optimum:.0f} greedy steps from (-0.5, 0))",
        "",
        "Each row is `experiment=mountain_car_paper` with the overrides shown, evaluated "
        "greedily after every iteration. Env steps and train wall seconds (collection + update, "
        "evaluations excluded) are per seed up to the first near-optimal evaluation (or the "
        "cap); medians over the seeds that got there. Final: the greedy steps after the cap's "
        f"last iteration (median; — when a seed's last policy misses the goal); last {LAST}: "
        f"the share of each seed's last {LAST} evaluations that are near-optimal (mean over "
        "seeds).",
        "",
        *header,
        *(ablation_line(r) for r in rows if held_out(r["seeds"])),
        *(peer_line(name, seeds, optimum) for name, seeds in peers if held_out(seeds)),
    ]
    training = [ablation_line(r) for r in rows if not held_out(r["seeds"])]
    training += [peer_line(name, seeds, optimum) for name, seeds in peers if not held_out(seeds)]
    if training:
        lines += [
            "",
            "Not yet measured on the held-out seeds: these rows are from the training seeds, "
            "where settings were chosen, so they are not results of the held-out protocol; "
            "`python -m benchmarks.reproduce --sections ablation --rows <i> --resume` measures an "
            "ablation row on the held-out seeds.",
            "",
            *header,
            *training,
        ]
    lines += ["", "Overrides per row:", ""]
    lines += [
        f"- {r['name']}: `{' '.join(r['overrides']) or '(none)'}`"
        + (f" (measured {r['date']})" if r.get("date") else "")
        + (f"; measured again: {again_line(r)}" if "before" in r else "")
        for r in rows
    ]
    lines += ["", "![ablation](mountain_car.png)", ""]
    return lines


def seed_range(seeds: list[dict]) -> str:
    """``first-last`` of a row's seeds, marked held out or training (where settings were chosen)."""
    ids = [x["seed"] for x in seeds]
    kind = "held out" if held_out(seeds) else (
        "training" if set(ids) <= set(TRAINING_SEEDS) else "mixed")  # fmt: skip
    return f"{ids[0]}-{ids[-1]} ({kind})"


def ppo(out: Path, seeds: list[int], budget: int, resume: bool = False) -> list[dict]:
    """TorchRL's PPO (``ppo_peer.train_ppo``) for ``budget`` env steps per seed; each seed's
    row is written to ``out/runs/ppo/<seed>`` (its ``summary.json`` beside its ``config.yaml``)
    as it finishes, and ``resume`` keeps a seed's row there of the same config and budget."""
    rows = []
    for seed in seeds:
        d = out / "runs" / "ppo" / str(seed)
        cfg = validate(
            compose_config(["experiment=mountain_car_paper", f"seed={seed}", "eval.episodes=1"])
        )
        if resume and d.exists():
            why = not_kept(d, cfg) or (
                None if summary_of(d)["budget"] == budget else "another budget"
            )
            if why is None:
                rows.append(_ppo_row(d))
                continue
            print(f"{d}: trained again: {why}", flush=True)
        res = train_ppo(cfg, budget)
        first = res["near_optimal"] or {}
        row = {
            "seed": seed,
            "budget": budget,
            "env_steps_to_near_optimal": first.get("env_steps"),
            "wall_s_to_near_optimal": first.get("wall_s"),
            "final_greedy_steps": res["history"][-1]["steps_to_goal"],
            "env_steps_total": res["history"][-1]["env_steps"],
            "wall_s_total": res["history"][-1]["wall_s"],
            "curve": [(x["env_steps"], x["steps_to_goal"]) for x in res["history"]],
        }
        d.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(cfg, d / "config.yaml")
        (d / "summary.json").write_text(json.dumps({**row, "interrupted": False}, indent=1))
        rows.append(_ppo_row(d))  # as a resumed section reads it
    return rows


def _ppo_row(run_dir: Path) -> dict:
    """A PPO seed's row as written beside its run (its summary less the ``interrupted`` flag)."""
    return {k: v for k, v in summary_of(run_dir).items() if k != "interrupted"}


def mountain_car_gym(
    out: Path, seeds: list[int], extra: list[str], resume: bool = False
) -> list[dict]:
    rows = []
    for seed in seeds:
        d = train_seed(out, "mountain_car_gym", seed, extra, plots=False, reuse=resume)
        s = summary_of(d)
        actor = load_policy(s["checkpoint"])
        td = rollout_episodes(actor, mountain_car_optimum.eval_env(seed), 200, greedy=True)
        mask = td["collector", "mask"]
        ret = torch.where(mask, td["next", "reward"].reshape(mask.shape), 0).sum(1)
        rows.append(
            {
                "seed": seed,
                "env_steps": s["env_steps"],
                "gym_mean_return": float(ret.mean()),
                "gym_success": float((mask.sum(1) < 200).double().mean()),
            }
        )
    return rows


def _finish(fig, ax, xlabel: str, ylabel: str, title: str, path: Path) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_mountain_car(learners: list[tuple[str, list[dict]]], optimum: int, path: Path) -> None:
    """Each seed's greedy steps against env steps, one colour per (legend name, seeds)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for j, (name, rows) in enumerate(learners):
        for i, r in enumerate(rows):
            x = [c[0] for c in r["curve"]]
            y = [c[1] if c[1] is not None else np.nan for c in r["curve"]]
            ax.plot(x, y, color=f"C{j}", alpha=0.6, lw=1, label=name if i == 0 else None)
    ax.axhline(optimum, color="k", ls="--", lw=1, label=f"optimum ({optimum})")
    ax.axhline(NEAR_OPTIMAL * optimum, color="k", ls=":", lw=1, label=f"{NEAR_OPTIMAL} x optimum")
    title = "Mountain Car (paper variant): greedy steps per iteration, best learner vs PPO"
    _finish(fig, ax, "env steps", "greedy steps to the goal from (-0.5, 0)", title, path)


SECTIONS = ("ablation", "ppo", "gym", "portfolio")


def load_previous(path: Path) -> dict:
    """Sections of an earlier run (``reproduce.json``), to re-render those not run again."""
    if not path.is_file():
        return {}
    old = json.loads(path.read_text())
    if "sections" in old:
        return old["sections"]
    # the first reproduction's layout (one key per table, no dates): gym and portfolio rows
    when = "2026-12-14, first reproduction (`python -m benchmarks.reproduce`, the learner of then)"
    return {k: {"date": when, "data": old[k]} for k in ("gym", "portfolio") if k in old}


def gym_lines(sec: dict, optimum: dict | None) -> list[str]:
    """The gym section; ``optimum``: ``benchmarks/mountain_car_optimum.py``'s JSON, if made."""
    rows = sec["data"]
    best = {r["seed"]: r["best_mean_return"] for r in optimum["seeds"]} if optimum else {}
    lines = [
        "## Mountain Car on gymnasium's MountainCar-v0 (100 seeded resets, 200-step limit)",
        "",
        f"Measured: {sec['date']}. `experiment=mountain_car_gym` ("
        + sec.get(
            "learner",
            "the vanilla learner of the first reproduction, not re-tuned; "
            "trained on the batched clone with gymnasium's starts and rewards",
        )
        + "); evaluated greedily on gymnasium's own MountainCar-v0.",
        "",
        "| seed | env steps | mean return | success rate | best mean return from the same starts |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['env_steps']} | {r['gym_mean_return']:.1f} | "
            f"{r['gym_success']:.2f} | {fmt(best.get(r['seed']), 2)} |"
        )
    mean, half = ci95([r["gym_mean_return"] for r in rows])
    lines += [
        "",
        f"Mean return {fmt(mean)} ± {fmt(half)} (95%); target: >= -100 within 50k env steps.",
        "",
    ]
    seeds = [r["seed"] for r in rows]
    if all(s in best for s in seeds):
        reach = statistics.mean(best[s] for s in seeds)
        lines += [
            f"The best mean return reachable from the same starts is {reach:.2f} "
            f"(`python -m benchmarks.mountain_car_optimum`: the fewest steps from each start by "
            f"exhaustive search over bang-bang sequences with <= {optimum['switches']} switches on "
            "gymnasium's dynamics; each is reached by a real action sequence): the target asks for "
            f"a policy within {reach + 100:.1f} steps per episode of the optimum, this learner is "
            f"{fmt(reach - mean if mean else None)} steps short of it.",
            "",
        ]
    else:
        lines += [
            "The best mean return reachable from these starts is not computed"
            + (f" (`reports/mountain_car_optimum.json` has seeds {sorted(best)})" if best else "")
            + ": `python -m benchmarks.mountain_car_optimum --seeds "
            + ",".join(map(str, seeds))
            + " --json reports/mountain_car_optimum.json`.",
            "",
        ]
    return lines


def control_lines(data: dict) -> list[str]:
    """The Pendulum / Acrobot section from ``benchmarks/control_curves.py``'s JSON."""
    lines = [
        "## Pendulum-v1 and Acrobot-v1: learning curves",
        "",
        f"Measured by `python -m benchmarks.control_curves` ({data.get('date', 'date not stored')}"
        f"): seeds {', '.join(map(str, data['seeds']))}, {data['iterations']} iterations of "
        "`python train.py env=<env>` with the overrides shown, greedy evaluation every 2 "
        "iterations (`eval.seed`). Returns are means over the seeds; the largest fall is how far "
        "the seed-mean curve ever drops below its running best (0: non-decreasing).",
        "",
        "| env | variant | first evaluation | best | last | largest fall |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for env, variants in data["envs"].items():
        for name, r in variants.items():
            lines.append(
                f"| {env} | {name} (`{' '.join(r['overrides']) or '(none)'}`) | {r['first']:.1f} | "
                f"{r['best']:.1f} | {r['last']:.1f} | {r['largest_fall']:.1f} |"
            )
    lines += ["", *[f"![{env}](control_{env}.png)" for env in data["envs"]], ""]
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 seeds, short runs: a few minutes")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--ppo-seeds", type=int, default=None, help="PPO seeds (default: --seeds)")
    parser.add_argument(
        "--sections", default=",".join(SECTIONS),
        help=f"comma-separated subset of {','.join(SECTIONS)} to run; the others are re-rendered "
        "from the previous reproduce.json, with their own date",
    )  # fmt: skip
    parser.add_argument(
        "--rows", default=None,
        help="comma-separated ablation row indices to run (the others are kept from the "
        "previous reproduce.json); default: all",
    )  # fmt: skip
    parser.add_argument(
        "--resume", action="store_true",
        help="ablation, ppo and gym: keep each seed's run that finished with the same config (a "
        "section stopped part-way goes on from its first unfinished seed)",
    )  # fmt: skip
    parser.add_argument("--out", default=str(ROOT / "reports"))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    wanted = [x for x in args.sections.split(",") if x]
    if bad := set(wanted) - set(SECTIONS):
        parser.error(f"unknown sections {sorted(bad)}: choose from {SECTIONS}")
    if not 1 <= args.seeds <= len(REPORT_SEEDS):
        parser.error(f"--seeds must be in [1, {len(REPORT_SEEDS)}] (held-out seeds {REPORT_SEEDS})")
    seeds = list(REPORT_SEEDS[: 2 if args.quick else args.seeds])
    ppo_seeds = seeds[: args.ppo_seeds] if args.ppo_seeds else seeds
    short = ["algorithm.iterations=4"] if args.quick else []
    command = "python -m benchmarks.reproduce " + " ".join(sys.argv[1:])
    today = f"{time.strftime('%Y-%m-%d')}, `{command.strip()}`"
    sections = load_previous(out / "reproduce.json") if not args.quick else {}
    start = time.perf_counter()

    if "ablation" in wanted:
        only = None if args.rows is None else {int(i) for i in args.rows.split(",")}
        old = sections.get("ablation", {})
        previous = [{"date": old.get("date"), **r} for r in old.get("data", [])]
        data = ablation(out, seeds, args.quick, only, previous, today, args.resume)
        sections["ablation"] = {"date": today, "data": data}
    if "ppo" in wanted:
        if "ablation" not in sections:
            parser.error("ppo takes its env-step budget from the ablation: run it first")
        best = defaults_row(sections["ablation"]["data"])
        budget = max(x["env_steps"] for x in best["seeds"]) if not args.quick else 1024 * 400 * 2
        sections["ppo"] = {"date": today, "data": ppo(out, ppo_seeds, budget, args.resume)}
    if "gym" in wanted:
        gym_seeds = seeds[: max(2, len(seeds) // 2)]
        sections["gym"] = {
            "date": today,
            "data": mountain_car_gym(out, gym_seeds, short, args.resume),
            "learner": "natural direction, KL step max_kl 0.1, kernel critic; trained on the "
            "batched clone with gymnasium's starts and rewards plus potential-based energy "
            "shaping (c = 10, gamma 0.99); 30 iterations x 8 cars x 200 steps",
        }
    if "portfolio" in wanted:
        pf_seeds = seeds[: 2 if args.quick else 5]
        quick_pf = ["algorithm.iterations=3", "eval.episodes=200", "env.batch_size=64"]
        quick_pf = quick_pf if args.quick else []
        data = portfolio_report.measure(out, pf_seeds, quick_pf)
        portfolio_report.figures(data, out, with_policies=True)
        sections["portfolio"] = {"date": today, "data": data}
    optimum = envs.optimal_steps()
    lines = [
        "# Reproduction report",
        "",
        f"Made by `{command.strip()}` on {time.strftime('%Y-%m-%d')} "
        + (
            f"({torch.get_num_threads()} CPU threads, {time.perf_counter() - start:.0f} s for the "
            f"sections run: {', '.join(wanted)})"
            if wanted
            else "(no section run: all re-rendered from reproduce.json)"
        )
        + "; every section says when and by which command it was measured.",
        "",
    ]
    if "ablation" in sections:
        sec = sections["ablation"]
        measured = [f"Ablation measured: {sec['date']}"]
        curves = [("kernel (natural + KL + critic)", defaults_row(sec["data"])["seeds"])]
        peers = []  # (table row, seeds)
        if peer := sections.get("ppo", {}).get("data"):
            peers.append((f"PPO (torchrl ClipPPOLoss, untuned: same env, starts, batch and "
                          f"env-step budget {peer[0]['budget']})", peer))  # fmt: skip
            curves.append(("PPO (torchrl, untuned)", peer))
            measured.append(f"torchrl PPO: {sections['ppo']['date']}")
        sweep = out / "ppo_sweep.json"
        if sweep.is_file() and (held := ppo_sweep.held_out_rows(
                json.loads(sweep.read_text())["runs"], optimum)):  # fmt: skip
            best_setting, rows = held
            peers.append((f"PPO (SB3: rl-zoo3's entry + the sweep's best on training seeds, "
                          f"{best_setting}; {rows[0]['budget']} env steps, evaluated at "
                          f"{len(rows[0]['curve'])} points)", rows))  # fmt: skip
            curves.append(("PPO (SB3, swept)", rows))
            measured.append("SB3 PPO: [ppo_sweep.md](ppo_sweep.md)")
        plot_mountain_car(curves, optimum, out / "mountain_car.png")
        lines += ["; ".join(measured), ""]
        lines += ablation_lines(sec["data"], peers, optimum)
    if "gym" in sections:
        optimum = out / "mountain_car_optimum.json"
        lines += gym_lines(
            sections["gym"], json.loads(optimum.read_text()) if optimum.is_file() else None
        )
    if (out / "control_curves.json").is_file():
        lines += control_lines(json.loads((out / "control_curves.json").read_text()))
    if "portfolio" in sections and "levers" in sections["portfolio"]["data"]:
        if "portfolio" not in wanted:  # the curves again, from the stored data
            portfolio_report.figures(sections["portfolio"]["data"], out, with_policies=False)
        lines += portfolio_report.lines(sections["portfolio"])
    (out / "README.md").write_text("\n".join(lines))
    (out / "reproduce.json").write_text(json.dumps({"sections": sections}, indent=1, default=str))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
