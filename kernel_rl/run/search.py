"""A hyperparameter search with Optuna's own API over Hydra's compose API.

    python -m kernel_rl.run.search experiment=mountain_car_paper hparams_search=mountain_car_optuna
        [search.n_trials=20] [key=value ...]

``hparams_search=<name>`` (``configs/hparams_search/``) fills the ``search`` node: the
``direction`` in which ``eval.objective`` is optimised (what ``run`` returns), the study's name,
``n_trials`` (finished trials in all, completed or diverged: a resumed search counts the ones
done), the TPE sampler's
``seed`` and ``params``, each key's range in Hydra's sweep grammar (``interval(a, b)``,
``tag(log, interval(a, b))``, ``int(interval(a, b))``, ``choice(...)``, ``range(...)``). Each
trial composes the config with the command line and the trial's values, trains it
(``kernel_rl.run.loop.run``) in ``<search.dir>/<trial number>`` and reports its objective.

Nothing is lost when the search is stopped: the study lives in a journal file in the search
directory (``study.log``), so the same command resumes it (a trial a kill interrupted, its run
directory no longer locked by a live process, is marked failed and drawn again as a new one;
its run directory stays), and the best trial so far is written after each one
(``optimization_results.yaml``: ``best_params``, ``best_value``, ``best_trial``). Several
processes given the same command (a Slurm array, Ray tasks, shells on a shared disk) share the
study through that file, each training its own trials. A trial whose run diverges
(``FloatingPointError``, a non-finite state) is failed and the search goes on; any other error
fails the trial and stops the search. This replaces the Hydra Optuna sweeper, which pins Optuna
2.10 (a conflict with rl-zoo3's Optuna >= 3).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, cast

from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep
from omegaconf import DictConfig, OmegaConf

from kernel_rl.run.checkpoint import NonFiniteState
from kernel_rl.run.checks import choices
from kernel_rl.run.cli import compose_config, quiet_libraries
from kernel_rl.run.loop import run
from kernel_rl.run.rundir import in_use

__all__ = ["distribution", "main", "search", "write_results"]


def distribution(key: str, spec: str) -> Any:
    """The Optuna distribution of ``spec``, a value of Hydra's sweep grammar for ``key``: an
    interval (float, or int under ``int(...)``; log-uniform with ``tag(log, ...)``), a range (an
    integer step grid) or a choice; ValueError naming the key otherwise."""
    from optuna.distributions import (
        CategoricalDistribution,
        FloatDistribution,
        IntDistribution,
    )

    sweep = OverridesParser.create().parse_override(f"{key}={spec}").value()
    log = "log" in getattr(sweep, "tags", set())
    if isinstance(sweep, IntervalSweep):
        low, high = sweep.start, sweep.end
        if isinstance(low, int) and isinstance(high, int):
            return IntDistribution(low, high, log=log)
        assert low is not None and high is not None
        return FloatDistribution(float(low), float(high), log=log)
    if isinstance(sweep, RangeSweep):
        start, stop, step = sweep.start, sweep.stop, sweep.step
        if isinstance(start, int) and isinstance(stop, int) and isinstance(step, int):
            last = stop - 1 - (stop - 1 - start) % step
            return IntDistribution(start, last, step=step, log=log)
    if isinstance(sweep, ChoiceSweep):
        return CategoricalDistribution(cast(list, sweep.list))
    raise ValueError(
        f"search.params.{key}={spec}: not a range Optuna can draw from; use interval(a, b), "
        "tag(log, interval(a, b)), int(interval(a, b)), range(a, b, step) or choice(...)"
    )


def search(overrides: Sequence[str]) -> DictConfig:
    """Run (or resume) the search the composed config's ``search`` node declares, ``overrides``
    the command line; returns ``optimization_results.yaml``'s contents."""
    import optuna
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend
    from optuna.trial import TrialState

    cfg = compose_config(overrides)
    s = cfg.get("search")
    if s is None or not s.params:
        raise ValueError(
            "no search space: give hparams_search=<name> (configs/hparams_search/) or search.params"
        )
    choices("search.direction", s.direction, ("maximize", "minimize"))
    if s.n_trials < 1:
        raise ValueError(f"search.n_trials must be at least 1, got {s.n_trials}")
    space = {key: distribution(key, str(spec)) for key, spec in s.params.items()}
    folder = Path(s.dir if s.dir is not None else Path("outputs") / "search" / s.study_name)
    folder.mkdir(parents=True, exist_ok=True)
    storage = JournalStorage(JournalFileBackend(str(folder / "study.log")))
    study = optuna.create_study(
        study_name=s.study_name, storage=storage, direction=s.direction,
        sampler=optuna.samplers.TPESampler(seed=s.seed), load_if_exists=True,
    )  # fmt: skip
    for stale in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if not in_use(folder / str(stale.number)):  # killed mid-trial, not another process' run
            study.tell(stale.number, state=TrialState.FAIL)

    def finished() -> int:  # completed or diverged (not killed: those are trained again)
        return sum(t.state == TrialState.COMPLETE or t.user_attrs.get("diverged", False)
                   for t in study.get_trials(deepcopy=False))  # fmt: skip

    while finished() < s.n_trials:
        trial = study.ask(space)
        values = [f"{key}={value!r}" for key, value in trial.params.items()]
        trial_dir = f"run_dir={folder / str(trial.number)}"
        try:
            value = run(compose_config([*overrides, *values, trial_dir]))
        except (FloatingPointError, NonFiniteState):
            trial.set_user_attr("diverged", True)  # a finished trial: the search goes on
            study.tell(trial, state=TrialState.FAIL)
            continue
        except BaseException:
            study.tell(trial, state=TrialState.FAIL)
            raise
        study.tell(trial, value)
        write_results(study, folder)
    return write_results(study, folder)


def write_results(study: Any, folder: Path) -> DictConfig:
    """``<folder>/optimization_results.yaml``: the best finished trial's parameters, objective
    and number, the direction and the trials finished (empty if none completed)."""
    from optuna.trial import TrialState

    done = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not done:
        return OmegaConf.create({})
    best = study.best_trial
    results = OmegaConf.create({
        "best_params": best.params, "best_value": best.value, "best_trial": best.number,
        "direction": study.direction.name.lower(), "completed_trials": len(done),
    })  # fmt: skip
    OmegaConf.save(results, folder / "optimization_results.yaml")
    return results


def main(argv: Sequence[str] | None = None) -> None:
    quiet_libraries()
    try:
        results = search(list(sys.argv[1:] if argv is None else argv))
    except ValueError as err:
        sys.exit(f"Error: {err}")
    print(OmegaConf.to_yaml(results))


if __name__ == "__main__":
    main()
