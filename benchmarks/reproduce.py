"""Reproduce the paper's experiments (§4) and compare with TorchRL's PPO; writes ``reports/``.

    python benchmarks/reproduce.py [--quick] [--seeds 10] [--out reports]

1. ``experiment=mountain_car_paper`` over the seeds: iterations and env steps until the greedy
   policy, and the stochastic policy's mean, need at most 1.05x the reference optimum.
2. PPO (``benchmarks/ppo_peer.py``) on the same env with the same env-step budget per seed.
3. ``experiment=mountain_car_gym``: the checkpoint loaded with ``load_policy`` and run on
   gymnasium's own ``MountainCar-v0`` (``GymEnv``, 100 seeded resets, its 200-step limit).
4. ``experiment=portfolio_paper``: the modified Sharpe ratio on held-out paths per iteration for
   the policy, buy-and-hold and the best fixed level (Figure 7), with 95% intervals over seeds,
   and the policy slice over position x volatility (Figures 4-6, from the first seed's run).

Every figure and number in the report comes from this run.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from hydra import compose, initialize_config_dir  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ppo_peer import train_ppo  # noqa: E402

import envs  # noqa: E402
from kernel_rl import load_policy  # noqa: E402
from kernel_rl.config import register_configs, validate  # noqa: E402
from kernel_rl.evaluate import rollout_episodes  # noqa: E402
from kernel_rl.train import run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
register_configs()


def config(overrides):
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        return compose("train", overrides=list(overrides))


def ci95(xs):
    """(mean, half-width of a 95% t-interval); t from a small table (normal beyond 30)."""
    xs = [x for x in xs if x is not None]
    if not xs:
        return None, None
    if len(xs) == 1:
        return xs[0], None
    t = {2: 12.71, 3: 4.30, 4: 3.18, 5: 2.78, 6: 2.57, 7: 2.45, 8: 2.36, 9: 2.31, 10: 2.26}.get(
        len(xs), 1.96
    )
    return statistics.mean(xs), t * statistics.stdev(xs) / math.sqrt(len(xs))


def fmt(x, digits=1):
    return "—" if x is None else (f"{x:.{digits}f}" if isinstance(x, float) else str(x))


def train_seed(out: Path, experiment: str, seed: int, overrides: list[str], plots: bool) -> Path:
    """Train one seed of an experiment into ``out/runs/<experiment>/<seed>``; returns that dir."""
    d = out / "runs" / experiment / str(seed)
    common = [f"experiment={experiment}", f"seed={seed}", "logger.progress=false", f"plots={plots}"]
    run(config([*common, f"run_dir={d}", *overrides]))
    return d


def summary_of(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def history_of(run_dir: Path) -> list[dict]:
    import torch as _t

    return _t.load(run_dir / "checkpoint.pt", weights_only=True)["state"]["history"]


def mountain_car_paper(out: Path, seeds: list[int], extra: list[str]) -> list[dict]:
    rows = []
    for seed in seeds:
        overrides = ["eval.stochastic=true", "eval.episodes=20", *extra]
        d = train_seed(out, "mountain_car_paper", seed, overrides, plots=seed == seeds[0])
        s, h = summary_of(d), history_of(d)
        per_iter = h[0]["train/env_steps"]
        wall = np.cumsum([x["time/collect_s"] + x["time/update_s"] for x in h])
        it, it_s = s["near_optimal_iteration"], s["near_optimal_iteration_stochastic"]
        rows.append(
            {
                "seed": seed,
                "iterations": s["iterations"],
                "near_optimal_iteration": it,
                "env_steps_to_near_optimal": None if it is None else it * per_iter,
                "wall_s_to_near_optimal": None if it is None else float(wall[it - 1]),
                "near_optimal_iteration_stochastic": it_s,
                "env_steps_to_near_optimal_stochastic": None if it_s is None else it_s * per_iter,
                "final_greedy_steps": s["eval_steps_to_goal"],
                "optimal_steps": s["optimal_steps"],
                "curve": [(x["train/env_steps"], x.get("eval/steps_to_goal")) for x in h],
                "env_steps_total": s["env_steps"],
            }
        )
    return rows


def ppo(out: Path, seeds: list[int], budget: int) -> list[dict]:
    rows = []
    for seed in seeds:
        cfg = validate(config(["experiment=mountain_car_paper", f"seed={seed}", "eval.episodes=1"]))
        res = train_ppo(cfg, budget)
        first = res["near_optimal"] or {}
        rows.append(
            {
                "seed": seed,
                "env_steps_to_near_optimal": first.get("env_steps"),
                "wall_s_to_near_optimal": first.get("wall_s"),
                "final_greedy_steps": res["history"][-1]["steps_to_goal"],
                "env_steps_total": res["history"][-1]["env_steps"],
                "curve": [(x["env_steps"], x["steps_to_goal"]) for x in res["history"]],
            }
        )
    return rows


def mountain_car_gym(out: Path, seeds: list[int], extra: list[str]) -> list[dict]:
    rows = []
    for seed in seeds:
        d = train_seed(out, "mountain_car_gym", seed, extra, plots=False)
        s = summary_of(d)
        actor = load_policy(s["checkpoint"])
        env = envs.make_env("MountainCar-v0", batch_size=100, seed=1000 + seed)
        td = rollout_episodes(actor, env, 200, greedy=True)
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


def portfolio(out: Path, seeds: list[int], extra: list[str]) -> tuple[list[dict], dict]:
    rows, curves = [], {}
    for seed in seeds:
        d = train_seed(out, "portfolio_paper", seed, extra, plots=seed == seeds[0])
        h = [x for x in history_of(d) if "eval/sharpe" in x]
        for x in h:
            curves.setdefault(x["iteration"], []).append(x)
        last = h[-1]
        rows.append(
            {
                "seed": seed,
                "sharpe": last["eval/sharpe"],
                "sharpe_se": last["eval/sharpe_se"],
                "buy_and_hold": last["eval/buy_and_hold_sharpe"],
                "best_fixed": last["eval/best_fixed_sharpe"],
                "best_fixed_level": last["eval/best_fixed_level"],
                "log_wealth": last["eval/log_wealth"],
            }
        )
    return rows, curves


def _finish(fig, ax, xlabel: str, ylabel: str, title: str, path: Path) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_mountain_car(kernel_rows, ppo_rows, optimum, path: Path):
    fig, ax = plt.subplots(figsize=(7, 4))
    for rows, color, name in (
        (kernel_rows, "C0", "kernel (this paper)"),
        (ppo_rows, "C3", "PPO (torchrl)"),
    ):
        for i, r in enumerate(rows):
            x = [c[0] for c in r["curve"]]
            y = [c[1] if c[1] is not None else np.nan for c in r["curve"]]
            ax.plot(x, y, color=color, alpha=0.6, lw=1, label=name if i == 0 else None)
    ax.axhline(optimum, color="k", ls="--", lw=1, label=f"optimum ({optimum})")
    ax.axhline(1.05 * optimum, color="k", ls=":", lw=1, label="1.05 x optimum")
    title = "Mountain Car (paper variant): greedy policy per iteration, all seeds"
    _finish(fig, ax, "env steps", "greedy steps to the goal from (-0.5, 0)", title, path)


def plot_portfolio(curves: dict, path: Path):
    its = sorted(curves)
    fig, ax = plt.subplots(figsize=(7, 4))
    for key, name, color in (
        ("eval/sharpe", "kernel policy", "C0"),
        ("eval/buy_and_hold_sharpe", "buy and hold", "C1"),
        ("eval/best_fixed_sharpe", "best fixed level", "C2"),
    ):
        stats = [ci95([x[key] for x in curves[i]]) for i in its]
        mean = np.array([s[0] for s in stats])
        half = np.array([s[1] or 0.0 for s in stats])
        ax.plot(its, mean, color=color, label=name, marker="o", ms=3)
        ax.fill_between(its, mean - half, mean + half, color=color, alpha=0.2)
    title = "Portfolio (Figure 7): mean over seeds, 95% interval"
    _finish(fig, ax, "iteration", "modified Sharpe ratio (held-out paths)", title, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2 seeds, short runs: a few minutes")
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--out", default=str(ROOT / "reports"))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(2 if args.quick else args.seeds))
    short = ["algorithm.iterations=6"] if args.quick else []
    start = time.perf_counter()

    mc = mountain_car_paper(out, seeds, short)
    budget = max(r["env_steps_total"] for r in mc)
    peer = ppo(out, seeds, budget)
    gym_rows = mountain_car_gym(out, seeds[: max(2, len(seeds) // 2)], short)
    pf_seeds = seeds[: max(2 if args.quick else 5, 0)]
    pf, curves = portfolio(
        out, pf_seeds, (["algorithm.iterations=6", "eval.episodes=200"] if args.quick else [])
    )
    optimum = mc[0]["optimal_steps"]
    plot_mountain_car(mc, peer, optimum, out / "mountain_car.png")
    plot_portfolio(curves, out / "portfolio_sharpe.png")

    lines = [
        "# Reproduction report",
        "",
        f"Made by `python benchmarks/reproduce.py{' --quick' if args.quick else ''}` on {time.strftime('%Y-%m-%d')} "
        f"({torch.get_num_threads()} CPU threads, {time.perf_counter() - start:.0f} s in all).",
        "Wall seconds are training time (collection and updates) up to the first near-optimal greedy "
        "evaluation, evaluations excluded; `—`: not reached within the budget.",
        "",
        f"## Mountain Car, paper variant (optimum {optimum} steps; near-optimal: <= {1.05 * optimum:.0f})",
        "",
        "| seed | kernel: iteration (greedy) | env steps | train wall s | iteration (stochastic mean) | final greedy steps | PPO: env steps | PPO wall s | PPO final greedy steps |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for k, p in zip(mc, peer, strict=True):
        lines.append(
            f"| {k['seed']} | {fmt(k['near_optimal_iteration'])} | {fmt(k['env_steps_to_near_optimal'])} | "
            f"{fmt(k['wall_s_to_near_optimal'])} | {fmt(k['near_optimal_iteration_stochastic'])} | "
            f"{fmt(k['final_greedy_steps'])} | {fmt(p['env_steps_to_near_optimal'])} | {fmt(p['wall_s_to_near_optimal'])} | "
            f"{fmt(p['final_greedy_steps'])} |"
        )

    def med(rows, key):
        xs = [r[key] for r in rows if r[key] is not None]
        return (statistics.median(xs) if xs else None), len(xs)

    for name, rows, key in (
        ("kernel: iterations to near-optimal (greedy)", mc, "near_optimal_iteration"),
        ("kernel: env steps to near-optimal (greedy)", mc, "env_steps_to_near_optimal"),
        (
            "kernel: iterations to near-optimal (stochastic mean)",
            mc,
            "near_optimal_iteration_stochastic",
        ),
        ("PPO: env steps to near-optimal (greedy)", peer, "env_steps_to_near_optimal"),
        ("kernel: wall s to near-optimal", mc, "wall_s_to_near_optimal"),
        ("PPO: wall s to near-optimal", peer, "wall_s_to_near_optimal"),
    ):
        m, n = med(rows, key)
        mean, half = ci95([r[key] for r in rows])
        lines.append(
            f"- {name}: median {fmt(m)} over the {n}/{len(rows)} seeds that got there; mean {fmt(mean)} ± {fmt(half)} (95%)"
        )
    lines += [
        f"- env-step budget per seed (both methods): {budget}",
        "",
        "![mountain car](mountain_car.png)",
        "",
    ]
    lines += [
        "## Mountain Car on gymnasium's MountainCar-v0 (100 seeded resets, 200-step limit)",
        "",
        "| seed | env steps | mean return | success rate |",
        "| --- | --- | --- | --- |",
    ]
    for r in gym_rows:
        lines.append(
            f"| {r['seed']} | {r['env_steps']} | {r['gym_mean_return']:.1f} | {r['gym_success']:.2f} |"
        )
    mean, half = ci95([r["gym_mean_return"] for r in gym_rows])
    lines += [
        "",
        f"Mean return {fmt(mean)} ± {fmt(half)} (95%); target: >= -100 within 50k env steps.",
        "",
    ]
    lines += [
        "## Portfolio (modified Sharpe ratio on held-out paths, last iteration)",
        "",
        "| seed | policy | ± s.e. | buy and hold | best fixed (level) | log wealth |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in pf:
        lines.append(
            f"| {r['seed']} | {r['sharpe']:.3f} | {r['sharpe_se']:.3f} | {r['buy_and_hold']:.3f} | "
            f"{r['best_fixed']:.3f} ({r['best_fixed_level']:.1f}) | {r['log_wealth']:.3f} |"
        )
    for key, name in (
        ("sharpe", "policy"),
        ("buy_and_hold", "buy and hold"),
        ("best_fixed", "best fixed"),
    ):
        mean, half = ci95([r[key] for r in pf])
        lines.append(f"- {name}: {mean:.3f} ± {fmt(half, 3)} (95% over seeds)")
    lines += [
        "",
        "![portfolio](portfolio_sharpe.png)",
        "",
        "Policy slices (position x volatility) and learning curves of the first seed: "
        "`runs/portfolio_paper/0/policy.png`, `runs/mountain_car_paper/0/policy.png`.",
        "",
    ]
    (out / "README.md").write_text("\n".join(lines))
    (out / "reproduce.json").write_text(
        json.dumps(
            {"mountain_car": mc, "ppo": peer, "gym": gym_rows, "portfolio": pf},
            indent=1,
            default=str,
        )
    )
    print("\n".join(lines))


if __name__ == "__main__":
    main()
