"""The paper's environments as batched torch ``EnvBase`` classes, and one factory for any env.

``make_env("mountain_car", batch_size=64, ...)`` and ``make_env("portfolio", ...)`` build the
project's envs; any other name is a gymnasium id, made through torchrl's ``GymWrapper`` around a
synchronous gymnasium vector env (with a batch dimension, also for one copy). Importing
this package also registers ``kernel_rl/MountainCar-v0`` and ``kernel_rl/Portfolio-v0`` with
gymnasium (batch 1, numpy in and out).
"""

from __future__ import annotations

import difflib
import inspect
import warnings
from collections.abc import Mapping
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch
from torchrl.envs import EnvBase, GymWrapper

from kernel_rl.envs.base import ENVS, BatchedTorchEnv
from kernel_rl.envs.gym_adapter import TorchEnvAsGym
from kernel_rl.envs.mountain_car import MountainCarEnv, optimal_steps
from kernel_rl.envs.portfolio import (
    PortfolioEnv,
    baselines,
    fixed_level_baselines,
    modified_sharpe,
    paired,
)
from kernel_rl.envs.task import Task, task_of

__all__ = [
    "BatchedTorchEnv",
    "ENVS",
    "project_env",
    "EnvShape",
    "check_env",
    "check_options",
    "MountainCarEnv",
    "PortfolioEnv",
    "Task",
    "TorchEnvAsGym",
    "baselines",
    "fixed_level_baselines",
    "paired",
    "env_exists",
    "unknown_env",
    "evaluation_options",
    "with_horizon",
    "make_env",
    "modified_sharpe",
    "optimal_steps",
    "task_of",
]


def project_env(name: str) -> type[BatchedTorchEnv] | None:
    """The ``BatchedTorchEnv`` class registered as ``name`` (``ENVS``; a dotted name outside the
    project is imported), or None for a gymnasium id."""
    return ENVS.find(name)


GYM_IDS = {"kernel_rl/MountainCar-v0": MountainCarEnv, "kernel_rl/Portfolio-v0": PortfolioEnv}
for _id, _cls in GYM_IDS.items():
    if _id not in gym.registry:
        gym.register(
            _id, entry_point="kernel_rl.envs.gym_adapter:TorchEnvAsGym", kwargs={"env_cls": _cls}
        )


def unknown_env(key: str, name: str) -> str:
    """The refusal of an unknown env name, with the closest known names."""
    close = difflib.get_close_matches(name, [*ENVS.names(), *gym.registry], n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    return f"{key}={name!r} is neither a project env nor a gymnasium id{hint}"


def env_exists(name: str) -> bool:
    """Whether ``make_env`` knows ``name`` (a project env or a registered gymnasium id)."""
    return project_env(name) is not None or name in gym.registry


def check_options(name: str, options: Mapping[str, Any], key: str = "env.options") -> None:
    """ValueError naming ``<key>.<option>`` for an option the project env ``name`` does not take
    (with the closest names), one that ``make_env`` sets itself, or a non-boolean value for a
    boolean option. A gymnasium id's options are checked by ``gymnasium.make`` when it is built."""
    cls = project_env(name)
    if cls is None:
        return
    params = {
        n: p for n, p in inspect.signature(cls.__init__).parameters.items() if n != "self"
    }  # fmt: skip
    for option, value in options.items():
        if option in ("batch_size", "device", "seed"):
            raise ValueError(f"{key}.{option}: set by env.batch_size, device and seed instead")
        if option not in params:
            close = difflib.get_close_matches(option, list(params), n=3)
            hint = f" (did you mean {', '.join(close)}?)" if close else ""
            raise ValueError(f"{key}.{option}: {name} has no option {option!r}{hint}")
        _check_type(f"{key}.{option}", value, params[option])


def _check_type(key: str, value: Any, param: inspect.Parameter) -> None:
    """ValueError naming ``key`` unless ``value`` has the kind of the option's default: a
    boolean for a boolean, a number for a number, a list of numbers for a tuple (of the same
    length, unless the annotation says ``...``); other options check their own values."""
    default, hint = param.default, str(param.annotation)

    def number(v: Any) -> bool:
        return isinstance(v, int | float) and not isinstance(v, bool)

    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{key}={value!r}: must be true or false")
    elif number(default) and hint in ("int", "float"):
        if not number(value) or (hint == "int" and not isinstance(value, int)):
            raise ValueError(
                f"{key}={value!r}: must be {'an integer' if hint == 'int' else 'a number'}"
            )
    elif isinstance(default, tuple):
        fixed = "..." not in hint
        if not (isinstance(value, list | tuple) and all(number(v) for v in value)) or (
            fixed and len(value) != len(default)
        ):
            size = f"{len(default)} numbers" if fixed else "numbers"
            raise ValueError(f"{key}={value!r}: must be a list of {size}")


class EnvShape(NamedTuple):
    """What a config's checks need to know of an env: its observation size and whether its
    actions are discrete."""

    observation_dim: int
    discrete: bool


def _check_gym(name: str, options: Mapping[str, Any], key: str) -> EnvShape:
    """The observation size and action kind of gymnasium's ``name`` built with ``options``;
    ValueError naming
    ``key`` unless it builds and has a 1-D Box observation and a Discrete or 1-D Box action."""
    try:
        env = gym.make(name, **options)
    except gym.error.DependencyNotInstalled as err:
        raise ValueError(f"{key}: {name} needs a package that is not installed ({err})") from None
    except Exception as err:  # the env's own message: e.g. an option it does not take
        hint = (
            f" (an env group chosen with another env.name keeps its options: for {name} use "
            f"env.name={name} alone, env=gym env.name={name}, or the group of that env)"
            if options
            else ""
        )
        raise ValueError(f"{key}: gymnasium could not build {name}: {err}{hint}") from None
    obs, act = env.observation_space, env.action_space
    try:  # an option of the wrong kind may fail only once the env runs
        env.reset(seed=0)
        env.step(act.sample())
    except Exception as err:
        raise ValueError(
            f"{key}: {name} failed its first step with {dict(options)}: {err}"
        ) from None
    finally:
        env.close()
    if not (isinstance(obs, gym.spaces.Box) and len(obs.shape) == 1):
        raise ValueError(
            f"{name}'s observations are {obs}: kernel policies need a 1-D Box observation "
            "(wrap the env, e.g. one-hot or flatten, or pick another)"
        )
    if not (isinstance(act, gym.spaces.Discrete)
            or (isinstance(act, gym.spaces.Box) and len(act.shape) == 1)):  # fmt: skip
        raise ValueError(f"{name}'s actions are {act}: supported are Discrete and 1-D Box actions")
    return EnvShape(int(obs.shape[0]), isinstance(act, gym.spaces.Discrete))


def _interface(env: EnvBase) -> tuple:
    """(observation size, action space) of a built env, comparable across envs."""
    space = env.action_spec.space
    action = ("discrete", int(space.n)) if hasattr(space, "n") else (
        "box", tuple(env.action_spec.shape[-1:]), space.low.flatten().tolist(),
        space.high.flatten().tolist())  # fmt: skip
    return int(env.observation_spec["observation"].shape[-1]), action


def check_env(
    name: str, options: Mapping[str, Any], eval_name: str, eval_options: Mapping[str, Any]
) -> EnvShape:
    """Check the training and evaluation envs before training, and return the training env's
    observation size and action kind.

    Checked: a project env's options (``check_options``) and its own range checks (a batch-1
    copy is built); a gymnasium id built once, with a 1-D Box observation and a Discrete or 1-D
    Box action; an evaluation env other than the training env with the same observation size
    and action space. ValueError naming the ``env.*`` key otherwise."""
    shapes = []
    for n, o, key in (
        (name, options, "env.options"),
        (eval_name, eval_options, "env.eval_options"),
    ):
        if project_env(n) is not None:
            check_options(n, o, key)
            try:  # a batch-1 copy: the env's own range checks
                d, action = _interface(make_env(n, **o))
            except (ValueError, TypeError) as err:
                raise ValueError(f"{key}: {err}") from None
            shapes.append(EnvShape(d, action[0] == "discrete"))
        else:
            shapes.append(_check_gym(n, o, key))
    if eval_name != name:
        train, evaluation = (_interface(make_env(n, **o))
                             for n, o in ((name, options), (eval_name, eval_options)))  # fmt: skip
        if train != evaluation:
            raise ValueError(
                f"env.eval_name={eval_name} does not match env.name={name}: (observation size, "
                f"action space) {evaluation} against {train}"
            )
    return shapes[0]


def with_horizon(name: str, options: Mapping[str, Any], max_steps: int) -> dict[str, Any]:
    """``options`` with the episode limit ``max_steps`` (``env.max_steps``) of a project env that
    takes one, unless they set their own; a gymnasium id keeps its registered time limit, and an
    env whose horizon is its own (the portfolio's window) takes none."""
    options = dict(options)
    cls = project_env(name)
    if cls is not None and "max_steps" in inspect.signature(cls.__init__).parameters:
        options.setdefault("max_steps", max_steps)
    return options


def evaluation_options(name: str, options: dict[str, Any]) -> dict[str, Any]:
    """A training env's options without those that shape training only (the env class's
    ``training_only``, e.g. Mountain Car's reward shaping): the evaluation env's options."""
    cls = project_env(name)
    drop = cls.training_only if cls is not None else ()
    return {k: v for k, v in options.items() if k not in drop}


def float32_observations(env: gym.Env) -> gym.Env:
    """``env`` observing in float32 where its Box observations are float64 (MuJoCo's): the
    vector env's final observations and the policy's buffers are float32, and a float64
    observation beside them failed at the first episode end."""
    space = env.observation_space
    if isinstance(space, gym.spaces.Box) and space.dtype == np.float64:
        with warnings.catch_warnings():  # the bounds' precision lowered: said once here
            warnings.simplefilter("ignore", UserWarning)
            return gym.wrappers.DtypeObservation(env, np.float32)
    return env


def make_env(
    name: str,
    batch_size: int = 1,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    **kwargs: Any,
) -> EnvBase:
    """Build an env by name: ``mountain_car``, ``portfolio`` or any gymnasium id.

    Args:
        name: a project env name or a gymnasium id (``CartPole-v1``, ``Pendulum-v1``, ...).
        batch_size: number of parallel copies (gymnasium ids: a synchronous gymnasium vector env).
        device: torch device of the env's outputs.
        seed: the env's seed.
        **kwargs: the env's own options (for a gymnasium id: passed to ``gymnasium.make``).

    Discrete gymnasium actions use integer (``Categorical``) encoding, like the project's envs;
    float64 observations are cast to float32 (``float32_observations``).
    """
    cls = project_env(name)
    if cls is not None:
        return cls(batch_size=batch_size, device=device, seed=seed, **kwargs)
    if not env_exists(name):
        raise ValueError(unknown_env("name", name))
    # a synchronous gymnasium vector env (same-step autoreset; no worker processes), also for one
    # copy: every env has the batch dimension that rollouts, masks and evaluation count along
    vector = gym.vector.SyncVectorEnv(
        [lambda: float32_observations(gym.make(name, **kwargs)) for _ in range(batch_size)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    env = GymWrapper(vector, device=device, categorical_action_encoding=True)
    if seed is not None:
        env.set_seed(seed)
    return env
