"""The off-policy learners' replay store: TorchRL's ``ReplayBuffer`` of transitions, in memory or
in memmap files under the run directory, checkpointed so that a resume reads every byte back as
it was written, or refuses naming what is wrong.

In memory (``LazyTensorStorage``) a checkpoint holds the filled rows themselves (the checkpoint's
checksum covers them). On disk (``LazyMemmapStorage`` in ``<run_dir>/replay``, ``memmap=True``)
the rows stay in their files and the checkpoint holds their count, the directory relative to the
run directory (so a moved or copied run resumes) and the digests of the rows written since the
previous checkpoint, one per file and block, which a resume verifies before reading a row; the
files are written and reopened through TorchRL's ``dumps`` / ``loads``, at the checkpoint's count. A
memmap store is append-only (the learner refuses one that would wrap), so what a kill leaves
beyond the checkpoint's count is rewritten by the resumed run, never trusted; a fresh run
overwrites the files of one killed before its first transitions were counted.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer

__all__ = ["REPLAY_DIR", "ReplayStore"]

#: the memmap store's directory, relative to the run directory
REPLAY_DIR = "replay"
#: torch's message for a failed write of a memmap file: its path, the cause and the errno
_WRITE_FAULT = re.compile(
    r"unable to write to file <?(?P<file>[^>:]*)>?: (?P<cause>.*) \((?P<errno>\d+)\)"
)


def _leaves(td: TensorDictBase) -> dict[str, torch.Tensor]:
    """The store's tensors by their file's path relative to its directory (``next/reward``)."""
    keys = sorted(td.keys(include_nested=True, leaves_only=True), key=str)
    return {"/".join((k,) if isinstance(k, str) else k): td.get(k) for k in keys}


def _digest(tensor: torch.Tensor, start: int, stop: int) -> str:
    rows = torch.as_tensor(tensor[start:stop]).contiguous()
    return hashlib.blake2b(rows.view(torch.uint8).numpy().tobytes(), digest_size=16).hexdigest()


class ReplayStore:
    """Transitions for an off-policy learner: ``extend`` rows, ``sample`` a batch of
    ``batch_size``, ``rows(index)`` to read; ``state_dict`` / ``load_state_dict`` for the run's
    checkpoint.

    Args:
        capacity: rows kept (a memmap store allocates them all at its first ``extend``).
        batch_size: rows per ``sample()``.
        device: where the rows live (a memmap store: the CPU).
        run_dir: the run directory; with ``memmap`` the files go in ``run_dir / REPLAY_DIR``,
            created here (a file in its place, or a directory that cannot be made, is an
            ``OSError`` with its errno before any training).
    """

    def __init__(
        self, capacity: int, batch_size: int, device: str | torch.device, run_dir: Path,
        memmap: bool = False,
    ) -> None:  # fmt: skip
        self.directory = run_dir / REPLAY_DIR if memmap else None
        if self.directory is not None:
            if self.directory.exists() and not self.directory.is_dir():
                raise NotADirectoryError(
                    errno.ENOTDIR, "a file stands where the replay store's directory goes",
                    str(self.directory),
                )  # fmt: skip
            self.directory.mkdir(parents=True, exist_ok=True)
            storage: LazyTensorStorage = LazyMemmapStorage(
                capacity, device=device, scratch_dir=str(self.directory), existsok=True
            )
        else:
            storage = LazyTensorStorage(capacity, device=device)
        self.buffer = ReplayBuffer(storage=storage, batch_size=batch_size)
        #: (memmap) the digests of the rows counted at each checkpoint: {start, stop, digests}
        self.blocks: list[dict[str, Any]] = []

    def __len__(self) -> int:
        return len(self.buffer)

    @property
    def memmap(self) -> bool:
        return self.directory is not None

    def extend(self, rows: TensorDictBase) -> None:
        """Append ``rows`` (a flat TensorDict of transitions); a failed write of a memmap file
        (a full disk, a read-only one) is an ``OSError`` with the cause's errno and the file.
        A memmap store's files get their disk blocks when they are made (``allocate``)."""
        made = not self.buffer.storage.initialized
        try:
            self.buffer.extend(rows)
        except RuntimeError as err:  # torch reports a memmap file's write fault so
            fault = _WRITE_FAULT.search(str(err))
            if fault is None:
                raise
            raise OSError(int(fault["errno"]), fault["cause"], fault["file"]) from err
        if made and self.memmap:
            self.allocate()

    def allocate(self) -> None:
        """Reserve every memmap file's disk blocks now. The files are made sparse, so a disk
        that fills up as the store grows would otherwise kill the process with SIGBUS at a
        write into the mapping; reserved, a full disk is an ``OSError`` (ENOSPC) here, at the
        store's creation. (A file system without ``posix_fallocate`` keeps the files sparse.)"""
        assert self.directory is not None
        for file in sorted(self.directory.rglob("*.memmap")):  # each made at its full size
            fd = os.open(file, os.O_RDWR)
            try:
                os.posix_fallocate(fd, 0, file.stat().st_size)
            except OSError as err:
                if err.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                    raise OSError(err.errno, err.strerror, str(file)) from None
            finally:
                os.close(fd)

    def sample(self) -> TensorDictBase:
        return self.buffer.sample()

    def rows(self, index: torch.Tensor) -> TensorDictBase:
        """The stored rows at ``index`` (positions below ``len(self)``)."""
        return self.buffer.storage[index]

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """In memory: the filled rows. On disk: their count, the directory relative to the run
        directory and the digests of every block of rows counted so far (those written since
        the last call are hashed now). Both: the writer's cursor and the sampler's state."""
        n = len(self)
        if self.memmap and n:
            self.buffer.storage.dumps(self.directory)  # in place: its metadata, the count
            self._hash_new_rows()
        rows = None if self.memmap or n == 0 else self.buffer.storage[:n].clone()
        return {"rows": rows, "len": n, "dir": REPLAY_DIR if self.memmap else None,
                "blocks": list(self.blocks) if self.memmap else None,
                "writer": self.buffer.writer.state_dict(),
                "sampler": self.buffer.sampler.state_dict()}  # fmt: skip

    def _hash_new_rows(self) -> None:
        """Append the digests of the rows written since the last block (memmap)."""
        n, start = len(self), self.blocks[-1]["stop"] if self.blocks else 0
        if n > start:
            rows = _leaves(self.buffer.storage[start:n])
            digests = {k: _digest(t, 0, n - start) for k, t in rows.items()}
            self.blocks.append({"start": start, "stop": n, "digests": digests})

    def load_state_dict(self, state: Mapping[str, Any], source: Path) -> None:
        """Refill the store from ``state_dict``'s output, saved in the run directory ``source``
        (the checkpoint's folder): its rows, or its files verified against their digests and
        reopened in place (copied first when ``source`` is another run's directory). A store
        saved in memory loads into files and the reverse. A missing, short or damaged store is
        a ``ValueError`` naming the file."""
        n = int(state["len"])
        if n and state["dir"] is not None:
            files = self._saved_files(state, source, n)
            if self.memmap:
                assert self.directory is not None
                if files.resolve() != self.directory.resolve():
                    shutil.copytree(files, self.directory, dirs_exist_ok=True)
                self._reopen(n)
                self.blocks = list(state.get("blocks") or [])  # (none before 2026-12-25)
                self.allocate()
            else:
                self.buffer.storage.set(slice(0, n), self._open(files, n)[:n].clone())
        elif n:
            self.buffer.storage.set(slice(0, n), state["rows"])
            if self.memmap:
                self.allocate()
                self.blocks = []
                self._hash_new_rows()  # the rows moved into the files
        self.buffer.writer.load_state_dict(state["writer"])
        self.buffer.sampler.load_state_dict(state["sampler"])

    def _reopen(self, n: int) -> None:
        """Open the verified files in place at the checkpoint's count ``n`` (TorchRL's
        ``loads``). Its count is that of the files' own metadata, which a kill between the
        checkpoint's ``dumps`` and the checkpoint file leaves ahead of ``n`` (and files written
        before the store dumped have none): then the first ``n`` rows are set again through
        the public API, from a copy, and the rest are left to be rewritten."""
        storage = self.buffer.storage
        assert self.directory is not None
        try:
            storage.loads(self.directory)
        except FileNotFoundError:  # no metadata: nothing was opened
            pass
        if len(self) != n:
            rows = self._open(self.directory, n)[:n].clone()
            self.buffer.empty()
            storage.set(slice(0, n), rows)

    def _saved_files(self, state: Mapping[str, Any], source: Path, n: int) -> Path:
        """The saved store's directory, its files checked against the checkpoint's digests."""
        saved = Path(state["dir"])  # checkpoints before 2026-12-25 stored an absolute path
        files = source / saved if (source / saved).is_dir() else source / saved.name
        if not (files / "meta.json").is_file():
            raise ValueError(
                f"the checkpoint's replay store {files} is missing (the checkpoint counts {n} "
                "transitions in it): restore the directory beside the checkpoint, or start afresh"
            )
        tensors = _leaves(self._open(files, n))
        blocks = state.get("blocks") or []
        for block in blocks:
            for key, digest in block["digests"].items():
                start, stop = block["start"], block["stop"]
                if key not in tensors or _digest(tensors[key], start, stop) != digest:
                    raise ValueError(
                        f"{files / key}.memmap: rows {start}-{stop} do not match "
                        "the checksum written at the checkpoint (damaged on disk or in a copy); "
                        "the replay store is refused"
                    )
        if blocks and blocks[-1]["stop"] != n:
            raise ValueError(f"{files}: the checkpoint's digests cover {blocks[-1]['stop']} of "
                             f"its {n} transitions; the replay store is refused")  # fmt: skip
        return files

    def _open(self, files: Path, n: int) -> TensorDictBase:
        """The memmap TensorDict in ``files``, holding at least ``n`` rows of this capacity."""
        try:
            td = TensorDict.load_memmap(files)
        except Exception as err:  # tensordict raises several types for damaged metadata
            first = (str(err).splitlines() or [type(err).__name__])[0]
            raise ValueError(f"the replay store {files} cannot be read ({first})") from None
        capacity = self.buffer.storage.max_size
        if td.batch_dims != 1 or td.shape[0] != capacity:
            raise ValueError(
                f"the replay store {files} holds {tuple(td.shape)} rows, not the "
                f"algorithm.buffer_size={capacity} of this run (a memmap store keeps its size)"
            )
        return td
