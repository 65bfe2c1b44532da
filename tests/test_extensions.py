"""A new kernel, env, step rule, compression or learner is one class and one YAML file: nothing
in kernel_rl is edited.

They are written into a module and a config directory of the test's own, outside the package,
and used end to end: ``python train.py`` picks them by group name (Hydra's ``hydra.searchpath``
adds the directory), the run's checkpoint is read back by ``load_policy`` (the kernel rebuilt
from its registered name), and validation lists the new options. The learner is a kernel policy
trained by TorchRL's own ``A2CLoss`` with a ``ValueOperator`` critic, through a
``FunctionCapture``: its class builds its loss, critic and optimisers and says what its
checkpoint holds, and a resumed run ends bit-identical to an uninterrupted one.
"""

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

MODULE = '''
import math

import torch
from torchrl.data import Bounded, Categorical, Composite

from dataclasses import dataclass

from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import A2CLoss

from kernel_rl.envs import BatchedTorchEnv
from kernel_rl.gradient import FunctionCapture
from kernel_rl.optim import StepRule
from kernel_rl.policy import policy_of
from kernel_rl.rkhs.compression import Compressor
from kernel_rl.rkhs.kernels import StationaryKernel
from kernel_rl.run.knobs import knob
from kernel_rl.run.learners import FunctionalConfig, FunctionalLearner, load_optimizer


class RationalQuadraticKernel(StationaryKernel):
    """(1 + r^2 / (2 alpha))^-alpha."""

    def __init__(self, lengthscale, alpha: float = 1.0):
        super().__init__(lengthscale)
        self.alpha = float(alpha)

    def profile(self, r):
        return (1 + r * r / (2 * self.alpha)) ** -self.alpha

    def arguments(self):
        return {**super().arguments(), "alpha": self.alpha}


class InverseSqrtStep(StepRule):
    """delta / sqrt(k + 1) / ||d||_H."""

    name = "inverse_sqrt"
    needs_norm = True

    def __init__(self, delta: float = 1.0, reject_worse: bool = False):
        super().__init__(reject_worse)
        self.delta = float(delta)

    def initial(self, iteration, norm, fisher_quadratic):
        return self.delta / math.sqrt(iteration + 1) / norm if norm > 0 else 0.0


class LargestTerms(Compressor):
    """The budget kernels of largest |a| (over outputs), then the projection."""

    name = "largest"

    @classmethod
    def from_config(cls, node, budget, generator=None):
        return cls(budget, node["eps"])

    def select(self, kernel, centres, coefficients):
        return coefficients.abs().amax(1).argsort(descending=True)[: self.budget]


class DoubleIntegrator(BatchedTorchEnv):
    """A point on a line pushed left or right; reward -x^2."""

    env_name = "double_integrator"

    def __init__(self, batch_size=1, max_steps=50, device="cpu", seed=None):
        super().__init__(batch_size, max_steps, device, seed)
        self.x = torch.zeros(self.batch_size, dtype=torch.float64, device=self.device)
        self.v = torch.zeros_like(self.x)

    def _make_specs(self):
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Bounded(-2.0, 2.0, shape=(*bs, 2), dtype=torch.float32, device=self.device),
            shape=bs,
        )
        self.action_spec = Categorical(2, shape=bs, device=self.device)

    def _init_state(self, mask):
        u = torch.rand(*self.batch_size, generator=self.rng, device=self.device, dtype=torch.float64)
        self.x = torch.where(mask, 2 * u - 1, self.x)
        self.v = torch.where(mask, torch.zeros_like(self.v), self.v)

    def _transition(self, action):
        push = 2.0 * action.reshape(self.batch_size).double() - 1.0
        self.v = (self.v + 0.1 * push).clamp(-2, 2)
        self.x = (self.x + 0.1 * self.v).clamp(-2, 2)
        return -self.x * self.x, torch.zeros_like(self.x, dtype=torch.bool)

    def _observe(self):
        return self._td(observation=torch.stack([self.x, self.v], -1).to(torch.float32))


@dataclass
class A2CConfig(FunctionalConfig):
    name: str = "kernel_rl_extension.a2c"
    critic_lr: float = knob(1e-2, "the critic's Adam rate", (0, 1, False, True))
    gae_lambda: float = 0.95


class A2CLearner(FunctionalLearner):
    """f trained by torchrl's A2CLoss (GAE advantages from a ValueOperator MLP critic)."""

    name = "a2c"
    Config = A2CConfig
    gradient_producer = "a FunctionCapture around A2CLoss"
    provides = frozenset({"outputs", "f_values", "scale"})

    def __init__(self, cfg, actor, env, run_dir):
        super().__init__(cfg, actor, env, run_dir)
        d = env.observation_spec["observation"].shape[-1]
        net = MLP(in_features=d, out_features=1, num_cells=[32])
        self.critic = ValueOperator(net, in_keys=["observation"])
        self.loss = A2CLoss(actor, self.critic, entropy_bonus=False)
        self.loss.make_value_estimator(gamma=cfg.algorithm.gamma, lmbda=cfg.algorithm.gae_lambda)
        self.critic_optimizer = torch.optim.Adam(net.parameters(), lr=cfg.algorithm.critic_lr)

    def modules(self):
        return {"critic": self.critic}

    def update(self, batch, iteration):
        with torch.no_grad():
            self.loss.value_estimator(batch)
        with FunctionCapture(policy_of(self.actor).function) as capture:
            out = self.loss(batch)
            self.critic_optimizer.zero_grad()
            (out["loss_objective"] + out["loss_critic"]).backward()
        self.critic_optimizer.step()
        self.last_gradient = capture.gradient()
        stats = self.optimizer.step(self.last_gradient)
        return {
            **{f"train/{k}": v for k, v in stats.items()},
            "train/loss_critic": float(out["loss_critic"]),
            "train/return_mean": float(batch["next", "reward"].sum(-2).mean()),
        }

    def state_dict(self):
        return {**super().state_dict(), "critic": self.critic.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict()}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.critic.load_state_dict(state["critic"])
        load_optimizer(self.critic_optimizer, state["critic_optimizer"])
'''

YAMLS = {
    "kernel/rq.yaml": """
        _target_: kernel_rl_extension.RationalQuadraticKernel
        lengthscale: 0.3
        alpha: 2.0
    """,
    "env/double_integrator.yaml": """
        name: kernel_rl_extension.double_integrator
        batch_size: 4
        max_steps: 40
        options: {}
        eval_options: {}
    """,
    "algorithm/step/inverse_sqrt.yaml": """
        _target_: kernel_rl_extension.InverseSqrtStep
        delta: 2.0
    """,
    "compression/largest.yaml": """
        name: kernel_rl_extension.largest
        budget: 30
        eps: 1.0e-08
    """,
    "algorithm/a2c.yaml": """
        defaults:
          - direction: vanilla
          - step: norm
          - override /critic@_global_.critic: none
          - _self_
        name: kernel_rl_extension.a2c
        iterations: 3
        gamma: 0.95
        basis: batch
        basis_size: 64
        step:
          delta: 0.5
        critic_lr: 0.01
    """,
}


@pytest.fixture
def extension(tmp_path, monkeypatch):
    """The module (on sys.path, and on PYTHONPATH for subprocesses) and the config directory."""
    (tmp_path / "kernel_rl_extension.py").write_text(MODULE)
    configs = tmp_path / "configs"
    for name, text in YAMLS.items():
        (configs / name).parent.mkdir(parents=True, exist_ok=True)
        (configs / name).write_text(textwrap.dedent(text).lstrip())
    monkeypatch.syspath_prepend(str(tmp_path))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    return configs, env


def test_a_kernel_an_env_and_a_step_rule_each_one_class_and_one_yaml(tmp_path, extension):
    configs, env = extension
    run_dir = tmp_path / "run"
    cmd = [
        sys.executable, str(ROOT / "train.py"), f"hydra.searchpath=[file://{configs}]",
        "kernel=rq", "env=double_integrator", "algorithm/step=inverse_sqrt",
        "algorithm.iterations=2", "critic=none", "algorithm.baseline=mean", "debug=tiny",
        "env.max_steps=40", "compression=largest", f"run_dir={run_dir}",
    ]  # fmt: skip
    done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]

    from kernel_rl import load_policy, policy_of, predict
    from kernel_rl.run.checkpoint import load_checkpoint

    saved = load_checkpoint(run_dir)
    assert saved["state"].iteration == 2
    step = saved["config"]["algorithm"]["step"]
    assert step == {"_target_": "kernel_rl_extension.InverseSqrtStep", "delta": 2.0}
    history = saved["state"].history
    assert all(h["train/direction_norm"] > 0 for h in history)  # the rule asked for the norm
    # eta = delta / sqrt(k + 1) / ||d||: the new rule's own formula, iteration by iteration
    for k, h in enumerate(history):
        assert h["train/eta"] == pytest.approx(2.0 / (k + 1) ** 0.5 / h["train/direction_norm"])
    # the new compression kept f to its budget of 30 kernels, by projection
    assert [h["train/num_kernels"] for h in history] == [30, 30]
    assert all(0 <= h["train/policy_residual"] < 1 for h in history)

    actor = load_policy(run_dir)  # the kernel rebuilt by its registered name
    rebuilt = policy_of(actor).function.kernel
    assert type(rebuilt).__name__ == "RationalQuadraticKernel" and rebuilt.alpha == 2.0
    actions = predict(actor, torch.zeros(3, 2))
    assert actions.shape == (3,)


def test_validation_lists_the_registered_options(extension):
    import kernel_rl_extension  # noqa: F401 (registers its classes)

    from kernel_rl.envs import env_exists
    from kernel_rl.optim import STEP_RULES
    from kernel_rl.rkhs.compression import COMPRESSORS
    from kernel_rl.rkhs.kernels import KERNELS

    assert "kernel_rl_extension.RationalQuadraticKernel" in KERNELS.names()
    assert "kernel_rl_extension.largest" in COMPRESSORS.names()
    assert "kernel_rl_extension.inverse_sqrt" in STEP_RULES.names()
    assert env_exists("kernel_rl_extension.double_integrator")
    with pytest.raises(ValueError, match="unknown step rule 'inverse_sqr'.*inverse_sqrt"):
        STEP_RULES.get("inverse_sqr")


def test_a_new_learner_is_one_class_and_one_yaml_and_resumes_bit_identical(tmp_path, extension):
    """``algorithm=a2c`` from outside the package: a kernel policy trained by TorchRL's A2CLoss
    with a ValueOperator critic; 3 iterations equal 2 then a resume to 3, f and the critic alike."""
    configs, env = extension

    def train(name, *extra):
        cmd = [
            sys.executable, str(ROOT / "train.py"), f"hydra.searchpath=[file://{configs}]",
            "algorithm=a2c", "env=double_integrator", "debug=tiny", "env.max_steps=40",
            f"run_dir={tmp_path / name}", *extra,
        ]  # fmt: skip
        done = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=600)  # fmt: skip
        assert done.returncode == 0, done.stderr[-3000:]

    train("full")
    train("half", "algorithm.iterations=2")
    train("resumed", f"resume={tmp_path / 'half'}")

    from kernel_rl.run.checkpoint import load_checkpoint

    full, resumed = (load_checkpoint(tmp_path / r) for r in ("full", "resumed"))
    assert full["state"].iteration == resumed["state"].iteration == 3
    assert full["config"]["algorithm"]["name"] == "kernel_rl_extension.a2c"
    f_state = full["policy"]["state_dict"]
    count = next(v for k, v in f_state.items() if k.endswith("function.count"))
    assert int(count) > 0  # the captured A2C gradient moved f
    for k, v in f_state.items():
        torch.testing.assert_close(resumed["policy"]["state_dict"][k], v, atol=0, rtol=0, msg=k)
    for k, v in full["learner"]["critic"].items():
        torch.testing.assert_close(resumed["learner"]["critic"][k], v, atol=0, rtol=0, msg=k)
    assert [h["train/loss_critic"] for h in full["state"].history] == [
        h["train/loss_critic"] for h in resumed["state"].history
    ]


#: a learner written inside the package (``kernel_rl/run/learners/still.py``): f stays as it is
STILL = '''
from dataclasses import dataclass
from typing import Any

from kernel_rl.run.learners.base import Learner, LearnerConfig


@dataclass
class StillConfig(LearnerConfig):
    name: str = "still"


class StillLearner(Learner):
    """Leaves f at zero and reports the batch's mean reward."""

    name = "still"
    Config = StillConfig

    def update(self, batch, iteration: int) -> dict[str, Any]:
        return {"train/return_mean": float(batch["next", "reward"].mean())}
'''


def test_a_learner_inside_the_package_is_one_class_file_and_one_yaml(tmp_path):
    """A copy of the project with one more module in ``kernel_rl/run/learners/`` and its
    ``configs/algorithm`` YAML, and nothing else edited (no import line, no list): ``python
    train.py algorithm=still`` trains with it, since the learners' registry imports every module
    of its package before its first lookup."""
    copy = tmp_path / "project"
    for part in ("kernel_rl", "envs", "configs"):
        shutil.copytree(ROOT / part, copy / part, symlinks=True,
                        ignore=shutil.ignore_patterns("__pycache__"))  # fmt: skip
    shutil.copy(ROOT / "train.py", copy / "train.py")
    (copy / "kernel_rl" / "run" / "learners" / "still.py").write_text(STILL)
    (copy / "configs" / "algorithm" / "still.yaml").write_text(
        "defaults:\n  - override /critic@_global_.critic: none\n"
        "  - override /compression@_global_.compression: none\n  - _self_\n\nname: still\n"
        "iterations: 2\ngamma: 0.98\n"
    )
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "train.py", "algorithm=still", "debug=tiny", "env=mountain_car",
         "kernel.lengthscale=0.5",
         f"run_dir={run_dir}"],
        cwd=copy, capture_output=True, text=True, timeout=300,
        env={**os.environ, "PYTHONPATH": str(copy)},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["iterations"] == 3 and summary["num_kernels"] == 0
    assert "name: still" in (run_dir / "config.yaml").read_text()
