"""The training loop: collect a batch -> the learner's ``update`` -> the callbacks.

``run(cfg)`` is what ``train.py`` calls under Hydra; it also runs from Python on a config built
from ``kernel_rl.run.schemas.TrainConfig``. What an algorithm does with a batch is its learner's
(``kernel_rl.run.learners``); evaluation, logging, progress, checkpoints and early stopping are
callbacks (``kernel_rl.run.callbacks``). Each iteration reseeds torch from (seed, iteration),
and the env too where the collector resets it (else the checkpoint holds the episodes in
progress: ``kernel_rl.run.episodes``), so a run stopped after iteration k and resumed from its
checkpoint ends with the same policy as an uninterrupted one.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torch.profiler import record_function
from torchrl.modules import ProbabilisticActor

if sys.platform != "win32":
    import fcntl
from kernel_rl.policy import ObservationNormalizer, policy_of
from kernel_rl.rkhs.kernels import StationaryKernel
from kernel_rl.rkhs.lengthscale import AUTO, fill_lengthscale, spread_lengthscales
from kernel_rl.run.callbacks import check_finite, default_callbacks
from kernel_rl.run.checkpoint import (
    FILENAME,
    NonFiniteState,
    TrainState,
    config_changes,
    find_checkpoint,
    load_checkpoint,
    save_checkpoint,
)  # fmt: skip
from kernel_rl.run.episodes import load_episodes, save_episodes
from kernel_rl.run.loggers import LOGGERS
from kernel_rl.run.parts import Parts, build
from kernel_rl.run.plots import plot_learning_curve, plot_policy_slice
from kernel_rl.run.validation import validate

__all__ = ["run", "train_iteration", "Loop"]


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


def _never_checkpointed(cfg: DictConfig) -> bool:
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


def iteration_seed(seed: int, iteration: int) -> int:
    return (seed * 1_000_003 + iteration) % (2**31)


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


def fit_normalizers(parts: Parts, batch: TensorDictBase) -> None:
    """Set the observation normalisers' dimensions left to data (``policy.normalize=auto``:
    the unbounded ones) from the first batch, before anything has read them: the initial f is
    zero (and a parametric part starts at zero), so the batch did not depend on them. The
    policy's and the critic's normalisers get the same statistics; they stay fixed after."""
    modules = [parts.actor, *parts.learner.modules().values()]
    for module in modules:
        for norm in module.modules():
            if isinstance(norm, ObservationNormalizer):
                norm.fit_(batch["observation"])


def fit_lengthscales(parts: Parts, cfg: DictConfig, batch: TensorDictBase) -> None:
    """``kernel.lengthscale=auto``: set the ARD lengthscales of the kernels built from the
    kernel group (the policy's, and the learner's that follow it: ``kernels_like_policy``)
    from the first batch's observations, after the normalisers: the initial f is zero, so
    nothing has been summed with them yet. They are saved with the policy and stay fixed."""
    policy = policy_of(parts.actor)
    obs = batch["observation"]
    z = policy.features(obs.reshape(-1, obs.shape[-1]).to(policy.function.centres.dtype))
    norm = next(m for m in parts.actor.modules() if isinstance(m, ObservationNormalizer))
    fill = fill_lengthscale(cfg.algorithm.basis_size, z.shape[-1])
    lengthscale = spread_lengthscales(z, norm.bounded, fill)
    kernels = [policy.function.kernel, *parts.learner.kernels_like_policy()]
    for kernel in kernels:
        assert isinstance(kernel, StationaryKernel)  # validated
        kernel.lengthscale.copy_(lengthscale.to(kernel.lengthscale))


def train_iteration(parts: Parts, cfg: DictConfig, state: TrainState) -> dict:
    """One iteration: seed torch from (seed, iteration), and the envs too for a learner that
    resets them at each batch (else at the first: its episodes run on, and a checkpoint holds
    them), collect, the learner's update, sync the collector's copy of the policy."""
    it, learner = state.iteration, parts.learner
    t0 = time.perf_counter()
    s = iteration_seed(cfg.seed, it)
    if learner.reset_each_batch or it == 0:
        parts.collector.set_seed(s)  # every worker's env, from (seed, iteration)
    torch.manual_seed(s)
    if parts.noise is not None:  # this batch's exploration functions, one per env copy
        parts.noise.redraw_(iteration_seed(cfg.seed, it))
    with record_function("step/collect"):
        batch = next(parts.batches)
    batch = parts.last_batch = batch.reshape(-1, batch.shape[-1])  # [copies, T]
    fit_normalizers(parts, batch)
    if it == 0 and cfg.kernel.get("lengthscale") == AUTO:
        fit_lengthscales(parts, cfg, batch)
    t1 = time.perf_counter()
    metrics = learner.update(batch, it)
    parts.collector.update_policy_weights_()
    t2 = time.perf_counter()
    state.iteration, state.env_steps = it + 1, state.env_steps + batch.numel()
    metrics.update(
        {"iteration": state.iteration, "train/env_steps": state.env_steps,
         "time/collect_s": t1 - t0, "time/update_s": t2 - t1}
    )  # fmt: skip
    return metrics


def checkpoint(parts: Parts, cfg: DictConfig, state: TrainState, wall0: float, path: Path) -> Path:
    state.wall_time_s = wall0 + time.perf_counter() - parts.started
    carries_over = not parts.learner.reset_each_batch
    return save_checkpoint(
        path, cfg=cfg, state=state, actor=parts.actor, learner=parts.learner.state_dict(),
        episodes=save_episodes(parts.env, parts.collector, carries_over),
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


def restore(parts: Parts, cfg: DictConfig) -> TrainState:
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
    modules = [parts.actor, *parts.learner.modules().values()]
    fresh = [None if fitted else _kernel_state(m) for m in modules]
    parts.learner.checkpoint_dir = find_checkpoint(cfg.resume).parent
    try:
        parts.actor.load_state_dict(ckpt["policy"]["state_dict"])
        parts.learner.load_state_dict(ckpt["learner"])
    except (RuntimeError, KeyError) as err:
        raise ValueError(
            f"resume={cfg.resume}: the checkpoint's policy or learner state does not fit this "
            f"config (another env, policy shape or algorithm): "
            f"{str(err).splitlines()[-1].strip()}"
        ) from None
    for module, state in zip(modules, fresh, strict=True):  # after the learner's own state
        if state:  # the new config's kernel parameters
            module.load_state_dict(state, strict=False)
    carries_over = not parts.learner.reset_each_batch
    load_episodes(parts.env, parts.collector, ckpt["episodes"], carries_over)
    parts.collector.update_policy_weights_()  # workers holding their own copy (ray) get it too
    return ckpt["state"]


def finish(
    parts: Parts, cfg: DictConfig, state: TrainState, path: Path, interrupted: bool,
    stop: dict[str, bool],
) -> float:  # fmt: skip
    """Final evaluation, summary.json and the PNGs; returns the final evaluation's
    ``eval.objective`` (the return, or the discounted return). A stop requested during the
    evaluation (``stop``) is recorded as ``interrupted``; a non-finite figure raises
    ``FloatingPointError`` (the checkpoint at ``path`` is the last good state) and writes no
    summary."""
    final = parts.evaluator(parts.actor)
    task, run_dir = parts.evaluator.task, path.parent
    interrupted = interrupted or stop["requested"]
    summary = {
        "eval_return": final["return"], "eval_episode_length": final["episode_length"],
        "iterations": state.iteration, "env_steps": state.env_steps,
        "wall_time_s": state.wall_time_s, "num_kernels": policy_of(parts.actor).function.num_kernels,
        "threads": torch.get_num_threads(),
        "checkpoint": str(path), "interrupted": interrupted, "eval": final, **task.reference,
        **task.summary(final),
    }  # fmt: skip
    if task.near_optimal_key is not None:
        summary["near_optimal_iteration"] = state.near_optimal.get("eval")
        summary["near_optimal_iteration_stochastic"] = state.near_optimal.get("eval_stochastic")
    check_finite(summary, f"the final evaluation (the last good state is in {path})")
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    pngs: list[Path] = []
    if cfg.plots:
        title = f"{cfg.env.name}, seed {cfg.seed}"
        pngs.append(plot_learning_curve(state.history, run_dir / "learning_curve.png", title))
        if parts.last_batch is not None:
            pngs += plot_policy_slice(
                parts.actor, parts.last_batch, parts.learner.last_gradient, run_dir,
                task.plot_dims, task.plot_names,
            )  # fmt: skip
    LOGGERS.get(cfg.logger.name).close(parts.logger, [path, run_dir / "summary.json", *pngs])
    return final[cfg.eval.objective]


@dataclass
class Loop:
    """What the callbacks see of a running loop: the config, the parts, the train state, where
    the checkpoint goes (``save``), and ``stopped`` (a callback ends the run by setting it)."""

    cfg: DictConfig
    parts: Parts
    state: TrainState
    path: Path
    wall0: float
    stopped: bool = False

    def save(self) -> Path:
        return checkpoint(self.parts, self.cfg, self.state, self.wall0, self.path)


def run(
    cfg: DictConfig,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None = None,
) -> float:
    """Train a kernel policy as the config says; returns the final evaluation's
    ``eval.objective`` (default: its return). ``on_iteration(actor, state)``, if given, is
    called after every iteration (its metrics logged, ``state.env_steps`` counted), e.g. by a
    benchmark that evaluates the policy in its own loop; it must not change the actor."""
    cfg = validate(cfg)
    size_threads(cfg)
    with owned_dir(cfg) as run_dir, storage_faults(run_dir):
        return _train(cfg, run_dir, on_iteration)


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


def _train(
    cfg: DictConfig,
    run_dir: Path,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None,
) -> float:
    torch.manual_seed(cfg.seed)
    parts = build(cfg, run_dir)
    try:
        return _iterate(cfg, parts, run_dir, on_iteration)
    except OSError as err:
        if err.errno in STORAGE_FAULTS:  # its buffered rows would fail again at exit, raw
            LOGGERS.get(cfg.logger.name).discard(parts.logger)
        raise


def _iterate(
    cfg: DictConfig,
    parts: Parts,
    run_dir: Path,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None,
) -> float:
    state = restore(parts, cfg) if cfg.resume and not _never_checkpointed(cfg) else TrainState()
    cut_logs(run_dir, state.iteration)
    config = run_dir / "config.yaml"  # written whole or not at all (a kill may come any time)
    OmegaConf.save(cfg, config.with_name(".config.yaml.tmp"))
    os.replace(config.with_name(".config.yaml.tmp"), config)
    loop = Loop(cfg, parts, state, run_dir / FILENAME, state.wall_time_s)
    if state.iteration == 0:  # the dir is writable and holds a checkpoint, before any training
        loop.save()
    callbacks = default_callbacks(cfg, state.iteration, on_iteration)
    with graceful_stop() as stop:
        while state.iteration < cfg.algorithm.iterations and not loop.stopped:
            try:
                metrics = train_iteration(parts, cfg, state)
                for callback in callbacks:
                    callback.on_iteration(loop, metrics)
            except NonFiniteState as err:  # not savable: the last checkpoint is the good state
                raise NonFiniteState(f"{err}; the last good state is in {loop.path}") from err
            except FloatingPointError as err:  # f is unchanged: keep the last good state
                raise FloatingPointError(f"{err}; the last good state is in {loop.save()}") from err
            loop.stopped = loop.stopped or stop["requested"]
        for callback in callbacks:
            callback.on_end(loop)
        path = loop.save()  # the episodes in progress are read from the collector: before its end
        parts.collector.shutdown()
        return finish(parts, cfg, state, path, loop.stopped, stop)
