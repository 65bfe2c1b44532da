"""A run's directory and process: who owns the directory, what a fault of its storage means,
how a signal stops it, how many threads it takes.

``owned_dir`` creates and locks the run directory before anything is built (two processes never
write into one; a directory holding a run is reused only by ``resume``), ``storage_faults``
turns a write that failed for want of space or permission into a ``StorageError`` naming the
last good checkpoint, ``graceful_stop`` lets SIGINT / SIGTERM end the loop at the end of an
iteration, and ``size_threads`` gives a job its share of the cores.
"""

from __future__ import annotations

import errno
import os
import signal
import sys
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

if sys.platform != "win32":
    import fcntl
from kernel_rl.run.checkpoint import FILENAME

__all__ = [
    "LOCK",
    "RUN_FILES",
    "STORAGE_FAULTS",
    "StorageError",
    "check_reusable",
    "graceful_stop",
    "in_use",
    "never_checkpointed",
    "owned_dir",
    "size_threads",
    "storage_faults",
]


#: the files that mark a directory as holding a run, and the lock a running process holds
RUN_FILES = (FILENAME, "summary.json", "config.yaml")
LOCK = ".lock"


@contextmanager
def owned_dir(cfg: DictConfig) -> Iterator[Path]:
    """The run's own directory, created, locked and checked before anything is built:
    ``run_dir`` if set (``run_dir/<job number>`` for each job of a ``-m`` sweep), else Hydra's
    run dir (unique per process: time to the microsecond and the pid; version_base 1.3 does not
    chdir), else a fresh ``outputs/python/<time>-<pid>`` outside Hydra.

    The directory is locked (an exclusive ``flock`` on ``.lock``, released when the run ends or
    its process dies) so that two processes never write into one; a directory that already
    holds a run (``RUN_FILES``) is refused unless ``resume`` points at it (the directory or its
    checkpoint): a run never overwrites another's files."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if cfg.run_dir is not None:
        path = Path(cfg.run_dir)
        if HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN:
            path = path / str(HydraConfig.get().job.num)
    elif HydraConfig.initialized():
        path = Path(HydraConfig.get().runtime.output_dir)
    else:
        stamp = time.strftime("%Y-%m-%d_%H-%M-%S") + f"-{time.time_ns() % 10**9:09d}"
        path = Path("outputs") / "python" / f"{stamp}-{os.getpid()}"
    try:
        path.mkdir(parents=True, exist_ok=True)
        lock = open(path / LOCK, "a")  # noqa: SIM115 (held open for the run, closed below)
    except OSError as err:
        raise ValueError(f"run_dir={path} is not a writable directory: {err}") from None
    with lock:
        if sys.platform != "win32":
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise ValueError(
                    f"run_dir={path} is in use by another running process: choose another run_dir"
                ) from None
        check_reusable(path, cfg.resume)
        yield path


def in_use(path: Path) -> bool:
    """Whether a running process holds the run directory ``path`` (its ``LOCK``, which
    ``owned_dir`` holds for the run and the kernel releases when the process dies); False where
    ``flock`` does not exist (Windows)."""
    if sys.platform == "win32" or not (path / LOCK).is_file():
        return False
    with open(path / LOCK, "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(lock, fcntl.LOCK_UN)
    return False


def check_reusable(path: Path, resume: str | None) -> None:
    """ValueError unless a run may start in ``path``: it holds no run (``RUN_FILES``), or only
    the config of one killed before its first checkpoint (nothing was learned: the directory is
    reused, its logs cut), or ``resume`` names it."""
    held = [name for name in RUN_FILES if (path / name).exists()]
    if held == ["config.yaml"] and resume is None:
        return
    if held and not _resumes(resume, path):
        raise ValueError(
            f"run_dir={path} already holds a run ({', '.join(held)}): pass resume={path} "
            "to continue it, or choose another run_dir"
        )


def never_checkpointed(cfg: DictConfig) -> bool:
    """Whether ``resume`` names a run directory killed before its first checkpoint (its
    config.yaml alone): it is resumed as a fresh start of the same config, warned."""
    target = Path(cfg.resume)
    fresh = (
        target.is_dir() and not (target / FILENAME).exists() and (target / "config.yaml").exists()
    )
    if fresh:
        warnings.warn(
            f"resume={cfg.resume}: the run stopped before its first checkpoint; starting it afresh",
            stacklevel=2,
        )
    return fresh


def _resumes(resume: str | None, path: Path) -> bool:
    """Whether ``resume`` names the run in ``path`` (the directory or its checkpoint file)."""
    if resume is None:
        return False
    target = Path(resume).resolve()
    return target in (path.resolve(), (path / FILENAME).resolve())


def size_threads(cfg: DictConfig) -> int:
    """Set torch's thread count: ``threads`` if given; else, inside a Hydra launcher that runs
    several jobs at once, the job's share of the cores: ``n_jobs`` (joblib) divides them, and
    ``cpus_per_task`` (submitit) or ``ray.remote.num_cpus`` (ray) is the share (two 2-thread jobs
    on 2 cores ran dense kernel sums many times slower: docs/measurements.md); else torch's
    default. Returns it."""
    from hydra.core.hydra_config import HydraConfig

    n = cfg.threads
    if n is None and HydraConfig.initialized():
        launcher = HydraConfig.get().launcher
        jobs = launcher.get("n_jobs")
        cores = os.cpu_count() or 1
        if jobs is not None:
            n = max(1, cores // (cores if jobs < 0 else max(1, min(jobs, cores))))
        else:
            n = launcher.get("cpus_per_task") or OmegaConf.select(launcher, "ray.remote.num_cpus")
    if n is not None:
        torch.set_num_threads(int(n))
    return torch.get_num_threads()


@contextmanager
def graceful_stop():
    """SIGINT / SIGTERM set ``stop["requested"]``; the loop stops at the end of the iteration."""
    stop = {"requested": False}

    def handler(signum, frame):
        if stop["requested"]:  # a second signal: stop now
            raise KeyboardInterrupt
        stop["requested"] = True

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for s in previous:
            signal.signal(s, handler)
    except ValueError:  # not the main thread (e.g. a joblib worker thread): no handlers
        previous = {}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


#: the storage faults a run reports as such: what they mean, and what to do
STORAGE_FAULTS = {
    errno.ENOSPC: "no space left on its device",
    errno.EDQUOT: "the disk quota is exhausted",
    errno.EFBIG: "a file reached the size limit (ulimit -f)",
    errno.EACCES: "permission denied",
    errno.EPERM: "the operation is not permitted",
    errno.EROFS: "its file system is read-only",
    errno.ENOTDIR: "a file stands where a directory goes",
}


class StorageError(OSError):
    """A run's write failed for want of space, a size limit or a permission (``errno`` kept)."""


@contextmanager
def storage_faults(run_dir: Path) -> Iterator[None]:
    """Re-raise a storage fault (``STORAGE_FAULTS``) of a run as a ``StorageError`` naming the
    run directory, the cause, the last good checkpoint (a checkpoint is written to a temporary
    file and renamed, so a failed write leaves the previous one) and the command that goes on
    once the cause is gone."""
    try:
        yield
    except OSError as err:
        if err.errno not in STORAGE_FAULTS or isinstance(err, StorageError):
            raise
        last = run_dir / FILENAME
        kept = (
            f"the last good checkpoint is {last}; once the cause is gone, resume={run_dir}"
            if last.is_file()
            else "no checkpoint was written; once the cause is gone, run it again"
        )
        raise StorageError(
            err.errno,
            f"run_dir={run_dir}: {STORAGE_FAULTS[err.errno]} ({err.filename or 'a write'}); {kept}",
        ) from err
