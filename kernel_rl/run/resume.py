"""A run's checkpoint of its parts, and the resume that loads one back.

``checkpoint`` writes the train state, the policy, the learner's state and the episodes in
progress (``kernel_rl.run.episodes``) through ``kernel_rl.run.checkpoint``; ``restore`` loads a
checkpoint into freshly built parts, refusing a config that differs outside ``RESUMABLE``
unless ``resume_allow_changes``; ``cut_logs`` drops the log rows a resumed run writes again.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from omegaconf import DictConfig

from kernel_rl.rkhs.lengthscale import AUTO
from kernel_rl.run.checkpoint import (
    TrainState,
    config_changes,
    find_checkpoint,
    load_checkpoint,
    save_checkpoint,
)  # fmt: skip
from kernel_rl.run.components import Components
from kernel_rl.run.episodes import load_episodes, save_episodes

__all__ = ["checkpoint", "cut_logs", "restore"]


def checkpoint(
    components: Components, cfg: DictConfig, state: TrainState, wall0: float, path: Path
) -> Path:
    state.wall_time_s = wall0 + time.perf_counter() - components.started
    carries_over = not components.learner.resets_each_batch(cfg)
    return save_checkpoint(
        path, cfg=cfg, state=state, actor=components.actor, learner=components.learner.state_dict(),
        episodes=save_episodes(components.env, components.collector, carries_over),
    )  # fmt: skip


def _kernel_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The kernel buffers (lengthscales) of a module, as built from the config."""
    return {k: v.clone() for k, v in module.state_dict().items() if ".kernel." in f".{k}"}


def cut_logs(run_dir: Path, iteration: int) -> None:
    """Drop the CSV log rows after ``iteration``: a run resumed in place logs them again (a run
    killed after its last checkpoint had logged them once already)."""
    for csv in (run_dir / "logs").rglob("*.csv"):
        lines = csv.read_text().splitlines(keepends=True)
        kept = [line for line in lines if float(line.split(",", 1)[0]) <= iteration]
        if len(kept) != len(lines):
            csv.write_text("".join(kept))


def restore(components: Components, cfg: DictConfig) -> TrainState:
    """Load a checkpoint into the built parts; returns its train state. A config that differs
    from the checkpoint's outside ``RESUMABLE`` is refused with the differences, unless
    ``resume_allow_changes``: then the new values are used (the kernels' and the optimizers'
    hyperparameters are set from the new config after loading)."""
    ckpt = load_checkpoint(cfg.resume, device=cfg.device)
    if ckpt.get("upgraded_from"):  # format 1's flat algorithm node held every learner's keys
        algorithm = ckpt["config"].get("algorithm", {})
        ckpt["config"]["algorithm"] = {k: v for k, v in algorithm.items() if k in cfg.algorithm}
    saved = ckpt["config"].get("algorithm", {}).get("name")
    if saved not in (None, cfg.algorithm.name):  # another learner's parts: nothing carries over
        raise ValueError(
            f"resume={cfg.resume}: the checkpoint is of algorithm={saved}, not "
            f"algorithm={cfg.algorithm.name}; a learner's state resumes only into the same learner "
            "(resume_allow_changes does not change it): start a new run to switch"
        )
    changes = config_changes(ckpt["config"], cfg)
    if changes and not cfg.resume_allow_changes:
        raise ValueError(
            f"resume={cfg.resume}: the config differs from the checkpoint's in "
            f"{'; '.join(changes)}. Resume with the checkpoint's values, or pass "
            "resume_allow_changes=true to train on with the new ones"
        )
    # the new config's kernel parameters, unless the first batch set them (``auto``)
    fitted = cfg.kernel.get("lengthscale") == AUTO
    modules = [components.actor, *components.learner.modules().values()]
    fresh = [None if fitted else _kernel_state(m) for m in modules]
    components.learner.checkpoint_dir = find_checkpoint(cfg.resume).parent
    try:
        components.actor.load_state_dict(ckpt["policy"]["state_dict"])
        components.learner.load_state_dict(ckpt["learner"])
    except (RuntimeError, KeyError) as err:
        raise ValueError(
            f"resume={cfg.resume}: the checkpoint's policy or learner state does not fit this "
            f"config (another env, policy shape or algorithm): "
            f"{str(err).splitlines()[-1].strip()}"
        ) from None
    for module, state in zip(modules, fresh, strict=True):  # after the learner's own state
        if state:  # the new config's kernel parameters
            module.load_state_dict(state, strict=False)
    carries_over = not components.learner.resets_each_batch(cfg)
    load_episodes(components.env, components.collector, ckpt["episodes"], carries_over)
    components.collector.update_policy_weights_()  # workers holding their own copy (ray) get it too
    return ckpt["state"]
