"""The training pipeline end to end: configs, train.py, multirun, resume, evaluation, errors."""

import json
import math
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from kernel_rl import builders, load_policy, policy_of
from kernel_rl.checkpoint import load_checkpoint
from kernel_rl.config import register_configs, validate
from kernel_rl.train import run

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
GROUPS = ["env", "kernel", "policy", "algorithm", "critic", "compression", "collector", "logger"]
EXPERIMENTS = sorted(p.stem for p in (CONFIGS / "experiment").glob("*.yaml"))
TINY = [
    "env.batch_size=4",
    "env.max_steps=60",
    "eval.episodes=2",
    "logger.progress=false",
    "plots=false",
]
register_configs()


def compose_train(overrides=()):
    with initialize_config_dir(config_dir=str(CONFIGS), version_base="1.3"):
        return compose("train", overrides=list(overrides))


def options(group):
    return sorted(p.stem for p in (CONFIGS / group).glob("*.yaml"))


@pytest.mark.parametrize("group, option", [(g, o) for g in GROUPS for o in options(g)])
def test_every_config_composes_and_instantiates(group, option):
    cfg = validate(compose_train([f"{group}={option}"]))
    env = builders.make_env(cfg, batch_size=2)
    actor = builders.make_actor(cfg, env)
    critic = builders.make_critic(cfg, env)
    loss = builders.make_loss(cfg, actor, critic)
    optimizer = builders.make_optimizer(cfg, actor, torch.Generator().manual_seed(0))
    td = env.rollout(3, actor, break_when_any_done=False)
    assert td.shape == (2, 3)
    assert optimizer.function is policy_of(actor).function and loss.actor is actor


@pytest.mark.parametrize("experiment", EXPERIMENTS)
@pytest.mark.parametrize("critic", ["none", "mlp", "kernel"])
def test_experiments_compose(experiment, critic):
    """Experiments leave the other groups swappable (a critic sets the baseline it needs)."""
    cfg = validate(compose_train([f"experiment={experiment}", f"critic={critic}"]))
    assert cfg.algorithm.iterations >= 1
    assert (cfg.algorithm.baseline == "critic") == (critic != "none")


def train(tmp_path, *overrides, check=True, timeout=300):
    cmd = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={tmp_path}", *overrides]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=tmp_path)
    if check:
        assert out.returncode == 0, out.stderr[-3000:]
    return out


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_two_iterations_per_experiment_through_train_py(tmp_path, experiment):
    train(tmp_path, f"experiment={experiment}", "algorithm.iterations=2", *TINY, "plots=true")
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in (
        "eval_return",
        "eval_episode_length",
        "iterations",
        "env_steps",
        "wall_time_s",
        "num_kernels",
        "checkpoint",
    ):
        assert key in summary
    assert summary["iterations"] == 2 and Path(summary["checkpoint"]).is_file()
    assert (tmp_path / "learning_curve.png").stat().st_size > 0
    assert (tmp_path / "policy.png").stat().st_size > 0
    assert (tmp_path / "logs" / "scalars").is_dir()
    if experiment == "mountain_car_paper":  # a fixed start: the task knows its optimum
        assert {"eval_steps_to_goal", "optimal_steps", "near_optimal_iteration"} <= set(summary)
        assert summary["optimal_steps"] == 102
    load_policy(summary["checkpoint"])  # the checkpoint opens as a policy


def test_multirun_two_jobs(tmp_path):
    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        "-m",
        "seed=0,1",
        "algorithm.iterations=1",
        *TINY,
        f"hydra.sweep.dir={tmp_path}",
        "hydra/launcher=joblib_local",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    summaries = sorted(tmp_path.glob("*/summary.json"))
    assert len(summaries) == 2
    seeds = {OmegaConf.load(p.parent / "config.yaml").seed for p in summaries}
    assert seeds == {0, 1}


def final_coefficients(checkpoint):
    actor = load_policy(checkpoint)
    f = policy_of(actor).function
    return f.active_centres.clone(), f.active_coefficients.clone()


def test_resumed_run_equals_uninterrupted(tmp_path):
    base = TINY + ["compression.budget=150", "policy.capacity=300", "algorithm.reuse_batches=1"]
    run(compose_train(base + ["algorithm.iterations=4", f"run_dir={tmp_path / 'full'}"]))
    run(compose_train(base + ["algorithm.iterations=2", f"run_dir={tmp_path / 'half'}"]))
    run(
        compose_train(
            base
            + [
                "algorithm.iterations=4",
                f"run_dir={tmp_path / 'resumed'}",
                f"resume={tmp_path / 'half'}",
            ]
        )
    )
    a = final_coefficients(tmp_path / "full" / "checkpoint.pt")
    b = final_coefficients(tmp_path / "resumed" / "checkpoint.pt")
    assert a[0].shape[0] > 0
    torch.testing.assert_close(a[0], b[0], atol=0, rtol=0)
    torch.testing.assert_close(a[1], b[1], atol=0, rtol=0)
    state = load_checkpoint(tmp_path / "resumed")["state"]
    assert state.iteration == 4 and len(state.history) == 4


def test_sigterm_checkpoints_and_resumes(tmp_path):
    args = [
        f"hydra.run.dir={tmp_path / 'run'}",
        "algorithm.iterations=200",
        *TINY,
        "checkpoint_every=1000",
    ]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), *args],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    logs = tmp_path / "run" / "logs" / "scalars" / "train"
    deadline = time.time() + 120
    while time.time() < deadline and not (logs.is_dir() and any(logs.iterdir())):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["interrupted"] and 1 <= summary["iterations"] < 200
    k = summary["iterations"]
    # resuming the interrupted run to k+1 iterations equals an uninterrupted run of k+1
    run(
        compose_train(
            [
                *TINY,
                f"algorithm.iterations={k + 1}",
                f"run_dir={tmp_path / 'resumed'}",
                f"resume={tmp_path / 'run'}",
            ]
        )
    )
    run(compose_train([*TINY, f"algorithm.iterations={k + 1}", f"run_dir={tmp_path / 'full'}"]))
    a = final_coefficients(tmp_path / "full" / "checkpoint.pt")
    b = final_coefficients(tmp_path / "resumed" / "checkpoint.pt")
    torch.testing.assert_close(a[1], b[1], atol=0, rtol=0)


INVALID = [
    ("kernel.lengthscale=-1", "kernel.lengthscale"),
    ("kernel.lengthscale=abc", "kernel.lengthscale"),
    ("kernel.name=polynomial", "kernel.name"),
    ("algorithm.iterations=0", "algorithm.iterations"),
    ("algorithm.iterations=many", "algorithm.iterations"),
    ("algorithm.gamma=1.5", "algorithm.gamma"),
    ("algorithm.step=adam", "algorithm.step"),
    ("algorithm.beta=1.0", "algorithm.beta"),
    ("compression.budget=0", "compression.budget"),
    ("compression.budget=100000", "compression.budget"),
    ("compression.name=pca", "compression.name"),
    ("env.batch_size=0", "env.batch_size"),
    ("device=tpu", "device"),
    ("seed=abc", "seed"),
    ("critic.name=none", "critic.name"),
    ("policy.head=tanh", "policy.head"),
    ("logger.name=wandb", "logger.name"),
    ("algorithm.direction=foo", "algorithm.direction"),
    ("algorithm.max_kl=0", "algorithm.max_kl"),
    ("algorithm.max_kl=-0.1", "algorithm.max_kl"),
    ("algorithm.basis=everything", "algorithm.basis"),
    ("algorithm.basis_size=0", "algorithm.basis_size"),
    ("algorithm.fisher_regularization=0", "algorithm.fisher_regularization"),
    ("algorithm.episodes=some", "algorithm.episodes"),
    ("algorithm.returns=discounted", "algorithm.returns"),
    ("algorithm.basis=samples", "algorithm.basis"),
    ("critic.sweeps=0", "critic.sweeps"),
]


@pytest.mark.parametrize("override, key", INVALID)
def test_invalid_config_rejected_naming_the_key(tmp_path, override, key):
    # a wrong type fails when Hydra composes onto the schema, a bad value in validate()
    with pytest.raises((ValueError, ConfigCompositionException), match=key.replace(".", r"\.")):
        run(compose_train([override, f"run_dir={tmp_path}"]))
    assert not (tmp_path / "checkpoint.pt").exists()


def test_invalid_config_through_train_py_fails_before_training(tmp_path):
    out = train(tmp_path, "kernel.lengthscale=-0.5", check=False)
    assert out.returncode != 0 and "kernel.lengthscale" in out.stderr
    assert not (tmp_path / "checkpoint.pt").exists()


def test_corrupt_or_truncated_checkpoint_gives_a_clear_error(tmp_path):
    run(compose_train([*TINY, "algorithm.iterations=1", f"run_dir={tmp_path / 'ok'}"]))
    good = (tmp_path / "ok" / "checkpoint.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        run(compose_train([*TINY, f"run_dir={tmp_path / 'r'}", f"resume={tmp_path / 'trunc.pt'}"]))
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        run(compose_train([*TINY, f"run_dir={tmp_path / 'r2'}", f"resume={tmp_path / 'missing'}"]))

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    (tmp_path / "evil.pt").write_bytes(
        pickle.dumps({"format": "kernel_rl.checkpoint/1", "x": Evil()})
    )
    with pytest.raises(ValueError, match="not a readable"):
        load_checkpoint(tmp_path / "evil.pt")


def test_evaluate_cli(tmp_path):
    run(compose_train([*TINY, "algorithm.iterations=1", f"run_dir={tmp_path / 'run'}"]))
    cmd = [
        sys.executable,
        "-m",
        "kernel_rl.evaluate",
        f"checkpoint={tmp_path / 'run' / 'checkpoint.pt'}",
        "env=mountain_car",
        "eval.episodes=3",
        f"hydra.run.dir={tmp_path / 'eval'}",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert {"return", "episode_length", "goal_rate"} <= set(metrics)


def test_multi_process_collector_trains(tmp_path):
    """MultiSyncCollector workers get the updated policy through the in-place weight sync."""
    run(
        compose_train(
            [*TINY, "collector=multi_sync", "algorithm.iterations=2", f"run_dir={tmp_path}"]
        )
    )
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["env_steps"] == 2 * 2 * 4 * 60


def test_tensorboard_logger(tmp_path):
    run(
        compose_train(
            [*TINY, "logger=tensorboard", "algorithm.iterations=1", f"run_dir={tmp_path}"]
        )
    )
    assert list((tmp_path / "logs").rglob("events.out.tfevents.*"))


def test_default_training_reaches_the_goal(tmp_path):
    """`python train.py` as it is: the greedy policy reaches the goal from (-0.5, 0)."""
    train(tmp_path, "logger.progress=false")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["eval_steps_to_goal"] is not None, summary
    assert summary["optimal_steps"] == 102 and summary["eval_steps_to_goal"] >= 102


VARIANTS = {
    "online": ["algorithm=online", "algorithm.update_every=20"],
    "mlp-critic": ["critic=mlp"],
    "kernel-critic-gae": ["critic=kernel", "critic.advantage=gae", "critic.sweeps=2"],
    "semi-parametric-reuse": ["policy=semi_parametric", "algorithm.reuse_batches=1"],
    "greedy-auto": ["compression=greedy", "compression.budget=100", "policy.backend=auto"],
    "natural-kl-grid": [
        "algorithm.direction=natural", "algorithm.basis=grid", "algorithm.basis_size=49",
        "algorithm.step=kl", "algorithm.max_kl=0.05",
    ],
    "vanilla-batch-basis": ["algorithm.basis=batch", "algorithm.basis_size=50"],
    "first-episode-discounted": [
        "algorithm.episodes=first", "algorithm.returns=discounted_reward_to_go",
    ],
}  # fmt: skip


@pytest.mark.parametrize("overrides", list(VARIANTS.values()), ids=list(VARIANTS))
def test_algorithm_variants_train(tmp_path, overrides):
    """Every variant trains 2 iterations and changes the policy by a finite, non-zero step."""
    run(compose_train([*TINY, "algorithm.iterations=2", f"run_dir={tmp_path}", *overrides]))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["num_kernels"] > 0
    history = load_checkpoint(tmp_path)["state"].history
    etas = [h["train/eta"] for h in history]  # 0 only where no reward was met yet (online)
    assert all(math.isfinite(e) and e >= 0 for e in etas) and etas[-1] > 0, etas
    if "algorithm.step=kl" in overrides:
        assert all(h["train/kl"] == pytest.approx(0.05, rel=0.1) for h in history)
    state = load_checkpoint(tmp_path)["policy"]["state_dict"]
    coefficients = next(v for k, v in state.items() if k.endswith("function.coefficients"))
    assert torch.isfinite(coefficients).all() and coefficients.abs().sum() > 0


def test_every_complete_episode_feeds_the_gradient(tmp_path):
    """With auto-reset, episodes=all uses every complete episode of a row, episodes=first only
    the first one (the same batch: the collector is seeded from (seed, iteration))."""
    used = {}
    for episodes in ("first", "all"):
        run(compose_train([
            *TINY, "env.max_steps=200", "+env.options.max_steps=40", "algorithm.iterations=1",
            f"algorithm.episodes={episodes}", f"run_dir={tmp_path / episodes}",
        ]))  # fmt: skip
        used[episodes] = load_checkpoint(tmp_path / episodes)["state"].history[0]
    assert used["first"]["train/used_steps"] <= 4 * 40
    assert used["all"]["train/used_steps"] >= 4 * 160
    assert used["all"]["train/episodes"] >= 4 * 4
