"""TorchRL's own losses, unmodified, train a kernel policy through ``FunctionCapture``.

For each loss L, the captured functional gradient sum_t g_t k(y_t, .) (g_t = -dL/df(y_t)) must give
the derivative of L along a perturbation delta of f's coefficients: moving f by
h = sum_i delta_i k(c_i, .) changes L at the rate <grad_f L, h>_H = sum_t (dL/df(y_t)) h(y_t),
checked against central finite differences of the loss itself in float64. A few functional steps
along the captured gradient then change f and lower the loss. The losses' own randomness (SAC's
reparameterised samples, TD3's target noise) is held fixed by reseeding before every evaluation.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import A2CLoss, ClipPPOLoss, SACLoss, SoftUpdate, TD3Loss

from kernel_rl import RBFKernel, make_kernel_actor, policy_of
from kernel_rl.gradient import FunctionCapture
from kernel_rl.objectives import FunctionalReinforceLoss
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.objectives.targets import KernelSoftUpdate
from kernel_rl.optim import ConstantStep, FunctionalOptimizer, SampleBasis, VanillaDirection
from kernel_rl.policy import ObservationNormalizer

D, N = 2, 32
F64 = torch.float64


def kernel_actor(discrete: bool = False):
    spec = Categorical(3) if discrete else Bounded(-1.0, 1.0, shape=(1,), dtype=F64)
    actor = make_kernel_actor(spec, D, RBFKernel(0.6), capacity=4096, dtype=F64, mean_bound=None)
    gen = torch.Generator().manual_seed(1)
    f = policy_of(actor).function
    out = f.output_dim
    f.assign_(
        torch.rand(12, D, generator=gen, dtype=F64) * 2 - 1,
        0.5 * torch.randn(12, out, generator=gen, dtype=F64),
    )
    return actor, spec


def qvalue(action_dim: int = 1) -> ValueOperator:
    torch.manual_seed(2)
    net = MLP(in_features=D + action_dim, out_features=1, num_cells=[32, 32]).double()
    return ValueOperator(net, in_keys=["observation", "action"])


def value() -> ValueOperator:
    torch.manual_seed(3)
    return ValueOperator(
        MLP(in_features=D, out_features=1, num_cells=[16]).double(), ["observation"]
    )


def batch(actor, discrete: bool = False) -> TensorDict:
    """N transitions with actions from a slightly different behaviour policy (ratios != 1)."""
    gen = torch.Generator().manual_seed(4)
    obs = torch.rand(N, D, generator=gen, dtype=F64) * 2 - 1
    td = TensorDict({"observation": obs}, [N])
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(5)
        td = actor(td)
    td["action_log_prob"] = td["action_log_prob"] + 0.05 * torch.randn(N, generator=gen, dtype=F64)
    td["advantage"] = torch.randn(N, 1, generator=gen, dtype=F64)
    td["value_target"] = torch.randn(N, 1, generator=gen, dtype=F64)
    nxt = torch.rand(N, D, generator=gen, dtype=F64) * 2 - 1
    td["next"] = TensorDict(
        {
            "observation": nxt,
            "reward": torch.randn(N, 1, generator=gen, dtype=F64),
            "done": torch.zeros(N, 1, dtype=torch.bool),
            "terminated": torch.zeros(N, 1, dtype=torch.bool),
        },
        [N],
    )
    return td


def ppo(actor, spec):
    return ClipPPOLoss(actor, value(), entropy_bonus=False, critic_coeff=None), "loss_objective"


def ppo_entropy(actor, spec):  # a softmax head: the entropy has a closed form
    return ClipPPOLoss(actor, value(), entropy_coeff=0.05, critic_coeff=None), (
        "loss_objective",
        "loss_entropy",
    )


def a2c(actor, spec):
    return A2CLoss(actor, value(), entropy_bonus=False, critic_coeff=None), "loss_objective"


def sac(actor, spec):
    return SACLoss(actor, qvalue(), num_qvalue_nets=2, action_spec=spec), "loss_actor"


def td3(actor, spec):
    return TD3Loss(actor, qvalue(), action_spec=spec), "loss_actor"


LOSSES = {
    "ClipPPOLoss": (ppo, False),
    "ClipPPOLoss-softmax-entropy": (ppo_entropy, True),
    "A2CLoss": (a2c, False),
    "SACLoss": (sac, False),
    "TD3Loss": (td3, False),
}


def evaluate(loss, keys, td: TensorDict) -> torch.Tensor:
    """The loss's scalar (the sum of ``keys``) with its randomness held fixed; TD3's actor acts
    deterministically, as TD3's does."""
    keys = (keys,) if isinstance(keys, str) else keys
    torch.manual_seed(6)
    mode = ExplorationType.DETERMINISTIC if isinstance(loss, TD3Loss) else ExplorationType.RANDOM
    with set_exploration_type(mode), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # torchrl's "no target updater" warning
        out = loss(td.clone())
    return sum(out[k] for k in keys)


@pytest.mark.parametrize("name", list(LOSSES))
def test_the_captured_gradient_is_the_losss_derivative_along_any_perturbation(name):
    make, discrete = LOSSES[name]
    actor, spec = kernel_actor(discrete)
    loss, keys = make(actor, spec)
    f = policy_of(actor).function
    td = batch(actor, discrete)
    with FunctionCapture(f) as capture:
        evaluate(loss, keys, td).backward()
    g = capture.gradient()
    assert g.coefficients.abs().sum() > 0
    base = f.active_coefficients.clone()
    gen = torch.Generator().manual_seed(7)
    for _ in range(3):
        delta = torch.randn(base.shape, generator=gen, dtype=F64)
        h = f.kernel.gram(g.centres, f.active_centres) @ delta  # h(y_t) [M, A]
        predicted = -(g.coefficients * h).sum()  # <grad_f L, h>_H
        eps = 1e-6
        values = []
        for sign in (1, -1):
            f.coefficients[: base.shape[0]] = base + sign * eps * delta
            values.append(float(evaluate(loss, keys, td).detach()))
        f.coefficients[: base.shape[0]] = base
        fd = (values[0] - values[1]) / (2 * eps)
        assert float(predicted) == pytest.approx(fd, rel=1e-6, abs=1e-9)


@pytest.mark.parametrize("name", list(LOSSES))
def test_functional_steps_along_the_captured_gradient_lower_the_loss(name):
    make, discrete = LOSSES[name]
    actor, spec = kernel_actor(discrete)
    loss, keys = make(actor, spec)
    f = policy_of(actor).function
    td = batch(actor, discrete)
    optimizer = FunctionalOptimizer(
        f, HeadGeometry(actor), VanillaDirection(), ConstantStep(0.5), SampleBasis()
    )
    start = float(evaluate(loss, keys, td).detach())
    before = f.active_coefficients.clone()
    for _ in range(3):
        with FunctionCapture(f) as capture:
            evaluate(loss, keys, td).backward()
        optimizer.step(capture.gradient())
    assert f.num_kernels > before.shape[0]  # f itself moved (not only log-std or the critic)
    assert float(evaluate(loss, keys, td).detach()) < start


def test_a_capture_records_only_grad_enabled_calls_of_the_functions_it_watches():
    actor, _ = kernel_actor()
    other, _ = kernel_actor()
    f = policy_of(actor).function
    td = TensorDict({"observation": torch.zeros(4, D, dtype=F64)}, [4])
    with FunctionCapture(f) as capture:
        with torch.no_grad():
            actor(td.clone())  # a target computation: not recorded
        other(td.clone())  # another function: not recorded
        actor(td.clone())
        actor(td.clone())  # several calls: their kernels are summed
    assert len(capture.records) == 2
    assert capture.gradient().batch_size == torch.Size([8])
    outside = policy_of(actor)(td.clone())["loc"]
    assert not outside.requires_grad  # outside a capture f is evaluated without a graph


def test_a_capture_around_the_projects_loss_gives_its_declared_gradient():
    """The REINFORCE surrogate's captured gradient is the one FunctionalReinforceLoss emits."""
    actor, _ = kernel_actor()
    td = batch(actor).unsqueeze(0)  # one trajectory of N steps
    td["next", "done"][0, -1] = True
    td["next", "terminated"][0, -1] = True
    del td["advantage"]
    loss = FunctionalReinforceLoss(actor, gamma=0.9, baseline="none")
    with FunctionCapture(policy_of(actor).function) as capture:
        out = loss(td)
        out["loss_objective"].backward()
    torch.testing.assert_close(capture.gradient().coefficients, out["gradient"].coefficients)


def test_a_kernel_target_actor_follows_f_under_kernel_soft_update_and_not_under_soft_update():
    actor, spec = kernel_actor()
    f = policy_of(actor).function
    gen = torch.Generator().manual_seed(8)

    def target_values(loss, y):
        with loss.target_actor_network_params.to_module(loss.actor_network), torch.no_grad():
            return policy_of(loss.actor_network).function(y)

    y = torch.rand(50, D, generator=gen, dtype=F64) * 2 - 1
    for updater, follows in ((SoftUpdate, False), (KernelSoftUpdate, True)):
        loss = TD3Loss(actor, qvalue(), action_spec=spec)
        update = updater(loss, tau=0.25)
        start = target_values(loss, y)
        # f moves on its own centres (the coefficients change): the target interpolates exactly
        old = f(y)
        f.coefficients[: f.num_kernels] += 0.3
        new = f(y)
        update.step()
        expected = 0.75 * old + 0.25 * new
        if follows:
            torch.testing.assert_close(target_values(loss, y), expected)
            # f gains kernels elsewhere: the target is projected onto f's new centres
            f.add_(torch.tensor([[0.9, -0.9]], dtype=F64), torch.tensor([[2.0]], dtype=F64))
            before, now = target_values(loss, y), f(y)
            update.step()
            err = (target_values(loss, y) - (0.75 * before + 0.25 * now)).abs().max()
            assert float(err) < 1e-3 * float(now.abs().max())
        else:  # the stock updater leaves the kernel target where it started: documented
            torch.testing.assert_close(target_values(loss, y), start)
        actor, spec = kernel_actor()
        f = policy_of(actor).function


def test_a_kernel_target_actor_takes_the_normaliser_fitted_after_it_was_copied():
    """A target copied before the first batch holds the unfitted normaliser and the kernel's
    first lengthscale; KernelSoftUpdate copies the fitted ones (``copy_buffers_``, and at each
    step): the target acts on the observations as its source does."""
    spec = Bounded(-1.0, 1.0, shape=(1,), dtype=F64)
    normalizer = ObservationNormalizer(
        torch.zeros(D), torch.ones(D), to_fit=torch.ones(D, dtype=torch.bool)
    )
    actor = make_kernel_actor(spec, D, RBFKernel(0.6), capacity=64, dtype=F64, mean_bound=None,
                              normalizer=normalizer)  # fmt: skip
    loss = TD3Loss(actor, qvalue(), action_spec=spec)
    update = KernelSoftUpdate(loss, tau=0.25)
    gen = torch.Generator().manual_seed(9)
    policy_of(actor).normalizer.fit_(3 + 5 * torch.randn(100, D, generator=gen))
    target = loss.target_actor_network_params
    key = next(k for k in target.keys(True, True) if k[-1] == "scale" and "normalizer" in k)
    assert not torch.equal(target.get(key), loss.actor_network_params.get(key))
    kernel = policy_of(actor).function.kernel  # a lengthscale set from that batch too
    kernel.lengthscale.copy_(torch.full_like(kernel.lengthscale, 0.9))
    scale = next(k for k in target.keys(True, True) if k[-2:] == ("kernel", "lengthscale"))
    update.copy_buffers_()
    for k in ("loc", "scale"):
        k = (*key[:-1], k)
        torch.testing.assert_close(target.get(k), loss.actor_network_params.get(k))
    torch.testing.assert_close(target.get(scale), kernel.lengthscale)
