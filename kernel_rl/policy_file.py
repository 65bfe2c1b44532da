"""Saving and loading kernel policies without pickled code.

A policy file is ``torch.save`` of a dict of plain values (the actor's build config) and tensors
(its state dict); ``load_policy`` reads it with ``torch.load(weights_only=True)``, which refuses
to run code, and rebuilds the actor with ``make_kernel_actor``.
"""

from __future__ import annotations

import hashlib
import math
import os
import pickletools
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchrl.modules import ProbabilisticActor

from kernel_rl.policy import ActionSpace, make_kernel_actor, policy_of
from kernel_rl.resources import check_memory
from kernel_rl.rkhs.function import MAX_CAPACITY
from kernel_rl.rkhs.kernels import kernel_from_config
from kernel_rl.rkhs.lengthscale import LENGTHSCALE_RANGE

__all__ = ["FILENAME", "save_policy", "load_policy", "atomic_save", "safe_load"]

FORMAT = "kernel_rl.policy/1"
#: a run directory's training checkpoint, which embeds its policy (``load_policy`` opens it)
FILENAME = "checkpoint.pt"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


#: the record entry holding the digest of its tensors (``checksum``)
CHECKSUM = "checksum"
#: the most a kernel_rl file's members may inflate, per byte of the file (torch stores them
#: uncompressed: a ratio beyond this is a decompression bomb)
MAX_INFLATION = 64


#: the prefix of a checksum over every value (tensors and plain values); a stored checksum
#: without it covers the tensors only (files written before plain values were covered)
EVERY_VALUE = "all:"


def checksum(obj: Any, plain: bool = True) -> str:
    """A digest of every value in a plain container, in the order the container lists them:
    each tensor's key path, dtype, shape and bytes, and (``plain``) each plain value's key path,
    type and ``repr`` (ints, floats, strings, booleans, None: counters, config, history).
    Written with a file and verified when it is read, so that a flipped byte anywhere in its
    data is refused (torch's archive does not check its CRCs). ``plain=False`` is the digest of
    the tensors alone, which files written before ``EVERY_VALUE`` carry."""
    digest = hashlib.blake2b(digest_size=16)

    def visit(node: Any, key: str) -> None:
        if isinstance(node, torch.Tensor):
            t = node.detach().cpu().contiguous()
            digest.update(f"{key}|{t.dtype}|{tuple(t.shape)}".encode())
            digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
        elif isinstance(node, dict):
            if plain:
                digest.update(f"{key}|dict|{len(node)}".encode())
            for k in node:
                if not (key == "" and k == CHECKSUM):
                    visit(node[k], f"{key}.{k!r}" if plain else f"{key}.{k}")
        elif isinstance(node, list | tuple):
            if plain:
                digest.update(f"{key}|{type(node).__name__}|{len(node)}".encode())
            for i, v in enumerate(node):
                visit(v, f"{key}[{i}]")
        elif plain:
            digest.update(f"{key}|{type(node).__name__}|{node!r}".encode())

    visit(obj, "")
    return (EVERY_VALUE if plain else "") + digest.hexdigest()


def atomic_save(obj: object, path: str | Path) -> Path:
    """``torch.save`` to a temporary file in the same folder, then rename: never a partial file.
    A dict gets the ``checksum`` of its values. Temporary files left by an interrupted earlier
    save of the same path are removed first; the file gets the mode of any other output (0666
    less the umask)."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(
            f"{path} is a directory: the file is written in its place (give a file path, e.g. "
            f"{path / 'policy.pt'})"
        )
    if isinstance(obj, dict):
        obj = {**obj, CHECKSUM: checksum(obj)}
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        stale.unlink(missing_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


_REFUSALS = {
    "code": "{path} holds Python objects that would run code when loaded; kernel_rl refuses to "
    "load it (its files hold only plain values and tensors)",
    "truncated": "{path} is truncated ({size} bytes; its end is missing)",
}


def _pickle_verdict(data: bytes) -> str:
    """``"code"`` if a pickle would import or call anything, ``"truncated"`` if it ends early,
    else ``"plain"``; from its opcodes alone (nothing is unpickled)."""
    calls = {"GLOBAL", "STACK_GLOBAL", "INST", "OBJ", "REDUCE", "NEWOBJ", "NEWOBJ_EX"}
    try:
        for op, _, _ in pickletools.genops(data):
            if op.name in calls:
                return "code"
    except Exception:  # pickletools raises ValueError on data that ends before STOP
        return "truncated"
    return "plain"


def safe_load(path: str | Path, map_location: str | torch.device | None = "cpu") -> dict:
    """``torch.load(weights_only=True)``, with one clear sentence for each way a file can be
    wrong: missing, not a regular file, empty, truncated, inflating far beyond its size, not a
    torch archive, not a kernel_rl file, holding objects that would run code when unpickled
    (refused, never loaded), or values (tensors and plain values) that do not match the file's
    checksum."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if not path.is_file():  # a directory, a FIFO or a device would be read without end
        raise ValueError(f"{path} is not a regular file: kernel_rl reads its files only")
    size = path.stat().st_size
    if size == 0:
        raise ValueError(f"{path} is empty (0 bytes): an interrupted copy? It holds no data")
    with path.open("rb") as fh:
        head = fh.read(4)
    zip_like, pickle_like = head == b"PK\x03\x04", head[:1] == b"\x80"
    if not (zip_like or pickle_like):
        raise ValueError(f"{path} is not a kernel_rl file (not a torch archive)")
    if pickle_like:  # a bare pickle (kernel_rl writes torch's zip archives): read its opcodes
        verdict = _pickle_verdict(path.read_bytes())
        if verdict != "plain":
            raise ValueError(_REFUSALS[verdict].format(path=path, size=size))
    if zip_like and zipfile.is_zipfile(path):  # sizes checked before anything is inflated
        with zipfile.ZipFile(path) as archive:
            inflated = sum(info.file_size for info in archive.infolist())
        if inflated > MAX_INFLATION * size:
            raise ValueError(
                f"{path} inflates to {inflated / 2**30:.3g} GiB from {size / 2**20:.3g} MiB: a "
                "decompression bomb, not a kernel_rl file (its members are stored uncompressed)"
            )
        check_memory(inflated, f"{path}'s members")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch raises several types for a damaged or unsafe archive
        text = str(err)
        if "GLOBAL" in text or "Unsupported global" in text:
            raise ValueError(_REFUSALS["code"].format(path=path, size=size)) from None
        if (zip_like and not zipfile.is_zipfile(path)) or "truncated" in text:
            raise ValueError(_REFUSALS["truncated"].format(path=path, size=size)) from None
        first = text.splitlines()[0] if text else type(err).__name__
        raise ValueError(f"{path} is not a readable kernel_rl file ({first})") from None
    if not isinstance(obj, dict) or "format" not in obj:
        raise ValueError(f"{path} is not a kernel_rl file (no 'format' entry)")
    stored = obj.pop(CHECKSUM, None)  # (absent from files written before it existed)
    if stored is not None:
        every = isinstance(stored, str) and stored.startswith(EVERY_VALUE)
        if stored != checksum(obj, plain=every):
            what = "values" if every else "tensors"
            raise ValueError(
                f"{path}: its stored {what} do not match the checksum written with them (damaged "
                "on disk or in a copy); it is refused"
            )
    return obj


def policy_record(actor: ProbabilisticActor) -> dict:
    """The plain dict that ``save_policy`` writes (also embedded in training checkpoints)."""
    policy = policy_of(actor)
    config = policy.build_config
    if config is None:
        raise TypeError("this actor was not built by make_kernel_actor; it cannot be saved")
    state = {k: v.detach().cpu() for k, v in actor.state_dict().items()}
    return {"format": FORMAT, "config": config, "state_dict": state}


def save_policy(actor: ProbabilisticActor, path: str | Path) -> Path:
    """Write the actor (kernels, normaliser, log-std, parametric weights) to ``path`` atomically."""
    return atomic_save(policy_record(actor), path)


_NUMBER = (int, float)
#: the build-config keys of a policy record (``make_kernel_actor``'s arguments) with their types
#: (keys absent in older files have defaults: ``actor_from_record``), and the buffers' dtypes
CONFIG_TYPES: dict[str, tuple[type, ...]] = {
    "action_space": (dict,), "observation_dim": (int,), "kernel": (dict,), "capacity": (int,),
    "head": (str,), "init_log_std": _NUMBER, "observation_key": (str,), "backend": (str,),
    "atol": _NUMBER, "dtype": (str,), "parametric": (bool,),
}  # fmt: skip
OPTIONAL_TYPES: dict[str, tuple[type, ...]] = {"mean_bound": (*_NUMBER, type(None)),
                                               "tol": _NUMBER, "rtol": _NUMBER,
                                               "state_log_std": (bool,),
                                               "parametric_hidden": (list, type(None))}  # fmt: skip
DTYPES = ("float16", "bfloat16", "float32", "float64")


def check_record(record: dict) -> None:
    """ValueError, before anything is allocated, unless the record's config has every key, a
    capacity in ``policy.capacity``'s range and a floating dtype, its kernel buffers have the
    shapes its config says and a count within the capacity, every floating tensor is finite,
    the normaliser's scale is > 0 and every lengthscale in ``LENGTHSCALE_RANGE``."""
    c, state = record.get("config"), record.get("state_dict")
    if not (isinstance(c, dict) and isinstance(state, dict)):
        raise ValueError("the policy record needs a 'config' dict and a 'state_dict' dict")
    if missing := [k for k in CONFIG_TYPES if k not in c]:
        raise ValueError(f"the policy's config lacks {missing}")
    for key, types in {**CONFIG_TYPES, **OPTIONAL_TYPES}.items():
        if key not in c:  # an optional key (every other one was checked present)
            continue
        value = c[key]
        wrong = not isinstance(value, types) or (bool not in types and isinstance(value, bool))
        if wrong or (isinstance(value, float) and not math.isfinite(value)):
            raise ValueError(f"the policy's config has {key}={value!r}, not a valid {key}")
    capacity, d = c["capacity"], c["observation_dim"]
    if not (isinstance(capacity, int) and 0 < capacity <= MAX_CAPACITY):
        raise ValueError(
            f"the policy's capacity {capacity!r} is not an int in (0, {MAX_CAPACITY:g}]"
        )
    if not (isinstance(d, int) and d >= 1):
        raise ValueError(f"the policy's observation_dim {d!r} is not a positive int")
    if c["dtype"] not in DTYPES:
        raise ValueError(f"the policy's dtype {c['dtype']!r} is not one of {list(DTYPES)}")
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"the policy's {key} is not a tensor")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise ValueError(f"the policy's {key} holds NaN or inf")
        if key.endswith("function.centres") and tuple(value.shape) != (capacity, d):
            raise ValueError(
                f"the policy's {key} has shape {tuple(value.shape)}, its config says "
                f"[capacity, observation_dim] = [{capacity}, {d}]"
            )
        if key.endswith("function.coefficients") and value.shape[:1] != (capacity,):
            raise ValueError(
                f"the policy's {key} has shape {tuple(value.shape)}, its config says "
                f"[capacity, outputs] = [{capacity}, ...]"
            )
        if key.endswith("function.count") and not (value.numel() == 1 and 0 <= value <= capacity):
            raise ValueError(f"the policy's {key} {value.tolist()} is not in [0, {capacity}]")
        if key.endswith("normalizer.scale") and (value <= 0).any():
            raise ValueError(f"the policy's {key} must be > 0")
        if (
            key.endswith("lengthscale")
            and not ((value >= LENGTHSCALE_RANGE[0]) & (value <= LENGTHSCALE_RANGE[1])).all()
        ):
            raise ValueError(f"the policy's {key} must be in {list(LENGTHSCALE_RANGE)}")


def actor_from_record(
    record: dict, parametric: nn.Module | None = None, device: str | torch.device | None = None
) -> ProbabilisticActor:
    """Rebuild an actor from ``policy_record``'s dict (``check_record`` first)."""
    if record.get("format") != FORMAT:
        raise ValueError(f"unknown policy format {record.get('format')!r}, expected {FORMAT!r}")
    check_record(record)
    c = record["config"]
    hidden = c.get("parametric_hidden")  # train.py's MLP: rebuilt from its widths
    widths = isinstance(hidden, list) and all(
        isinstance(w, int) and not isinstance(w, bool) and 1 <= w <= 2**16 for w in hidden
    )
    if hidden is not None and not widths:
        raise ValueError(f"the policy's parametric_hidden {hidden!r} is not a list of widths")
    part: nn.Module | list[int] | None = parametric
    if c["parametric"] and part is None:
        part = hidden
    if c["parametric"] and part is None:
        raise ValueError(
            "this policy has a parametric part: pass an nn.Module of the same structure as "
            "parametric= (its weights are loaded from the file)"
        )
    space = c["action_space"]
    try:
        space = ActionSpace(
            space["encoding"],
            space["n"],
            None if space["low"] is None else tuple(space["low"]),
            None if space["high"] is None else tuple(space["high"]),
        )
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"the policy's action_space {space!r} is not valid ({err})") from None
    try:
        kernel = kernel_from_config(c["kernel"])
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"the policy's kernel {c['kernel']!r} is not valid: {err}") from None
    try:
        actor = make_kernel_actor(
            space,
            c["observation_dim"],
            kernel,
            capacity=c["capacity"],
            head=c["head"],
            parametric=part if c["parametric"] else None,
            init_log_std=c["init_log_std"],
            mean_bound=c.get("mean_bound"),  # absent in files written before it existed: unbounded
            state_log_std=c.get("state_log_std", False),
            observation_key=c["observation_key"],
            backend=c["backend"],
            atol=c["atol"],
            tol=c.get("tol", 0.0),  # absent in files written before it existed: exact in f units
            rtol=c.get("rtol", 0.0),
            dtype=getattr(torch, c["dtype"]),
        )
    except (TypeError, ValueError) as err:  # a value the actor's own checks refuse
        raise ValueError(f"the policy's config cannot build an actor: {err}") from None
    try:
        actor.load_state_dict(record["state_dict"])
    except RuntimeError as err:  # missing, unexpected or misshapen keys
        lines = [ln.strip() for ln in str(err).splitlines()[1:] if ln.strip()]
        raise ValueError(f"the policy's state does not fit its config: {' '.join(lines)}") from None
    return actor.to(device) if device is not None else actor


def load_policy(
    path: str | Path, parametric: nn.Module | None = None, device: str | torch.device = "cpu"
) -> ProbabilisticActor:
    """Load a policy written by ``save_policy`` (or a training checkpoint) without unpickling code.

    Args:
        path: a policy file, a training checkpoint (which embeds the policy), or a run
            directory (its checkpoint).
        parametric: the module structure of a semi-parametric policy, if it has one.
        device: where to put the actor.
    """
    path = Path(path)
    file = path / FILENAME if path.is_dir() else path
    record = safe_load(file)
    record = record.get("policy", record)
    try:
        return actor_from_record(record, parametric, device)
    except ValueError as err:  # the record's fault: name the file
        raise ValueError(f"{file}: {err}") from None
