"""The off-policy losses on stacked critics (``kernel_rl.objectives.actor_critic``, ``.sac``,
``.td3``, ``.dqn``) compute what TorchRL's own ``SACLoss``, ``DiscreteSACLoss``, ``TD3Loss`` and
``DQNLoss`` compute.

Each pair gets one kernel actor (float64), critics with the same weights (the stacked ensemble's
copied into TorchRL's vmapped parameters) and the same seed before each evaluation: the losses,
the critics' gradients and the captured functional gradient of the actor's objective agree to
float64 rounding. The ensemble itself equals its networks run one by one.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ValueOperator
from torchrl.objectives import DiscreteSACLoss, SACLoss, TD3Loss

from kernel_rl import RBFKernel, make_kernel_actor, policy_of
from kernel_rl.gradient import FunctionCapture
from kernel_rl.objectives.actor_critic import QEnsemble
from kernel_rl.objectives.sac import KernelSACLoss
from kernel_rl.objectives.td3 import KernelTD3Loss

D, N, F64 = 2, 24, torch.float64
pytestmark = pytest.mark.filterwarnings("ignore:No target network updater")


def kernel_actor(spec):
    actor = make_kernel_actor(spec, D, RBFKernel(0.6), capacity=64, dtype=F64, mean_bound=None)
    gen = torch.Generator().manual_seed(1)
    f = policy_of(actor).function
    f.assign_(
        torch.rand(12, D, generator=gen, dtype=F64) * 2 - 1,
        0.5 * torch.randn(12, f.output_dim, generator=gen, dtype=F64),
    )
    return actor


def transitions(actions: torch.Tensor) -> TensorDict:
    gen = torch.Generator().manual_seed(4)
    terminated = torch.zeros(N, 1, dtype=torch.bool)
    terminated[::5] = True  # a few episode ends: their targets do not bootstrap
    return TensorDict(
        {
            "observation": torch.rand(N, D, generator=gen, dtype=F64) * 2 - 1,
            "action": actions,
            "next": {
                "observation": torch.rand(N, D, generator=gen, dtype=F64) * 2 - 1,
                "reward": torch.randn(N, 1, generator=gen, dtype=F64),
                "done": terminated.clone(),
                "terminated": terminated,
            },
        },
        [N],
    )


def torchrl_critic(ensemble: QEnsemble, in_keys, out_key: str) -> ValueOperator:
    widths = [ensemble.weights[0].shape[1], *(w.shape[2] for w in ensemble.weights)]
    net = MLP(in_features=widths[0], out_features=widths[-1], num_cells=widths[1:-1],
              activation_class=torch.nn.ReLU).double()  # fmt: skip
    return ValueOperator(net, in_keys=in_keys, out_keys=[out_key])


def copy_into(params, ensemble: QEnsemble) -> None:
    """The ensemble's weights into TorchRL's stacked functional parameters ([n, out, in])."""
    leaves = sorted(params.items(True, True), key=lambda kv: (int(kv[0][-2]), kv[0][-1]))
    weights = [v for k, v in leaves if k[-1] == "weight"]
    biases = [v for k, v in leaves if k[-1] == "bias"]
    with torch.no_grad():
        for mine, w, b, wb in zip(weights, ensemble.weights, ensemble.biases, biases, strict=True):
            mine.copy_(w.transpose(1, 2))
            wb.copy_(b[:, 0])


def evaluate(loss, td: TensorDict, actor, keys) -> tuple[dict, list, object]:
    """The losses (seeded), the gradients of their sum on ``params`` and the capture's
    functional gradient of the actor's objective."""
    torch.manual_seed(7)
    with FunctionCapture(policy_of(actor).function) as capture:
        out = loss(td.clone())
    total = sum(out[k] for k in keys)
    return {k: out[k].detach() for k in keys}, total, capture


def critic_grads(params) -> list[torch.Tensor]:
    return [p.grad.clone() for p in params]


def compare(mine, theirs, keys, critic_pairs) -> None:
    (lm, tm, cm), (lt, tt, ct) = mine, theirs
    for k in keys:
        torch.testing.assert_close(lm[k], lt[k], rtol=1e-10, atol=1e-12, msg=k)
    tm.backward()
    tt.backward()
    for a, b in critic_pairs():
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    gm, gt = cm.gradient(), ct.gradient()
    torch.testing.assert_close(gm.centres, gt.centres, rtol=0, atol=0)
    torch.testing.assert_close(gm.coefficients, gt.coefficients, rtol=1e-10, atol=1e-12)


def test_the_ensemble_is_its_networks_run_one_by_one():
    torch.manual_seed(0)
    ensemble = QEnsemble(3, 4, 2, [8, 5]).double()
    x = torch.randn(6, 4, dtype=F64)
    out = ensemble(x)
    assert out.shape == (3, 6, 2)
    for j in range(3):
        h = x
        for layer, (w, b) in enumerate(zip(ensemble.weights, ensemble.biases, strict=True)):
            h = h @ w[j] + b[j, 0]
            h = h.relu() if layer < 2 else h
        torch.testing.assert_close(out[j], h, rtol=1e-12, atol=1e-12)
    detached = ensemble(x, [p.detach() for p in ensemble.parameters()])
    torch.testing.assert_close(detached, out)
    assert not detached.requires_grad
    with pytest.raises(ValueError, match="hidden widths >= 1"):
        QEnsemble(2, 4, 1, [0])


def test_kernel_sac_loss_is_torchrl_s_sac_loss():
    spec = Bounded(-1.0, 1.0, shape=(1,), dtype=F64)
    actor = kernel_actor(spec)
    torch.manual_seed(2)
    ensemble = QEnsemble(2, D + 1, 1, [16, 16]).double()
    mine = KernelSACLoss(actor, ensemble, gamma=0.9, action_dim=1, alpha_init=0.7)
    theirs = SACLoss(actor, torchrl_critic(ensemble, ["observation", "action"],
                     "state_action_value"), num_qvalue_nets=2, loss_function="l2",
                     alpha_init=0.7, action_spec=spec)  # fmt: skip
    theirs.make_value_estimator(gamma=0.9)
    copy_into(theirs.qvalue_network_params, ensemble)
    copy_into(theirs.target_qvalue_network_params, ensemble)
    td = transitions(torch.rand(N, 1, dtype=F64) * 2 - 1)
    keys = ("loss_actor", "loss_qvalue", "loss_alpha", "alpha", "entropy")
    objectives = ("loss_actor", "loss_qvalue", "loss_alpha")
    a, b = evaluate(mine, td, actor, objectives), evaluate(theirs, td, actor, objectives)
    with torch.no_grad():
        torch.manual_seed(7)
        full_mine = mine(td.clone())
        torch.manual_seed(7)
        full_theirs = theirs(td.clone())
    for k in keys:
        torch.testing.assert_close(full_mine[k], full_theirs[k], rtol=1e-10, atol=1e-12, msg=k)
    compare(a, b, objectives, lambda: pairs(mine, theirs))
    torch.testing.assert_close(mine.log_alpha.grad, theirs.log_alpha.grad)


def pairs(mine, theirs):
    """(my critic gradient, TorchRL's) per layer's weight and bias."""
    leaves = sorted(theirs.qvalue_network_params.items(True, True),
                    key=lambda kv: (int(kv[0][-2]), kv[0][-1]))  # fmt: skip
    grads = {k: v.grad for k, v in leaves}
    weights = [g for k, g in grads.items() if k[-1] == "weight"]
    biases = [g for k, g in grads.items() if k[-1] == "bias"]
    for w, b, gw, gb in zip(mine.qvalue.weights, mine.qvalue.biases, weights, biases, strict=True):
        yield w.grad, gw.transpose(1, 2)
        yield b.grad[:, 0], gb


def test_the_discrete_kernel_sac_loss_is_torchrl_s_discrete_sac_loss():
    spec = Categorical(3)
    actor = kernel_actor(spec)
    torch.manual_seed(2)
    ensemble = QEnsemble(2, D, 3, [16]).double()
    mine = KernelSACLoss(actor, ensemble, gamma=0.9, num_actions=3)
    theirs = DiscreteSACLoss(actor, torchrl_critic(ensemble, ["observation"], "action_value"),
                             action_space=spec, num_actions=3, num_qvalue_nets=2,
                             loss_function="l2")  # fmt: skip
    theirs.make_value_estimator(gamma=0.9)
    copy_into(theirs.qvalue_network_params, ensemble)
    copy_into(theirs.target_qvalue_network_params, ensemble)
    td = transitions(torch.randint(0, 3, (N,)))
    objectives = ("loss_actor", "loss_qvalue", "loss_alpha")
    a, b = evaluate(mine, td, actor, objectives), evaluate(theirs, td, actor, objectives)
    for k in ("entropy", "alpha"):
        with torch.no_grad():
            torch.testing.assert_close(mine(td.clone())[k], theirs(td.clone())[k], msg=k)
    compare(a, b, objectives, lambda: pairs(mine, theirs))


def test_kernel_td3_loss_is_torchrl_s_td3_loss_and_its_target_actor_follows():
    spec = Bounded(-1.0, 1.0, shape=(1,), dtype=F64)
    actor = kernel_actor(spec)
    torch.manual_seed(2)
    ensemble = QEnsemble(2, D + 1, 1, [16]).double()
    mine = KernelTD3Loss(actor, ensemble, gamma=0.9, low=spec.space.low, high=spec.space.high,
                         policy_noise=0.2, noise_clip=0.5)  # fmt: skip
    theirs = TD3Loss(actor, torchrl_critic(ensemble, ["observation", "action"],
                     "state_action_value"), action_spec=spec, num_qvalue_nets=2,
                     loss_function="l2", policy_noise=0.2, noise_clip=0.5)  # fmt: skip
    theirs.make_value_estimator(gamma=0.9)
    copy_into(theirs.qvalue_network_params, ensemble)
    copy_into(theirs.target_qvalue_network_params, ensemble)
    td = transitions(torch.rand(N, 1, dtype=F64) * 2 - 1)
    objectives = ("loss_actor", "loss_qvalue")
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = evaluate(mine, td, actor, objectives), evaluate(theirs, td, actor, objectives)
    compare(a, b, objectives, lambda: pairs(mine, theirs))
    # the target actor: f' moves a share tau of the way to f, in H
    f, f_target = (policy_of(x).function for x in (actor, mine.target_actor))
    before = f_target.active_coefficients.clone()
    with torch.no_grad():
        f.coefficients[: f.num_kernels] += 1.0
    mine.update_targets(0.25)
    torch.testing.assert_close(f_target.active_coefficients, before + 0.25)
    critic = [p.detach() for p in mine.qvalue.parameters()]
    for t, s in zip(mine.target_qvalue.parameters(), critic, strict=True):
        torch.testing.assert_close(t, s)  # equal from the start: interpolation keeps them so


def test_a_critic_reads_the_action_where_the_loss_says():
    spec = Bounded(-1.0, 1.0, shape=(1,), dtype=F64)
    with pytest.raises(ValueError, match="action_dim .* or num_actions"):
        KernelSACLoss(kernel_actor(spec), QEnsemble(2, D + 1, 1, [4]).double(), gamma=0.9)
    with pytest.raises(ValueError, match="gamma must lie in"):
        KernelSACLoss(kernel_actor(spec), QEnsemble(2, D + 1, 1, [4]).double(), gamma=1.5,
                      action_dim=1)  # fmt: skip


def test_td3_s_action_bounds_take_the_critics_dtype():
    """A float64 action box with float32 critics: the target action's clip stays float32 (a
    promoted action would not enter the critics)."""
    spec = Bounded(-1.0, 1.0, shape=(1,), dtype=F64)
    loss = KernelTD3Loss(kernel_actor(spec), QEnsemble(2, D + 1, 1, [4]), gamma=0.9,
                         low=spec.space.low, high=spec.space.high, policy_noise=0.2,
                         noise_clip=0.5)  # fmt: skip
    assert loss.low.dtype == loss.high.dtype == torch.float32


def test_kernel_dqn_loss_is_torchrl_s_dqn_loss():
    """KernelDQNLoss against TorchRL's DQNLoss on the same kernel Q(s, .) (the softmax head's
    logits as the action values, QValueModule's greedy action; the target copy made at
    construction in both): the Huber loss and the gradient it gives f's coefficients agree."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import QValueModule
    from torchrl.objectives import DQNLoss

    from kernel_rl.objectives.dqn import KernelDQNLoss

    spec = Categorical(3)
    actor = make_kernel_actor(spec, D, RBFKernel(0.6), capacity=64, dtype=F64, head="softmax")
    gen = torch.Generator().manual_seed(1)
    f = policy_of(actor).function
    f.assign_(torch.rand(12, D, generator=gen, dtype=F64) * 2 - 1,
              0.5 * torch.randn(12, 3, generator=gen, dtype=F64))  # fmt: skip
    values = TensorDictSequential(
        policy_of(actor),
        TensorDictModule(lambda q: q, in_keys=["logits"], out_keys=["action_value"]),
        QValueModule(action_space="categorical", spec=spec),
    )
    theirs = DQNLoss(values, loss_function="smooth_l1", delay_value=True, action_space=spec)
    theirs.make_value_estimator(gamma=0.9)
    mine = KernelDQNLoss(actor, gamma=0.9)
    td = transitions(torch.randint(0, 3, (N,)))

    def loss_and_gradient(loss):
        with FunctionCapture(f) as capture:
            out = loss(td.clone())["loss"]
            out.backward()
        g = capture.gradient()
        phi = f.kernel.gram(g.centres.to(F64), f.active_centres)
        return out.detach(), phi.T @ g.coefficients.to(F64)

    (lm, gm), (lt, gt) = loss_and_gradient(mine), loss_and_gradient(theirs)
    torch.testing.assert_close(lm, lt, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(gm, gt, rtol=1e-10, atol=1e-12)
