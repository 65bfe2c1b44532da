"""The primitives of config checking, each naming the key at fault: a choice among names, a
number within a range, the keys a schema declares, finite leaves, and an object built from a
``_target_`` node of a registry. ``kernel_rl.run.validation`` and the learners' own ``check``
are written with them."""

from __future__ import annotations

import difflib
import inspect
import math
import re
from dataclasses import is_dataclass
from typing import Any

import torch
from hydra.utils import get_class, instantiate
from omegaconf import DictConfig, OmegaConf

__all__ = [
    "build_node", "choices", "finite_leaves", "in_range", "nonfinite", "range_text",
    "unknown_keys",
]  # fmt: skip


def choices(key: str, value: Any, allowed: tuple | list) -> None:
    """ValueError unless ``value`` is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{key} must be one of {list(allowed)}, got {value!r}")


def range_text(lo: float, hi: float, lo_in: bool, hi_in: bool) -> str:
    return f"{'[' if lo_in else '('}{lo:g}, {hi:g}{']' if hi_in else ')'}"


def in_range(key: str, value: Any, lo: float, hi: float, lo_in: bool, hi_in: bool) -> None:
    """ValueError unless ``value`` is a finite number within the range."""
    text = range_text(lo, hi, lo_in, hi_in)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{key} must be a number in {text}, got {value!r}")
    ok = (
        math.isfinite(value)
        and (value >= lo if lo_in else value > lo)
        and (value <= hi if hi_in else value < hi)
    )
    if not ok:
        raise ValueError(f"{key} must be finite and in {text}, got {value!r}")


def unknown_keys(cfg: DictConfig, schema: DictConfig, prefix: str = "") -> None:
    """ValueError naming a key that no schema declares (e.g. a typo added with ``+``), with the
    closest declared names; open nodes (``kernel``, ``env.options``) take any key."""
    declared = [str(k) for k in schema.keys()]
    for key in map(str, cfg.keys()):
        path = f"{prefix}{key}"
        if key not in declared:  # (``in schema`` is False for a MISSING value)
            close = difflib.get_close_matches(key, declared, n=3)
            hint = f" (did you mean {', '.join(prefix + str(c) for c in close)}?)" if close else ""
            raise ValueError(f"unknown config key {path}{hint}")
        sub, node = schema._get_node(key), cfg._get_node(key)
        if (
            isinstance(sub, DictConfig)
            and isinstance(node, DictConfig)
            and is_dataclass(OmegaConf.get_type(sub))
        ):
            unknown_keys(node, sub, f"{path}.")


def nonfinite(node: Any, prefix: str = "") -> tuple[str, Any] | None:
    """(the dotted key, the value) of the first non-finite number in a plain container (nested
    dicts, lists and tuples; floats, and the floating tensors' entries), or None; None values
    are missing, not errors."""
    if isinstance(node, dict):
        items: Any = ((f"{prefix}.{k}" if prefix else str(k), v) for k, v in node.items())
    elif isinstance(node, list | tuple):
        items = ((f"{prefix}[{i}]", v) for i, v in enumerate(node))
    else:
        bad = (isinstance(node, float) and not math.isfinite(node)) or (
            isinstance(node, torch.Tensor)
            and node.is_floating_point()
            and not bool(torch.isfinite(node).all())
        )
        return (prefix, node) if bad else None
    for key, value in items:
        if (found := nonfinite(value, key)) is not None:
            return found
    return None


def finite_leaves(node: Any, prefix: str = "") -> None:
    """Every float in a plain container (free-form env options included) is finite."""
    if (found := nonfinite(node, prefix)) is not None:
        raise ValueError(f"{found[0]} must be finite, got {found[1]!r}")


def build_node(key: str, node: Any, registry: Any, **extra: Any) -> Any:
    """The object a ``_target_`` node builds (``algorithm.step``, ``algorithm.direction``), or a
    ValueError naming ``key``: the node must name a class of ``registry``, and build."""
    names = ", ".join(registry.names())
    group = key.replace(".", "/")
    if not isinstance(node, DictConfig) or "_target_" not in node:
        raise ValueError(
            f"{key}={node!r}: {key} is a config node, chosen with {group}=<name> ({names}), "
            f"its arguments set with {key}.<argument>=..."
        )
    try:
        cls = get_class(str(node._target_))
    except Exception as err:
        raise ValueError(f"{key}._target_={node._target_!r} is not an importable class") from err
    if registry.name_of(cls) not in registry:
        raise ValueError(f"{key}._target_={node._target_!r} is not a {registry.what} ({names})")
    try:
        return instantiate(node, **extra, _convert_="all")
    except Exception as err:  # Hydra wraps the constructor's error
        message = str(err.__cause__ or err)
        unexpected = re.search(r"unexpected keyword argument '(\w+)'", message)
        if unexpected:
            takes = [p for p in inspect.signature(cls).parameters if p not in extra]
            message = (
                f"{key}.{unexpected[1]}: {cls.__name__} takes no argument {unexpected[1]!r} "
                f"(it takes {', '.join(takes)})"
            )
        elif message.split(" ", 1)[0] in node:  # the constructor names its argument first
            message = f"{key}.{message}"
        else:
            message = f"{key} ({node._target_}): {message}"
        raise ValueError(message) from err
