"""``algorithm=sac`` and ``algorithm=td3``: a kernel actor on a replay buffer, end to end.

``KernelSACLoss`` / ``KernelTD3Loss`` (TorchRL's losses' maths on stacked critics, compared with
TorchRL's own in ``tests/test_actor_critic.py``) train the critics (and SAC's temperature); the
kernel actor moves along the functional gradient of the loss's actor objective that a
``FunctionCapture`` records. Here: a tiny run of each trains f, a resumed run ends
bit-identical with its replay buffer, the landmark refresh keeps f on the replay states, TD3's
actor and targets step every ``policy_delay``-th step at a fixed exploration noise, and the
configs either cannot honour are refused naming the key.
"""

import json
import math
import re
import warnings

import pytest
import torch

from kernel_rl import load_policy, policy_of
from kernel_rl.run.checkpoint import load_checkpoint
from kernel_rl.run.cli import compose_config
from kernel_rl.run.components import build
from kernel_rl.run.learners.offpolicy import TRANSITION
from kernel_rl.run.loop import run
from kernel_rl.run.validation import validate

#: a SAC of seconds: 4 Pendulum copies x 60 steps per iteration, small critics and basis
SMALL = [
    "algorithm=sac", "env=pendulum", "algorithm.learning_starts=40", "algorithm.batch_size=32",
    "algorithm.basis_size=16", "algorithm.hidden=[8]", "algorithm.refresh_every=200",
    "algorithm.utd=0.1",
]  # fmt: skip


@pytest.mark.parametrize("algorithm", ["sac", "td3"])
@pytest.mark.parametrize("update", ["adam", "functional"])
def test_a_tiny_off_policy_run_trains_the_kernel_actor(tmp_path, train_cfg, update, algorithm):
    run(train_cfg(*SMALL, "algorithm.iterations=3", f"algorithm.actor_update={update}",
                  f"algorithm={algorithm}"))  # fmt: skip
    check_trained(tmp_path, auto=True)


def test_td3_steps_its_actor_every_policy_delay_th_step_at_a_fixed_noise(tmp_path, train_cfg):
    """policy_delay=3: f and the targets move on every third step, the critics on every one;
    the head's log-std is log(exploration_noise) and stays."""
    cfg = validate(compose_config(["debug=tiny", *SMALL, "algorithm=td3", f"run_dir={tmp_path}",
                                   "algorithm.policy_delay=3", "algorithm.exploration_noise=0.3"]))  # fmt: skip
    components = build(cfg, tmp_path)
    learner = components.learner
    batch = next(components.batches)
    components.collector.shutdown()
    learner.update(batch, 0)  # fills the buffer, fits the normaliser, refreshes, steps
    policy = policy_of(components.actor)
    assert policy.log_std is not None and not policy.log_std.requires_grad
    torch.testing.assert_close(policy.log_std, torch.full_like(policy.log_std, math.log(0.3)))
    target = learner.loss.target_qvalue
    moved = []
    for _ in range(6):
        f_before = learner.function.active_coefficients.clone()
        target_before = [p.clone() for p in target.parameters()]
        learner.gradient_step()
        learner.updates += 1
        f_moved = not torch.equal(learner.function.active_coefficients, f_before)
        target_moved = not all(map(torch.equal, target.parameters(), target_before))
        assert f_moved == target_moved
        moved.append(f_moved)
    start = learner.updates - 6
    assert moved == [(start + i + 1) % 3 == 0 for i in range(6)]
    # a target actor acts on the normalised observations as the actor does
    mine, theirs = (policy_of(a).normalizer for a in (learner.loss.target_actor, components.actor))
    for name in ("loc", "scale"):
        torch.testing.assert_close(getattr(mine, name), getattr(theirs, name))


def test_sac_trains_a_state_dependent_log_std_and_a_linear_part(tmp_path, train_cfg):
    """policy.state_log_std: f's second output is the log-std's, moved by the same captured
    gradient (the std then differs between states); policy.parametric_hidden=[]: a linear map
    added to f, trained by its Adam from zero."""
    run(train_cfg(*SMALL, "algorithm.iterations=3", "policy.state_log_std=true",
                  "policy.parametric_hidden=[]"))  # fmt: skip
    policy = policy_of(load_policy(tmp_path))  # the part rebuilt from its recorded widths
    assert policy.state_log_std and policy.function.output_dim == 2
    assert policy.function.num_kernels == 16
    assert policy.function.active_coefficients[:, 1].abs().sum() > 0  # g moved
    (layer,) = policy.parametric
    assert isinstance(layer, torch.nn.Linear) and layer.weight.abs().sum() > 0
    obs = torch.tensor([[1.0, 0.0, -4.0], [-1.0, 0.0, 4.0], [0.0, 1.0, 0.0]])
    with torch.no_grad():
        _, scale = policy.module(obs)
    assert scale.std() > 0


def test_a_learner_state_of_another_format_or_loss_is_refused_not_half_loaded(tmp_path):
    """A checkpoint of TorchRL's vmapped losses (format 1: no ``format`` key), one of format 2
    (the actor update's state inside the learner's) and one whose loss holds other tensors are
    refused naming what differs; the learner's own state loads."""
    cfg = validate(compose_config(["debug=tiny", *SMALL, f"run_dir={tmp_path}"]))
    components = build(cfg, tmp_path)
    components.collector.shutdown()
    learner = components.learner
    state = learner.state_dict()
    learner.load_state_dict(state)
    old = {k: v for k, v in state.items() if k != "format"}
    with pytest.raises(ValueError, match=r"format 1 \(TorchRL's vmapped losses"):
        learner.load_state_dict(old)
    with pytest.raises(ValueError, match=r"format 2 \(the stacked critics with the actor update"):
        learner.load_state_dict({**state, "format": 2})
    other = {**state, "loss": {**state["loss"], "qvalue_network_params.module.0.weight": None}}
    with pytest.raises(ValueError, match="loss state has the keys"):
        learner.load_state_dict(other)


def test_actor_update_none_holds_f_at_zero_and_trains_the_linear_part_alone(tmp_path, train_cfg):
    """The linear-only ablation: f stays zero on its landmarks, the linear map beside it moves;
    without a parametric part the option is refused naming the keys."""
    run(train_cfg(*SMALL, "algorithm.iterations=3", "algorithm.actor_update=none",
                  "policy.parametric_hidden=[]"))  # fmt: skip
    policy = policy_of(load_policy(tmp_path))
    assert policy.function.num_kernels == 16
    assert policy.function.active_coefficients.abs().sum() == 0
    (layer,) = policy.parametric
    assert layer.weight.abs().sum() > 0
    with pytest.raises(ValueError, match=r"actor_update=none holds f.*parametric_hidden"):
        validate(compose_config([*SMALL, "algorithm.actor_update=none"]))


@pytest.mark.parametrize("algorithm", ["sac", "td3"])
def test_a_parametric_part_steps_at_policy_parametric_lr(tmp_path, algorithm):
    """The linear part beside f gets ``policy.parametric_lr``, SAC's log-std ``algorithm.lr``."""
    cfg = validate(compose_config(["debug=tiny", *SMALL, f"algorithm={algorithm}",
                                   "policy.parametric_hidden=[]", "policy.parametric_lr=0.002",
                                   "algorithm.lr=0.0001", f"run_dir={tmp_path}"]))  # fmt: skip
    components = build(cfg, tmp_path)
    components.collector.shutdown()
    groups = {g["name"]: g for g in components.learner.adam.param_groups}
    layer = policy_of(components.actor).parametric
    lrs = {"critic": 0.0001, "parametric": 0.002}
    lrs.update({"alpha": 0.0001, "actor": 0.0001} if algorithm == "sac" else {})
    assert {k: g["lr"] for k, g in groups.items()} == lrs
    assert {id(p) for p in groups["parametric"]["params"]} == {id(p) for p in layer.parameters()}


def test_a_tiny_discrete_sac_run_trains_the_logits(tmp_path, train_cfg):
    """CartPole through the discrete KernelSACLoss: the sigmoid head's f is the actor."""
    small = [o for o in SMALL if o != "env=pendulum"]
    run(train_cfg(*small, "env=cartpole", "env.max_steps=60", "algorithm.iterations=3"))
    check_trained(tmp_path, auto=True)


def check_trained(tmp_path, auto: bool) -> None:
    """3 iterations of 240 env steps (4 copies x 60): updates from learning_starts=40 on at 0.1
    per step; f holds its 16 landmarks, moved."""
    ckpt = load_checkpoint(tmp_path)
    history = ckpt["state"].history
    # 240 env steps per iteration, updates from learning_starts=40 on at 0.1 per step
    assert [h.get("train/updates", 0) for h in history] == [20, 44, 68]
    assert all(h["train/loss_qvalue"] > 0 for h in history)
    f = policy_of(load_policy(tmp_path)).function
    assert f.num_kernels == 16 and f.active_coefficients.abs().sum() > 0
    assert (ckpt["config"]["policy"]["normalize"] == "auto") == auto  # SAC's default
    assert ckpt["learner"]["counters"]["env_steps"] == 720


@pytest.mark.parametrize(
    "algorithm, memmap, bonus",
    [("sac", False, False), ("sac", True, False), ("td3", False, False), ("sac", False, True)],
)
def test_a_resumed_off_policy_run_ends_bit_identical(tmp_path, train_cfg, algorithm, memmap, bonus):
    """The replay buffer, the critics and their targets (TD3: the target actor's f too), the
    temperature, the landmarks, an exploration bonus's visit counts and every optimizer are
    checkpointed: 2 + 2 iterations equal 4 (a refresh falls in between). A memmap buffer stays
    in its files: the checkpoint holds its count, not its rows, and the run resumes in place
    after its directory was moved."""
    small = [*SMALL, f"algorithm.memmap={memmap}", "algorithm.buffer_size=2000",
             f"algorithm={algorithm}", *(["exploration=density"] if bonus else [])]  # fmt: skip
    run(train_cfg(*small, "algorithm.iterations=4", run="full"))
    run(train_cfg(*small, "algorithm.iterations=2", run="half"))
    half = load_checkpoint(tmp_path / "half")["learner"]["buffer"]
    assert half["len"] == 480 and (half["rows"] is None) == memmap
    if memmap:
        (tmp_path / "half").rename(tmp_path / "resumed")
        resume = tmp_path / "resumed"
    else:
        resume = tmp_path / "half"
    run(train_cfg(*small, "algorithm.iterations=4", f"resume={resume}", run="resumed"))
    full, resumed = (load_checkpoint(tmp_path / r) for r in ("full", "resumed"))
    for k, v in full["policy"]["state_dict"].items():
        torch.testing.assert_close(resumed["policy"]["state_dict"][k], v, atol=0, rtol=0, msg=k)
    for k, v in full["learner"]["loss"].items():  # critics, targets, log-alpha
        torch.testing.assert_close(resumed["learner"]["loss"][k], v, atol=0, rtol=0, msg=k)
    if algorithm == "td3":
        assert any(k.startswith("target_actor.") for k in full["learner"]["loss"])
    assert full["learner"]["counters"] == resumed["learner"]["counters"]
    keys = ("train/loss_qvalue", "train/loss_actor", "train/alpha")
    assert [[h.get(k) for k in keys] for h in full["state"].history] == [
        [h.get(k) for k in keys] for h in resumed["state"].history
    ]


@pytest.mark.parametrize("algorithm", ["sac", "td3"])
def test_a_compiled_critic_step_gives_the_eager_run_to_rounding(tmp_path, train_cfg, algorithm):
    """``algorithm.compile=true`` evaluates the critic ensembles through ``torch.compile``
    (inductor, in this process): the same losses, critics, targets and policy as the eager run
    of the same seed, to float32 rounding."""
    import torch._dynamo
    from torch._dynamo.utils import counters

    small = [*SMALL, "algorithm.iterations=2", f"algorithm={algorithm}"]
    run(train_cfg(*small, run="eager"))
    torch._dynamo.reset()  # graphs an earlier test compiled would serve this run's ensembles
    counters.clear()
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback to eager
        run(train_cfg(*small, "algorithm.compile=true", run="compiled"))
    assert counters["stats"]["unique_graphs"] >= 2  # the online and the target ensemble's
    eager, compiled = (load_checkpoint(tmp_path / r) for r in ("eager", "compiled"))
    assert_runs_close(eager, compiled, atol=1e-4, rtol=1e-4)


def test_a_compile_failure_falls_back_to_the_eager_step_with_a_warning(
    tmp_path, train_cfg, monkeypatch
):
    """Where inductor cannot build (here: its C++ compiler does not exist, with no cached
    kernels to reuse), the run warns once, naming the failure, and gives the eager run bit for
    bit."""
    import torch._dynamo
    import torch._inductor.config as inductor

    small = [*SMALL, "algorithm.iterations=2"]
    run(train_cfg(*small, run="eager"))
    torch._dynamo.reset()
    monkeypatch.setattr(inductor.cpp, "cxx", (None, "/nonexistent/g++"))
    monkeypatch.setattr(inductor, "fx_graph_cache", False)
    with pytest.warns(RuntimeWarning, match="torch.compile of the critic ensemble is unavailable"):
        run(train_cfg(*small, "algorithm.compile=true", run="fallback"))
    torch._dynamo.reset()
    eager, fallback = (load_checkpoint(tmp_path / r) for r in ("eager", "fallback"))
    assert_runs_close(eager, fallback, atol=0, rtol=0)


def assert_runs_close(a: dict, b: dict, atol: float, rtol: float) -> None:
    """Two runs' checkpoints: the policy, the loss's state (critics, targets, temperature) and
    the logged losses of every iteration within the tolerances."""
    for part in ("policy", "learner"):
        mine = a["policy"]["state_dict"] if part == "policy" else a["learner"]["loss"]
        theirs = b["policy"]["state_dict"] if part == "policy" else b["learner"]["loss"]
        assert set(mine) == set(theirs)
        for k, v in mine.items():
            torch.testing.assert_close(theirs[k], v, atol=atol, rtol=rtol, msg=k)
    keys = ("train/loss_qvalue", "train/loss_actor")
    logged = [torch.tensor([[math.nan if h.get(k) is None else h[k] for k in keys]
                            for h in r["state"].history]) for r in (a, b)]  # fmt: skip
    torch.testing.assert_close(logged[1], logged[0], atol=atol, rtol=rtol, equal_nan=True)


def test_train_freq_episodes_run_on_across_collections_and_resume_bit_identical(
    tmp_path, train_cfg
):
    """``algorithm.train_freq=15`` on the paper's Mountain Car (a project env, 60-step episodes
    here): each iteration steps both cars 15 times and their episodes run on, so a checkpoint
    holds them mid-episode, and 4 + 4 iterations end bit-identical to 8."""
    small = [*SMALL, "env=mountain_car", "algorithm.train_freq=15", "env.batch_size=2",
             "algorithm.learning_starts=30", "algorithm.batch_size=16"]  # fmt: skip
    run(train_cfg(*small, "algorithm.iterations=8", run="full"))
    run(train_cfg(*small, "algorithm.iterations=4", run="half"))
    half = load_checkpoint(tmp_path / "half")
    assert half["state"].env_steps == 4 * 2 * 15 and half["episodes"] is not None
    run(train_cfg(*small, "algorithm.iterations=8", f"resume={tmp_path / 'half'}", run="resumed"))
    full, resumed = (load_checkpoint(tmp_path / r) for r in ("full", "resumed"))
    assert_runs_close(full, resumed, atol=0, rtol=0)
    assert full["learner"]["counters"]["env_steps"] == 240


def test_train_freq_1_fits_the_normaliser_from_the_replay_not_the_first_step(tmp_path, train_cfg):
    """One env copy stepped once per iteration: the first batch is one observation, from which
    no normaliser can be fitted; the off-policy learner fits it from the replay's states at its
    first landmark draw (``learning_starts`` of them), then trains."""
    small = [*SMALL, "algorithm.train_freq=1", "env.batch_size=1", "algorithm.learning_starts=32",
             "algorithm.batch_size=32", "algorithm.iterations=40", "algorithm.utd=1"]  # fmt: skip
    run(train_cfg(*small))
    ckpt = load_checkpoint(tmp_path)
    state = ckpt["policy"]["state_dict"]
    norm = {k.rsplit(".", 1)[-1]: v for k, v in state.items() if "normalizer" in k or "norm." in k}
    assert not norm.get("to_fit", torch.zeros(1)).any()
    assert ckpt["learner"]["counters"]["updates"] > 0 and ckpt["state"].env_steps == 40


def test_a_training_return_counts_an_episode_from_its_start_in_an_earlier_batch(tmp_path):
    """With episodes running on, an episode's training return sums its rewards over every
    batch it spans (each copy's running return is carried, and checkpointed)."""
    cfg = validate(compose_config(["debug=tiny", *SMALL, "algorithm.train_freq=3",
                                   "env.batch_size=2", "algorithm.iterations=20",
                                   f"run_dir={tmp_path}"]))  # fmt: skip
    learner = build(cfg, tmp_path).learner
    from tensordict import TensorDict

    def batch(rewards, dones):
        r, d = torch.tensor(rewards)[..., None], torch.tensor(dones)[..., None]
        return TensorDict({"next": {"reward": r, "done": d}}, batch_size=r.shape[:2])

    first = learner.episode_returns(batch([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]],
                                          [[False, True, False], [False, False, False]]))  # fmt: skip
    assert first.tolist() == [2.0]
    second = learner.episode_returns(batch([[1.0, 1.0, 1.0], [2.0, 2.0, 2.0]],
                                           [[False, False, True], [True, False, False]]))  # fmt: skip
    assert sorted(second.tolist()) == [4.0, 8.0]  # copy 1: 2+2+2 then 2; copy 0: 1, then 1+1+1
    assert learner.state_dict()["running"].tolist() == [0.0, 4.0]


def test_the_landmark_refresh_keeps_f_on_the_replay_states(tmp_path):
    """A refresh redraws the landmarks from the replay states and projects f onto them: on those
    states f moves by under 5% of its RMS (relative RMS), and the landmarks are replay states."""
    cfg = validate(compose_config(["debug=tiny", *SMALL, "algorithm.basis_size=64",
                                   f"run_dir={tmp_path}"]))  # fmt: skip
    components = build(cfg, tmp_path)
    learner = components.learner
    for _ in range(3):
        batch = next(components.batches).reshape(-1, cfg.env.max_steps)
        learner.buffer.extend(batch.reshape(-1).select(*TRANSITION))
        learner.env_steps += batch.numel()
    components.collector.shutdown()
    learner.refresh()
    f = learner.function
    gen = torch.Generator().manual_seed(0)
    f.coefficients[: f.num_kernels] = torch.randn(f.num_kernels, 1, generator=gen)
    z = policy_of(components.actor).features(
        learner.buffer.rows(torch.arange(len(learner.buffer)))["observation"]
    )
    before = f(z).clone()
    stats = learner.refresh()
    after = f(z)
    rms = before.square().mean().sqrt()
    assert (after - before).square().mean().sqrt() < 0.05 * rms
    assert stats["train/refresh_residual"] < 0.2  # in H, off the data too
    assert torch.isin(f.active_centres, z.to(f.centres.dtype)).all(-1).all()


@pytest.mark.parametrize("update", ["adam", "functional", "none"])
def test_the_functional_step_s_keys_are_read_only_where_they_act(update):
    """``algorithm.direction`` and ``algorithm.step`` belong to ``actor_update=functional``'s
    ``FunctionalStep``: a direction that does not build is refused there, naming the key, and
    not read by Adam on the coefficients or by f held at zero."""
    overrides = [*SMALL, f"algorithm.actor_update={update}", "policy=kernel_linear",
                 "algorithm.direction._target_=kernel_rl.optim.NoSuchDirection"]  # fmt: skip
    if update != "functional":
        validate(compose_config(overrides))
        return
    with pytest.raises(ValueError, match="algorithm.direction"):
        validate(compose_config(overrides))


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["env=cartpole", "policy.head=gaussian"], "policy.head=gaussian with algorithm=sac"),
        (["policy.head=softmax"], "policy.head=softmax with algorithm=sac"),
        (["critic=kernel"], "critic=kernel with algorithm=sac"),
        (["compression=random"], "compression=random with algorithm=sac"),
        (["algorithm.actor_update=sgd"], "algorithm.actor_update"),
        (["algorithm.basis=grid"], "algorithm.basis"),
        (["algorithm.batch_size=512", "algorithm.buffer_size=100"], "algorithm.batch_size"),
        (["policy.capacity=8"], "policy.capacity"),
        (["algorithm.tau=0"], "algorithm.tau"),
        (["env=cartpole", "policy.state_log_std=true"], "policy.state_log_std=true needs the"),
        (["algorithm.env_copies=0"], "algorithm.env_copies"),
        # runs that would take no gradient step: refused, not an untrained policy saved
        (
            ["algorithm.learning_starts=1000000", "algorithm.iterations=2"],
            r"never reach algorithm.learning_starts=1000000",
        ),
        (["algorithm.utd=1e-9"], r"algorithm.utd=1e-09 .* is no gradient step"),
        (["algorithm.target_entropy=1e30"], r"algorithm.target_entropy must be auto or a number"),
        (["algorithm.target_entropy=true"], r"algorithm.target_entropy .* got True"),
        (["algorithm.target_entropy=-1e5"], r"algorithm.target_entropy .*overflows"),
    ],
)
def test_what_sac_cannot_honour_is_refused_naming_the_key(overrides, key):
    base = (
        [o for o in SMALL if not o.startswith("env=")] if overrides[0].startswith("env=") else SMALL
    )
    with pytest.raises(ValueError, match=key):
        validate(compose_config([*base, *overrides]))


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["env=cartpole"], "algorithm=td3 on env.name=CartPole-v1's discrete actions"),
        (["policy.head=softmax"], "policy.head=softmax with algorithm=td3"),
        (["policy.init_log_std=-1"], "policy.init_log_std=-1.0 with algorithm=td3"),
        (["algorithm.policy_delay=0"], "algorithm.policy_delay"),
        (["algorithm.exploration_noise=0"], "algorithm.exploration_noise"),
        (["algorithm.noise_clip=-1"], "algorithm.noise_clip"),
        (["critic=kernel"], "critic=kernel with algorithm=td3"),
        (["policy.state_log_std=true"], "policy.state_log_std=true with algorithm=td3"),
    ],
)
def test_what_td3_cannot_honour_is_refused_naming_the_key(overrides, key):
    base = [o for o in SMALL if not (overrides[0].startswith("env=") and o.startswith("env="))]
    with pytest.raises(ValueError, match=re.escape(key)):
        validate(compose_config([*base, "algorithm=td3", *overrides]))


@pytest.mark.parametrize(
    "iterations, frames, learning_starts, batch_size, utd, steps",
    [
        (4, 240, 40, 32, 0.1, int(0.1 * (200 + 3 * 240))),  # SMALL at 4 iterations: 92
        (1, 240, 240, 32, 1.0, 0),  # the first batch only reaches learning_starts
        (2, 240, 240, 32, 1.0, 240),
        (3, 100, 10, 256, 1.0, 100),  # batch_size, not learning_starts, gates the start: batch 3
    ],
)
def test_the_gradient_steps_of_a_run_are_counted_as_update_takes_them(
    iterations, frames, learning_starts, batch_size, utd, steps
):
    """``gradient_steps`` (the no-op check's count) against ``update``'s own accounting."""
    from omegaconf import OmegaConf

    from kernel_rl.run.learners.sac import SACLearner

    a = {"iterations": iterations, "learning_starts": learning_starts, "batch_size": batch_size,
         "utd": utd, "train_freq": None}  # fmt: skip
    cfg = OmegaConf.create({"algorithm": a, "env": {"batch_size": 1, "max_steps": frames},
                            "collector": {"name": "sync"}})  # fmt: skip
    assert SACLearner.gradient_steps(cfg) == steps
    env, carry, taken = 0, 0.0, 0  # update()'s loop
    for _ in range(iterations):
        env += frames
        if env >= max(learning_starts, batch_size):
            n = carry + utd * min(frames, env - learning_starts)
            taken, carry = taken + int(n), n - int(n)
    assert taken == steps


def test_a_non_finite_optimizer_state_stops_the_run_keeping_the_last_checkpoint(
    tmp_path, train_cfg, monkeypatch
):
    """A temperature whose Adam state overflows (here: a gradient of 1e30 forced on it) stops
    the run naming the parameters; the last checkpoint stays loadable and resumes."""
    from kernel_rl.run.checkpoint import NonFiniteState
    from kernel_rl.run.learners.sac import SACLearner

    step = SACLearner.gradient_step

    def overflowing(self):
        out = step(self)
        if self.updates >= 30:  # in the second iteration
            state = self.adam.state[self.loss.log_alpha]
            state["exp_avg_sq"].fill_(math.inf)
        return out

    monkeypatch.setattr(SACLearner, "gradient_step", overflowing)
    cfg = train_cfg(*SMALL, "algorithm.iterations=3", "checkpoint_every=1", run="run")
    with pytest.raises(
        NonFiniteState, match=r"optimizer state of the 'alpha' parameters.*last good"
    ):
        run(cfg)
    ckpt = load_checkpoint(tmp_path / "run")
    assert ckpt["state"].iteration == 1
    monkeypatch.setattr(SACLearner, "gradient_step", step)
    run(train_cfg(*SMALL, "algorithm.iterations=3", f"resume={tmp_path / 'run'}", run="run"))
    assert load_checkpoint(tmp_path / "run")["state"].iteration == 3


@pytest.mark.parametrize("algorithm", ["sac", "td3"])
def test_total_steps_is_the_budget_in_env_steps_in_whole_collections(
    tmp_path, train_cfg, algorithm
):
    """``algorithm.total_steps`` replaces ``iterations``: the run trains exactly that many env
    steps (with ``train_freq``, any number); a budget that is not whole collections is refused
    naming the nearest ones."""
    cfg = validate(train_cfg(*SMALL, f"algorithm={algorithm}", "algorithm.total_steps=150",
                             "algorithm.train_freq=5", "env.batch_size=2"))  # fmt: skip
    assert cfg.algorithm.iterations == 15
    run(cfg)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["env_steps"] == 150 and summary["iterations"] == 15
    with pytest.raises(ValueError, match=r"total_steps=500 .* use 480 or 720"):
        validate(train_cfg(*SMALL, f"algorithm={algorithm}", "algorithm.total_steps=500"))


def test_the_exploration_bonus_is_stored_with_the_rewards_not_in_the_training_return(
    tmp_path, train_cfg
):
    """``exploration=density`` with an off-policy learner: each transition's reward in the replay
    is the env's plus the bonus of its next state (positive, at most ``exploration.scale``),
    the logged training return is the env's alone, and the counts are in the checkpoint."""
    run(train_cfg(*SMALL, "algorithm.iterations=2", "exploration=density",
                  "exploration.scale=0.5"))  # fmt: skip
    plain_dir = tmp_path / "plain"
    run(train_cfg(*SMALL, "algorithm.iterations=2", run="plain"))
    bonus, plain = (load_checkpoint(d)["learner"] for d in (tmp_path, plain_dir))
    stored, env = (
        bonus["buffer"]["rows"]["next", "reward"],
        plain["buffer"]["rows"]["next", "reward"],
    )
    extra = (stored - env)[:240]  # the first batch: f = 0 in both, the same env steps
    assert bool((extra > 0).all()) and bool((extra <= 0.5 + 1e-6).all())
    assert bonus["exploration"]["seen"] == 480 and plain["exploration"] is None
