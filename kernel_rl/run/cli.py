"""The command line's side of a run's config: Hydra's ConfigStore, composing ``configs/`` outside
a Hydra app, routing an env name to its group, plugins named by their extra, and the multirun
check that validates every job before the first one trains."""

from __future__ import annotations

import importlib.util
import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from kernel_rl.run.rundir import check_reusable
from kernel_rl.run.schemas import CONFIG_DIR, EvaluateConfig, TrainConfig, schema
from kernel_rl.run.validation import validate

__all__ = [
    "CONFIG_DIR",
    "SweepCheck",
    "check_plugins",
    "compose_config",
    "register_configs",
    "quiet_libraries",
    "route_env_name",
]


#: command-line choices that need a Hydra plugin, with the module it installs and the extra
PLUGINS = {
    "hydra/launcher=ray_local": ("hydra_plugins.hydra_ray_launcher", "distributed"),
    "hydra/launcher=slurm": ("hydra_plugins.hydra_submitit_launcher", "distributed"),
}


def check_plugins(argv: Sequence[str]) -> None:
    """ValueError naming the extra to install when a command line picks a Hydra plugin that is
    not installed (Hydra itself would only say that it cannot find the config group option),
    or names a search space (``hparams_search=``), which ``python -m kernel_rl.run.search``
    runs, not ``train.py`` (that would train the defaults once and search nothing)."""
    for arg in argv:
        if arg.lstrip("+~").startswith("hparams_search="):
            raise ValueError(
                f"{arg} is a search space: run it with python -m kernel_rl.run.search "
                "<the same overrides> (Optuna's own API; train.py would train one run)"
            )
        for prefix, (module, extra) in PLUGINS.items():
            if arg.lstrip("+~").startswith(prefix) and importlib.util.find_spec(module) is None:
                raise ValueError(
                    f"{arg} needs the {module.split('.')[-1]} Hydra plugin: "
                    f'pip install -e ".[{extra}]"'
                )


class SweepCheck(Callback):
    """Hydra callback (``hydra.callbacks`` in ``configs/train.yaml``): before a multirun
    launches, every job's config is composed and validated and its run directory checked, so
    that a bad value or an occupied directory in a later job is refused before the first trains (the process exits with the job's error: Hydra
    would only warn about an exception raised here). Sweeps whose values a sweeper draws (Optuna's
    ``interval``) are left to the sweeper, whose search space the config declares."""

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        from hydra import compose
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        parsed = OverridesParser.create().parse_overrides(list(config.hydra.overrides.task))
        if any(o.is_interval_sweep() for o in parsed):
            return
        for num, job in enumerate(BasicSweeper.split_arguments(parsed, None)[0]):
            try:
                cfg = validate(compose(config.hydra.job.config_name, overrides=list(job)))
                if cfg.get("run_dir") is not None:  # (the job's own: run_dir/<job number>)
                    check_reusable(Path(cfg.run_dir) / str(num), cfg.resume)
            except Exception as err:  # Hydra turns a callback's Exception into a warning
                raise SystemExit(f"Error: sweep job {num} ({' '.join(job)}): {err}") from None


def compose_config(overrides: Sequence[str] = (), name: str = "train") -> DictConfig:
    """The config ``name`` of ``configs/`` with command-line style ``overrides`` (env names
    routed to their group, ``route_env_name``), composed outside a Hydra app (tests, benchmarks,
    notebooks); ``run(compose_config([...]))`` trains."""
    register_configs()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(name, overrides=route_env_name(overrides, name))


def route_env_name(overrides: Sequence[str], name: str = "train") -> list[str]:
    """``overrides`` with ``env=<group>`` put before ``env.name`` where only the name is given:
    the group of ``configs/env`` that names that env (``env.name=CartPole-v1`` -> ``env=cartpole``),
    else ``env=gym``, so that the default group's options (the paper Mountain Car's
    ``num_actions``, ``start``, ...) do not reach another env. Left as given: an env group or an
    experiment chosen, a sweep over names, the default group's own env, a config ``name``
    without an env group."""
    keys = [o.split("=", 1)[0].lstrip("+~") for o in overrides]
    values = [o.split("=", 1)[1] for o, k in zip(overrides, keys, strict=True) if k == "env.name"]
    root = cast(dict, OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / f"{name}.yaml")))
    defaults = root.get("defaults") or []
    default = next((d["env"] for d in defaults if isinstance(d, dict) and "env" in d), None)
    if (default is None or {"env", "experiment"} & set(keys) or len(values) != 1
            or re.search(r"[,()\[\]]", values[0])):  # fmt: skip
        return list(overrides)
    groups = {p.stem: cast(dict, OmegaConf.to_container(OmegaConf.load(p))).get("name")
              for p in sorted((CONFIG_DIR / "env").glob("*.yaml"))}  # fmt: skip
    if groups.get(default) == values[0]:
        return list(overrides)
    group = next((g for g, env in groups.items() if env == values[0]), "gym")
    at = keys.index("env.name")  # beside it: argparse takes no positional after an option
    return [*overrides[:at], f"env={group}", *overrides[at:]]


def quiet_libraries() -> None:
    """Lower torchrl's INFO lines (env spec checks, storage sizes) to its warnings, so that a
    run prints its progress bar, warnings and errors; ``hydra.verbose=torchrl`` (or ``true``)
    keeps them."""
    from hydra.core.hydra_config import HydraConfig

    verbose = HydraConfig.get().verbose if HydraConfig.initialized() else False
    names = [verbose] if isinstance(verbose, str) else [] if isinstance(verbose, bool) else verbose
    if verbose is not True and "torchrl" not in {n for v in names for n in str(v).split(",")}:
        logging.getLogger("torchrl").setLevel(logging.WARNING)


def register_configs() -> None:
    """Register the schemas ``train_schema`` and ``evaluate_schema`` (first in the root configs)
    and the ``kernel_rl.pid`` resolver (the process id, in the default run directories)."""
    if not OmegaConf.has_resolver("kernel_rl.pid"):
        OmegaConf.register_new_resolver("kernel_rl.pid", os.getpid)
    ConfigStore.instance().store(name="train_schema", node=schema(TrainConfig))
    ConfigStore.instance().store(name="evaluate_schema", node=schema(EvaluateConfig))
