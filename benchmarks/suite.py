"""The benchmark suite: kernel_rl against the learners a user would otherwise pick.

Learners x tasks x seeds, each run trained once to its task's largest env-step budget and
evaluated along the way by one loop shared by every learner (``evaluate``): the unmodified
gymnasium env, deterministic actions, ``EPISODES`` episodes from reset seeds (``EVAL_SEEDS``)
disjoint from every training and tuning seed. A cell (task, learner, budget) is each seed's mean
evaluation return after the last update within the budget; over seeds it gets the mean and the
interquartile mean with 95% stratified bootstrap intervals (``stats.py``), and kernel_rl's rows
a verdict (ahead / tied / behind) against the best peer from the intervals.

Learners:
- ``kernel_rl``: the on-policy batch learner with its defaults, only the env chosen (``python
  train.py env=<group> algorithm=batch``: an env group that chooses another learner is told
  otherwise) and the iterations set by the budget;
- ``kernel_rl_tuned``: a per-task config where the repo has one (the paper's Mountain Car:
  ``experiment=mountain_car_paper``, whose settings were chosen on seeds 0-9;
  MountainCarContinuous-v0: the exploration bonus, chosen on seeds 0-4);
- ``kernel_rl_sac``: the off-policy learner (``algorithm=sac``; discrete actions through
  ``KernelSACLoss``'s discrete loss), and ``kernel_rl_td3`` for continuous actions (``algorithm=td3``; only
  where ``--learners`` names it: ``ON_REQUEST``), one env copy as SB3's SAC, to at most 50k env
  steps like SAC (a gradient step per env step), kernel_rl_sac with ``SAC_TUNED``'s settings
  where a task has them (chosen on training seeds), or ``--overrides`` alone on top for an
  ablation on training seeds (``--seeds 0,1,2 --out <its own>``);
- ``kernel_rl_dqn``: the kernel Q-learner for discrete actions (``algorithm=dqn``, one env copy)
  on rl-zoo3's DQN schedule for the task (``dqn_schedule``) with ``DQN_CHOICES`` on top (an
  ablation's ``--overrides`` replace the choices, not the schedule), to at most 50k env steps;
- ``ppo``, and ``sac`` for continuous actions (to at most 50k env steps: ``MAX_BUDGET``):
  Stable-Baselines3 with rl-zoo3's hyperparameters for the task, read from the installed rl-zoo3 (``zoo_hyperparams``; where it has no entry, a
  borrowed one, named in the report). Observation normalisation (``normalize``) is applied to
  the agent's evaluation with its training statistics. On the project's envs (the paper's
  Mountain Car) their ``n_envs`` copies are one batch (``batched_vec_env.BatchedVecEnv``), so
  ``start: mixed`` means what it means for the kernel learner: half the copies at the fixed
  start. (Runs measured before 2026-12-22 used batch-1 copies, which always explore.)

Each run is one process with one torch thread; ``--jobs`` runs at once (default: the cores).
Finished runs are kept in ``<out>/suite.json``, each with the commit of the code it ran, and
skipped when the suite is run again; a kernel_rl run stopped part way resumes from its last
checkpoint (every ``RESUME_EVERY`` env steps, in ``<out>/partial/``) if the code is unchanged.
``--rerun-stale`` also re-runs those measured at another commit. Suites sharing one store
merge their runs (``locked``).
Writes ``<out>/suite.md`` and ``<out>/suite_<task>.png`` (greedy return against env steps, mean
and 95% band over seeds, every learner on one axis).

    python -m benchmarks.suite                  # the full suite (hours; resumable)
    python -m benchmarks.suite --quick          # 2 tasks, 2 seeds, 20k steps (reports/suite_quick)
    python -m benchmarks.suite --report-only    # redraw suite.md and the PNGs from suite.json

Needs ``pip install -e ".[bench]"`` (SB3, rl-zoo3, rliable, MuJoCo).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import json
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import stats  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

#: evaluation episodes per point of a curve, and their reset seeds (disjoint from every
#: training seed: ``check_seeds``)
EPISODES = 20
#: a kernel_rl run's checkpoint period in env steps, and its curve so far in its scratch folder
#: (``<out>/partial/<run>/``, removed once the run is stored): a stopped run resumes from there
RESUME_EVERY = 5_000
PROGRESS = "suite_progress.json"
EVAL_SEEDS = tuple(range(2_000_000_000, 2_000_000_000 + EPISODES))
#: the suite's training seeds: held out from the seeds 0-9 that kernel_rl's settings were chosen on
SEEDS = (100, 101, 102, 103, 104)
BUDGETS = (20_000, 50_000, 150_000)
#: the seeds a cell needs to take part in a verdict, as kernel_rl's judged cell or as the best
#: peer (a cell of one or two seeds, e.g. runs still in progress, is shown and judges nothing)
MIN_SEEDS = 3
#: points of a peer's curve between 0 and its largest budget (kernel_rl: one per iteration)
CURVE_POINTS = 15
#: the largest budget of a learner whose per-step cost makes the tasks' largest impractical: SAC
#: takes a gradient step per env step (the report's run table gives its wall seconds)
MAX_BUDGET = {
    "sac": 50_000, "dqn": 50_000, "crossq": 20_000, "kernel_rl_sac": 50_000,
    "kernel_rl_td3": 50_000, "kernel_rl_dqn": 50_000,
}  # fmt: skip


@dataclass(frozen=True)
class Task:
    """A suite task: kernel_rl's env group and the gymnasium id every learner is judged on.

    Attributes:
        env_group: ``configs/env/<env_group>.yaml``.
        gym_id: the env SB3 trains on and every learner is evaluated on; ``train_kwargs`` /
            ``eval_kwargs`` its options (empty: the unmodified gymnasium env).
        continuous: a Box action space (SAC runs too).
        budgets: env-step budgets of the cells; runs train to the largest.
        zoo: the rl-zoo3 entry per algorithm where it is not ``gym_id`` (borrowed).
    """

    env_group: str
    gym_id: str
    continuous: bool
    budgets: tuple[int, ...] = BUDGETS
    train_kwargs: dict = field(default_factory=dict)
    eval_kwargs: dict = field(default_factory=dict)
    zoo: dict = field(default_factory=dict)


def kernel_budget(reproduce_json: Path = ROOT / "reports" / "reproduce.json") -> int:
    """The largest budget of the paper's Mountain Car, here and in ``ppo_sweep.py``: the env
    steps of the ablation's defaults row (``reproduce.json``) at its cap, its iterations of
    ``experiment=mountain_car_paper``'s batch; the kernel learner's slowest training seed needed
    all of them (seed 1, 8 of 8 iterations, 2026-12-16). Read from the row's cap, not from its
    seeds, so that the row measured on held-out seeds sets no budget."""
    from kernel_rl.run.cli import compose_config

    sections = json.loads(reproduce_json.read_text())["sections"]
    row = next(r for r in sections["ablation"]["data"] if r["name"].endswith("the defaults"))
    env = compose_config(["experiment=mountain_car_paper"]).env
    return int(row["cap"]) * int(env.batch_size) * int(env.max_steps)


def _paper_mountain_car() -> Task:
    """The paper's Mountain Car through its gymnasium view, trained on the env config's options
    (mixed starts) and evaluated on its evaluation options (the fixed start), unshaped; its
    largest budget is ``kernel_budget()``."""
    from omegaconf import OmegaConf

    from kernel_rl.envs import evaluation_options
    from kernel_rl.run.cli import compose_config

    env = compose_config(["env=mountain_car"]).env
    train = OmegaConf.to_container(env.options, resolve=True)
    evaluation = {**evaluation_options("mountain_car", train), **env.eval_options}
    return Task(
        "mountain_car", "kernel_rl/MountainCar-v0", False, (*BUDGETS, kernel_budget()),
        train_kwargs=train, eval_kwargs=evaluation,
        zoo={"ppo": "MountainCar-v0", "dqn": "MountainCar-v0"},
    )  # fmt: skip


@functools.cache
def tasks() -> dict[str, Task]:
    """The suite's tasks by name (built once per process: the paper's task composes a config)."""
    bullet = "InvertedDoublePendulumBulletEnv-v0"  # rl-zoo3 has no SAC entry for the MuJoCo pair
    # nor a CrossQ one: its nearest, Pendulum-v1's (a dense-reward balance, its default networks)
    return {
        "CartPole-v1": Task("cartpole", "CartPole-v1", False),
        "Acrobot-v1": Task("acrobot", "Acrobot-v1", False),
        "Pendulum-v1": Task("pendulum", "Pendulum-v1", True),
        "MountainCarContinuous-v0": Task(
            "mountain_car_continuous", "MountainCarContinuous-v0", True
        ),
        "InvertedPendulum-v5": Task(
            "inverted_pendulum", "InvertedPendulum-v5", True,
            zoo={"ppo": "InvertedPendulum-v2", "sac": bullet, "crossq": "Pendulum-v1"},
        ),
        "InvertedDoublePendulum-v5": Task(
            "inverted_double_pendulum", "InvertedDoublePendulum-v5", True,
            zoo={"ppo": "InvertedDoublePendulum-v2", "sac": bullet, "crossq": "Pendulum-v1"},
        ),
        "paper Mountain Car": _paper_mountain_car(),
    }  # fmt: skip


#: kernel_rl configs per task beyond the defaults, each tuned on training seeds 0-9 only
#: (MountainCarContinuous-v0's exploration bonus on seeds 0-4: reports/levers/bonus_4_copies.md)
TUNED = {
    "paper Mountain Car": ["experiment=mountain_car_paper"],
    "MountainCarContinuous-v0": ["exploration=density", "exploration.scale=1.0"],
}
#: kernel_rl_sac's settings per task beyond OFF_POLICY's in the suite's rows (not in an
#: ablation, whose ``--overrides`` stand alone), each chosen on training seeds 0-2: the density
#: bonus on MountainCarContinuous-v0 (92.8 / 94.4 / 93.3 at 20k, against function-space noise's
#: 94.1 / 39.0 / 91.3 and white noise's -0.0 / -0.1 / -0.1: reports/sac_ablation/density_1,
#: function_noise and adam)
SAC_TUNED = {"MountainCarContinuous-v0": ["exploration=density", "exploration.scale=1.0"]}
#: kernel_rl's off-policy learners, one env copy as SB3's SAC has
OFF_POLICY = {
    "kernel_rl_sac": ["algorithm=sac", "env.batch_size=1"],
    "kernel_rl_td3": ["algorithm=td3", "env.batch_size=1"],
    "kernel_rl_dqn": ["algorithm=dqn", "env.batch_size=1"],
}
#: kernel_rl_dqn's settings beyond rl-zoo3's DQN schedule for the task (``dqn_schedule``),
#: chosen on Acrobot-v1's training seeds at 50k (reports/dqn_ablation, docs/measurements.md): f
#: plus a linear part, both at rl-zoo3's Acrobot-v1 learning rate, and ARD lengthscales from the
#: replay's spread at the first landmark draw (``kernel.lengthscale=auto``: the box-normalised
#: velocities are narrow, which ``fill`` barely resolves; seeds 0 / 1 at 20k -109.5 / -96.0
#: against -500.0 / -86.3 with ``fill``, both at about -100 from 10k on where ``fill`` swings
#: between -85 and -500)
DQN_CHOICES = [
    "policy=kernel_linear", "algorithm.actor_lr=6.3e-4", "policy.parametric_lr=6.3e-4",
    "kernel.lengthscale=auto",
]  # fmt: skip
LEARNERS = (
    "kernel_rl", "kernel_rl_tuned", "kernel_rl_sac", "kernel_rl_td3", "kernel_rl_dqn", "ppo",
    "sac", "dqn", "crossq",
)  # fmt: skip
OURS = ("kernel_rl", "kernel_rl_tuned", "kernel_rl_sac", "kernel_rl_td3", "kernel_rl_dqn")
#: learners that run only where ``--learners`` names them, not in the suite's rows:
#: kernel_rl_td3 lost to kernel_rl_sac on training seeds (reports/sac_ablation/td3)
ON_REQUEST = ("kernel_rl_td3",)
#: the peers: Stable-Baselines3's PPO, SAC and DQN, sb3-contrib's CrossQ (SAC without target
#: networks, batch renormalisation in its critics; to 20k env steps, its cost per step)
PEERS = ("ppo", "sac", "dqn", "crossq")


def learners_for(name: str, task: Task) -> list[str]:
    """The learners that run on a task."""
    out = ["kernel_rl"] + (["kernel_rl_tuned"] if name in TUNED else []) + ["kernel_rl_sac"]
    if task.continuous:
        return [*out, "kernel_rl_td3", "ppo", "sac", "crossq"]
    return [*out, "kernel_rl_dqn", "ppo", "dqn"]


def dqn_schedule(task: Task) -> list[str]:
    """rl-zoo3's DQN schedule for the task (its entry, or the borrowed one) as ``algorithm=dqn``
    overrides: the buffer, the batch, the start, the discount, the exploration, ``train_freq``
    and ``gradient_steps`` (as ``utd``); SB3's target interval counts env steps, but its
    target copies happen during collection, while the network stands still, so it is
    max(gradient_steps, interval x utd) gradient steps here. The learning rates are not
    mapped: an MLP's is not a kernel expansion's."""
    hp = zoo_hyperparams("dqn", task.zoo.get("dqn", task.gym_id))
    freq = int(hp.get("train_freq", 4))
    steps = int(hp.get("gradient_steps", 1))
    steps = freq if steps < 0 else steps
    interval = max(steps, round(int(hp.get("target_update_interval", 10_000)) * steps / freq))
    return [
        f"algorithm.batch_size={hp.get('batch_size', 32)}",
        f"algorithm.buffer_size={int(hp.get('buffer_size', 1_000_000))}",
        f"algorithm.learning_starts={int(hp.get('learning_starts', 100))}",
        f"algorithm.gamma={hp.get('gamma', 0.99)}",
        f"algorithm.train_freq={freq}",
        f"algorithm.utd={steps / freq}",
        f"algorithm.target_update_interval={interval}",
        f"algorithm.exploration_fraction={hp.get('exploration_fraction', 0.1)}",
        f"algorithm.exploration_final_eps={hp.get('exploration_final_eps', 0.05)}",
    ]


def kernel_overrides(learner: str, task: str, extra: Sequence[str] = ()) -> list[str]:
    """The overrides of one of kernel_rl's learners on a task (``extra``: an ablation's, for
    the off-policy learners)."""
    if learner == "kernel_rl_tuned":
        return list(TUNED[task])
    if learner not in OFF_POLICY:
        return ["algorithm=batch"]
    if learner == "kernel_rl_dqn":  # the schedule always; the choices unless an ablation's
        schedule = dqn_schedule(tasks()[task])
        return [*OFF_POLICY[learner], *schedule, *(extra or DQN_CHOICES)]
    tuned = SAC_TUNED.get(task, []) if learner == "kernel_rl_sac" and not extra else []
    return [*OFF_POLICY[learner], *tuned, *extra]


# ---------------------------------------------------------------- the one evaluation loop
Act = Callable[[np.ndarray], np.ndarray]


def evaluate(
    act: Act, env_id: str, kwargs: dict | None = None, seeds=EVAL_SEEDS, gamma: float = 1.0
) -> list[float]:
    """The return (discounted by ``gamma``; 1: the plain sum) of one episode per reset seed, all
    episodes stepped together: ``act(observations [n, d]) -> actions [n, ...]`` is called on the
    episodes still running."""
    import gymnasium as gym

    import kernel_rl.envs  # noqa: F401  (registers the project's gymnasium ids)

    episodes = [gym.make(env_id, **(kwargs or {})) for _ in seeds]
    obs = [env.reset(seed=int(s))[0] for env, s in zip(episodes, seeds, strict=True)]
    returns = np.zeros(len(episodes))
    alive, discount = list(range(len(episodes))), 1.0
    while alive:
        actions = act(np.stack([obs[i] for i in alive]))
        still = []
        for i, a in zip(alive, actions, strict=True):
            obs[i], reward, terminated, truncated, _ = episodes[i].step(a)
            returns[i] += discount * float(reward)
            if not (terminated or truncated):
                still.append(i)
        alive, discount = still, discount * gamma
    for env in episodes:
        env.close()
    return returns.tolist()


def check_seeds(train_seeds: set[int]) -> None:
    """ValueError if an evaluation reset seed is also a training seed."""
    shared = train_seeds & set(EVAL_SEEDS)
    if shared:
        raise ValueError(f"evaluation seeds {sorted(shared)} are also training seeds")


# ---------------------------------------------------------------- learners
def train_kernel_rl(
    task: Task, seed: int, budget: int, overrides: list[str], scratch: Path | None = None,
    commit: str = "unknown",
) -> dict:  # fmt: skip
    """kernel_rl for the largest whole number of iterations within ``budget``; evaluated before
    training and after the first iteration at or past every ``env.batch_size x env.max_steps``
    env steps (every iteration, unless an off-policy learner's ``train_freq`` makes them
    shorter) and after the last.

    With ``scratch``, a folder of this run's own, the run is resumable: its run directory
    (checkpointed about every ``RESUME_EVERY`` env steps) and its curve so far
    (``PROGRESS``) live there, and a run stopped part way resumes from its last checkpoint,
    bit-identical, if the code is still at ``commit`` (else it starts afresh, said so). Its train
    wall is then its segments' walls up to the checkpoint each resumed from."""
    from kernel_rl import predict
    from kernel_rl.run import builders
    from kernel_rl.run.checkpoint import FILENAME
    from kernel_rl.run.cli import compose_config
    from kernel_rl.run.learners import LEARNERS
    from kernel_rl.run.loop import iteration_seed, run
    from kernel_rl.run.validation import validate

    base = [f"env={task.env_group}", *overrides]
    probe = compose_config(base)
    per_iteration = LEARNERS.get(probe.algorithm.name).frames_per_batch(probe)
    spacing = probe.env.batch_size * probe.env.max_steps  # of the curve's evaluations
    iterations = budget // per_iteration
    if iterations < 1:
        raise ValueError(f"{task.env_group}: one iteration ({per_iteration} steps) > {budget}")
    check_seeds({iteration_seed(seed, i) + k for i in range(iterations)
                 for k in range(probe.env.batch_size)})  # fmt: skip
    with contextlib.ExitStack() as stack:
        if scratch is None:
            scratch = Path(stack.enter_context(tempfile.TemporaryDirectory()))
        run_dir = scratch / "run"
        mark = {"commit": commit, "base": base, "seed": seed, "iterations": iterations}
        curve = Curve.resume(scratch / PROGRESS, mark) if (run_dir / FILENAME).exists() else None
        if curve is None:
            if (scratch / PROGRESS).exists():
                print(f"{scratch}: a run of another commit or config, or never checkpointed: "
                      "starting afresh", flush=True)  # fmt: skip
            shutil.rmtree(scratch, ignore_errors=True)
            scratch.mkdir(parents=True)
            curve = Curve(scratch / PROGRESS, mark)
        resumed = bool(curve.points)

        def record(actor, env_steps: int) -> None:
            t = time.perf_counter()
            returns = evaluate(lambda o: predict(actor, o), task.gym_id, task.eval_kwargs)
            curve.add(env_steps, returns, time.perf_counter() - t)

        def on_iteration(actor, state) -> None:
            nonlocal resumed
            if resumed:  # the first iteration after the checkpoint: drop what came after it
                resumed = False
                curve.cut(state.env_steps - per_iteration)
            if state.env_steps % spacing < per_iteration or state.iteration == iterations:
                record(actor, state.env_steps)

        cfg = validate(compose_config([
            *base, f"seed={seed}", f"algorithm.iterations={iterations}", f"run_dir={run_dir}",
            "threads=1", "plots=false", "logger.progress=false", f"eval.every={iterations}",
            "eval.stop_near_optimal=false",
            f"checkpoint_every={max(1, RESUME_EVERY // per_iteration)}",
            *([f"resume={run_dir}"] if curve.points else []),
        ]))  # fmt: skip
        if not curve.points:  # f = 0: the start
            actor = builders.make_actor(cfg, builders.make_env(cfg))
            curve.start()
            record(actor, 0)
        curve.start()
        run(cfg, on_iteration=on_iteration)
    return {"curve": curve.points, "train_wall_s": curve.walls[-1], "config": " ".join(base),
            "iterations": iterations}  # fmt: skip


@dataclass
class Curve:
    """A suite run's evaluations so far, ``points`` ([env steps, returns]), with its train wall
    at each (``walls``: evaluation excluded), written whole to ``path`` at every point, so that
    a stopped run resumes them (``mark``: what the run was; ``resume`` refuses another's)."""

    path: Path
    mark: dict
    points: list = field(default_factory=list)
    walls: list = field(default_factory=list)
    prior: float = 0.0  # the train wall before this process's segment
    t0: float = 0.0  # this segment's start
    eval_s: float = 0.0  # its evaluations' seconds

    @classmethod
    def resume(cls, path: Path, mark: dict) -> Curve | None:
        """The curve saved at ``path`` by a run of the same ``mark``, else None."""
        saved = json.loads(path.read_text()) if path.exists() else None
        if saved is None or saved["mark"] != mark or not saved["points"]:
            return None
        return cls(path, mark, saved["points"], saved["walls"], prior=saved["walls"][-1])

    def start(self) -> None:
        """This segment's clock starts now."""
        self.t0, self.eval_s = time.perf_counter(), 0.0

    def add(self, env_steps: int, returns: list[float], eval_seconds: float) -> None:
        self.eval_s += eval_seconds
        self.points.append([env_steps, returns])
        self.walls.append(self.prior + time.perf_counter() - self.t0 - self.eval_s)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"mark": self.mark, "points": self.points, "walls": self.walls}))
        os.replace(tmp, self.path)

    def cut(self, env_steps: int) -> None:
        """Drop the points past ``env_steps`` (a resumed run's checkpoint), whose iterations
        the run does again; the wall before this segment is the last kept point's."""
        keep = sum(steps <= env_steps for steps, _ in self.points)
        del self.points[keep:], self.walls[keep:]
        self.prior = self.walls[-1] if self.walls else 0.0


def zoo_hyperparams(algo: str, env_id: str, table: dict | None = None) -> dict:
    """rl-zoo3's hyperparameters of ``algo`` for ``env_id`` (from the installed rl-zoo3's
    ``hyperparams/<algo>.yml`` unless ``table`` is given), as SB3 constructor arguments plus
    ``n_envs``, ``normalize`` (a dict of ``VecNormalize`` arguments, or None) and ``policy``.
    ``lin_<x>`` values become linear schedules; ``policy_kwargs`` strings are evaluated with
    ``nn`` = ``torch.nn``. Keys this reader does not implement (wrappers, frame stacks,
    callbacks) raise ``ValueError``, never a silently different agent."""
    if table is None:
        import rl_zoo3
        import yaml

        path = Path(rl_zoo3.__file__).parent / "hyperparams" / f"{algo}.yml"
        table = yaml.safe_load(path.read_text())
    if env_id not in table:
        raise ValueError(f"rl-zoo3 has no {algo} entry {env_id!r}")
    hp = dict(table[env_id])
    unsupported = {"env_wrapper", "frame_stack", "callback", "vec_env_wrapper", "env_kwargs"}
    if unsupported & hp.keys():
        raise ValueError(
            f"{algo}/{env_id}: unsupported rl-zoo3 keys {sorted(unsupported & hp.keys())}"
        )
    hp.pop("n_timesteps", None)
    out: dict[str, Any] = {"n_envs": int(hp.pop("n_envs", 1)), "policy": hp.pop("policy")}
    normalize = hp.pop("normalize", False)
    if isinstance(normalize, str):
        normalize = eval(
            normalize, {"__builtins__": {}}, {"dict": dict, "True": True, "False": False}
        )  # noqa: S307
    out["normalize"] = (
        None if normalize is False
        else {"norm_obs": True, "norm_reward": True, **({} if normalize is True else normalize)}
    )  # fmt: skip
    if out["normalize"] is not None and "gamma" in hp:
        out["normalize"]["gamma"] = hp["gamma"]  # as rl-zoo3 does
    if isinstance(hp.get("policy_kwargs"), str):
        from torch import nn

        hp["policy_kwargs"] = eval(
            hp["policy_kwargs"], {"__builtins__": {}}, {"dict": dict, "nn": nn}
        )  # noqa: S307
    for key, value in hp.items():
        if isinstance(value, str) and value.startswith("lin_"):
            start = float(value[4:])
            hp[key] = lambda progress, start=start: progress * start  # progress: 1 -> 0
    return {**out, **hp}


def train_sb3(
    algo: str,
    task: Task,
    seed: int,
    budget: int,
    env_id: str,
    overrides: dict | None = None,
    eval_gamma: float = 1.0,
) -> dict:
    """SB3 ``algo`` with rl-zoo3's hyperparameters of ``env_id`` (with ``overrides`` on top) for
    ``budget`` env steps, evaluated at ``CURVE_POINTS`` evenly spaced env-step counts and at each
    of the task's budgets (with its training observation statistics when it normalises; returns
    discounted by ``eval_gamma``)."""
    import gymnasium as gym
    import sb3_contrib
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from benchmarks.batched_vec_env import BatchedVecEnv
    from kernel_rl.envs import GYM_IDS  # (and registers the project's gymnasium ids)

    hp = {**zoo_hyperparams(algo, env_id), **(overrides or {})}
    if hp["normalize"] is not None and "gamma" in (overrides or {}):
        hp["normalize"] = {**hp["normalize"], "gamma": hp["gamma"]}  # as rl-zoo3 does
    n_envs, normalize, policy = hp.pop("n_envs"), hp.pop("normalize"), hp.pop("policy")
    check_seeds(set(range(seed, seed + n_envs)))
    batched = task.gym_id in GYM_IDS  # a project env: the copies as one batch
    if batched:
        venv = VecMonitor(BatchedVecEnv(GYM_IDS[task.gym_id], n_envs, seed, **task.train_kwargs))
    else:
        venv = make_vec_env(
            lambda: gym.make(task.gym_id, **task.train_kwargs), n_envs=n_envs, seed=seed
        )
    if normalize is not None:
        venv = VecNormalize(venv, **normalize)
    algorithm = {"crossq": sb3_contrib.CrossQ}.get(algo) or getattr(sb3, algo.upper())
    model = algorithm(policy, venv, seed=seed, device="cpu", verbose=0, **hp)
    points = sorted({*np.linspace(0, budget, CURVE_POINTS + 1).astype(int).tolist(),
                     *(b for b in task.budgets if b <= budget)})  # fmt: skip
    curve, eval_s = [], 0.0

    def act(obs: np.ndarray) -> np.ndarray:
        obs = venv.normalize_obs(obs) if normalize is not None else obs
        return model.predict(obs, deterministic=True)[0]

    def record(env_steps: int) -> None:
        nonlocal eval_s
        t0 = time.perf_counter()
        curve.append([env_steps, evaluate(act, task.gym_id, task.eval_kwargs, gamma=eval_gamma)])
        eval_s += time.perf_counter() - t0

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            while points and self.num_timesteps >= points[0]:
                points.pop(0)
                record(self.num_timesteps)
            return True

    record(points.pop(0))  # 0: the untrained agent
    eval_s, t0 = 0.0, time.perf_counter()
    model.learn(total_timesteps=budget, callback=Evaluate())
    wall = time.perf_counter() - t0 - eval_s
    borrowed = "" if env_id == task.gym_id else " (borrowed)"
    config = f"rl-zoo3 {algo}/{env_id}{borrowed}" + (f", {BATCHED}" if batched else "")
    return {"curve": curve, "train_wall_s": wall, "config": config}


#: how a peer's run on a project env says it trained on one batch of copies
BATCHED = "its copies as one batch"


def run_config(record: dict) -> str:
    """A run's config as the report shows it: a peer's run on a project env from before
    ``BATCHED`` (batch-1 copies) is marked, since batch options such as ``start: mixed`` then
    meant something else (half of a batch of 1 is 0: every copy explored)."""
    from kernel_rl.envs import GYM_IDS

    task = tasks().get(record["task"])
    old = (record["learner"] in PEERS and task is not None and task.gym_id in GYM_IDS
           and BATCHED not in record["config"])  # fmt: skip
    return record["config"] + (" (batch-1 copies: `start: mixed` always explored)" if old else "")


def exit_with_parent(parent: int, every: float = 2.0) -> threading.Thread:
    """Start a daemon thread that ends this process once its parent ``parent`` is gone (this
    process re-parented): a stopped suite's workers would otherwise run on, orphaned, into the
    scratch folders that the suite, started again, resumes from."""

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(every)
        os._exit(3)

    thread = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    thread.start()
    return thread


def run_job(
    job: dict, scratch: Path | None = None, commit: str = "unknown", parent: int | None = None
) -> dict:
    """One run (a process of its own, one torch thread): ``job`` names task, learner, seed and
    budget; returns the run's record (curve, wall seconds, config). A kernel_rl run resumes
    from ``scratch`` (``train_kernel_rl``) if a run of the same job at ``commit`` stopped
    there. With ``parent`` (the suite's pid) the process ends when the suite does."""
    import logging

    import torch

    if parent is not None:
        exit_with_parent(parent)
    torch.set_num_threads(1)
    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines drown the log
    task = tasks()[job["task"]]
    learner, seed, budget = job["learner"], job["seed"], job["budget"]
    if learner in OURS:
        overrides = kernel_overrides(learner, job["task"], job.get("overrides", ()))
        out = train_kernel_rl(task, seed, budget, overrides, scratch, commit)
    else:
        out = train_sb3(learner, task, seed, budget, task.zoo.get(learner, task.gym_id))
    return {**job, **out, "env_steps": out["curve"][-1][0], "date": time.strftime("%Y-%m-%d")}


def key(job: dict) -> str:
    return f"{job['task']}|{job['learner']}|{job['seed']}"


def partial(out: Path, job: dict) -> Path:
    """The scratch folder of ``job``'s run under ``out`` while it is unfinished."""
    return out / "partial" / "".join(c if c.isalnum() else "_" for c in key(job))


# ---------------------------------------------------------------- statistics and report
def score_at(record: dict, budget: int) -> float | None:
    """A run's mean evaluation return after its last update within ``budget`` env steps (None
    if the run did not reach the budget's last update, e.g. a shorter run)."""
    if record["budget"] < budget:
        return None
    within = [returns for steps, returns in record["curve"] if steps <= budget]
    return float(np.mean(within[-1]))


def cells(records: dict[str, dict], names: list[str]) -> dict:
    """{task: {budget: {learner: {"scores", "mean", "iqm", "n"}}}} with 95% intervals."""
    table: dict = {}
    for name in names:
        longest = max(r["budget"] for r in records.values() if r["task"] == name)
        for budget in [b for b in tasks()[name].budgets if b <= longest]:
            row = table.setdefault(name, {}).setdefault(budget, {})
            for learner in LEARNERS:
                scores = [s for r in records.values() if r["task"] == name
                          and r["learner"] == learner
                          for s in [score_at(r, budget)] if s is not None]  # fmt: skip
                if scores:
                    row[learner] = {
                        "scores": scores, "n": len(scores),
                        "mean": stats.interval(scores, stats.mean),
                        "iqm": stats.interval(scores, stats.iqm),
                    }  # fmt: skip
            peers = [row[p] for p in PEERS if p in row and row[p]["n"] >= MIN_SEEDS]
            if peers:
                best = max(peers, key=lambda c: c["iqm"].estimate)
                for learner in OURS:
                    if learner in row and row[learner]["n"] >= MIN_SEEDS:
                        row[learner]["verdict"] = stats.verdict(row[learner]["iqm"], best["iqm"])
    return table


def _fmt(cell: dict | None) -> str:
    if cell is None:
        return "—"
    i, m = cell["iqm"], cell["mean"]
    verdict = f" **{cell['verdict']}**" if "verdict" in cell else ""
    return f"{i.estimate:.1f} [{i.low:.1f}, {i.high:.1f}] (mean {m.estimate:.1f}, n={cell['n']}){verdict}"


def report(records: dict[str, dict], meta: dict, out: Path) -> None:
    """``suite.md`` (the table, per budget, and per-run costs) and one PNG per task."""
    names = [n for n in tasks() if any(r["task"] == n for r in records.values())]
    table = cells(records, names)
    present = [l for l in LEARNERS if any(r["learner"] == l for r in records.values())]
    lines = [
        "# Benchmark suite: kernel_rl against Stable-Baselines3 (rl-zoo3 hyperparameters)", "",
        f"Runs measured on {', '.join(sorted({r['date'] for r in records.values()}))}, one "
        "torch thread each, by:", "",
        *(f"- {i['date']}, `{i['command']}` on {i['host']}: {i['runs']} runs in "
          + ("a wall time not recorded" if i["wall_s"] is None else f"{i['wall_s'] / 60:.1f} min")
          + f", {i['jobs']} at once" for i in meta["invocations"]),
        *([] if meta["invocations"] else ["- (invocations not recorded)"]), "",
        f"{len(records)} runs in all; the table below has every cell they fill.", "",
        f"Each cell: the interquartile mean over seeds of the greedy return (the mean of "
        f"{EPISODES} deterministic episodes on the unmodified gymnasium env from reset seeds "
        f"{EVAL_SEEDS[0]}-{EVAL_SEEDS[-1]}) after the last update within the budget, its 95% "
        "stratified bootstrap interval, the mean and the number of seeds. kernel_rl's verdict "
        "compares its interval with the best peer's (the highest IQM of the peers measured on "
        f"at least {MIN_SEEDS} seeds; a kernel_rl cell of fewer seeds has none): ahead or "
        "behind when the intervals do not overlap, tied when they do. Each run trains once to "
        "its task's largest budget (schedules such as PPO's linear ones span that budget), SAC "
        f"and DQN to at most {MAX_BUDGET['sac']:,} env steps, CrossQ to "
        f"{MAX_BUDGET['crossq']:,} (their cost per env step); a "
        f"smaller budget reads its curve. Training seeds {', '.join(map(str, meta['seeds']))}; "
        "kernel_rl's settings were chosen on seeds 0-9.", "",
    ]  # fmt: skip
    for budget in sorted({b for n in names for b in tasks()[n].budgets}):
        rows = [n for n in names if budget in table.get(n, {})]
        if not rows:
            continue
        lines += [f"## {budget:,} env steps", "", "| task | " + " | ".join(present) + " |",
                  "|---" * (len(present) + 1) + "|"]  # fmt: skip
        for n in rows:
            lines.append(
                f"| {n} | " + " | ".join(_fmt(table[n][budget].get(l)) for l in present) + " |"
            )
        lines.append("")
    lines += ["## Runs", "",
              "Wall seconds of training alone (evaluation excluded), one torch thread; per 1k env "
              "steps they compare learners run in the same invocation (the invocations above).", "",
              "| task | learner | config | seeds | env steps | train wall s (median) | "
              "s per 1k env steps (median) | code |",
              "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for n in names:
        for learner in present:
            rs = [r for r in records.values() if r["task"] == n and r["learner"] == learner]
            if rs:
                lines.append(
                    f"| {n} | {learner} | "
                    f"{'; '.join(sorted({run_config(r) for r in rs})) or 'defaults'} | "
                    f"{','.join(str(r['seed']) for r in sorted(rs, key=lambda r: r['seed']))} | "
                    f"{max(r['env_steps'] for r in rs):,} | "
                    f"{float(np.median([r['train_wall_s'] for r in rs])):.0f} | "
                    f"{float(np.median([1e3 * r['train_wall_s'] / r['env_steps'] for r in rs])):.2f} | "
                    + ", ".join(sorted({r.get("commit", "not recorded") for r in rs}))
                    + " |"
                )
    lines += ["", "Curves: " + ", ".join(f"[{n}]({png_name(n)})" for n in names), ""]
    lines += lever_tables(out / "levers")
    lines += actor_parts_table(out / ABLATION)
    lines += ablation_tables(out / ABLATION)
    (out / "suite.md").write_text("\n".join(lines))
    for n in names:
        plot_task(n, [r for r in records.values() if r["task"] == n], out / png_name(n))


def lever_tables(levers: Path) -> list[str]:
    """The ablation: each lever's table as ``benchmarks/levers.py`` wrote it (``<lever>.md``,
    on and off on training seeds, with its command), under one heading."""
    files = sorted(levers.glob("*.md"))
    if not files:
        return []
    lines = [
        "## Levers: the ablation on training seeds", "",
        "Each lever on and off with every other setting at its default, on training seeds 0-2 "
        "(disjoint from this suite's seeds), by `benchmarks/levers.py`; a lever becomes a default "
        "only where it helps there. Its file: `reports/levers/<lever>.md`.", "",
    ]  # fmt: skip
    for f in files:
        head, *body = f.read_text().strip().splitlines()
        lines += [f"### {head.lstrip('#').strip()}", *body, ""]
    return lines


#: the off-policy learners' ablation: one store per variant, ``<out>/ABLATION/<variant>/``
ABLATION = "sac_ablation"


#: the kernel actor's parts, side by side: the ablation variants whose stores give each column,
#: a later one replacing an earlier one's task (``adam``: f alone, the defaults before
#: ``policy=kernel_linear``; ``linear_only``: the linear part alone, ``policy=kernel_linear
#: algorithm.actor_update=none``; ``linear``: both, ``policy.parametric_hidden=[]``, and
#: ``linear_parametric_lr`` the same with the part at ``policy.parametric_lr``)
ACTOR_PARTS = {
    "kernel only": ("adam",),
    "linear only": ("linear_only",),
    "mixed": ("linear", "linear_parametric_lr"),
}


def actor_parts_table(folder: Path, budget: int = 20_000) -> list[str]:
    """kernel_rl_sac's actor on training seeds at ``budget`` env steps, per task: f alone, the
    linear part alone and both (``ACTOR_PARTS``' stores under ``folder``); empty if none is
    there."""
    cell: dict[tuple[str, str], tuple[str, dict | None]] = {}  # (column, task) -> (variant, cell)
    for col, variants in ACTOR_PARTS.items():
        for variant in variants:
            runs = load_store(folder / variant / "suite.json")["runs"]
            names = [n for n in tasks() if any(r["task"] == n for r in runs.values())]
            for n, row in cells(runs, names).items():
                cell[col, n] = (variant, row.get(budget, {}).get("kernel_rl_sac"))
    if not cell:
        return []
    lines = [
        "## The kernel actor's parts on training seeds", "",
        f"`kernel_rl_sac` at {budget:,} env steps on training seeds: f alone, the linear part "
        "alone (f held at zero) and both, each cell from the store of an ablation variant under "
        f"`{ABLATION}/` (named in the cell); where the linear part alone ties the mixed actor, "
        "the RKHS part is not what learns.", "",
        "| task | " + " | ".join(ACTOR_PARTS) + " |", "|---" * (len(ACTOR_PARTS) + 1) + "|",
    ]  # fmt: skip
    for n in [n for n in tasks() if any(task == n for _, task in cell)]:
        row = [cell.get((col, n)) for col in ACTOR_PARTS]
        lines.append(f"| {n} | " + " | ".join(
            "—" if c is None else f"{_fmt(c[1])} `{c[0]}`" for c in row) + " |")  # fmt: skip
    return [*lines, ""]


def ablation_tables(folder: Path) -> list[str]:
    """The off-policy learners' ablation on training seeds: each variant's store
    (``--out reports/sac_ablation/<variant>``, its learner and ``--overrides``), one row per
    variant, task and budget, the cells as the suite's own."""
    stores = sorted(folder.glob("*/suite.json"))
    if not stores:
        return []
    lines = [
        "## The off-policy learners' ablation on training seeds", "",
        "Each variant trains on training seeds (disjoint from this suite's) with one change from "
        "the defaults, by `python -m benchmarks.suite --learners <learner> --tasks <task> --seeds "
        f"0,1,2 --budget 20000 --jobs 1 --overrides '<overrides>' --out reports/{ABLATION}/"
        "<variant>`; a choice becomes a default only where it helps there.", "",
        "| variant | learner | overrides | task | env steps | IQM [95%] (mean, n) | seeds | "
        "s per 1k env steps (median) | code |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for store in stores:
        runs = load_store(store)["runs"]
        names = [n for n in tasks() if any(r["task"] == n for r in runs.values())]
        table = cells(runs, names)
        for n in names:
            for budget, row in sorted(table[n].items()):
                for learner, cell in row.items():
                    rs = [r for r in runs.values() if r["task"] == n and r["learner"] == learner]
                    overrides = "; ".join(sorted({" ".join(r.get("overrides", [])) for r in rs}))
                    lines.append(
                        f"| {store.parent.name} | {learner} | {overrides or 'defaults'} | {n} | "
                        f"{budget:,} | {_fmt(cell)} | "
                        f"{','.join(str(r['seed']) for r in sorted(rs, key=lambda r: r['seed']))}"
                        f" | {float(np.median([1e3 * r['train_wall_s'] / r['env_steps'] for r in rs])):.2f}"
                        " | " + ", ".join(sorted({r.get("commit", "?") for r in rs})) + " |"
                    )
    return [*lines, ""]


def png_name(task: str) -> str:
    return "suite_" + "".join(c if c.isalnum() or c in "-_" else "_" for c in task) + ".png"


def plot_task(name: str, records: list[dict], path: Path) -> None:
    """Greedy return against env steps: the seed mean of each learner and its 95% bootstrap band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for learner in LEARNERS:
        rs = [r for r in records if r["learner"] == learner]
        if not rs:
            continue
        n = min(len(r["curve"]) for r in rs)
        steps = [rs[0]["curve"][i][0] for i in range(n)]
        per_seed = np.array([[np.mean(r["curve"][i][1]) for i in range(n)] for r in rs])
        bands = [stats.interval(per_seed[:, i], stats.mean, reps=500) for i in range(n)]
        ax.plot(
            steps, [b.estimate for b in bands], marker=".", label=f"{learner} ({len(rs)} seeds)"
        )
        ax.fill_between(steps, [b.low for b in bands], [b.high for b in bands], alpha=0.2)
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"greedy return (mean of {EPISODES} episodes)")
    ax.set_title(f"{name}: seed mean and 95% bootstrap band")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ---------------------------------------------------------------- main
def code_commit(root: Path = ROOT) -> str:
    """The commit the code under ``root`` is at (``+dirty`` with uncommitted changes to tracked
    files outside ``reports/``, where the measurements themselves are written; ``unknown``
    outside git): what a run was measured with."""
    import subprocess

    def git(*cmd: str) -> str:
        done = subprocess.run(["git", "-C", str(root), *cmd], capture_output=True, text=True)
        return done.stdout.strip() if done.returncode == 0 else ""

    head = git("rev-parse", "--short=12", "HEAD")
    if not head:
        return "unknown"
    changed = git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!reports")
    return head + ("+dirty" if changed else "")


def provenance() -> dict[str, str]:
    """What a benchmark's figures were measured with: the code's commit (``code_commit``) and the
    command line that printed them."""
    module = "benchmarks." + Path(sys.argv[0]).stem
    return {"commit": code_commit(), "command": " ".join(["python -m", module, *sys.argv[1:]])}


@contextmanager
def locked(path: Path) -> Iterator[dict]:
    """The store at ``path`` (``{"runs": {}}`` if absent), read under an exclusive lock and
    written back atomically when the block ends: two suites sharing a store (e.g. SAC on one
    core, kernel_rl on the other) merge their runs, neither overwrites the other's."""
    import fcntl

    with open(path.with_suffix(".json.lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        data = json.loads(path.read_text()) if path.exists() else {"runs": {}}
        yield data
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1))
        os.replace(tmp, path)


def load_store(path: Path) -> dict:
    """The store at ``path`` (``{"runs": {}}`` if absent), read without a lock: writers replace it
    atomically (``locked``), so a read sees one whole version."""
    return json.loads(path.read_text()) if path.exists() else {"runs": {}}


def stale(record: dict | None, job: dict, commit: str, rerun_stale: bool) -> bool:
    """Whether ``job`` must run: no record, a record of a smaller budget, or (with
    ``rerun_stale``) a record measured at another commit than ``commit`` (or before runs
    recorded theirs). A stale record stays in the store until its new run replaces it."""
    if record is None or record.get("budget", -1) < job["budget"]:
        return True
    return rerun_stale and record.get("commit") != commit


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="CartPole-v1 and Pendulum-v1, 2 seeds, 20k steps")  # fmt: skip
    parser.add_argument("--tasks", help="comma-separated task names (default: all)")
    parser.add_argument("--learners", help=f"comma-separated, of {', '.join(LEARNERS)}")
    parser.add_argument("--seeds", help="comma-separated training seeds")
    parser.add_argument("--budget", type=int, help="train every run to this many env steps "
                        "(MAX_BUDGET's caps included)")  # fmt: skip
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--out", help="folder of suite.json/md/PNGs (default reports/, "
                        "reports/suite_quick with --quick)")  # fmt: skip
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--overrides", default="",
                        help="space-separated overrides of the off-policy learners' runs (an "
                        "ablation: use its own --out)")  # fmt: skip
    parser.add_argument("--rerun-stale", action="store_true",
                        help="also re-run the selected runs measured at another commit")  # fmt: skip
    args = parser.parse_args(argv)
    known = tasks()
    names = args.tasks.split(",") if args.tasks else (
        ["CartPole-v1", "Pendulum-v1"] if args.quick else list(known))  # fmt: skip
    unknown = [n for n in names if n not in known]
    if unknown:
        parser.error(f"unknown tasks {unknown}; known: {list(known)}")
    seeds = [int(s) for s in args.seeds.split(",")] if args.seeds else list(
        SEEDS[:2] if args.quick else SEEDS)  # fmt: skip
    budget_of = {n: args.budget or (BUDGETS[0] if args.quick else max(known[n].budgets))
                 for n in names}  # fmt: skip
    out = Path(args.out) if args.out else ROOT / "reports" / ("suite_quick" if args.quick else "")
    out.mkdir(parents=True, exist_ok=True)
    store = out / "suite.json"
    data = load_store(store)
    commit = code_commit()
    command = "python -m benchmarks.suite " + " ".join(argv if argv is not None else sys.argv[1:])
    host = (
        f"{platform.node()} ({os.cpu_count()} cores, {platform.processor() or platform.machine()})"
    )
    t0, failed = time.perf_counter(), []
    if not args.report_only:
        # this invocation, kept in suite.json with its wall time so far (a stopped run included)
        invocation = {"date": time.strftime("%Y-%m-%d %H:%M"), "command": command.strip(),
                      "host": host, "jobs": args.jobs, "runs": 0, "wall_s": 0.0,
                      "commit": commit}  # fmt: skip
        with locked(store) as data:
            data.setdefault("invocations", []).append(invocation)
            number = len(data["invocations"]) - 1
        wanted = set(args.learners.split(",")) if args.learners else set(LEARNERS) - set(ON_REQUEST)
        missing = [m for m in ("stable_baselines3", "rl_zoo3", "rliable")
                   if wanted & set(PEERS) and importlib.util.find_spec(m) is None]  # fmt: skip
        if missing:
            parser.error(f'the peers need {missing}: pip install -e ".[bench]"')
        extra = args.overrides.split()
        jobs = [{"task": n, "learner": l, "seed": s,
                 "budget": args.budget or min(budget_of[n], MAX_BUDGET.get(l, budget_of[n])),
                 **({"overrides": extra} if extra and l in OFF_POLICY else {})}
                for n in names for l in learners_for(n, known[n]) if l in wanted
                for s in seeds]  # fmt: skip
        todo = [j for j in jobs if stale(data["runs"].get(key(j)), j, commit, args.rerun_stale)]
        # the cheap runs first, so that a stopped suite has the most cells: capped learners
        # (SAC) last, then by budget
        todo.sort(key=lambda j: (j["learner"] in MAX_BUDGET, j["budget"]))
        print(f"{len(jobs) - len(todo)} of {len(jobs)} runs already in {store}", flush=True)
        # one thread per run, in every library a run may start (set before the workers spawn)
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
            os.environ[var] = "1"
        with ProcessPoolExecutor(args.jobs, mp_context=get_context("spawn"),
                                 max_tasks_per_child=1) as pool:  # fmt: skip
            futures = {
                pool.submit(run_job, j, partial(out, j), commit, os.getpid()): j for j in todo
            }
            for done in as_completed(futures):
                job = futures[done]
                try:
                    record = done.result()
                except Exception as err:  # the others go on; this run is tried again next time
                    failed.append(key(job))
                    print(f"{key(job)}: FAILED, {type(err).__name__}: {err}", flush=True)
                    continue
                invocation["runs"] += 1
                invocation["wall_s"] = time.perf_counter() - t0
                with locked(store) as data:  # merged with what other suites wrote meanwhile
                    data["runs"][key(job)] = {**record, "host": host, "commit": commit}
                    data["invocations"][number] = invocation
                shutil.rmtree(partial(out, job), ignore_errors=True)
                print(
                    f"{key(job)}: return {np.mean(record['curve'][-1][1]):.1f} at "
                    f"{record['env_steps']} steps, {record['train_wall_s']:.0f} s",
                    flush=True,
                )
    data = load_store(store)  # the report covers every stored run, not only this invocation's
    runs = data["runs"]
    all_seeds = sorted({r["seed"] for r in runs.values()})
    report(runs, {"seeds": all_seeds, "invocations": data.get("invocations", [])}, out)
    print(f"wrote {out / 'suite.md'} ({(time.perf_counter() - t0) / 60:.1f} min)")
    if failed:
        sys.exit(f"{len(failed)} runs failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
