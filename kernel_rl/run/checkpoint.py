"""Training checkpoints: everything needed to continue a run exactly, without pickled code.

A checkpoint is a dict of plain values and tensors (``torch.load(weights_only=True)`` reads it):
the policy (as ``save_policy`` writes it, so ``load_policy`` opens a checkpoint too), the
learner's state (``Learner.state_dict``: its critics, optimisers, replay store and generators,
TensorDicts stored as tagged plain dicts), the episodes in progress where they run on across
batches (``kernel_rl.run.episodes``), the iteration and env-step counters, the metric history
and the run's config; its checksum covers every value. Files of the first format (the batch learner's parts at the top
level) are read as the second.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase

from kernel_rl.policy_file import FILENAME, atomic_save, check_record, policy_record, safe_load
from kernel_rl.run.checks import nonfinite

__all__ = [
    "RESUMABLE", "NonFiniteState", "PolicySnapshot", "TrainState", "config_changes", "find_checkpoint",
    "load_checkpoint",
    "save_checkpoint",
]  # fmt: skip

FORMAT = "kernel_rl.run.checkpoint/2"
#: the first format: the critic, optimizers, generator and replay store at the top level
FORMAT_1 = "kernel_rl.run.checkpoint/1"
#: the tag of a stored TensorDict
TENSORDICT = "__tensordict__"


class NonFiniteState(FloatingPointError):
    """A learner's state went non-finite: it is not saved (a resume could not load it); the
    checkpoint written before it is the run's last good state."""


class Stateful(Protocol):
    """What the checkpoint saves of an optimizer (torch's, or ``FunctionalOptimizer``)."""

    def state_dict(self) -> Any: ...

    def load_state_dict(self, state_dict: Any) -> Any: ...


class PolicySnapshot:
    """The policy a step started from (its full state: f's buffers and any parameters), kept so
    that a rejected step (``algorithm.reject_worse``) can be undone; part of the checkpoint."""

    def __init__(self) -> None:
        self.state: dict[str, torch.Tensor] | None = None

    def save(self, module: torch.nn.Module) -> None:
        self.state = {k: v.detach().clone() for k, v in module.state_dict().items()}

    def restore(self, module: torch.nn.Module) -> None:
        if self.state is None:
            raise RuntimeError("no policy snapshot to restore: no step was taken yet")
        module.load_state_dict(self.state)

    def state_dict(self) -> dict:
        return {"state": self.state}

    def load_state_dict(self, state: dict) -> None:
        self.state = state["state"]


@dataclass
class TrainState:
    """The counters and logs of a run (the modules hold the rest)."""

    iteration: int = 0
    env_steps: int = 0
    wall_time_s: float = 0.0
    history: list[dict] = field(default_factory=list)
    #: first iteration within 1.05x of the optimum, per evaluation mode ("eval", "eval_stochastic")
    near_optimal: dict[str, int] = field(default_factory=dict)


def to_plain(obj: Any) -> Any:
    """``obj`` with every TensorDict (at any depth of dicts, lists and tuples) as a tagged plain
    dict of its batch size and tensors, on the CPU: what ``torch.load(weights_only=True)``
    reads back."""
    if isinstance(obj, TensorDictBase):
        return {TENSORDICT: {"batch_size": list(obj.batch_size), "data": obj.cpu().to_dict()}}
    if isinstance(obj, Mapping):
        return {k: to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(to_plain(v) for v in obj)
    return obj


def from_plain(obj: Any) -> Any:
    """The inverse of ``to_plain``: tagged dicts back to TensorDicts."""
    if isinstance(obj, dict):
        if obj.keys() == {TENSORDICT}:
            stored = obj[TENSORDICT]
            return TensorDict(stored["data"], batch_size=stored["batch_size"])
        return {k: from_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return type(obj)(from_plain(v) for v in obj)
    return obj


def save_checkpoint(
    path: str | Path,
    *,
    cfg: DictConfig,
    state: TrainState,
    actor,
    learner: Mapping[str, Any] | None = None,
    episodes: Mapping[str, Any] | None = None,
) -> Path:
    """Write the checkpoint atomically (temp file + rename); ``learner`` is the learner's
    ``state_dict()``, ``episodes`` the episodes in progress (``kernel_rl.run.episodes``) or
    None. A non-finite number in it is a ``NonFiniteState``, nothing written (the
    previous checkpoint stays)."""
    plain = to_plain(dict(learner or {}))
    if (found := nonfinite(plain)) is not None:
        raise NonFiniteState(f"the learner's {found[0]} is not finite: not saved")
    record = {
        "format": FORMAT,
        "config": OmegaConf.to_container(cfg, resolve=True),
        "policy": policy_record(actor),
        "learner": plain,
        "episodes": to_plain(episodes),
        "state": {
            "iteration": state.iteration,
            "env_steps": state.env_steps,
            "wall_time_s": state.wall_time_s,
            "history": state.history,
            "near_optimal": state.near_optimal,
        },
    }
    return atomic_save(record, path)


#: keys a resumed run may change freely (the others need ``resume_allow_changes=true``)
RESUMABLE = (
    "algorithm.iterations", "logger", "eval", "checkpoint_every", "plots", "resume", "run_dir",
    "resume_allow_changes", "device", "search",
)  # fmt: skip


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for key, value in node.items():
            out.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: node}


def config_changes(saved: dict, cfg: DictConfig) -> list[str]:
    """``key: checkpoint value -> new value`` for every key outside ``RESUMABLE`` on which the
    checkpoint's resolved config and ``cfg`` differ."""
    old = _flatten(saved)
    new = _flatten(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False))
    free = tuple(RESUMABLE)
    return [
        f"{key}: {old.get(key, '<absent>')!r} -> {new.get(key, '<absent>')!r}"
        for key in sorted(set(old) | set(new))
        if not (key in free or key.startswith(tuple(f"{k}." for k in free)))
        and old.get(key, "<absent>") != new.get(key, "<absent>")
    ]


def find_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or the ``checkpoint.pt`` inside a run directory."""
    path = Path(path)
    candidate = path / FILENAME if path.is_dir() else path
    if not candidate.is_file():
        raise FileNotFoundError(
            f"no checkpoint at {candidate} (resume= and checkpoint= take a "
            "checkpoint file or a run directory)"
        )
    return candidate


def load_checkpoint(path: str | Path, device: str | torch.device = "cpu") -> dict:
    """Read a checkpoint (no code is unpickled); replay batches come back as TensorDicts."""
    file = find_checkpoint(path)
    obj = safe_load(file, map_location=device)
    if obj.get("format") == FORMAT_1:  # the batch learner's parts, at the top level
        components = ("critic", "optimizers", "generator", "replay")
        obj["learner"] = {k: obj.pop(k) for k in components if k in obj}
        obj["learner"]["replay"] = [{TENSORDICT: r} for r in obj["learner"].get("replay", [])]
        obj["upgraded_from"] = FORMAT_1
    elif obj.get("format") != FORMAT:
        raise ValueError(
            f"{path} is not a kernel_rl training checkpoint (format {obj.get('format')!r})"
        )
    if missing := [k for k in ("config", "policy", "state") if k not in obj]:
        raise ValueError(f"{file}: the checkpoint has no {', '.join(map(repr, missing))} entry")
    try:
        check_record(obj["policy"])
    except ValueError as err:
        raise ValueError(f"{file}: {err}") from None
    if not isinstance(obj.get("learner"), dict):
        raise ValueError(f"{path}: the checkpoint has no learner state (a dict)")
    if (found := nonfinite(obj["learner"])) is not None:
        raise ValueError(f"{path}: the learner's {found[0]} is not a finite tensor")
    obj["learner"] = from_plain(obj["learner"])
    obj["episodes"] = from_plain(obj.get("episodes"))  # (absent before 2026-12-25)
    obj["state"] = train_state(obj["state"], path)
    return obj


def train_state(saved: Any, path: str | Path) -> TrainState:
    """The ``TrainState`` of a checkpoint's ``state`` entry; ValueError naming what is wrong."""
    types: dict[str, type | tuple[type, ...]] = {
        "iteration": int, "env_steps": int, "wall_time_s": (int, float), "history": list,
        "near_optimal": dict,
    }  # fmt: skip
    if not (isinstance(saved, dict) and saved.keys() == types.keys()):
        got = sorted(saved) if isinstance(saved, dict) else type(saved).__name__
        raise ValueError(f"{path}: the checkpoint's state must have {sorted(types)}, got {got}")
    for key, kind in types.items():
        value = saved[key]
        if not isinstance(value, kind) or (isinstance(value, int | float) and not value >= 0):
            raise ValueError(f"{path}: the checkpoint's state {key}={value!r} is not valid")
    return TrainState(**saved)
