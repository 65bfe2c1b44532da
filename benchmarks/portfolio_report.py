"""The portfolio experiment's section of the reproduction (paper §4.2, Figures 4-7).

Every policy and reference is judged on the same held-out market paths (``eval.episodes`` paths
from ``eval.seed``: the market does not depend on the actions), from the same start, so each
comparison is a paired difference per path (``envs.portfolio.paired``). Measured here:

- the ceiling: what the capped Merton rule min(mu / v_t, 1) gains over buy-and-hold on those
  paths, free and under the agent's moves, under each reading of the SDE's volatility noise;
- ``LEVERS``: each learner over the seeds, for both paper rewards (the modified Sharpe ratio of
  ``experiment=portfolio_paper``, Figures 4 and 7; plain log utility, ``experiment=portfolio_log``,
  Figure 5), with the final evaluation's paired gains;
- the figures: ``portfolio_sharpe.png`` and ``portfolio_log.png`` (learning curves and paired
  gains, Figure 7 and its log-utility twin), ``portfolio_policy.png`` (the greedy policy over
  position x volatility, Figures 4 and 5) and ``portfolio_trajectories.png`` (positions over time
  coloured by volatility, Figure 6).
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from benchmarks.runs import ci95, fmt, history_of, summary_of, train_seed  # noqa: E402
from kernel_rl import load_policy, predict  # noqa: E402
from kernel_rl.envs.portfolio import PortfolioEnv, baselines, paired  # noqa: E402
from kernel_rl.run.builders import make_env  # noqa: E402
from kernel_rl.run.cli import compose_config  # noqa: E402
from kernel_rl.run.evaluation import rollout_episodes  # noqa: E402

#: the paper's two rewards: (experiment, the metric judged, the reference it must beat)
REWARDS = {
    "sharpe": ("portfolio_paper", "sharpe", "buy_and_hold_constrained"),
    "log": ("portfolio_log", "log_wealth", "best_fixed"),
}
#: the reference every gain is also quoted against, and the ceiling
BUY_AND_HOLD, CEILING = "buy_and_hold_constrained", "merton_constrained"
#: the reset seed of the reported evaluation paths: disjoint from the default ``eval.seed``
#: (12345), whose paths the experiments' settings were chosen on
REPORT_EVAL_SEED = 20_000_000

#: the learners compared: overrides of the experiment and the rewards they run for; each row
#: adds one lever to the one before (the fourth swaps the third's direction and step), and the
#: last row is the experiments' defaults
LEVERS = {
    "the paper's update: mean baseline, g itself, RKHS-norm step, 128 paths (the first "
    "reproduction's learner)": (
        ["algorithm.baseline=mean", "algorithm.returns=total", "algorithm.basis=samples",
         "algorithm/step=norm", "algorithm.step.delta=2.0", "env.batch_size=128"],
        ("sharpe", "log")),
    "+ reference baseline (buy-and-hold's return on the same market path)": (
        ["algorithm.basis=samples", "algorithm/step=norm", "algorithm.step.delta=2.0",
         "env.batch_size=128"], ("sharpe",)),
    "+ decaying step (norm_decay)": (
        ["algorithm.basis=samples", "env.batch_size=128"], ("sharpe",)),
    "natural direction + KL step (max_kl 0.05) instead, 128 paths": (
        ["algorithm/direction=natural", "algorithm/step=kl", "algorithm.step.max_kl=0.05",
         "env.batch_size=128"], ("sharpe",)),
    "+ wide batch at linear cost (512 paths, g projected onto 1000 visited points): the "
    "defaults": ([], ("sharpe", "log")),
}  # fmt: skip


def _gain(final: dict, name: str, metric: str) -> dict:
    """The final evaluation's paired gain over ``name``: {mean, ci_low, ci_high}."""
    return {s: final[f"paired/{name}/{metric}_gain/{s}"] for s in ("mean", "ci_low", "ci_high")}


def ceilings(cfg: DictConfig) -> list[dict]:
    """The capped Merton rule's paired gain over constrained buy-and-hold on the evaluation's
    paths (``cfg.eval``), free and constrained, under each reading of the volatility noise."""
    options = dict(OmegaConf.to_container(cfg.env.options, resolve=True))  # type: ignore[arg-type]
    rows = []
    for reading in ("multiplicative", "sqrt"):
        b = baselines(
            int(cfg.eval.episodes), int(cfg.eval.seed), **{**options, "vol_noise": reading}
        )
        for name in ("merton", CEILING):
            rows.append(
                {
                    "reading": reading,
                    "rule": name,
                    "paths": int(cfg.eval.episodes),
                    **{
                        f"{m}_gain": paired(b[name][m], b[BUY_AND_HOLD][m])
                        for m in ("sharpe", "log_wealth")
                    },
                }
            )
    return rows


def measure(out: Path, seeds: list[int], extra: list[str]) -> dict:
    """Train every lever for both rewards over ``seeds``; the first seed of the defaults also
    draws the policy figures (from its checkpoint, not kept in the report)."""
    extra = [f"eval.seed={REPORT_EVAL_SEED}", *extra]
    cfg = compose_config(["experiment=portfolio_paper", *extra])
    # every option of the env the runs used, its defaults included (mu, v_hat, vol_noise, ...)
    options = PortfolioEnv(1, **OmegaConf.to_container(cfg.env.options, resolve=True)).options
    data: dict = {"options": options, "ceilings": ceilings(cfg), "levers": {},
                  "eval_seed": REPORT_EVAL_SEED}  # fmt: skip
    for reward, (experiment, _, _) in REWARDS.items():
        rows = []
        for i, (name, (overrides, rewards)) in enumerate(LEVERS.items()):
            if reward not in rewards:
                continue
            per_seed = []
            for seed in seeds:
                d = train_seed(out, f"portfolio/{reward}/{i}", seed, [*overrides, *extra],
                               plots=False, experiment=experiment)  # fmt: skip
                s = summary_of(d)
                curve = [
                    {"iteration": h["iteration"], "env_steps": h["train/env_steps"],
                     **{k.removeprefix("eval/"): v for k, v in h.items() if k.startswith("eval/")}}
                    for h in history_of(d) if "eval/sharpe" in h
                ]  # fmt: skip
                per_seed.append(
                    {"seed": seed, "env_steps": s["env_steps"], "wall_s": s["wall_time_s"],
                     "final": s["eval"], "curve": curve, "run_dir": str(d)}
                )  # fmt: skip
            rows.append({"name": name, "overrides": overrides, "seeds": per_seed})
        data["levers"][reward] = rows
    return data


def _mean(xs: list[float]) -> float:
    return float(np.mean(xs))


def _interval(g: dict) -> str:
    """A paired gain as ``mean [ci_low, ci_high]``."""
    return f"{g['mean']:+.4f} [{g['ci_low']:+.4f}, {g['ci_high']:+.4f}]"


def _ceiling(final: dict, reference: str, metric: str) -> float:
    """What the constrained Merton rule gains over ``reference`` on the final evaluation."""
    return final[f"{CEILING}_{metric}"] - final[f"{reference}_{metric}"]


def _over_seeds(values: list[float], digits: int = 4) -> str:
    mean, half = ci95(values)
    return f"{mean:+.{digits}f} ± {fmt(half, digits)}"


def seeds_and_paths(gains: list[dict]) -> tuple[float, float]:
    """(mean, 95% half-width) of a paired gain over seeds that counts the noise of the shared
    evaluation paths too. Each seed's gain carries its own 95% interval over the paths; the
    paths are the same for every seed, so that noise does not average out over seeds: the
    path half-width of the seed mean is at most the mean of the seeds' (the standard error of an
    average is at most the average standard error), added in quadrature to the t-interval over
    seeds (a conservative interval)."""
    mean, between = ci95([g["mean"] for g in gains])
    paths = float(np.mean([(g["ci_high"] - g["ci_low"]) / 2 for g in gains]))
    return float(mean), math.hypot(between or 0.0, paths)


def _over_seeds_and_paths(gains: list[dict]) -> str:
    mean, half = seeds_and_paths(gains)
    return f"{mean:+.4f} ± {half:.4f}"


def targets(data: dict) -> list[str]:
    """The issue's targets on the defaults (the last lever row), met or not, with the numbers:
    ci_low > 0 over seeds for both rewards, and >= 50% of Merton's gain for the Sharpe reward."""
    out = []
    for reward, what in (("sharpe", "Sharpe"), ("log", "log-wealth")):
        _, metric, reference = REWARDS[reward]
        seeds = data["levers"][reward][-1]["seeds"]
        mean, half = seeds_and_paths([_gain(x["final"], reference, metric) for x in seeds])
        low, high = mean - half, mean + half
        ceiling = _mean([_ceiling(x["final"], reference, metric) for x in seeds])
        share = mean / ceiling
        line = (
            f"- {reward} reward, {len(seeds)} seeds: paired {what} gain over {reference} "
            f"{mean:+.4f}, 95% interval over seeds and paths [{low:+.4f}, {high:+.4f}] (target "
            "ci_low > 0: "
            f"{'met' if low > 0 else 'not met'}); {share:.0%} of the constrained Merton rule's "
            f"gain {ceiling:+.4f}"
        )
        out.append(
            line + (f" (target >= 50%: {'met' if share >= 0.5 else 'not met'})." if reward ==
                    "sharpe" else ".")
        )  # fmt: skip
    return out


def lines(sec: dict) -> list[str]:
    """The report's portfolio section from a ``measure`` result (``sec["data"]``)."""
    data = sec["data"]
    first = data["levers"]["sharpe"][-1]["seeds"][0]["final"]
    o = data["options"]
    out = [
        "## Portfolio (§4.2): paired gains on the same evaluation paths",
        "",
        f"Measured: {sec['date']}. Every policy and reference is evaluated on the same "
        f"{first['episodes']} market paths (`eval.seed` "
        + (
            f"{data['eval_seed']}, disjoint from the default 12345 that settings were chosen on"
            if "eval_seed" in data
            else "12345: the paths the settings were chosen on"
        )
        + f"), from the same start "
        f"(`env.options.initial_position` {o['initial_position']}), so each gain is a paired "
        f"difference per path. Reading of the SDE: {o['vol_noise']} volatility noise "
        f"(`env.options.vol_noise`), mu = {o['mu']}, v_hat = {o['v_hat']}. `_constrained`: from "
        "the agent's start, under its moves (one level per step).",
        "",
        "### The ceiling: the capped Merton rule min(mu / v, 1) over buy-and-hold",
        "",
        "| reading of the volatility noise | rule | paths | Sharpe gain [95% over paths] | "
        "log-wealth gain [95% over paths] |",
        "| --- | --- | --- | --- | --- |",
    ]
    for c in data["ceilings"]:
        cells = [_interval(c["sharpe_gain"]), _interval(c["log_wealth_gain"])]
        out.append(f"| {c['reading']} | {c['rule']} | {c['paths']} | " + " | ".join(cells) + " |")
    for c in data["ceilings"]:
        g = c["sharpe_gain"]
        if c["rule"] == CEILING:
            out += [
                "",
                f"Under the {c['reading']} reading the constrained Merton rule's Sharpe gain "
                + (
                    f"excludes 0 ({g['ci_low']:+.4f} to {g['ci_high']:+.4f}): a policy can beat "
                    "buy-and-hold here, by about that much."
                    if g["ci_low"] > 0
                    else f"includes 0 ({g['ci_low']:+.4f} to {g['ci_high']:+.4f}): on these "
                    "paths no policy can be shown to beat buy-and-hold by following it."
                ),
            ]
    out += [
        "",
        "### Learners (final evaluation; mean over seeds ± 95% interval: over seeds for the "
        "Sharpe ratio, over seeds and the shared paths for the gains, `seeds_and_paths`)",
        "",
        "| reward | learner | seeds | Sharpe | Sharpe gain over B&H | seeds with ci_low > 0 | "
        "share of Merton's gain | log-wealth gain over best fixed | seeds with ci_low > 0 | "
        "env steps | wall s (median) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for reward, rows in data["levers"].items():
        for r in rows:
            fin = [x["final"] for x in r["seeds"]]
            sg = [_gain(f, BUY_AND_HOLD, "sharpe") for f in fin]
            lg = [_gain(f, "best_fixed", "log_wealth") for f in fin]
            share = _mean([g["mean"] for g in sg]) / _mean(
                [_ceiling(f, BUY_AND_HOLD, "sharpe") for f in fin]
            )
            out.append(
                f"| {reward} | {r['name']} | {len(fin)} | {_over_seeds([f['sharpe'] for f in fin], 3)} | "
                f"{_over_seeds_and_paths(sg)} | {sum(g['ci_low'] > 0 for g in sg)}/{len(sg)} | "
                f"{share:.0%} | {_over_seeds_and_paths(lg)} | "
                f"{sum(g['ci_low'] > 0 for g in lg)}/{len(lg)} | {r['seeds'][0]['env_steps']} | "
                f"{float(np.median([x['wall_s'] for x in r['seeds']])):.0f} |"
            )
    out += ["", "Targets (the defaults, last row of each reward):", "", *targets(data), ""]
    out += ["Overrides per learner (on `experiment=portfolio_paper` / `portfolio_log`):", ""]
    out += [f"- {name}: `{' '.join(o) or '(none)'}`" for name, (o, _) in LEVERS.items()]
    out += ["", "Per seed, the defaults (final evaluation; [95% over paths]):", ""]
    out += [
        "| reward | seed | Sharpe | gain over B&H | gain over constrained Merton | log wealth | "
        "log-wealth gain over best fixed |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for reward, rows in data["levers"].items():
        for x in rows[-1]["seeds"]:
            f = x["final"]
            out.append(
                f"| {reward} | {x['seed']} | {f['sharpe']:.3f} | "
                f"{_interval(_gain(f, BUY_AND_HOLD, 'sharpe'))} | "
                f"{_interval(_gain(f, CEILING, 'sharpe'))} | {f['log_wealth']:.4f} | "
                f"{_interval(_gain(f, 'best_fixed', 'log_wealth'))} |"
            )
    out += [
        "",
        "![Figure 7: Sharpe reward](portfolio_sharpe.png)",
        "![Figure 7, log utility](portfolio_log.png)",
        "![Figures 4 and 5: policies](portfolio_policy.png)",
        "![Figure 6: trajectories](portfolio_trajectories.png)",
        "",
    ]
    return out


# ------------------------------------------------------------------------------------ figures
def plot_curves(data: dict, reward: str, path: Path) -> None:
    """Left: the judged metric per iteration (the defaults, mean ± 95% over seeds) beside the
    references; right: each learner's paired gain over its reference, with Merton's gain."""
    _, metric, reference = REWARDS[reward]
    rows = data["levers"][reward]
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.2))

    def band(ax, seeds, key, label, color, ls="-"):
        its = [c["iteration"] for c in seeds[0]["curve"]]
        stats = [ci95([s["curve"][i][key] for s in seeds]) for i in range(len(its))]
        mean = np.array([m for m, _ in stats])
        half = np.array([h or 0.0 for _, h in stats])
        ax.plot(its, mean, color=color, ls=ls, marker="o", ms=3, label=label)
        ax.fill_between(its, mean - half, mean + half, color=color, alpha=0.2)

    best = rows[-1]["seeds"]
    band(left, best, metric, "kernel policy (defaults)", "C0")
    for key, label, color in (
        (f"{BUY_AND_HOLD}_{metric}", "buy and hold", "C1"),
        (f"best_fixed_{metric}", "best fixed level", "C2"),
        (f"{CEILING}_{metric}", "Merton min(mu/v, 1), constrained", "k"),
    ):
        band(left, best, key, label, color, ls="--")
    name = {"sharpe": "modified Sharpe ratio", "log_wealth": "log wealth"}[metric]
    left.set(xlabel="iteration", ylabel=f"{name} (held-out paths)", title=f"{reward} reward")
    left.legend(fontsize=8)
    for i, r in enumerate(rows):
        band(right, r["seeds"], f"paired/{reference}/{metric}_gain/mean", r["name"][:48], f"C{i}")
    ceiling = _mean([_ceiling(c, reference, metric) for c in best[0]["curve"]])
    right.axhline(ceiling, color="k", ls="--", lw=1, label="Merton (constrained) gain")
    right.axhline(ceiling / 2, color="k", ls=":", lw=1, label="half of it")
    right.axhline(0, color="grey", lw=0.8)
    right.set(xlabel="iteration", ylabel=f"paired gain over {reference.removesuffix('_constrained')}",
              title="paired gain, mean over seeds, 95% interval")  # fmt: skip
    right.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _policy_and_env(run_dir: Path, paths: int):
    cfg = OmegaConf.load(run_dir / "config.yaml")
    actor = load_policy(run_dir / "checkpoint.pt")
    return actor, make_env(cfg, evaluation=True, batch_size=paths, seed=int(cfg.eval.seed))


@torch.no_grad()
def plot_policies(data: dict, path: Path, time_left: float = 0.5) -> None:
    """Figures 4 and 5: the greedy move of each reward's policy (first seed of the defaults)
    over position x volatility at ``time_left``, with Merton's boundary v = mu / A (above it the
    capped Merton rule sells)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    a = np.linspace(0, 1, 11)
    v = np.geomspace(0.03, 4.0, 120)
    for ax, reward in zip(axes, REWARDS, strict=True):
        actor, env = _policy_and_env(Path(data["levers"][reward][-1]["seeds"][0]["run_dir"]), 1)
        A, V = np.meshgrid(a, v)
        obs = torch.tensor(np.stack([V.ravel(), A.ravel(), np.full(A.size, time_left)], -1),
                           dtype=torch.float32)  # fmt: skip
        moves = env.moves.double() / (env.levels - 1)
        greedy = moves[torch.as_tensor(predict(actor, obs))].reshape(V.shape).numpy()
        im = ax.pcolormesh(A, V, greedy, cmap="RdBu", vmin=-0.1, vmax=0.1, shading="nearest")
        ax.plot(a[1:], np.minimum(env.mu / a[1:], 4.0), "k--", lw=1.2, label="Merton: v = mu / A")
        ax.set(yscale="log", xlabel="position A", ylabel="volatility v",
               title=f"{reward} reward: greedy move, {time_left:.0%} of the window left")  # fmt: skip
        ax.legend(fontsize=8, loc="lower left")
        fig.colorbar(im, ax=ax, label="move of the position")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


@torch.no_grad()
def plot_trajectories(data: dict, path: Path, paths: int = 4) -> None:
    """Figure 6: the Sharpe policy's greedy positions over time on held-out paths (those with
    the highest peak volatility), coloured by the volatility v_t."""
    actor, env = _policy_and_env(Path(data["levers"]["sharpe"][-1]["seeds"][0]["run_dir"]), 256)
    td = rollout_episodes(actor, env, env.max_steps, greedy=True)
    obs = td["observation"].double()
    vol, pos = obs[..., 0], obs[..., 1]
    pick = vol.max(1).values.argsort(descending=True)[:paths]
    fig, axes = plt.subplots(paths, 1, figsize=(8, 1.8 * paths), sharex=True)
    norm = LogNorm(vmin=float(vol.min()), vmax=float(vol.max()))
    t = np.arange(env.max_steps)
    for ax, i in zip(np.atleast_1d(axes), pick.tolist(), strict=True):
        ax.plot(t, pos[i], color="grey", lw=0.8)
        sc = ax.scatter(t, pos[i], c=vol[i], cmap="viridis", norm=norm, s=14)
        ax.axhline(1.0, color="C1", ls=":", lw=0.8)
        ax.set(ylim=(-0.05, 1.05), ylabel="position")
    np.atleast_1d(axes)[-1].set_xlabel("trading day")
    fig.colorbar(sc, ax=axes, label="volatility v_t")
    fig.suptitle("Sharpe policy on the held-out paths with the highest volatility (Figure 6)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def figures(data: dict, out: Path, with_policies: bool) -> None:
    """The curves (from ``data`` alone) and, when the checkpoints exist, the policy figures."""
    plot_curves(data, "sharpe", out / "portfolio_sharpe.png")
    plot_curves(data, "log", out / "portfolio_log.png")
    if with_policies:
        plot_policies(data, out / "portfolio_policy.png")
        plot_trajectories(data, out / "portfolio_trajectories.png")
