"""What the reproduction's sections share: training one seed of an experiment into the report's
run tree, reading its summary and history back, and 95% intervals over seeds."""

from __future__ import annotations

import json
import math
import shutil
import statistics
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from kernel_rl.run.cli import compose_config
from kernel_rl.run.loop import run
from kernel_rl.run.validation import validate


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


def _flat(tree: object, prefix: str = "") -> dict[str, object]:
    """A nested config as {dotted key: leaf value} (an empty mapping is a leaf)."""
    if not isinstance(tree, dict) or not tree:
        return {prefix: tree}
    return {k: v for key, sub in tree.items()
            for k, v in _flat(sub, f"{prefix}.{key}" if prefix else str(key)).items()}  # fmt: skip


def not_kept(run_dir: Path, cfg: DictConfig, needs: tuple[str, ...] = ()) -> str | None:
    """Why ``run_dir`` does not hold a run of ``cfg`` that ran to its last iteration (summary
    written, not interrupted, the same config) with the files ``needs`` names; None if it does."""
    summary, saved = run_dir / "summary.json", run_dir / "config.yaml"
    files = (summary, saved, *(run_dir / f for f in needs))
    if missing := [p.name for p in files if not p.is_file()]:
        return f"no {', '.join(missing)}"
    if json.loads(summary.read_text()).get("interrupted", True):
        return "interrupted"
    old, new = OmegaConf.to_container(OmegaConf.load(saved)), OmegaConf.to_container(cfg)
    if old == new:
        return None
    old, new = _flat(old), _flat(new)
    differ = sorted(k for k in old.keys() | new.keys() if old.get(k, ...) != new.get(k, ...))
    more = f" and {len(differ) - 5} more" if len(differ) > 5 else ""
    return f"another config ({', '.join(differ[:5])}{more})"


def train_seed(
    out: Path,
    name: str,
    seed: int,
    overrides: list[str],
    plots: bool,
    experiment: str | None = None,
    reuse: bool = False,
    needs: tuple[str, ...] = ("checkpoint.pt",),
) -> Path:
    """Train one seed of an experiment (``name`` by default; "" for none) into
    ``out/runs/<name>/<seed>``, replacing an earlier measurement there; returns that dir.
    ``reuse``: keep an earlier run there that finished with the same config and has the files
    ``needs`` names (``not_kept``; the reason is printed otherwise) instead, so that a section stopped part-way resumes at
    its first unfinished seed."""
    d = out / "runs" / name / str(seed)
    experiment = name if experiment is None else experiment
    common = [f"seed={seed}", "logger.progress=false", f"plots={plots}"]
    common += [f"experiment={experiment}"] if experiment else []
    cfg = validate(compose_config([*common, f"run_dir={d}", *overrides]))
    if reuse and d.exists():
        if (why := not_kept(d, cfg, needs)) is None:
            return d
        print(f"{d}: trained again: {why}", flush=True)
    if d.exists():  # the report's own run tree: a section measured again replaces its runs
        shutil.rmtree(d)
    run(cfg)
    return d


def summary_of(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def history_of(run_dir: Path) -> list[dict]:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)["state"]["history"]
