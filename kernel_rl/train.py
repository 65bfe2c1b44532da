"""The training loop: collect -> (critic) -> loss -> functional optimizer step -> log, checkpoint.

``run(cfg)`` is what ``train.py`` calls under Hydra; it also runs from Python on a config built
from ``kernel_rl.config.TrainConfig``. Each iteration reseeds the env and torch from
(seed, iteration) and the collector resets the env, so a run stopped after iteration k and
resumed from its checkpoint ends with the same policy as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torchrl.modules import ProbabilisticActor
from tqdm import tqdm

from kernel_rl import builders

if sys.platform != "win32":
    import fcntl
from kernel_rl.builders import Parts
from kernel_rl.checkpoint import (
    FILENAME,
    Stateful,
    TrainState,
    config_changes,
    load_checkpoint,
    save_checkpoint,
)  # fmt: skip
from kernel_rl.config import validate
from kernel_rl.evaluation import first_episode_mask
from kernel_rl.objectives import Critic
from kernel_rl.plots import plot_learning_curve, plot_policy_slice

__all__ = ["run", "train_iteration", "episodes_mask"]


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
        held = [name for name in RUN_FILES if (path / name).exists()]
        if held and not _resumes(cfg.resume, path):
            raise ValueError(
                f"run_dir={path} already holds a run ({', '.join(held)}): pass resume={path} "
                "to continue it, or choose another run_dir"
            )
        yield path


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
    on 2 cores ran dense kernel sums ~30x slower); else torch's default. Returns it."""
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


def episodes_mask(done: torch.Tensor, episodes: str, keep_tail: bool) -> torch.Tensor:
    """[B, T] mask of the steps that feed the gradient: each row's first episode
    (``episodes="first"``), or every complete episode (``"all"``), plus the row's unfinished
    tail when ``keep_tail`` (a critic bootstraps it)."""
    done = done.reshape(done.shape[0], done.shape[1])
    if episodes == "first":
        return first_episode_mask(done)
    if keep_tail:
        return torch.ones_like(done, dtype=torch.bool)
    ended_later = done.flip(1).long().cumsum(1).flip(1) > 0  # a done at this step or later
    return ended_later


def chronological(replay) -> list[TensorDictBase]:
    """The stored batches, oldest first (the ring buffer's order depends on where it wrapped)."""
    return sorted(replay.storage, key=lambda b: int(b["collector", "iteration"].reshape(-1)[0]))


def fit_critic(
    parts: Parts, critic: Critic, batch: TensorDictBase, cfg: DictConfig
) -> dict[str, float]:
    """Fitted TD(lambda) / MC: ``critic.sweeps`` rounds of (value targets with the current critic,
    regression on them), on ``batch`` and the last ``critic.stored_batches`` stored ones (§5: the
    value function refitted on this and the stored batches; their targets follow the old
    policies' actions, a bias traded for the variance of one batch). Each round draws its own
    basis, or with ``critic.shared_basis`` all rounds refit one design."""
    stored = chronological(parts.replay)
    batches = [*stored[max(0, len(stored) - cfg.critic.stored_batches) :], batch]
    mse, refit = float("nan"), None
    for _ in range(cfg.critic.sweeps):
        pairs = [parts.loss.value_targets(b) for b in batches]
        obs, target = (torch.cat(x) for x in zip(*pairs, strict=True))
        if refit is None or not cfg.critic.shared_basis:
            refit = critic.fitter(obs, parts.generator)
        mse = refit(target)
    return {"train/loss_critic": mse}


def optimizers(parts: Parts) -> dict[str, Stateful]:
    """Every optimizer of the run (and the policy snapshot), by checkpoint name."""
    return {**parts.optimizers, "functional": parts.optimizer, "snapshot": parts.snapshot}


def batch_step(parts: Parts, batch: TensorDictBase, it: int, cfg: DictConfig) -> dict:
    """The batch algorithm's update from ``batch`` [B, T] (and the stored batches, importance-
    weighted): critic fit; the last step judged by this batch's first-episode returns (the
    kl_adaptive radius; with reject_worse, a step that made things worse is undone and no new
    one is taken); functional gradient, optimizer step, parametric step."""
    a = cfg.algorithm
    batch.set(
        ("collector", "mask"),
        episodes_mask(batch["next", "done"], a.episodes, parts.critic is not None),
    )
    batch.set(("collector", "iteration"), torch.full(batch.shape, it, device=batch.device))
    metrics = fit_critic(parts, parts.critic, batch, cfg) if parts.critic is not None else {}
    first = first_episode_mask(batch["next", "done"])  # one episode per row: the start law's
    returns = torch.where(first, batch["next", "reward"].reshape(first.shape), 0).sum(1)
    judged = parts.optimizer.observe(returns)
    metrics.update({f"train/{k}": v for k, v in judged.items()})
    mask = batch["collector", "mask"]
    reward = torch.where(mask, batch["next", "reward"].reshape(mask.shape), 0)
    episodes = max(1, int((batch["next", "done"].reshape(mask.shape) & mask).sum()))
    metrics.update(
        {"train/return_mean": float(reward.sum() / episodes), "train/episodes": episodes,
         "train/used_steps": int(mask.sum())}
    )  # fmt: skip
    if judged.get("rejected"):  # the last step made things worse: undo it, draw again
        parts.snapshot.restore(parts.actor)
        return {**metrics, "train/eta": 0.0}
    if parts.optimizer.step_rule.reject_worse:
        parts.snapshot.save(parts.actor)  # the policy this step starts from
    stored = chronological(parts.replay)
    batches = [*stored[max(0, len(stored) - a.reuse_batches) :], batch]
    outs = [parts.loss(parts.loss.value_estimator(b)) for b in batches]
    gradient = TensorDict.cat([o["gradient"] for o in outs])
    for key in ("coefficients", "weight", "scale"):
        gradient[key] = gradient[key] / len(outs)
    stats = parts.optimizer.step(gradient)  # raises, f unchanged, on a non-finite update
    if "policy" in parts.optimizers:
        parts.optimizers["policy"].zero_grad()
        (sum(o["loss_objective"] for o in outs) / len(outs)).backward()
        parts.optimizers["policy"].step()
    parts.replay.extend([batch])  # only batches whose update went through are stored
    parts.last_gradient = outs[-1]["gradient"]
    return {
        **metrics,
        **{f"train/{k}": v for k, v in stats.items()},
        "train/entropy": float(outs[-1]["entropy"]),
        "train/ess": float(outs[-1]["ess"]),
    }


def online_step(parts: Parts, batch: TensorDictBase) -> dict:
    """Algorithm 1 over the steps of ``batch`` [B, T], then a step along its estimate."""
    gpomdp = parts.gpomdp
    if gpomdp is None:
        raise RuntimeError("online_step needs the parts of algorithm=online")
    for t in range(batch.shape[-1]):
        gpomdp.step(batch[:, t])
    stats = parts.optimizer.step(gpomdp.gradient())
    gpomdp.restart()
    return {
        **{f"train/{k}": v for k, v in stats.items()},
        "train/reward_mean": float(batch["next", "reward"].mean()),
    }


def train_iteration(parts: Parts, cfg: DictConfig, state: TrainState) -> dict:
    """One iteration: seed, collect, update, sync the collector, evaluate when due."""
    it, online = state.iteration, cfg.algorithm.name == "online"
    t0 = time.perf_counter()
    if not online or it == 0:
        s = iteration_seed(cfg.seed, it)
        parts.collector.set_seed(s)  # every worker's env, from (seed, iteration)
        torch.manual_seed(s)
    batch = next(parts.batches)
    batch = parts.last_batch = batch.reshape(-1, batch.shape[-1])  # [copies, T]
    t1 = time.perf_counter()
    metrics = online_step(parts, batch) if online else batch_step(parts, batch, it, cfg)
    parts.collector.update_policy_weights_()
    t2 = time.perf_counter()
    state.iteration, state.env_steps = it + 1, state.env_steps + batch.numel()
    metrics.update(
        {"iteration": state.iteration, "train/env_steps": state.env_steps,
         "time/collect_s": t1 - t0, "time/update_s": t2 - t1}
    )  # fmt: skip
    if state.iteration % cfg.eval.every == 0 or state.iteration == cfg.algorithm.iterations:
        evaluation = evaluate_iteration(parts, cfg, state)
        check_finite(evaluation, f"the evaluation after iteration {state.iteration}")
        metrics.update(evaluation)
        metrics["time/eval_s"] = time.perf_counter() - t2
    return metrics


def evaluate_iteration(parts: Parts, cfg: DictConfig, state: TrainState) -> dict:
    """``eval/*`` metrics (greedy unless ``eval.greedy=false``) and, with ``eval.stochastic``,
    ``eval_stochastic/*``; records the first near-optimal iteration (the task's notion)."""
    task, metrics = parts.evaluator.task, {}
    modes = [("eval", cfg.eval.greedy)] + (
        [("eval_stochastic", False)] if cfg.eval.stochastic else []
    )
    for prefix, greedy in modes:
        ev = parts.evaluator(parts.actor, greedy=greedy)
        metrics.update({f"{prefix}/{k}": v for k, v in ev.items()})
        value = ev.get(task.near_optimal_key) if task.near_optimal_key else None
        near = (
            value is not None
            and ev.get("goal_rate", 1.0) == 1.0
            and value <= task.near_optimal_limit
        )
        if near and state.near_optimal.get(prefix) is None:
            state.near_optimal[prefix] = state.iteration
    return metrics


def checkpoint(parts: Parts, cfg: DictConfig, state: TrainState, wall0: float, path: Path) -> Path:
    state.wall_time_s = wall0 + time.perf_counter() - parts.started
    return save_checkpoint(
        path, cfg=cfg, state=state, actor=parts.actor, critic=parts.critic,
        optimizers=optimizers(parts),
        generator=parts.generator, replay=chronological(parts.replay),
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
    changes = config_changes(ckpt["config"], cfg)
    if changes and not cfg.resume_allow_changes:
        raise ValueError(
            f"resume={cfg.resume}: the config differs from the checkpoint's in "
            f"{'; '.join(changes)}. Resume with the checkpoint's values, or pass "
            "resume_allow_changes=true to train on with the new ones"
        )
    kernels = [parts.actor, parts.critic]
    fresh = [None if m is None else _kernel_state(m) for m in kernels]
    try:
        parts.actor.load_state_dict(ckpt["policy"]["state_dict"])
        if parts.critic is not None and ckpt["critic"] is not None:
            parts.critic.load_state_dict(ckpt["critic"])
    except RuntimeError as err:
        raise ValueError(
            f"resume={cfg.resume}: the checkpoint's policy or critic does not fit this config "
            f"(another env or policy shape): {str(err).splitlines()[-1].strip()}"
        ) from None
    for module, state in zip(kernels, fresh, strict=True):
        if module is not None and state:  # the new config's kernel parameters
            module.load_state_dict(state, strict=False)
    for name, opt in optimizers(parts).items():
        if name == "snapshot" and name not in ckpt["optimizers"]:
            continue  # files written before step rejection existed
        lrs = [g["lr"] for g in getattr(opt, "param_groups", [])]
        opt.load_state_dict(ckpt["optimizers"][name])
        for group, lr in zip(getattr(opt, "param_groups", []), lrs, strict=True):
            group["lr"] = lr  # the configured learning rate, not the checkpoint's
    if ckpt["generator"] is not None:
        parts.generator.set_state(ckpt["generator"])
    for old in ckpt["replay"]:
        parts.replay.extend([old.to(cfg.device)])
    parts.collector.update_policy_weights_()  # workers holding their own copy (ray) get it too
    return ckpt["state"]


def check_finite(values: Any, where: str, key: str = "") -> None:
    """FloatingPointError naming the first non-finite number in ``values`` (nested dicts and
    lists; None is a missing value, not an error)."""
    if isinstance(values, dict):
        for k, v in values.items():
            check_finite(v, where, f"{key}.{k}" if key else str(k))
    elif isinstance(values, list | tuple):
        for i, v in enumerate(values):
            check_finite(v, where, f"{key}[{i}]")
    elif isinstance(values, int | float) and not math.isfinite(values):
        raise FloatingPointError(f"{where}: {key} = {values} is not finite")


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
        "wall_time_s": state.wall_time_s, "num_kernels": parts.optimizer.function.num_kernels,
        "threads": torch.get_num_threads(),
        "checkpoint": str(path), "interrupted": interrupted, "eval": final, **task.reference,
        **task.summary(final),
    }  # fmt: skip
    if task.near_optimal_key is not None:
        summary["eval_steps_to_goal"] = final.get("steps_to_goal")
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
                parts.actor, parts.last_batch, parts.last_gradient, run_dir,
                task.plot_dims, task.plot_names,
            )  # fmt: skip
    builders.close_logger(parts.logger, [path, run_dir / "summary.json", *pngs])
    return final[cfg.eval.objective]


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
    with owned_dir(cfg) as run_dir:
        return _train(cfg, run_dir, on_iteration)


def _train(
    cfg: DictConfig,
    run_dir: Path,
    on_iteration: Callable[[ProbabilisticActor, TrainState], None] | None,
) -> float:
    torch.manual_seed(cfg.seed)
    parts = builders.build(cfg, run_dir)
    state = restore(parts, cfg) if cfg.resume else TrainState()
    cut_logs(run_dir, state.iteration)
    OmegaConf.save(cfg, run_dir / "config.yaml")
    path, wall0, interrupted = run_dir / FILENAME, state.wall_time_s, False
    bar = tqdm(
        total=cfg.algorithm.iterations, initial=state.iteration,
        disable=not cfg.logger.progress, desc="train",
    )  # fmt: skip
    with graceful_stop() as stop:
        while state.iteration < cfg.algorithm.iterations and not interrupted:
            try:
                metrics = train_iteration(parts, cfg, state)
            except FloatingPointError as err:  # f is unchanged: keep the last good state
                saved = checkpoint(parts, cfg, state, wall0, path)
                raise FloatingPointError(f"{err}; the last good state is in {saved}") from err
            state.history.append(metrics)
            for k, v in metrics.items():
                if k != "iteration" and v is not None:
                    parts.logger.log_scalar(k, float(v), step=state.iteration)
            ret = metrics.get("train/return_mean", metrics.get("train/reward_mean"))
            bar.update(1)
            bar.set_postfix(ret=f"{ret:.3g}", kernels=parts.optimizer.function.num_kernels)
            if state.iteration % cfg.checkpoint_every == 0:
                checkpoint(parts, cfg, state, wall0, path)
            if on_iteration is not None:
                on_iteration(parts.actor, state)
            done = cfg.eval.stop_near_optimal and state.near_optimal.get("eval") is not None
            interrupted = stop["requested"] or done
        bar.close()
        parts.collector.shutdown()
        saved = checkpoint(parts, cfg, state, wall0, path)
        return finish(parts, cfg, state, saved, interrupted, stop)
