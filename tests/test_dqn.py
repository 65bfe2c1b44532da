"""``algorithm=dqn``: a kernel Q-function on a replay buffer, end to end.

Q(s, .) is the softmax head's logits, f on landmarks (``KernelDQNLoss``: TorchRL's ``DQNLoss``
maths with SB3's Huber loss); the collector acts epsilon-greedily (``EpsilonGreedy``) on SB3's
linear schedule (``epsilon``). Here: the schedule, the exploration module, the loss against a
hand-computed TD target and its captured gradient against autograd, a tiny run, a resume that
ends bit-identical, the target's interval, and the configs DQN cannot honour refused naming the
key.
"""

import re

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import set_interaction_type
from torchrl.envs.utils import ExplorationType

from kernel_rl import policy_of
from kernel_rl.epsilon_greedy import EpsilonGreedy
from kernel_rl.gradient import FunctionCapture
from kernel_rl.objectives.dqn import KernelDQNLoss
from kernel_rl.policy import ActionSpace, make_kernel_actor
from kernel_rl.rkhs.kernels import RBFKernel
from kernel_rl.run.checkpoint import load_checkpoint
from kernel_rl.run.cli import compose_config
from kernel_rl.run.components import build
from kernel_rl.run.learners.dqn import epsilon
from kernel_rl.run.loop import run
from kernel_rl.run.validation import validate

#: a DQN of seconds on the paper's Mountain Car (a project env: episodes resume exactly): two
#: cars stepped 15 times per iteration, episodes running on
SMALL = [
    "algorithm=dqn", "env=mountain_car", "env.batch_size=2", "algorithm.train_freq=15",
    "algorithm.learning_starts=30", "algorithm.batch_size=16", "algorithm.basis_size=16",
    "algorithm.refresh_every=100", "algorithm.utd=0.5", "algorithm.target_update_interval=4",
]  # fmt: skip


@given(
    st.integers(0, 10_000), st.integers(1, 10_000), st.floats(0, 1), st.floats(0, 1),
    st.floats(0, 1),
)  # fmt: skip
def test_epsilon_falls_linearly_from_initial_to_final_then_holds(step, total, a, b, fraction):
    initial, final = max(a, b), min(a, b)
    eps = epsilon(step, total, initial, final, fraction)
    assert final - 1e-12 <= eps <= initial + 1e-12
    assert epsilon(0, total, initial, final, fraction) == (initial if fraction > 0 else final)
    if step >= fraction * total:
        assert eps == final
    later = epsilon(step + 1, total, initial, final, fraction)
    assert later <= eps + 1e-12


def q_actor(n: int = 3, d: int = 2):
    """A kernel actor with the softmax head whose f has 4 centres with random coefficients."""
    actor = make_kernel_actor(
        ActionSpace(encoding="categorical", n=n), d, RBFKernel(0.7), capacity=8, head="softmax"
    )
    g = torch.Generator().manual_seed(0)
    f = policy_of(actor).function
    f.assign_(torch.randn(4, d, generator=g), torch.randn(4, n, generator=g))
    return actor


def test_epsilon_greedy_is_greedy_at_0_uniform_at_1_and_passes_the_mode_in_evaluation():
    actor = q_actor()
    greedy = EpsilonGreedy(actor, eps=0.0)
    obs = torch.randn(4000, 2)
    td = TensorDict({"observation": obs}, batch_size=[4000])
    with set_interaction_type(ExplorationType.RANDOM):
        out = greedy(actor(td.clone()))
    q = out["logits"]
    assert torch.equal(out["action"], q.argmax(-1))
    torch.testing.assert_close(out["action_log_prob"], torch.zeros(4000))
    greedy.set_eps(1.0)
    with set_interaction_type(ExplorationType.RANDOM):
        out = greedy(actor(td.clone()))
    counts = torch.bincount(out["action"], minlength=3) / 4000
    torch.testing.assert_close(counts, torch.full((3,), 1 / 3), atol=0.03, rtol=0)
    torch.testing.assert_close(
        out["action_log_prob"], torch.full((4000,), -torch.log(torch.tensor(3.0)))
    )
    with set_interaction_type(ExplorationType.DETERMINISTIC):
        mode = greedy(actor(td.clone()))
    assert torch.equal(mode["action"], q.argmax(-1))
    with pytest.raises(ValueError, match="eps must lie in"):
        greedy.set_eps(1.5)


def test_the_dqn_loss_is_the_huber_loss_to_the_target_copy_s_max_and_its_capture_is_autograd():
    actor = q_actor()
    loss = KernelDQNLoss(actor, gamma=0.9)
    f, target_f = policy_of(actor).function, policy_of(loss.target_actor).function
    with torch.no_grad():  # the target lags: its coefficients differ
        target_f.coefficients.mul_(0.5)
    g = torch.Generator().manual_seed(1)
    B = 64
    sample = TensorDict(
        {
            "observation": torch.randn(B, 2, generator=g),
            "action": torch.randint(3, (B,), generator=g),
            "next": {
                "observation": torch.randn(B, 2, generator=g),
                "reward": torch.randn(B, 1, generator=g),
                "terminated": torch.rand(B, 1, generator=g) < 0.2,
            },
        },
        batch_size=[B],
    )
    dtype = f.active_centres.dtype
    with torch.no_grad():
        z, z2 = sample["observation"].to(dtype), sample["next", "observation"].to(dtype)
        alive = ~sample["next", "terminated"][:, 0]
        y = sample["next", "reward"][:, 0].to(dtype) + 0.9 * alive * target_f(z2).max(-1).values
    coefficients = f.active_coefficients.detach().clone().requires_grad_(True)
    phi = f.kernel.gram(z, f.active_centres)
    q = (phi @ coefficients).gather(-1, sample["action"][:, None]).squeeze(-1)
    expected = torch.nn.functional.smooth_l1_loss(q, y)
    expected.backward()
    with FunctionCapture(f) as capture:
        out = loss(sample)
        out["loss"].backward()
    torch.testing.assert_close(out["loss"].to(dtype), expected.detach(), atol=1e-5, rtol=1e-5)
    gradient = capture.gradient()  # of -loss
    from_capture = -(f.kernel.gram(gradient.centres.to(dtype), f.active_centres).T
                     @ gradient.coefficients.to(dtype))  # fmt: skip
    torch.testing.assert_close(from_capture, coefficients.grad, atol=1e-5, rtol=1e-5)
    double = KernelDQNLoss(actor, gamma=0.9, double=True)
    target = policy_of(double.target_actor).function
    with torch.no_grad():
        target.coefficients.mul_(0.5)
        chosen = f(z2).argmax(-1, keepdim=True)
        y2 = y - 0.9 * alive * (target_f(z2).max(-1).values - target(z2).gather(-1, chosen)[:, 0])
        expected = torch.nn.functional.smooth_l1_loss(q, y2)
    torch.testing.assert_close(double(sample)["loss"].to(dtype), expected, atol=1e-5, rtol=1e-5)
    loss.update_targets(1.0)
    torch.testing.assert_close(target_f.active_coefficients, f.active_coefficients)


def test_a_tiny_dqn_run_trains_the_q_function_and_anneals_eps(tmp_path, train_cfg):
    run(train_cfg(*SMALL, "algorithm.iterations=8", "algorithm.exploration_fraction=0.5"))
    ckpt = load_checkpoint(tmp_path)
    history = ckpt["state"].history
    eps = [h["train/eps"] for h in history]
    assert eps[0] < 1.0 and eps[-1] == 0.05 and eps == sorted(eps, reverse=True)
    assert all(h["train/loss"] > 0 for h in history if h.get("train/updates", 0) > 0)
    assert history[-1]["train/updates"] == int(0.5 * (8 * 30 - 30))
    assert ckpt["config"]["policy"]["head"] == "softmax"  # auto, for 2 actions too
    f = ckpt["policy"]["state_dict"]
    coefficients = next(v for k, v in f.items() if k.endswith("function.coefficients"))
    assert coefficients.abs().sum() > 0


def test_the_target_copy_moves_every_target_update_interval_th_gradient_step(tmp_path):
    cfg = validate(compose_config(["debug=tiny", *SMALL, f"run_dir={tmp_path}",
                                   "algorithm.learning_starts=16"]))  # fmt: skip
    components = build(cfg, tmp_path)
    learner = components.learner
    learner.update(next(components.batches), 0)  # fills the buffer, refreshes, steps
    components.collector.shutdown()
    target = policy_of(learner.loss.target_actor).function
    f = learner.function
    synced = []
    for _ in range(8):
        learner.gradient_step()
        learner.updates += 1
        synced.append(torch.equal(target.active_coefficients, f.active_coefficients))
    assert [learner.updates - 8 + i + 1 for i, s in enumerate(synced) if s] == [
        u for u in range(learner.updates - 7, learner.updates + 1) if u % 4 == 0
    ]


def test_a_resumed_dqn_run_ends_bit_identical(tmp_path, train_cfg):
    """The replay, f and its target copy, the landmarks, Adam and the episodes in progress
    are checkpointed and eps is a function of the env steps: 4 + 4 iterations equal 8."""
    run(train_cfg(*SMALL, "algorithm.iterations=8", run="full"))
    run(train_cfg(*SMALL, "algorithm.iterations=4", run="half"))
    run(train_cfg(*SMALL, "algorithm.iterations=8", f"resume={tmp_path / 'half'}", run="resumed"))
    full, resumed = (load_checkpoint(tmp_path / r) for r in ("full", "resumed"))
    for k, v in full["policy"]["state_dict"].items():
        torch.testing.assert_close(resumed["policy"]["state_dict"][k], v, atol=0, rtol=0, msg=k)
    for k, v in full["learner"]["loss"].items():  # the target copy
        torch.testing.assert_close(resumed["learner"]["loss"][k], v, atol=0, rtol=0, msg=k)
    assert any(k.startswith("target_actor.") for k in full["learner"]["loss"])
    assert full["learner"]["counters"] == resumed["learner"]["counters"]
    keys = ("train/loss", "train/eps", "train/q_value")
    assert [[h.get(k) for k in keys] for h in full["state"].history] == [
        [h.get(k) for k in keys] for h in resumed["state"].history
    ]


def test_dqn_with_a_linear_part_trains_it_at_parametric_lr(tmp_path, train_cfg):
    run(train_cfg(*SMALL, "policy=kernel_linear", "policy.parametric_lr=0.01",
                  "algorithm.iterations=4"))  # fmt: skip
    ckpt = load_checkpoint(tmp_path)
    groups = ckpt["learner"]["adam"]["param_groups"]
    assert [(g["name"], g["lr"]) for g in groups] == [("parametric", 0.01)]
    linear = [v for k, v in ckpt["policy"]["state_dict"].items() if "parametric" in k]
    assert linear and any(v.abs().sum() > 0 for v in linear)


@pytest.mark.parametrize(
    "overrides, key",
    [
        (["env=pendulum"], "algorithm=dqn on env.name=Pendulum-v1's Box actions"),
        (["policy.head=sigmoid"], "policy.head=sigmoid with algorithm=dqn"),
        (["policy.noise=function"], "policy.noise=function with algorithm=dqn"),
        (["collector=multi_sync"], "use collector=sync, not collector=multi_sync"),
        (["algorithm.loss_function=huber"], "algorithm.loss_function"),
        (
            ["algorithm.exploration_final_eps=0.5", "algorithm.exploration_initial_eps=0.2"],
            "algorithm.exploration_final_eps=0.5 above",
        ),
        (["algorithm.exploration_fraction=2"], "algorithm.exploration_fraction"),
        (["algorithm.target_update_interval=0"], "algorithm.target_update_interval"),
        (["critic=kernel"], "critic=kernel with algorithm=dqn"),
    ],
)
def test_what_dqn_cannot_honour_is_refused_naming_the_key(overrides, key):
    with pytest.raises(ValueError, match=re.escape(key)):
        validate(compose_config([*SMALL, *overrides]))


def test_train_py_runs_dqn_on_a_gymnasium_task_and_a_sweep_over_double(tmp_path):
    """End to end through the command line: ``python train.py -m env=cartpole algorithm=dqn
    algorithm.double=false,true`` (two jobs) writes each job's summary with its evaluation."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, str(root / "train.py"), "-m", f"hydra.sweep.dir={tmp_path}",
           "debug=tiny", "env=cartpole", "algorithm=dqn", "algorithm.train_freq=20",
           "algorithm.learning_starts=32", "algorithm.basis_size=16", "algorithm.iterations=2",
           "env.batch_size=2", "threads=1", "algorithm.double=false,true"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    summaries = sorted(tmp_path.glob("*/summary.json"))
    assert len(summaries) == 2
    for path in summaries:
        summary = json.loads(path.read_text())
        assert summary["env_steps"] == 2 * 2 * 20 and summary["eval"]["episodes"] >= 1
