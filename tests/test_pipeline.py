"""The training pipeline end to end: configs, train.py, multirun, resume, evaluation, errors."""

import errno
import importlib.util
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from kernel_rl import load_policy, policy_of
from kernel_rl.objectives import KernelRidgeCritic
from kernel_rl.optim import StepRule
from kernel_rl.policy_file import CHECKSUM
from kernel_rl.run import builders, schemas
from kernel_rl.run.checkpoint import load_checkpoint
from kernel_rl.run.cli import CONFIG_DIR, compose_config, route_env_name
from kernel_rl.run.collectors import COLLECTORS
from kernel_rl.run.components import build
from kernel_rl.run.learners import LEARNERS, BatchLearner, FunctionalLearner
from kernel_rl.run.loop import run
from kernel_rl.run.validation import validate

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
GROUPS = ["env", "kernel", "policy", "algorithm", "algorithm/step", "algorithm/direction",
          "critic", "compression", "exploration", "collector", "logger", "debug"]  # fmt: skip
EXPERIMENTS = sorted(p.stem for p in (CONFIGS / "experiment").glob("*.yaml"))


def options(group):
    return sorted(p.stem for p in (CONFIGS / group).glob("*.yaml"))


@pytest.mark.parametrize("group, option", [(g, o) for g in GROUPS for o in options(g)])
def test_every_config_composes_and_instantiates(group, option):
    # the online algorithm has no critic baseline: the default critic=kernel is refused with it;
    # the step rules and directions are tried with the batch algorithm's other defaults; TD3
    # acts on Box actions (the default paper Mountain Car's are discrete)
    extra = {("algorithm", "online"): ["critic=none"], ("env", "gym"): ["env.name=Acrobot-v1"],
             ("algorithm", "td3"): ["env=pendulum"]}  # fmt: skip
    extra = extra.get((group, option), [])
    needs = {("collector", "ray"): "ray", ("logger", "mlflow"): "mlflow"}.get((group, option))
    if needs is not None and importlib.util.find_spec(needs) is None:  # named, before training
        with pytest.raises(ValueError, match=r'pip install -e "\.\[distributed\]"'):
            validate(compose_config([f"{group}={option}"]))
        return
    cfg = validate(compose_config([f"{group}={option}", *extra]))
    env = builders.make_env(cfg, batch_size=2)
    actor = builders.make_actor(cfg, env)
    learner = LEARNERS.get(cfg.algorithm.name)(cfg, actor, env, Path("unused"))
    td = env.rollout(3, actor, break_when_any_done=False)
    assert td.shape == (2, 3)
    assert learner.actor is actor
    if isinstance(learner, FunctionalLearner):
        assert learner.optimizer.function is policy_of(actor).function
    if isinstance(learner, BatchLearner):
        assert learner.loss.actor is actor


@pytest.mark.parametrize(
    "overrides, learner, copies",
    [
        (["env=pendulum"], "sac", 1),  # chosen on training seeds (configs/env/pendulum.yaml)
        (["env.name=InvertedPendulum-v5"], "sac", 1),  # the group that names the id
        (["env=inverted_double_pendulum"], "sac", 1),
        (["env=mountain_car_continuous"], "batch", 4),  # SAC not ahead on training seeds
        (["env=pendulum", "algorithm=batch"], "batch", 64),  # the command line wins
        (["env=cartpole"], "batch", 16),
        (["env=cartpole", "algorithm=sac"], "sac", 1),  # the copies follow the learner
        (["env=pendulum", "algorithm=sac", "algorithm.env_copies=3"], "sac", 3),
        (["env=pendulum", "env.batch_size=8"], "sac", 8),
        (["env=gym", "env.name=Pendulum-v1"], "batch", 16),  # no group, no evidence: batch
        ([], "batch", 256),  # the paper's Mountain Car keeps its own
    ],
)
def test_an_env_group_chooses_its_learner_and_the_env_copies_follow_it(overrides, learner, copies):
    cfg = validate(compose_config(overrides))
    assert (cfg.algorithm.name, cfg.env.batch_size) == (learner, copies)
    assert (cfg.critic.name == "none") == (learner == "sac")  # the learner's own groups


@pytest.mark.parametrize(
    "overrides, hidden",
    [
        (["env=inverted_double_pendulum"], []),  # f + linear, chosen on training seeds
        (["env.name=InvertedDoublePendulum-v5"], []),
        (["env=inverted_double_pendulum", "policy=kernel"], None),  # the command line wins
        (["env=pendulum"], None),  # tied there: f alone
    ],
)
def test_an_env_group_chooses_its_actor(overrides, hidden):
    cfg = validate(compose_config(overrides))
    assert cfg.policy.parametric_hidden == hidden


@pytest.mark.parametrize("experiment", EXPERIMENTS)
@pytest.mark.parametrize("critic", ["none", "mlp", "kernel"])
def test_experiments_compose(experiment, critic):
    """Experiments leave the other groups swappable (a critic sets the baseline it needs; the
    portfolio experiments pick the reference baseline, which a critic replaces by name)."""
    overrides = [f"experiment={experiment}", f"critic={critic}"]
    if experiment.startswith("portfolio") and critic != "none":
        with pytest.raises(ValueError, match="algorithm.baseline=reference with critic="):
            validate(compose_config(overrides))
        overrides.append("algorithm.baseline=critic")
    cfg = validate(compose_config(overrides))
    assert cfg.algorithm.iterations >= 1
    assert (cfg.algorithm.baseline == "critic") == (critic != "none")


#: each experiment's step rule and radius, as measured (the defaults elsewhere: kl, max_kl 0.2)
MEASURED_STEPS = {
    "mountain_car_paper": ("KLStep", "max_kl", 0.5),
    "mountain_car_gym": ("KLStep", "max_kl", 0.1),
    "portfolio_paper": ("NormDecayStep", "delta", 2.0),
    "portfolio_log": ("NormDecayStep", "delta", 2.0),
}


def test_every_experiment_names_its_measured_step():
    assert sorted(MEASURED_STEPS) == EXPERIMENTS


@pytest.mark.parametrize("experiment", EXPERIMENTS)
@pytest.mark.parametrize("step", options("algorithm/step"))
def test_experiments_keep_their_radius_and_any_step_rule_replaces_it(experiment, step):
    """Each experiment was measured with its own step rule and radius (a step config that
    extends the rule's, e.g. kl_wide); another step rule from the command line replaces the
    experiment's, none of its keys leaking in (an experiment that set ``algorithm.step.delta``
    itself broke every ``algorithm/step=kl`` on it)."""
    assert compose_config([]).algorithm.step.max_kl == 0.2
    rule, key, value = MEASURED_STEPS[experiment]
    own = compose_config([f"experiment={experiment}"]).algorithm.step
    assert own._target_.endswith(rule) and own[key] == value
    cfg = validate(compose_config([f"experiment={experiment}", f"algorithm/step={step}"]))
    assert cfg.algorithm.step == compose_config([f"algorithm/step={step}"]).algorithm.step
    actor = builders.make_actor(cfg, builders.make_env(cfg, batch_size=2))
    builders.make_optimizer(cfg, actor, torch.Generator().manual_seed(0))  # the rule is built


def train(tmp_path, *overrides, check=True, timeout=300):
    cmd = [sys.executable, str(ROOT / "train.py"), f"hydra.run.dir={tmp_path}", *overrides]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=tmp_path)
    if check:
        assert out.returncode == 0, out.stderr[-3000:]
    return out


@pytest.mark.parametrize("experiment", EXPERIMENTS)
def test_two_iterations_per_experiment_through_train_py(tmp_path, experiment, test_size):
    train(tmp_path, f"experiment={experiment}", "algorithm.iterations=2", *test_size, "plots=true")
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
    if experiment.startswith("portfolio"):  # paired gains over the references on the same paths
        assert {"sharpe", "log_wealth", "baselines", "paired"} <= set(summary)
        assert {"buy_and_hold", "best_fixed", "merton"} <= set(summary["baselines"])
        for gains in summary["paired"].values():
            for g in gains.values():
                assert g["ci_low"] <= g["mean"] <= g["ci_high"]
    load_policy(summary["checkpoint"])  # the checkpoint opens as a policy


@pytest.mark.parametrize(
    "fixed_run_dir", [pytest.param(False, marks=pytest.mark.slow), True]
)  # (the sweep's own run_dir by default; Hydra's sweep dir on demand: 20 s each)
def test_multirun_two_jobs(tmp_path, test_size, fixed_run_dir):
    """Both jobs' results survive, also with one run_dir for the sweep (run_dir/<job number>)."""
    cmd = [
        sys.executable,
        str(ROOT / "train.py"),
        "-m",
        "seed=0,1",
        "algorithm.iterations=1",
        *test_size,
        f"hydra.sweep.dir={tmp_path}",
        "hydra/launcher=joblib_local",
        *([f"run_dir={tmp_path / 'fixed'}"] if fixed_run_dir else []),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    summaries = sorted((tmp_path / "fixed" if fixed_run_dir else tmp_path).glob("*/summary.json"))
    assert len(summaries) == 2
    seeds = {OmegaConf.load(p.parent / "config.yaml").seed for p in summaries}
    assert seeds == {0, 1}
    # two parallel jobs share the cores instead of oversubscribing them
    threads = {json.loads(p.read_text())["threads"] for p in summaries}
    assert threads == {max(1, (os.cpu_count() or 1) // 2)}


def final_coefficients(checkpoint):
    actor = load_policy(checkpoint)
    f = policy_of(actor).function
    return f.active_centres.clone(), f.active_coefficients.clone()


def test_resumed_run_equals_uninterrupted(tmp_path, train_cfg):
    base = ["compression.budget=150", "policy.capacity=300", "algorithm.reuse_batches=1"]
    base.append("algorithm/step=kl_adaptive")  # its radius is part of the state
    run(train_cfg(*base, "algorithm.iterations=4", run="full"))
    run(train_cfg(*base, "algorithm.iterations=2", run="half"))
    run(train_cfg(*base, "algorithm.iterations=4", f"resume={tmp_path / 'half'}", run="resumed"))
    a = final_coefficients(tmp_path / "full" / "checkpoint.pt")
    b = final_coefficients(tmp_path / "resumed" / "checkpoint.pt")
    assert a[0].shape[0] > 0
    torch.testing.assert_close(a[0], b[0], atol=0, rtol=0)
    torch.testing.assert_close(a[1], b[1], atol=0, rtol=0)
    full_ckpt, resumed_ckpt = (load_checkpoint(tmp_path / r) for r in ("full", "resumed"))
    for part in ("policy", "critic"):  # every buffer, the normaliser's declared box included
        if part == "policy":
            a_state, b_state = full_ckpt[part]["state_dict"], resumed_ckpt[part]["state_dict"]
        else:
            a_state, b_state = full_ckpt["learner"][part], resumed_ckpt["learner"][part]
        assert a_state.keys() == b_state.keys()
        for k in a_state:
            torch.testing.assert_close(a_state[k], b_state[k], atol=0, rtol=0, msg=k)
    bounded = [v for k, v in resumed_ckpt["policy"]["state_dict"].items() if "bounded" in k]
    assert len(bounded) == 1 and bounded[0].all()  # Mountain Car's box: both dimensions
    state = resumed_ckpt["state"]
    assert state.iteration == 4 and len(state.history) == 4
    full = load_checkpoint(tmp_path / "full")["state"].history
    assert [h["train/max_kl"] for h in state.history] == [h["train/max_kl"] for h in full]


@pytest.mark.parametrize("env", ["mountain_car", "portfolio"])
def test_an_online_run_resumes_mid_episode_bit_identical(tmp_path, train_cfg, env):
    """``algorithm=online``'s episodes run across batches: its checkpoint holds the traces, the
    env copies' mid-episode state and the collector's next step, so 2 + a resume to 4 iterations
    equal 4 (on Mountain Car, 60-step episodes cut by 20-step batches; on the portfolio env)."""
    base = [f"env={env}", "algorithm=online", "algorithm.update_every=20", "seed=5"]
    run(train_cfg(*base, "algorithm.iterations=4", run="full"))
    run(train_cfg(*base, "algorithm.iterations=2", run="half"))
    half = load_checkpoint(tmp_path / "half")
    assert half["episodes"] is not None and int(half["episodes"]["env"]["steps"].max()) > 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no "episodes restart" warning
        run(
            train_cfg(*base, "algorithm.iterations=4", f"resume={tmp_path / 'half'}", run="resumed")
        )
    full, resumed = (load_checkpoint(tmp_path / r) for r in ("full", "resumed"))
    for k, v in full["policy"]["state_dict"].items():
        torch.testing.assert_close(resumed["policy"]["state_dict"][k], v, atol=0, rtol=0, msg=k)
    for k, v in full["learner"]["traces"].items():
        torch.testing.assert_close(resumed["learner"]["traces"][k], v, atol=0, rtol=0, msg=k)
    assert policy_of(load_policy(tmp_path / "full")).function.num_kernels > 0


def test_episodes_that_cannot_be_saved_restart_on_resume_with_a_warning(tmp_path, train_cfg):
    """A gymnasium env keeps its state to itself: the checkpoint holds no episodes and the
    resume says that the interrupted ones restart."""
    base = ["env=cartpole", "algorithm=online", "algorithm.update_every=20", "critic=none"]
    run(train_cfg(*base, "algorithm.iterations=1", run="half"))
    assert load_checkpoint(tmp_path / "half")["episodes"] is None
    with pytest.warns(UserWarning, match="episodes in progress were not saved"):
        run(train_cfg(*base, "algorithm.iterations=2", f"resume={tmp_path / 'half'}", run="r"))


def test_a_checkpoint_of_the_first_format_resumes_as_if_uninterrupted(tmp_path, train_cfg):
    """Files written before learners owned their parts (format 1: the critic, optimizers,
    generator and replay store at the top level; every learner's keys in one algorithm node)
    resume: 1 + 1 iterations equal 2."""
    base = ["compression.budget=150", "policy.capacity=300", "critic.stored_batches=1"]
    run(train_cfg(*base, "algorithm.iterations=2", run="full"))
    run(train_cfg(*base, "algorithm.iterations=1", run="old"))
    path = tmp_path / "old" / "checkpoint.pt"
    obj = torch.load(path, weights_only=True)
    del obj[CHECKSUM]  # (format 1 had none)
    obj.update(obj.pop("learner"))
    obj["replay"] = [r["__tensordict__"] for r in obj["replay"]]
    obj["format"] = "kernel_rl.run.checkpoint/1"
    obj["config"]["algorithm"].update(trace_decay=0.95, update_every=50)  # online's, then
    torch.save(obj, path)
    run(train_cfg(*base, "algorithm.iterations=2", f"resume={tmp_path / 'old'}", run="new"))
    for a, b in zip(*(final_coefficients(tmp_path / r / "checkpoint.pt") for r in ("full", "new")),
                    strict=True):  # fmt: skip
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_a_run_killed_before_its_first_checkpoint_is_no_dead_end(tmp_path, train_cfg):
    """The first checkpoint comes at the first iteration's end, whatever checkpoint_every says;
    a run directory holding only its config (a kill before that) is reused by a fresh run, or
    resumed as a fresh start of its config, warned."""
    seen = []
    run(train_cfg("algorithm.iterations=2", "checkpoint_every=100", run="a"),
        on_iteration=lambda actor, state: seen.append((tmp_path / "a" / "checkpoint.pt").exists()))  # fmt: skip
    assert seen == [True, True]
    for name in ("b", "c"):  # killed before iteration 1 ended: its config.yaml alone
        (tmp_path / name).mkdir()
        OmegaConf.save(train_cfg(run=name), tmp_path / name / "config.yaml")
    run(train_cfg("algorithm.iterations=1", run="b"))
    with pytest.warns(UserWarning, match="before its first checkpoint"):
        run(train_cfg("algorithm.iterations=1", f"resume={tmp_path / 'c'}", run="c"))
    for name in ("b", "c"):
        assert load_checkpoint(tmp_path / name)["state"].iteration == 1


@pytest.mark.parametrize(
    "code, cause",
    [(errno.ENOSPC, "no space left"), (errno.EFBIG, "size limit"), (errno.EACCES, "permission")],
)
def test_a_storage_fault_names_the_run_dir_and_keeps_the_last_checkpoint(
    tmp_path, train_cfg, monkeypatch, code, cause
):
    """A write that fails for want of space, a size limit or a permission is a StorageError
    naming the run directory, the cause and the command that goes on; the last good checkpoint
    stays (a checkpoint is renamed into place), and the resume works once the cause is gone.
    The first checkpoint is written before any training: a run that cannot write one stops
    there, and its directory is reused."""
    from kernel_rl.run import checkpoint as ck
    from kernel_rl.run.rundir import StorageError

    save, saves = ck.atomic_save, []

    def failing(fail_at):
        def write(obj, path):
            saves.append(path)
            if len(saves) == fail_at:
                raise OSError(code, os.strerror(code), str(path))
            return save(obj, path)

        return write

    monkeypatch.setattr(ck, "atomic_save", failing(3))  # iteration 0, 1, then 2 fails
    cfg = train_cfg("algorithm.iterations=3", "checkpoint_every=1")
    with pytest.raises(StorageError, match=f"run_dir={tmp_path}: .*{cause}.*resume={tmp_path}"):
        run(cfg)
    assert load_checkpoint(tmp_path)["state"].iteration == 1
    monkeypatch.setattr(ck, "atomic_save", save)
    run(train_cfg("algorithm.iterations=3", f"resume={tmp_path}"))
    assert load_checkpoint(tmp_path)["state"].iteration == 3
    saves.clear()
    monkeypatch.setattr(ck, "atomic_save", failing(1))
    fresh = train_cfg("algorithm.iterations=1", run="fresh")
    with pytest.raises(StorageError, match="no checkpoint was written.*run it again"):
        run(fresh)
    monkeypatch.setattr(ck, "atomic_save", save)
    run(fresh)  # the directory (its config alone) is reused
    assert load_checkpoint(tmp_path / "fresh")["state"].iteration == 1


def test_sigterm_checkpoints_and_resumes(tmp_path, train_cfg, test_size):
    args = [
        f"hydra.run.dir={tmp_path / 'run'}",
        "algorithm.iterations=200",
        *test_size,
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
    run(train_cfg(f"algorithm.iterations={k + 1}", f"resume={tmp_path / 'run'}", run="resumed"))
    run(train_cfg(f"algorithm.iterations={k + 1}", run="full"))
    a = final_coefficients(tmp_path / "full" / "checkpoint.pt")
    b = final_coefficients(tmp_path / "resumed" / "checkpoint.pt")
    torch.testing.assert_close(a[1], b[1], atol=0, rtol=0)


INVALID = [
    ("kernel.lengthscale=-1", "kernel.lengthscale"),
    ("kernel.lengthscale=abc", "kernel.lengthscale"),
    ("kernel._target_=kernel_rl.rkhs.kernels.Polynomial", "kernel._target_"),
    ("kernel._target_=torch.nn.Linear", "kernel._target_"),
    ("+kernel.nu=0.5", "kernel_rl.rkhs.kernels.RBFKernel"),  # RBF takes no nu
    ("algorithm.iterations=0", "algorithm.iterations"),
    ("algorithm.iterations=many", "algorithm.iterations"),
    ("algorithm.gamma=1.5", "algorithm.gamma"),
    ("algorithm/step=adam", "algorithm/step"),
    ("algorithm.trace_decay=1.0", "algorithm.trace_decay"),
    ("compression.budget=0", "compression.budget"),
    ("compression.budget=100000", "compression.budget"),
    ("compression.name=pca", "compression.name"),
    ("env.batch_size=0", "env.batch_size"),
    ("device=tpu", "device"),
    ("seed=abc", "seed"),
    ("critic.name=none", "critic.name"),
    ("policy.head=tanh", "policy.head"),
    ("logger.name=wandb", "logger.name"),
    ("algorithm/direction=foo", "algorithm/direction"),
    ("algorithm.step.max_kl=0", "algorithm.step.max_kl"),
    ("algorithm.step.max_kl=-0.1", "algorithm.step.max_kl"),
    ("algorithm/step=kl_adaptive algorithm.step.kl_growth=0.5", "algorithm.step.kl_growth"),
    ("algorithm/step=kl_adaptive algorithm.step.kl_span=0", "algorithm.step.kl_span"),
    ("algorithm/step=trust", "algorithm/step"),
    ("algorithm.step=norm", "algorithm/step=<name>"),  # the flat syntax of before
    ("algorithm/step=constant +algorithm.step.delta=1", "algorithm.step.delta"),
    ("algorithm.basis=everything", "algorithm.basis"),
    ("algorithm.basis_size=0", "algorithm.basis_size"),
    ("algorithm.direction.fisher_regularization=0", "algorithm.direction.fisher_regularization"),
    ("algorithm.episodes=some", "algorithm.episodes"),
    ("algorithm.returns=discounted", "algorithm.returns"),
    ("algorithm.basis=samples", "algorithm.basis"),
    ("critic.sweeps=0", "critic.sweeps"),
    # finiteness and ranges (issue [reliable])
    ("algorithm/step=norm algorithm.step.delta=inf", "algorithm.step.delta"),
    ("compression.eps=nan", "compression.eps"),
    ("algorithm.regularization=nan", "algorithm.regularization"),
    ("algorithm/step=decay algorithm.step.decay_power=nan", "algorithm.step.decay_power"),
    ("algorithm.entropy_coef=nan", "algorithm.entropy_coef"),
    ("algorithm.entropy_coef=inf", "algorithm.entropy_coef"),
    ("policy.init_log_std=nan", "policy.init_log_std"),
    ("kernel.lengthscale=1e-30", "kernel.lengthscale"),
    ("kernel.lengthscale=fil", "kernel.lengthscale"),
    ("kernel.lengthscale=[0.1,nan]", "kernel.lengthscale"),
    ("critic.lr=nan", "critic.lr"),
    ("seed=-1", "seed"),
    ("eval.seed=-1", "eval.seed"),
    ("device=cudaX", "device"),
    ("env.eval_name=nope", "env.eval_name"),
    ("env.name=nope", "env.name"),
    ("env.batch_size=1", "env.batch_size"),  # step rejection needs >= 2 episodes per batch
    ("+algorithm.gama=0.9", "algorithm.gama"),  # unknown keys, e.g. a typo added with +
    ("+critic.lrr=0.1", "critic.lrr"),
    ("+env.options.bogus=1", "env.options.bogus"),  # an option the env does not take
    ("+env.eval_options.strt=fixed", "env.eval_options.strt"),
    ("env=portfolio +env.options.noise='false'", "env.options.noise"),  # a string, not a bool
    # envs are checked before training: built by gymnasium, 1-D Box observations, train = eval
    ("env=cartpole +env.options.bogus=1", "env.options: gymnasium could not build CartPole-v1"),
    ("env=pendulum env.eval_name=CartPole-v1", "env.eval_name=CartPole-v1 does not match"),
    ("env=cartpole env.name=FrozenLake-v1", "1-D Box observation"),
    ("env=portfolio +env.options.sigma_v=1e6", "sigma_v sqrt"),  # physical ranges: inf Sharpe
    ("env=portfolio env.options.dt=1e-9", "dt must be >= 1e-5"),  # a 1e9-step burn-in
    ("+env.options.dt=nan", "env.options.dt"),
    ("critic=mlp algorithm=online", "algorithm=online"),
    ("algorithm.baseline=median", "algorithm.baseline"),
    ("algorithm=online algorithm.baseline=mean", "algorithm.baseline"),
    # the default env (Mountain Car) has no reference strategy to subtract
    ("algorithm.baseline=reference critic=none", "algorithm.baseline=reference"),
]


@pytest.mark.parametrize("override, key", INVALID)
def test_invalid_config_rejected_naming_the_key(tmp_path, override, key, train_cfg):
    # a wrong type fails when Hydra composes onto the schema, a bad value in validate()
    with pytest.raises((ValueError, ConfigCompositionException), match=key.replace(".", r"\.")):
        run(train_cfg(*override.split(), test_size=False))
    assert not (tmp_path / "checkpoint.pt").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a CPU-only torch")
@pytest.mark.parametrize("d", [1, 2, 3, 6])
def test_fill_lengthscale_follows_the_dimension(train_cfg, d):
    """kernel.lengthscale=fill: 2.5 / basis_size^(1/d) (0.1 for d = 2 and 625 kernels), for the
    policy's kernel and the critic's (null: the kernel group's); a number stays as given."""
    cfg = validate(train_cfg("algorithm.basis_size=625"))
    assert cfg.kernel.lengthscale == "fill"
    kernel = builders.make_kernel(cfg, observation_dim=d)
    assert float(kernel.lengthscale) == pytest.approx(2.5 / 625 ** (1 / d), rel=1e-6)
    default = builders.make_kernel(validate(train_cfg()), observation_dim=2)
    assert float(default.lengthscale) == pytest.approx(0.1, rel=1e-7)
    given = validate(train_cfg("kernel.lengthscale=0.3"))
    assert float(builders.make_kernel(given, observation_dim=d).lengthscale) == pytest.approx(0.3)


def test_cuda_on_a_cpu_only_torch_is_refused(train_cfg):
    with pytest.raises(ValueError, match="device=cuda, but this torch build"):
        run(train_cfg("device=cuda"))


def test_lengthscale_of_the_wrong_dimension_names_the_key(train_cfg):
    with pytest.raises(ValueError, match=r"kernel\.lengthscale has 3 values .* d=2"):
        run(train_cfg("kernel.lengthscale=[0.1,0.2,0.3]"))


def test_a_missing_hydra_plugin_names_its_extra(monkeypatch):
    from kernel_rl.run import cli

    monkeypatch.setattr(cli.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(
        ValueError, match=r'hydra_submitit_launcher .*pip install -e "\.\[distributed\]"'
    ):
        cli.check_plugins(["-m", "hydra/launcher=slurm"])
    cli.check_plugins(["seed=1", "hydra/launcher=joblib_local"])  # joblib: a core dependency


@pytest.mark.parametrize(
    ("overrides", "group"),
    [
        (["env.name=CartPole-v1"], "cartpole"),  # the group that names it
        (["env.name=LunarLander-v3", "seed=1"], "gym"),  # no group of its own
        (["env=acrobot", "env.name=CartPole-v1"], None),  # a group chosen: as given
        (["experiment=mountain_car_paper", "env.name=mountain_car"], None),
        (["env.name=CartPole-v1,Acrobot-v1"], None),  # a sweep over names: as given
        (["env.name=mountain_car"], None),  # the default group's own env
    ],
)
def test_an_env_name_alone_takes_its_group_not_the_default_groups_options(overrides, group):
    """``env.name=<id>`` without ``env=``: the paper Mountain Car's options (``num_actions``,
    ``start``, ...) would reach the other env, so the id's own group (or ``gym``) is chosen."""
    routed = route_env_name(overrides)
    assert routed == (overrides if group is None else [f"env={group}", *overrides])
    if group == "cartpole":
        cfg = validate(compose_config(overrides))
        assert cfg.env.name == "CartPole-v1" and not cfg.env.options
        assert cfg.env.batch_size == compose_config(["env=cartpole"]).env.batch_size


def test_an_env_name_alone_trains_that_env_through_train_py(tmp_path):
    out = train(tmp_path, "env.name=CartPole-v1", "--cfg", "job")
    assert "name: CartPole-v1" in out.stdout and "num_actions" not in out.stdout
    # a group chosen with another env's name keeps that group's options: refused, with the fix
    out = train(tmp_path, "env=mountain_car", "env.name=CartPole-v1", check=False)
    assert out.returncode != 0 and "env=gym env.name=CartPole-v1" in out.stderr


def test_train_py_is_quiet_but_for_warnings_unless_hydra_verbose_names_torchrl(tmp_path):
    """torchrl's INFO lines (a gymnasium env's spec check) only with hydra.verbose=torchrl."""
    args = ("debug=tiny", "env=pendulum", "algorithm=batch", "algorithm.iterations=1")
    for run_dir in ("quiet", "verbose"):
        (tmp_path / run_dir).mkdir()
    out = train(tmp_path / "quiet", *args)
    assert "[torchrl][INFO]" not in out.stdout + out.stderr
    out = train(tmp_path / "verbose", *args, "hydra.verbose=torchrl")
    assert "check_env_specs succeeded" in out.stdout + out.stderr


def test_invalid_config_through_train_py_fails_before_training(tmp_path):
    out = train(tmp_path, "kernel.lengthscale=-0.5", check=False)
    assert out.returncode != 0 and "kernel.lengthscale" in out.stderr
    assert not (tmp_path / "checkpoint.pt").exists()


def test_corrupt_or_truncated_checkpoint_gives_a_clear_error(tmp_path, train_cfg):
    run(train_cfg("algorithm.iterations=1", run="ok"))
    good = (tmp_path / "ok" / "checkpoint.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match=r"trunc\.pt is truncated"):
        run(train_cfg(f"resume={tmp_path / 'trunc.pt'}", run="r"))
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(ValueError, match="is empty"):
        load_checkpoint(tmp_path / "empty.pt")
    (tmp_path / "notes.pt").write_text("hello")
    with pytest.raises(ValueError, match="not a kernel_rl file"):
        load_checkpoint(tmp_path / "notes.pt")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        run(train_cfg(f"resume={tmp_path / 'missing'}", run="r2"))

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    (tmp_path / "evil.pt").write_bytes(
        pickle.dumps({"format": "kernel_rl.run.checkpoint/1", "x": Evil()})
    )
    with pytest.raises(ValueError, match="would run code") as refused:
        load_checkpoint(tmp_path / "evil.pt")
    assert "weights_only" not in str(refused.value)


@pytest.mark.parametrize("target", ["run/checkpoint.pt", "run"])  # a file, or the run dir
def test_evaluate_cli(tmp_path, train_cfg, target):
    run(train_cfg("algorithm.iterations=1", run="run"))
    cmd = [
        sys.executable,
        "-m",
        "kernel_rl.evaluate",
        f"checkpoint={tmp_path / target}",
        "env=mountain_car",
        "eval.episodes=3",
        f"hydra.run.dir={tmp_path / 'eval'}",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    metrics = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert {"return", "episode_length", "goal_rate"} <= set(metrics)


def test_evaluate_cli_routes_an_env_name_to_its_group(tmp_path, train_cfg):
    """``env.name=Pendulum-v1`` alone picks the env group that names it, as ``train.py`` does
    (the default group's Mountain Car options would not fit Pendulum)."""
    run(train_cfg("env=pendulum", "algorithm=batch", "algorithm.iterations=1", run="run"))
    cmd = [sys.executable, "-m", "kernel_rl.evaluate", f"checkpoint={tmp_path / 'run'}",
           "env.name=Pendulum-v1", "eval.episodes=2", f"hydra.run.dir={tmp_path / 'eval'}"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    assert json.loads((tmp_path / "eval" / "eval.json").read_text())["env"] == "Pendulum-v1"


def test_multi_process_collector_trains(tmp_path, train_cfg):
    """MultiSyncCollector workers get the updated policy through the in-place weight sync."""
    run(train_cfg("collector=multi_sync", "algorithm.iterations=2"))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["env_steps"] == 2 * 2 * 4 * 60


def test_tree_backed_workers_follow_the_weight_sync(train_cfg):
    """A multi-process worker's policy with the kd-tree backend evaluates the synced terms,
    not a tree cached before the in-place sync."""
    cfg = validate(
        train_cfg("collector=multi_sync", "collector.num_workers=1", "policy.backend=tree",
                  "policy.atol=0")
    )  # fmt: skip
    env = builders.make_env(cfg)
    actor = builders.make_actor(cfg, env)
    f = policy_of(actor).function
    g = torch.Generator().manual_seed(0)

    def terms():
        return torch.rand(40, 2, generator=g) * 2 - 1, torch.randn(40, f.output_dim, generator=g)

    f.assign_(*terms())
    collector = COLLECTORS.get("multi_sync").make(cfg, env, actor, frames=20, reset_each=True)
    try:
        batches = iter(collector)
        next(batches)
        f.assign_(*terms())  # same number of kernels, new values
        collector.update_policy_weights_()
        batch = next(batches).reshape(-1)
    finally:
        collector.shutdown()
    f.backend = "dense"
    with torch.no_grad():
        expected = actor.get_dist(batch.select("observation")).log_prob(batch["action"])
    torch.testing.assert_close(batch["action_log_prob"], expected, atol=1e-4, rtol=1e-4)


def test_tensorboard_logger(tmp_path, train_cfg):
    run(train_cfg("logger=tensorboard", "algorithm.iterations=1"))
    assert list((tmp_path / "logs").rglob("events.out.tfevents.*"))


#: the default run's greedy steps to the goal depend on the host's float ordering (the learner is
#: chaotic): 104 on this project's Intel hosts, 109 on an AMD one (docs/measurements.md). The
#: near-optimal target (1.05 x 102 = 107) is a benchmark's, not a test's; a test asserts 1.1 x.
DEFAULT_STEPS_BOUND = 1.1


@pytest.mark.slow  # the full default run (~75 s): an experiment check, with the benchmarks
def test_default_training_reaches_the_goal_within_10_percent_of_the_optimum(tmp_path):
    """`python train.py` as it is: the greedy policy reaches the goal from (-0.5, 0) within
    1.1 x the optimal 102 steps, in the configured 8 iterations."""
    # the full default run (70-76 s on 2 idle cores, 2026-12-23): a hang guard, not a speed
    # limit; on a loaded host it took over 300 s (2026-12-21, two benchmarks on the 2 cores)
    train(tmp_path, "logger.progress=false", timeout=1200)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["optimal_steps"] == 102 and summary["iterations"] == 8, summary
    steps = summary["eval_steps_to_goal"]
    assert steps is not None and 102 <= steps <= DEFAULT_STEPS_BOUND * 102, summary


VARIANTS = {
    "online": ["algorithm=online", "critic=none", "algorithm.update_every=20"],
    "mlp-critic": ["critic=mlp"],
    "kernel-critic-gae": ["critic=kernel", "critic.advantage=gae", "critic.sweeps=2"],
    "semi-parametric-reuse": ["policy=semi_parametric", "algorithm.reuse_batches=1"],
    "greedy-auto": ["compression=greedy", "compression.budget=100", "policy.backend=auto"],
    "grid-rtol": ["policy.backend=grid", "policy.atol=0", "policy.rtol=1e-3"],
    "natural-kl-grid": [
        "algorithm/direction=natural", "algorithm.basis=grid", "algorithm.basis_size=49",
        "algorithm/step=kl", "algorithm.step.max_kl=0.05",
    ],
    "vanilla-batch-basis": ["algorithm.basis=batch", "algorithm.basis_size=50"],
    "landmarks-basis": ["algorithm.basis=landmarks", "algorithm.basis_size=50"],
    "epochs": ["algorithm.epochs=3", "algorithm.importance=per_step", "algorithm.max_total_kl=0.6"],
    "first-episode-discounted": [
        "algorithm.episodes=first", "algorithm.returns=discounted_reward_to_go",
    ],
}  # fmt: skip


@pytest.mark.parametrize(
    "overrides",
    [
        ["algorithm.epochs=2"],
        ["algorithm.epochs=2", "algorithm.importance=per_step", "algorithm/step=norm"],
    ],
)
def test_epochs_need_a_kl_step_and_per_step_ratios(overrides):
    with pytest.raises(ValueError, match="algorithm.epochs=2 with algorithm.step="):
        validate(compose_config(overrides))


@pytest.mark.parametrize("overrides", list(VARIANTS.values()), ids=list(VARIANTS))
def test_algorithm_variants_train(tmp_path, overrides, train_cfg):
    """Every variant trains 2 iterations and changes the policy by a finite, non-zero step (no
    step rejection, which may leave a step at 0 by design)."""
    reject = [] if "algorithm=online" in overrides else ["algorithm.reject_worse=false"]
    run(train_cfg("algorithm.iterations=2", *reject, *overrides))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["iterations"] == 2 and summary["num_kernels"] > 0
    history = load_checkpoint(tmp_path)["state"].history
    etas = [h["train/eta"] for h in history]  # 0 only where no reward was met yet (online)
    assert all(math.isfinite(e) and e >= 0 for e in etas) and etas[-1] > 0, etas
    if "algorithm/step=kl" in overrides:
        assert all(h["train/kl"] == pytest.approx(0.05, rel=0.1) for h in history)
    if "algorithm.epochs=3" in overrides:  # a second step per batch, up to the total radius
        assert all(2 <= h["train/epochs"] <= 3 for h in history), history
        assert all(h["train/anchor_kl"] <= 0.6 for h in history), history
    state = load_checkpoint(tmp_path)["policy"]["state_dict"]
    coefficients = next(v for k, v in state.items() if k.endswith("function.coefficients"))
    assert torch.isfinite(coefficients).all() and coefficients.abs().sum() > 0


def test_a_rejected_step_restores_the_policy_it_started_from(tmp_path, train_cfg, monkeypatch):
    """reject_worse: when the batch after a step is judged worse, the policy goes back exactly to
    the one before that step (f and the Gaussian head's log-std), and no step is taken: the batch
    of iteration 3 judges step 2, so the policy after 3 iterations is the one after 1."""
    calls = []
    judge = StepRule.assess

    def assess(self, returns):
        out = judge(self, returns)
        calls.append(out)
        return {**out, "rejected": 1.0} if len(calls) == 3 else out

    monkeypatch.setattr(StepRule, "assess", assess)
    fits = []
    fit_critic = BatchLearner.fit_critic
    monkeypatch.setattr(
        BatchLearner, "fit_critic", lambda self, *a: fits.append(1) or fit_critic(self, *a)
    )
    overrides = [
        "env=pendulum",
        "algorithm=batch",
        "env.max_steps=20",
        "algorithm.reject_worse=true",
    ]
    run(train_cfg(*overrides, "algorithm.iterations=1", run="one"))
    calls.clear(), fits.clear()
    run(train_cfg(*overrides, "algorithm.iterations=3", run="three"))  # iteration 3 rejects
    one, three = (load_checkpoint(tmp_path / r) for r in ("one", "three"))
    for key, value in one["policy"]["state_dict"].items():
        torch.testing.assert_close(three["policy"]["state_dict"][key], value, atol=0, rtol=0)
    assert three["state"].history[-1]["train/eta"] == 0.0 and len(calls) == 3
    assert len(fits) == 2  # the rejected policy's batch fits no critic


@pytest.mark.parametrize("basis", ["fresh", "shared", "policy"])
def test_the_critic_regresses_on_the_stored_batches_too(tmp_path, train_cfg, monkeypatch, basis):
    """critic.stored_batches=1: from the second iteration on, the kernel critic's regression
    holds the stored batch's samples beside the new batch's (every step is valid: no terminal);
    its two sweeps per iteration each draw a design (critic.basis=fresh), or share one (shared,
    policy: one ``fitter``, refitted twice)."""
    sizes, refits = [], []
    fitter = KernelRidgeCritic.fitter

    def recording(self, obs, generator=None, design=None, hold=None):
        sizes.append(obs.shape[0])
        refit = fitter(self, obs, generator, design, hold)

        def counted(target):
            refits.append(target.shape[0])
            return refit(target)

        return counted

    monkeypatch.setattr(KernelRidgeCritic, "fitter", recording)
    run(train_cfg("env=pendulum", "algorithm=batch", "env.max_steps=20", "critic.sweeps=2",
                  "critic.stored_batches=1", "algorithm.iterations=3",
                  f"critic.basis={basis}"))  # fmt: skip
    per_iteration = [4 * 20, 2 * 4 * 20, 2 * 4 * 20]
    assert refits == [n for n in per_iteration for _ in range(2)]
    assert sizes == (refits if basis == "fresh" else per_iteration)


@pytest.mark.parametrize("basis", ["fresh", "shared", "policy"])
def test_one_design_per_iteration_with_the_policys_basis(tmp_path, train_cfg, monkeypatch, basis):
    """critic.basis=policy: the critic's sweeps and the natural direction read one design per
    iteration (the policy's grid), so its kernel design is evaluated once; the critic is fitted
    on the policy's basis. A fresh basis builds one design per sweep plus the direction's, a
    shared one two."""
    from kernel_rl.rkhs import design as design_module

    built = []
    init = design_module.Design.__init__

    def counting(self, kernel, samples, basis_, *args, **kwargs):
        built.append(basis_.shape[0])
        init(self, kernel, samples, basis_, *args, **kwargs)

    monkeypatch.setattr(design_module.Design, "__init__", counting)
    cfg = train_cfg("env.max_steps=30", "critic.sweeps=3", "algorithm.iterations=2",
                    "algorithm.basis_size=49", "algorithm.reject_worse=false",
                    f"critic.basis={basis}")  # fmt: skip
    run(cfg)
    per_iteration = {"fresh": 3 + 1, "shared": 1 + 1, "policy": 1}[basis]
    assert len(built) == 2 * per_iteration
    if basis == "policy":
        assert built == [49, 49]  # the 7 x 7 grid of algorithm.basis=auto in d = 2
        ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
        grid = torch.cartesian_prod(*[torch.linspace(-1, 1, 7, dtype=torch.float64)] * 2)
        critic_centres = ckpt["learner"]["critic"]["module.function.centres"][:49]
        torch.testing.assert_close(critic_centres.double(), grid, atol=1e-6, rtol=0)


def test_the_critic_solver_and_its_sketch_are_validated():
    with pytest.raises(ValueError, match="critic.solver"):
        validate(compose_config(["critic=kernel", "critic.solver=cholesky"]))
    for bad in ("critic.sketch_rows=0", "critic.tol=0", "critic.tol=2"):
        with pytest.raises(ValueError, match=bad.split("=")[0]):
            validate(compose_config(["critic=kernel", bad]))


def test_the_old_shared_basis_key_is_refused_with_the_new_one(train_cfg):
    with pytest.raises(ValueError, match="critic.basis=shared"):
        validate(compose_config(["critic=kernel", "+critic.shared_basis=true"]))


def test_every_complete_episode_feeds_the_gradient(tmp_path, train_cfg):
    """With auto-reset, episodes=all uses every complete episode of a row, episodes=first only
    the first one (the same batch: the collector is seeded from (seed, iteration))."""
    used = {}
    for episodes in ("first", "all"):
        run(train_cfg(
            "env.max_steps=200", "+env.options.max_steps=40", "algorithm.iterations=1",
            f"algorithm.episodes={episodes}", run=episodes,
        ))  # fmt: skip
        used[episodes] = load_checkpoint(tmp_path / episodes)["state"].history[0]
    assert used["first"]["train/used_steps"] <= 4 * 40
    assert used["all"]["train/used_steps"] >= 4 * 160
    assert used["all"]["train/episodes"] >= 4 * 4


def test_a_non_finite_update_raises_and_keeps_the_last_good_state(tmp_path, train_cfg, monkeypatch):
    """A non-finite update is never skipped: the run stops naming the iteration, f untouched,
    with the completed iterations checkpointed (and resumable)."""
    from kernel_rl.optim import FunctionalOptimizer

    step = FunctionalOptimizer.step

    def poisoned(self, gradient, design=None, anchor=None):
        if self.iteration == 1:
            gradient = gradient.clone()
            gradient.coefficients[0] = float("nan")
        return step(self, gradient, design)

    monkeypatch.setattr(FunctionalOptimizer, "step", poisoned)
    with pytest.raises(FloatingPointError, match="non-finite functional-gradient coefficients "
                       "at iteration 1.*last good state"):  # fmt: skip
        run(train_cfg("algorithm.iterations=3", "checkpoint_every=100"))
    ckpt = load_checkpoint(tmp_path)
    assert ckpt["state"].iteration == 1 and len(ckpt["learner"]["replay"]) == 1
    f = policy_of(load_policy(tmp_path / "checkpoint.pt")).function
    assert torch.isfinite(f.active_coefficients).all() and f.num_kernels > 0


def test_resume_in_place_logs_each_iteration_once_and_cleans_temp_files(tmp_path, train_cfg):
    run(train_cfg("algorithm.iterations=2"))
    logs = sorted((tmp_path / "logs" / "scalars").rglob("*.csv"))
    for csv in logs:  # as if killed after logging iteration 3, before its checkpoint
        csv.write_text(csv.read_text() + "3,0.0\n")
    (tmp_path / ".checkpoint.pt.killed.tmp").write_bytes(b"partial")  # an interrupted write
    run(train_cfg("algorithm.iterations=4", f"resume={tmp_path}"))
    steps = [int(line.split(",")[0]) for line in (tmp_path / "logs/scalars/train/eta.csv").open()]
    assert steps == [1, 2, 3, 4]
    assert not list(tmp_path.glob(".checkpoint.pt.*.tmp"))
    mask = os.umask(0)
    os.umask(mask)
    assert (tmp_path / "checkpoint.pt").stat().st_mode & 0o777 == 0o666 & ~mask


def test_resume_refuses_config_changes_unless_allowed_and_then_uses_them(tmp_path, train_cfg):
    run(train_cfg("algorithm.iterations=1", run="a"))
    with pytest.raises(
        ValueError, match=r"kernel\.lengthscale: 'fill' -> 0\.5.*resume_allow_changes"
    ):
        run(train_cfg("algorithm.iterations=2", "kernel.lengthscale=0.5",
                      f"resume={tmp_path / 'a'}", run="b"))  # fmt: skip
    run(train_cfg("algorithm.iterations=2", "kernel.lengthscale=0.5", "resume_allow_changes=true",
                  f"resume={tmp_path / 'a'}", run="c"))  # fmt: skip
    f = policy_of(load_policy(tmp_path / "c" / "checkpoint.pt")).function
    assert f.kernel.lengthscale.item() == pytest.approx(0.5)
    assert OmegaConf.load(tmp_path / "c" / "config.yaml").kernel.lengthscale == 0.5
    with pytest.raises(ValueError, match="does not fit this config"):
        run(train_cfg("env=pendulum", "algorithm=batch", "resume_allow_changes=true",
                      f"resume={tmp_path / 'a'}", run="d"))  # fmt: skip
    with pytest.raises(ValueError, match="is of algorithm=batch, not algorithm=online"):
        run(train_cfg("algorithm=online", "resume_allow_changes=true", f"resume={tmp_path / 'a'}",
                      run="e"))  # fmt: skip


def test_the_objective_ranks_a_faster_controller_higher(tmp_path, train_cfg):
    """Two bang-bang controllers that both reach the top (124 and 125 steps) score the same
    return (+1) but their discounted returns, the objective of the Optuna search, rank the faster
    one higher; run() returns the configured objective."""
    from tensordict.nn import TensorDictModule

    cfg = validate(compose_config(["eval.objective=discounted_return"]))
    evaluator = builders.make_evaluator(cfg)
    scores = []
    for threshold in (0.0, -0.003):  # push forward when v >= threshold
        rule = lambda o, t=threshold: (o[..., 1] >= t).long()  # noqa: E731
        ev = evaluator(TensorDictModule(rule, in_keys=["observation"], out_keys=["action"]))
        scores.append(ev)
    assert [s["return"] for s in scores] == [1.0, 1.0]
    assert [s["steps_to_goal"] for s in scores] == [124, 125]
    gamma = cfg.algorithm.gamma
    assert scores[0]["discounted_return"] == pytest.approx(gamma**123)
    assert scores[0]["discounted_return"] > scores[1]["discounted_return"]
    optuna = OmegaConf.load(CONFIG_DIR / "hparams_search" / "mountain_car_optuna.yaml")
    assert optuna.eval.objective == "discounted_return" and optuna.eval.gamma == 0.99
    value = run(train_cfg("eval.objective=discounted_return", "algorithm.iterations=1"))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert value == summary["eval"]["discounted_return"]
    with pytest.raises(ValueError, match="eval.objective"):
        validate(compose_config(["eval.objective=steps"]))


def test_a_running_process_holds_its_run_dir(tmp_path, train_cfg):
    """While a run holds its directory's lock, another run there is refused, even before the
    first has written a file; the lock goes with the run."""
    from kernel_rl.run.rundir import owned_dir

    cfg = validate(train_cfg("algorithm.iterations=1", run="busy"))
    with owned_dir(cfg) as path:
        assert list(path.iterdir()) == [path / ".lock"]
        with pytest.raises(ValueError, match="in use by another running process"):
            run(train_cfg("algorithm.iterations=1", run="busy"))
    run(train_cfg("algorithm.iterations=1", run="busy"))  # released: the directory is free
    assert (tmp_path / "busy" / "summary.json").is_file()


def test_a_run_owns_its_directory(tmp_path, train_cfg):
    """A run_dir that holds a run is refused before anything is built (its files untouched)
    unless resume= points at it; a run_dir that cannot be written is refused up front."""
    run(train_cfg("algorithm.iterations=1"))
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()}
    with pytest.raises(ValueError, match="already holds a run"):
        run(train_cfg("algorithm.iterations=2"))
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir() if p.is_file()} == before
    run(train_cfg("algorithm.iterations=2", f"resume={tmp_path / 'checkpoint.pt'}"))
    assert load_checkpoint(tmp_path)["state"].iteration == 2
    (tmp_path / "a_file").write_text("")
    with pytest.raises(ValueError, match="not a writable directory"):
        run(train_cfg(run="a_file/run"))


@pytest.mark.slow  # (3 train.py at once, ~25 s; the hostile probe's multirun group tries it too)
def test_runs_started_together_get_their_own_directories(tmp_path, test_size):
    """Hydra's default run directory is unique per process (microseconds and the pid)."""
    cmd = [sys.executable, str(ROOT / "train.py"), "algorithm.iterations=1", *test_size]
    procs = [
        subprocess.Popen([*cmd, f"seed={s}"], cwd=tmp_path, stderr=subprocess.PIPE, text=True)
        for s in (0, 1, 2)
    ]
    for p in procs:
        assert p.wait(timeout=300) == 0, p.stderr.read()[-3000:] if p.stderr else ""
    configs = sorted((tmp_path / "outputs").glob("*/*/config.yaml"))
    assert len(configs) == 3
    assert {OmegaConf.load(c).seed for c in configs} == {0, 1, 2}
    assert all((c.parent / "checkpoint.pt").is_file() for c in configs)


@pytest.mark.parametrize("bad_call", [1, 2])  # the last iteration's evaluation, the final one
def test_a_non_finite_evaluation_is_an_error_and_writes_no_summary(
    tmp_path, train_cfg, monkeypatch, bad_call
):
    """A non-finite figure raises naming it, keeps the checkpoint and writes no summary.json."""
    from kernel_rl.run.evaluation import Evaluator

    calls, evaluate = [], Evaluator.__call__

    def evaluate_badly(self, actor, greedy=None):
        calls.append(1)
        out = evaluate(self, actor, greedy)
        return {**out, "return": math.inf} if len(calls) == bad_call else out

    monkeypatch.setattr(Evaluator, "__call__", evaluate_badly)
    with pytest.raises(FloatingPointError) as err:
        run(train_cfg("algorithm.iterations=1"))
    assert "return = inf is not finite" in str(err.value) and "last good state" in str(err.value)
    assert (tmp_path / "checkpoint.pt").is_file() and not (tmp_path / "summary.json").exists()


def test_sigterm_during_the_final_evaluation_still_writes_the_summary(
    tmp_path, train_cfg, monkeypatch
):
    from kernel_rl.run.evaluation import Evaluator

    calls, evaluate = [], Evaluator.__call__

    def evaluate_then_signal(self, actor, greedy=None):
        out = evaluate(self, actor, greedy)
        calls.append(1)
        if len(calls) == 2:  # the final evaluation (the first is the last iteration's)
            os.kill(os.getpid(), signal.SIGTERM)
        return out

    monkeypatch.setattr(Evaluator, "__call__", evaluate_then_signal)
    run(train_cfg("algorithm.iterations=1"))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert len(calls) == 2 and summary["interrupted"] is True


def test_the_python_defaults_are_the_command_lines():
    """``TrainConfig()`` (a run built in Python) is ``python train.py``'s composed config: one
    set of defaults, whichever way a run is made."""
    from kernel_rl.run.schemas import TrainConfig

    composed = OmegaConf.to_container(compose_config([]), resolve=True)
    python = OmegaConf.to_container(OmegaConf.structured(TrainConfig()), resolve=True)
    assert python == composed


@pytest.mark.parametrize("name", LEARNERS.names())
def test_every_learner_s_dataclass_is_its_yaml_key_by_key(name):
    """``algorithm=<name>`` composed (its YAML and the groups it picks) holds the values of its
    dataclass, every key and every nested strategy argument (a run built from the dataclass in
    Python is the command line's)."""
    composed = compose_config([f"algorithm={name}"])
    yaml = OmegaConf.to_container(composed.algorithm, resolve=True)
    python = OmegaConf.to_container(OmegaConf.structured(LEARNERS.get(name).Config()))
    assert yaml == python


def test_every_learner_key_is_declared_once_with_a_doc_and_the_docs_are_current():
    """Each key of the run, of every group's dataclass and of every learner inside the package
    has a one-line doc on its field (``kernel_rl.run.knobs.knob``), every numeric one a range
    there, and the generated key tables of docs/configuration.md are what ``python -m
    kernel_rl.run.schemas`` writes."""
    from kernel_rl.run import knobs

    nodes = {f"algorithm={cls.name}": cls.Config for cls in schemas.own_learners()}
    for where, config in {**nodes, **schemas.GROUPS, "the run": schemas.TrainConfig}.items():
        defaults = config()
        for key, meta in knobs.declared(config).items():
            if config is schemas.TrainConfig and key in schemas.NODES:
                continue
            assert meta.get("doc"), f"{where}: {key} has no doc"
            value = getattr(defaults, key)
            numeric = isinstance(value, int | float) and not isinstance(value, bool)
            assert not numeric or meta.get("range"), f"{where}: {key} has no range"
    assert schemas.generated() in schemas.DOCS.read_text(), "run python -m kernel_rl.run.schemas"


def test_online_traces_carry_long_episodes_over_updates(tmp_path, train_cfg):
    """Algorithm 1 keeps the kernels of each episode in progress across updates: with Mountain
    Car's 400-step episodes and a step every 10, they outgrow one batch's steps (the traces
    were sized by those and the policy's capacity, and filled up after about 26 updates)."""
    run(train_cfg(
        "algorithm=online", "critic=none", "env.batch_size=8", "env.max_steps=400",
        "algorithm.update_every=10", "algorithm.iterations=40", "eval.every=40",
    ))  # fmt: skip
    assert load_checkpoint(tmp_path)["state"].iteration == 40


@pytest.mark.parametrize("group, reward_per_step", [("cartpole", 1.0), ("acrobot", -1.0)])
def test_one_evaluation_episode_on_a_gymnasium_env_is_one_whole_episode(
    train_cfg, group, reward_per_step
):
    """``eval.episodes=1`` counts one episode, not each step of it as an episode (a single
    gymnasium env had no batch dimension): the untrained greedy policy's return is its length
    times the per-step reward (CartPole falls within a few dozen steps, Acrobot never swings up)."""
    cfg = validate(train_cfg(f"env={group}", "eval.episodes=1", test_size=False))
    env = builders.make_env(cfg, batch_size=1)
    assert env.batch_size == (1,)
    metrics = builders.make_evaluator(cfg)(builders.make_actor(cfg, env))
    assert metrics["episodes"] == 1 and metrics["episode_length"] > 5, metrics
    assert metrics["return"] == pytest.approx(reward_per_step * metrics["episode_length"]), metrics


def test_auto_normalisation_fits_the_unbounded_dimensions_on_the_first_batch(tmp_path, train_cfg):
    """``policy.normalize=auto`` on CartPole (its velocities unbounded): after training, the
    policy's and the kernel critic's normalisers hold the same first-batch statistics there and
    the box's map elsewhere; the file keeps them."""
    cfg = validate(train_cfg("env=cartpole", "policy.normalize=auto", "algorithm.iterations=2"))
    components = build(cfg, tmp_path / "parts")
    fresh = policy_of(components.actor).normalizer
    assert fresh.to_fit.tolist() == [False, True, False, True]
    run(cfg)
    saved = policy_of(load_policy(tmp_path)).normalizer
    assert not saved.to_fit.any() and (saved.scale[[1, 3]] != 1).all()
    torch.testing.assert_close(saved.loc[[0, 2]], fresh.loc[[0, 2]])
    torch.testing.assert_close(saved.scale[[0, 2]], fresh.scale[[0, 2]])
    critic = load_checkpoint(tmp_path)["learner"]["critic"]
    keys = [k for k in critic if k.endswith("normalizer.scale")]
    assert keys and all(torch.equal(critic[k].to(saved.scale.dtype), saved.scale) for k in keys)


@pytest.mark.gpu
@pytest.mark.parametrize("critic_basis", ["fresh", "policy"])
def test_an_update_on_cuda_is_the_cpu_update_and_cuda_trains(tmp_path, train_cfg, critic_basis):
    """The same batch through the same parts: the learner's update on CUDA gives the CPU's f
    (the grid basis and the critic's draws are the same; the products differ by rounding), and
    2 tiny iterations train end to end on the device."""
    cfgs = {
        dev: validate(train_cfg(f"device={dev}", "env=pendulum", "algorithm=batch",
                                "algorithm.reject_worse=false",
                                f"critic.basis={critic_basis}", run=dev))
        for dev in ("cpu", "cuda")
    }  # fmt: skip
    components = {}
    for dev, cfg in cfgs.items():
        (tmp_path / dev).mkdir()
        components[dev] = build(cfg, tmp_path / dev)
    batch = next(components["cpu"].batches)
    batch = batch.reshape(-1, batch.shape[-1])
    for dev, p in components.items():
        p.learner.update(batch.clone().to(dev), 0)
        p.collector.shutdown()
    probe = torch.rand(500, batch["observation"].shape[-1]) * 2 - 1  # normalised points
    f_cpu = policy_of(components["cpu"].actor).function(probe)
    f_cuda = policy_of(components["cuda"].actor).function(probe.cuda()).cpu()
    scale = float(f_cpu.abs().max())
    assert scale > 0
    torch.testing.assert_close(f_cuda, f_cpu, atol=1e-3 * scale, rtol=1e-3)
    cfg = train_cfg("device=cuda", "algorithm.iterations=2", run="trained")
    assert math.isfinite(run(cfg))


def test_spread_lengthscales_follow_the_data_within_the_box():
    from kernel_rl.rkhs.lengthscale import spread_lengthscales

    z = torch.stack(
        [0.1 * torch.randn(4000), 5 * torch.randn(4000), torch.randn(4000), torch.zeros(4000)], 1
    )
    bounded = torch.tensor([True, False, True, True])
    ls = spread_lengthscales(z, bounded, fill=0.5)
    std = z.double().std(0)
    torch.testing.assert_close(
        ls[:2], 0.5 * 2 * std[:2]
    )  # narrow where the data is, wide where unbounded
    assert (
        ls[2] == 0.5 and ls[3] == 0.5
    )  # a box's full width at most; a constant dimension keeps fill


def test_auto_lengthscales_are_set_by_the_first_batch_and_kept_on_resume(tmp_path, train_cfg):
    """kernel.lengthscale=auto: after the first batch the policy's and the kernel critic's ARD
    lengthscales are the spread ones (narrower than fill in Mountain Car's barely visited
    velocity, within the box), and so are the exploration bonus's; a resumed run keeps them
    (the bonus's came back as the config's placeholder before they were checkpointed)."""
    from kernel_rl.rkhs.lengthscale import fill_lengthscale

    auto = ["kernel.lengthscale=auto", "exploration=density"]
    run(validate(train_cfg(*auto, "algorithm.iterations=1", run="a")))
    run(validate(train_cfg(*auto, "algorithm.iterations=2", f"resume={tmp_path / 'a'}", run="b")))
    scales = {}
    for name in ("a", "b"):
        ckpt = load_checkpoint(tmp_path / name)
        policy = [
            v for k, v in ckpt["policy"]["state_dict"].items() if k.endswith("kernel.lengthscale")
        ]
        critic = [
            v for k, v in ckpt["learner"]["critic"].items() if k.endswith("kernel.lengthscale")
        ]
        assert len(policy) == len(critic) == 1
        torch.testing.assert_close(policy[0], critic[0])
        bonus = ckpt["learner"]["optimizers"]["exploration"]["kernel"]["lengthscale"]
        torch.testing.assert_close(policy[0], bonus.to(policy[0]))
        scales[name] = policy[0]
    fill = fill_lengthscale(compose_config([]).algorithm.basis_size, 2)
    assert scales["a"].shape == (2,) and (scales["a"] <= fill).all() and (scales["a"] < fill).any()
    torch.testing.assert_close(scales["a"], scales["b"], atol=0, rtol=0)


@pytest.mark.parametrize(
    "group,option",
    [(g, p.stem) for g in schemas.PRESET_GROUPS for p in sorted((CONFIG_DIR / g).glob("*.yaml"))],
)
def test_every_group_option_is_its_dataclass_plus_what_its_yaml_changes(group, option):
    """A group option's YAML (and the options it extends) sets only the keys where the option
    differs from its dataclass's default, so each default is written once, on the field; the
    composed ``group=option`` node is ``schemas.option(group, option)``, the dataclass a run
    built from Python gets, value by value."""
    default = OmegaConf.to_container(OmegaConf.structured(schemas.GROUPS[group]()))
    own: dict = {}
    for layer in schemas.option_layers(group, option):
        own.update({k: v for k, v in layer.items() if k != "defaults"})
    repeated = [k for k, v in own.items() if k != "name" and k in default and v == default[k]]
    assert not repeated, (
        f"configs/{group}/{option}.yaml repeats the dataclass's defaults {repeated}"
    )
    composed = OmegaConf.to_container(compose_config([f"{group}={option}"])[group], resolve=True)
    preset = schemas.option(group, option)
    assert isinstance(preset, schemas.GROUPS[group])
    assert composed == OmegaConf.to_container(OmegaConf.structured(preset)) == {**default, **own}


def test_an_unknown_option_or_group_is_refused_naming_the_known_ones():
    with pytest.raises(ValueError, match="options: kernel, mlp, none"):
        schemas.option("critic", "mpl")
    with pytest.raises(ValueError, match="presets of policy"):
        schemas.option("env", "pendulum")
