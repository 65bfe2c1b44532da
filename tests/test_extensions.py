"""A new kernel, env or step rule is one class and one YAML file: nothing in kernel_rl is edited.

The three are written into a module and a config directory of the test's own, outside the
package, and used end to end: ``python train.py`` picks them by group name (Hydra's
``hydra.searchpath`` adds the directory), the run's checkpoint is read back by ``load_policy``
(the kernel rebuilt from its registered name), and validation lists the new options.
"""

import os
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

from kernel_rl.envs import BatchedTorchEnv
from kernel_rl.rkhs.kernels import StationaryKernel
from kernel_rl.optim import StepRule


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
        "env.max_steps=40", f"run_dir={run_dir}",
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

    actor = load_policy(run_dir)  # the kernel rebuilt by its registered name
    rebuilt = policy_of(actor).function.kernel
    assert type(rebuilt).__name__ == "RationalQuadraticKernel" and rebuilt.alpha == 2.0
    actions = predict(actor, torch.zeros(3, 2))
    assert actions.shape == (3,)


def test_validation_lists_the_registered_options(extension):
    import kernel_rl_extension  # noqa: F401 (registers its classes)

    from kernel_rl.envs import env_exists
    from kernel_rl.optim import STEP_RULES
    from kernel_rl.rkhs.kernels import KERNELS

    assert "kernel_rl_extension.RationalQuadraticKernel" in KERNELS.names()
    assert "kernel_rl_extension.inverse_sqrt" in STEP_RULES.names()
    assert env_exists("kernel_rl_extension.double_integrator")
    with pytest.raises(ValueError, match="unknown step rule 'inverse_sqr'.*inverse_sqrt"):
        STEP_RULES.get("inverse_sqr")
