"""``python -m kernel_rl.run.search``: an Optuna study over Hydra-composed runs (the search
space of ``hparams_search=<name>``), resumable from its journal file, and the extras that
install it beside the suite's peers."""

import json
import subprocess
import sys
from pathlib import Path

import optuna
import pytest
from omegaconf import OmegaConf

from kernel_rl.run.cli import check_plugins
from kernel_rl.run.search import distribution, search

ROOT = Path(__file__).resolve().parents[1]
#: three tiny trials of the paper's Mountain Car in the search's own directory
TINY = ["experiment=mountain_car_paper", "hparams_search=mountain_car_optuna", "debug=tiny",
        "algorithm.iterations=1", "search.n_trials=3"]  # fmt: skip


@pytest.mark.parametrize(
    "spec, expected",
    [
        ("interval(0.95, 0.995)", optuna.distributions.FloatDistribution(0.95, 0.995)),
        ("tag(log, interval(0.03, 0.3))",
         optuna.distributions.FloatDistribution(0.03, 0.3, log=True)),
        ("int(interval(1, 100))", optuna.distributions.IntDistribution(1, 100)),
        ("range(2, 11, 3)", optuna.distributions.IntDistribution(2, 8, step=3)),
        ("choice(rbf, laplacian)", optuna.distributions.CategoricalDistribution(["rbf", "laplacian"])),
    ],
)  # fmt: skip
def test_hydra_sweep_grammar_becomes_optuna_distributions(spec, expected):
    assert distribution("key", spec) == expected


def test_a_value_that_is_no_range_is_refused_naming_the_key():
    with pytest.raises(ValueError, match=r"search.params.kernel.lengthscale=0.1: not a range"):
        distribution("kernel.lengthscale", "0.1")


def test_a_search_maximises_the_objective_and_resumes_from_its_journal(tmp_path):
    """Three trials, each a run in its own directory with values from the declared ranges; the
    best of them is the one optimization_results.yaml names. Resumed with one more trial asked
    for and a trial a kill left running: that one is failed, not counted, and one new trial
    trains (the study's journal holds the rest)."""
    folder = tmp_path / "search"
    results = search([*TINY, f"search.dir={folder}"])
    summaries = sorted(folder.glob("*/summary.json"))
    assert [p.parent.name for p in summaries] == ["0", "1", "2"]
    values = [json.loads(p.read_text())["eval"]["discounted_return"] for p in summaries]
    assert results.best_value == max(values) and results.completed_trials == 3
    assert OmegaConf.load(folder / "optimization_results.yaml") == results
    assert set(results.best_params) == {"kernel.lengthscale", "algorithm.step.max_kl",
                                        "algorithm.gamma"}  # fmt: skip
    configs = [OmegaConf.load(p.parent / "config.yaml") for p in summaries]
    assert len({c.kernel.lengthscale for c in configs}) == 3
    assert all(0.03 <= c.kernel.lengthscale <= 0.3 and 0.95 <= c.algorithm.gamma <= 0.995
               for c in configs)  # fmt: skip
    # a kill mid-trial leaves it running in the journal
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(folder / "study.log"))
    )
    optuna.load_study(study_name="mountain_car", storage=storage).ask()
    resumed = search([*TINY, "search.n_trials=4", f"search.dir={folder}"])
    assert sorted(p.parent.name for p in folder.glob("*/summary.json")) == ["0", "1", "2", "4"]
    assert resumed.completed_trials == 4
    states = [t.state for t in optuna.load_study(study_name="mountain_car", storage=storage).trials]
    assert states.count(optuna.trial.TrialState.FAIL) == 1


def test_a_trial_another_process_is_running_is_left_to_it(tmp_path):
    """Several processes share a study: one that starts while another trains a trial (its run
    directory locked) leaves that trial running instead of failing it."""
    import fcntl

    from kernel_rl.run.rundir import LOCK

    folder = tmp_path / "search"
    search([*TINY, "search.n_trials=1", f"search.dir={folder}"])
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(folder / "study.log"))
    )
    live = optuna.load_study(study_name="mountain_car", storage=storage).ask()
    (folder / str(live.number)).mkdir()
    with open(folder / str(live.number) / LOCK, "a") as lock:  # the other process's run
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        search([*TINY, "search.n_trials=2", f"search.dir={folder}"])
    study = optuna.load_study(study_name="mountain_car", storage=storage)
    assert study.trials[live.number].state == optuna.trial.TrialState.RUNNING
    assert [t.state for t in study.trials].count(optuna.trial.TrialState.COMPLETE) == 2


def test_no_search_space_is_refused_and_train_py_points_at_the_search(tmp_path):
    with pytest.raises(ValueError, match="no search space"):
        search(["debug=tiny"])
    with pytest.raises(ValueError, match="search.direction"):
        search([*TINY, "search.direction=up", f"search.dir={tmp_path}"])
    with pytest.raises(ValueError, match=r"python -m kernel_rl.run.search"):
        check_plugins(["-m", "hparams_search=mountain_car_optuna"])


def test_every_extra_installs_beside_the_others():
    """pip resolves the test, bench and distributed extras together (rl-zoo3's Optuna >= 3 and
    the search's pinned Optuna were once two conflicting pins): a dry run, nothing installed."""
    report = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--quiet",
         "--report", "-",
         "-e", f"{ROOT}[test,bench,distributed]"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr[-3000:]
    installs = {i["metadata"]["name"].lower().replace("_", "-")
                for i in json.loads(report.stdout)["install"]}  # fmt: skip
    assert {"rl-zoo3", "optuna", "ray", "mlflow", "stable-baselines3"} <= installs
