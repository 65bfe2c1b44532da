"""Figures of a run, saved as PNG: learning curves and functions on a 2-D slice of the state space.

- ``learning_curve.png``: the training batch's mean return and the evaluation return per iteration
  (with the modified Sharpe ratio of the policy and the baselines for the portfolio, Figure 7).
- ``policy.png``: the policy's action preference on a 2-D slice (Figures 3-6): P(a=1) for the
  sigmoid head, the expected action index (scaled to [0, 1]) for softmax, the mean action for a
  Gaussian; with sample trajectories of the last batch drawn on top.
- ``gradient.png``: the last functional gradient sum_t beta_t k(y_t, .) on the same slice
  (Figure 1).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDict, TensorDictBase  # noqa: E402
from torchrl.modules import ProbabilisticActor  # noqa: E402

from kernel_rl.gradient import FunctionalGradient  # noqa: E402
from kernel_rl.policy import policy_of  # noqa: E402
from kernel_rl.rkhs.kernel_sum.dense import dense_kernel_sum  # noqa: E402

__all__ = ["plot_learning_curve", "plot_policy_slice", "action_preference"]


def plot_learning_curve(history: list[dict], path: Path, title: str = "") -> Path:
    """Every ``train/return_mean`` and ``eval/*return|sharpe`` series against the iteration, and
    the greedy steps to the goal (Mountain Car) in a second panel."""
    steps = [
        (h["iteration"], h["eval/steps_to_goal"]) for h in history if h.get("eval/steps_to_goal")
    ]
    fig, axes = plt.subplots(1, 2 if steps else 1, figsize=(11 if steps else 6, 4), squeeze=False)
    ax = axes[0, 0]
    keys = sorted(
        {k for h in history for k in h if k.endswith(("return_mean", "/return", "sharpe"))}
    )
    for key in keys:
        pts = [(h["iteration"], h[key]) for h in history if h.get(key) is not None]
        if pts:
            x, y = zip(*pts, strict=True)
            ax.plot(x, y, marker="o" if len(pts) < 30 else None, label=key)
    ax.set_xlabel("iteration")
    ax.set_ylabel("return / Sharpe")
    ax.set_title(title or "learning curve")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if steps:
        x, y = zip(*steps, strict=True)
        axes[0, 1].plot(x, y, marker="o", ms=3)
        axes[0, 1].set_xlabel("iteration")
        axes[0, 1].set_ylabel("greedy steps to the goal")
        axes[0, 1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


@torch.no_grad()
def action_preference(actor: ProbabilisticActor, observation: torch.Tensor) -> torch.Tensor:
    """A scalar per observation [N, d] -> [N] summarising mu(. | y) (see the module docstring)."""
    policy = policy_of(actor)
    params = dict(zip(policy.out_keys, policy.module(observation), strict=True))
    if policy.head == "gaussian":
        dist = actor.build_dist_from_params(TensorDict(params, batch_size=[observation.shape[0]]))
        return dist.deterministic_sample[:, 0]
    probs = params["logits"].softmax(-1)
    if policy.head == "sigmoid":
        return probs[:, 1]
    idx = torch.arange(probs.shape[-1], dtype=probs.dtype, device=probs.device)
    return (probs * idx).sum(-1) / (probs.shape[-1] - 1)


def _heatmap(xs, ys, values, names, label, **style):
    fig, ax = plt.subplots(figsize=(6, 4.5))
    fig.colorbar(ax.pcolormesh(xs, ys, values, shading="auto", **style), ax=ax, label=label)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    return fig, ax


def _save(fig, ax, title, path: Path) -> Path:
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _grid(low, high, dims, base, n=80):
    xs = torch.linspace(float(low[dims[0]]), float(high[dims[0]]), n)
    ys = torch.linspace(float(low[dims[1]]), float(high[dims[1]]), n)
    gx, gy = torch.meshgrid(xs, ys, indexing="xy")
    pts = base.expand(n * n, -1).clone()
    pts[:, dims[0]], pts[:, dims[1]] = gx.reshape(-1), gy.reshape(-1)
    return xs, ys, pts


@torch.no_grad()
def plot_policy_slice(
    actor: ProbabilisticActor,
    batch: TensorDictBase,
    gradient: FunctionalGradient | None,
    out_dir: Path,
    dims: tuple[int, int] = (0, 1),
    names: tuple[str, str] | None = None,
    trajectories: int = 5,
) -> list[Path]:
    """``policy.png`` (and ``gradient.png`` if a gradient is given) on the slice ``dims``; the other
    coordinates are held at the median of the batch's observations."""
    policy = policy_of(actor)
    obs = batch["observation"]
    mask = batch.get(("collector", "mask"), torch.ones(obs.shape[:-1], dtype=torch.bool))
    flat = obs[mask].double().cpu()
    low, high = flat.min(0).values, flat.max(0).values
    span = (high - low).clamp_min(1e-6)
    low, high = low - 0.05 * span, high + 0.05 * span
    base = flat.median(0).values.unsqueeze(0)
    xs, ys, pts = _grid(low, high, dims, base)
    device = policy.function.centres.device
    pts_dev = pts.to(device=device, dtype=obs.dtype)
    names = names or (f"obs[{dims[0]}]", f"obs[{dims[1]}]")
    n = len(xs)
    paths = []

    pref = action_preference(actor, pts_dev).reshape(n, n).cpu()
    label = {"sigmoid": "P(a = 1)", "softmax": "E[a] / (n - 1)"}.get(policy.head, "mean action")
    fig, ax = _heatmap(xs, ys, pref, names, label, cmap="RdBu_r")
    for row in range(min(trajectories, obs.shape[0])):
        traj = obs[row][mask[row]].cpu()
        ax.plot(traj[:, dims[0]], traj[:, dims[1]], color="k", lw=0.8, alpha=0.7)
        ax.plot(traj[:1, dims[0]], traj[:1, dims[1]], "o", color="k", ms=3)
    title = f"policy ({policy.function.num_kernels} kernels) and sample trajectories"
    paths.append(_save(fig, ax, title, out_dir / "policy.png"))

    if gradient is not None and gradient.batch_size[0] > 0:
        z = policy.features(pts_dev).to(policy.function.centres.dtype)
        c = gradient.centres.to(z)
        b = gradient.coefficients.to(z)
        g = dense_kernel_sum(policy.function.kernel, c, b, z)[:, -1].reshape(n, n).cpu()
        lim = float(g.abs().max()) or 1.0
        fig, ax = _heatmap(
            xs, ys, g, names, "functional gradient", cmap="PuOr", vmin=-lim, vmax=lim
        )
        title = f"last functional gradient ({c.shape[0]} kernels)"
        paths.append(_save(fig, ax, title, out_dir / "gradient.png"))
    return paths
