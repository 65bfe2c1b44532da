"""Past one machine, run here without a cluster (`pip install -e ".[test,distributed]"`, then
`python -m pytest -m slow tests/test_distributed.py`): Ray collectors, the submitit and Ray
launchers and the MLflow logger (the Optuna search: tests/test_search.py). Each starts Ray, subprocesses or a database,
so all are ``slow``."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from kernel_rl import policy_of
from kernel_rl.run.checkpoint import TrainState
from kernel_rl.run.components import build
from kernel_rl.run.loop import run, train_iteration
from kernel_rl.run.validation import validate

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def sweep(tmp_path, *overrides, timeout=600):
    cmd = [sys.executable, str(ROOT / "train.py"), "-m", f"hydra.sweep.dir={tmp_path}", *overrides]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    return sorted(tmp_path.glob("*/summary.json"))


@pytest.mark.parametrize("backend", ["dense", "grid"])
def test_ray_collector_workers_run_the_synced_policy(tmp_path, train_cfg, backend):
    """After each update's sync every worker's f equals the learner's (with the grid backend,
    a worker's cached index is rebuilt for the new terms, not reused stale)."""
    pytest.importorskip("ray")
    cfg = validate(
        train_cfg(
            "collector=ray", "collector.num_workers=2", "algorithm.iterations=2",
            f"policy.backend={backend}",
        )
    )  # fmt: skip
    components = build(cfg, tmp_path)
    try:
        state = TrainState()
        for _ in range(2):
            train_iteration(components, cfg, state)
        # two remote collectors of env.batch_size copies each, stacked
        assert components.last_batch.shape == (2 * cfg.env.batch_size, cfg.env.max_steps)
        local = policy_of(components.actor).function
        obs = components.last_batch["observation"].reshape(-1, local.input_dim)
        assert local.num_kernels > 0
        for remote in components.collector.get_distant_attr("policy"):
            f = policy_of(remote).function
            assert f.num_kernels == local.num_kernels
            torch.testing.assert_close(f.active_centres, local.active_centres, rtol=0, atol=0)
            torch.testing.assert_close(f(obs), local(obs), rtol=0, atol=0)
    finally:
        components.collector.shutdown()


def test_ray_collector_resumes_from_the_checkpoint_policy(tmp_path, train_cfg):
    pytest.importorskip("ray")
    base = ["collector=ray", "compression.budget=150", "policy.capacity=300"]
    run(train_cfg(*base, "algorithm.iterations=1", run="half"))
    cfg = validate(train_cfg(*base, "algorithm.iterations=2", f"resume={tmp_path / 'half'}"))
    from kernel_rl.run.resume import restore

    components = build(cfg, tmp_path / "resumed")
    try:
        restore(components, cfg)
        local = policy_of(components.actor).function
        assert local.num_kernels > 0
        for remote in components.collector.get_distant_attr("policy"):
            torch.testing.assert_close(
                policy_of(remote).function.active_coefficients, local.active_coefficients
            )
    finally:
        components.collector.shutdown()


@pytest.mark.parametrize(
    "plugin, launcher",
    [
        # threads: the job's share is cpus_per_task (submitit) or ray.remote.num_cpus (ray)
        ("hydra_submitit_launcher", ["hydra/launcher=submitit_local", "hydra.launcher.cpus_per_task=1"]),
        ("hydra_ray_launcher", ["hydra/launcher=ray_local"]),
    ],
)  # fmt: skip
def test_launcher_two_jobs(tmp_path, test_size, plugin, launcher):
    pytest.importorskip(f"hydra_plugins.{plugin}")
    summaries = sweep(tmp_path, *launcher, "seed=0,1", "algorithm.iterations=1", *test_size)
    assert [p.parent.name for p in summaries] == ["0", "1"]
    assert {OmegaConf.load(p.parent / "config.yaml").seed for p in summaries} == {0, 1}
    assert {json.loads(p.read_text())["threads"] for p in summaries} == {1}
    if plugin == "hydra_submitit_launcher":
        assert (tmp_path / ".submitit").is_dir()


def test_mlflow_logger_reads_back(tmp_path, train_cfg):
    mlflow = pytest.importorskip("mlflow")
    cfg = train_cfg("logger=mlflow", "algorithm.iterations=2", "plots=true")
    run(cfg)
    mlflow.set_tracking_uri(f"sqlite:///{tmp_path / 'mlflow.db'}")
    runs = mlflow.search_runs(experiment_names=["kernel_rl"])
    assert len(runs) == 1 and runs["status"][0] == "FINISHED"
    assert runs["params.algorithm.gamma"][0] == str(cfg.algorithm.gamma)
    assert runs["params.env.batch_size"][0] == "4"
    assert "metrics.train/return_mean" in runs.columns and "metrics.eval/return" in runs.columns
    history = mlflow.MlflowClient().get_metric_history(runs["run_id"][0], "train/return_mean")
    assert [m.step for m in history] == [1, 2]
    artifacts = {a.path for a in mlflow.MlflowClient().list_artifacts(runs["run_id"][0])}
    assert {"checkpoint.pt", "summary.json", "learning_curve.png", "policy.png"} <= artifacts
