"""Functional-gradient objectives against exact answers on a problem small enough to enumerate.

The chain: 1-D observations, start at y0; action a in {0, 1} moves to y_{1+a}; a second action
there ends the episode with reward R[state, action]. The sigmoid kernel policy depends on f only
through f(y0), f(y1), f(y2), so J(f) is a closed-form function of three numbers, and its
functional gradient is sum_s dJ/df(y_s) k(y_s, .).
"""

import math
import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical

from kernel_rl import RBFKernel, make_kernel_actor, policy_of
from kernel_rl.gradient import FunctionalGradient
from kernel_rl.objectives import FunctionalReinforceLoss, OnlineGPOMDP
from kernel_rl.objectives.score import HeadGeometry
from kernel_rl.optim import (
    STEP_RULES,
    AdaptiveKLStep,
    FunctionalOptimizer,
    GridBasis,
    KLDecayStep,
    KLStep,
    NaturalDirection,
    NormStep,
    make_basis,
)
from kernel_rl.rkhs.compression import GreedyBasis, RandomSubset, project
from kernel_rl.rkhs.design import Design

Y = torch.tensor([[0.0], [0.7], [-0.6]], dtype=torch.float64)  # y0, y1 (after a=0), y2 (after a=1)
R = torch.tensor([[1.0, 0.0], [0.2, 0.6]], dtype=torch.float64)  # reward at y1 / y2 for a = 0, 1
TEST_POINTS = torch.linspace(-1.5, 1.5, 13, dtype=torch.float64).unsqueeze(-1)


def optimizer(actor, rule="constant", regularization=0.0, compressor=None, basis="samples", **kw):
    """A FunctionalOptimizer of the actor's f with the given step rule."""
    return FunctionalOptimizer(
        policy_of(actor).function,
        HeadGeometry(actor),
        step=STEP_RULES.get(rule)(**kw),
        basis=make_basis(basis, 64),
        regularization=regularization,
        compressor=compressor,
    )


def make_actor():
    actor = make_kernel_actor(Categorical(2), 1, RBFKernel(0.5), capacity=64, dtype=torch.float64)
    f = policy_of(actor).function
    f.add_(torch.tensor([[0.3], [-0.5]]), torch.tensor([[0.4], [-0.8]]))
    return actor


def exact_J(fvals: torch.Tensor) -> torch.Tensor:
    """J from (f(y0), f(y1), f(y2)); mu(a=1 | y) = sigmoid(f(y))."""
    p = torch.sigmoid(fvals)
    second = torch.stack(
        [(1 - p[1]) * R[0, 0] + p[1] * R[0, 1], (1 - p[2]) * R[1, 0] + p[2] * R[1, 1]]
    )
    return (1 - p[0]) * second[0] + p[0] * second[1]


def J_of(actor) -> torch.Tensor:
    return exact_J(policy_of(actor).function(Y)[:, 0])


def exact_gradient_at(actor, points):
    fvals = policy_of(actor).function(Y)[:, 0].clone().requires_grad_(True)
    (d,) = torch.autograd.grad(exact_J(fvals), fvals)
    return policy_of(actor).function.kernel(points, Y) @ d


def sample_chain(actor, n, generator=None, noise=0.0):
    """n trajectories [n, 2] of the chain, sampled with the actor (a TensorDict like a collector's).
    ``noise``: an exogenous N(0, noise^2) term xi added to the final reward (J is unchanged) and
    written as ``("next", "reference_reward")``, what a reference strategy would earn from it."""
    f = policy_of(actor).function
    with torch.no_grad():
        p0 = torch.sigmoid(f(Y[:1])[0, 0]).expand(n)
        a0 = torch.bernoulli(p0, generator=generator).long()
        y1 = Y[1 + a0]
        p1 = torch.sigmoid(f(y1)[:, 0])
        a1 = torch.bernoulli(p1, generator=generator).long()
    obs = torch.stack([Y[0].expand(n, 1), y1], 1)
    action = torch.stack([a0, a1], 1)
    logp = torch.stack(
        [torch.where(a0 == 1, p0, 1 - p0).log(), torch.where(a1 == 1, p1, 1 - p1).log()], 1
    )
    xi = noise * torch.randn(n, dtype=torch.float64, generator=generator)
    zero = torch.zeros(n, dtype=torch.float64)
    reward = torch.stack([zero, R[a0, a1] + xi], 1)
    done = torch.tensor([False, True]).expand(n, 2)
    return TensorDict(
        {
            "observation": obs,
            "action": action,
            "action_log_prob": logp,
            "next": {
                "observation": torch.stack([y1, y1], 1),
                "reward": reward.unsqueeze(-1),
                "reference_reward": torch.stack([zero, xi], 1).unsqueeze(-1),
                "done": done.unsqueeze(-1),
                "terminated": done.unsqueeze(-1),
            },
        },
        batch_size=[n, 2],
    )


def estimate_at(out, kernel, points):
    g = out["gradient"]
    return kernel(points, g.centres.double()) @ g.coefficients.double()[:, 0]


@pytest.mark.parametrize(
    "returns, baseline",
    [("total", "none"), ("total", "mean"), ("reward_to_go", "none"), ("reward_to_go", "mean")],
)
def test_batch_gradient_matches_exact_functional_gradient(returns, baseline):
    torch.manual_seed(0)
    actor = make_actor()
    loss = FunctionalReinforceLoss(actor, gamma=1.0, returns=returns, baseline=baseline)
    kernel = policy_of(actor).function.kernel
    estimates = torch.stack(
        [estimate_at(loss(sample_chain(actor, 4000)), kernel, TEST_POINTS) for _ in range(20)]
    )
    mean, se = estimates.mean(0), estimates.std(0) / math.sqrt(len(estimates))
    exact = exact_gradient_at(actor, TEST_POINTS)
    assert ((mean - exact).abs() <= 4 * se + 2e-3).all(), (mean, exact, se)


@pytest.mark.parametrize("returns", ["total", "reward_to_go"])
def test_reference_baseline_is_unbiased_and_removes_exogenous_noise(returns):
    """An input-driven baseline: the reward carries exogenous noise xi that the actions cannot
    change; subtracting the reference's return (xi) keeps the estimate on the exact gradient and
    cuts its spread far below the mean baseline's."""
    torch.manual_seed(2)
    actor = make_actor()
    kernel = policy_of(actor).function.kernel
    exact = exact_gradient_at(actor, TEST_POINTS)
    spread = {}
    for baseline in ("mean", "reference"):
        loss = FunctionalReinforceLoss(actor, gamma=1.0, returns=returns, baseline=baseline)
        estimates = torch.stack(
            [estimate_at(loss(sample_chain(actor, 4000, noise=3.0)), kernel, TEST_POINTS)
             for _ in range(20)]
        )  # fmt: skip
        mean, se = estimates.mean(0), estimates.std(0) / math.sqrt(len(estimates))
        assert ((mean - exact).abs() <= 4 * se + 2e-3).all(), (baseline, mean, exact, se)
        spread[baseline] = estimates.std(0).max()
    assert spread["reference"] < 0.25 * spread["mean"], spread


def test_reference_baseline_needs_the_reference_reward():
    actor = make_actor()
    batch = sample_chain(actor, 10)
    del batch["next", "reference_reward"]
    loss = FunctionalReinforceLoss(actor, gamma=1.0, baseline="reference")
    with pytest.raises(KeyError, match="reference_reward"):
        loss(batch)


def test_small_step_along_the_estimate_increases_J():
    torch.manual_seed(1)
    actor = make_actor()
    before = J_of(actor)
    out = FunctionalReinforceLoss(actor, gamma=1.0, baseline="mean")(sample_chain(actor, 20_000))
    optimizer(actor, eta=0.5).step(out["gradient"])
    assert J_of(actor) > before + 1e-4


def test_the_exact_gradient_oracle_matches_finite_differences():
    """The oracle ``exact_gradient_at`` (the functional gradient of the chain's exact J, which
    the estimator tests above compare the loss's estimates with) is checked here on its own:
    its value at x is J's directional derivative along k(x, .), by finite differences."""
    actor = make_actor()
    f = policy_of(actor).function
    x = torch.tensor([[0.25]], dtype=torch.float64)
    eps = 1e-5
    h = f.kernel(Y, x)[:, 0]  # f + eps k(x, .) shifts f(y_s) by eps k(y_s, x)
    base = f(Y)[:, 0]
    fd = (exact_J(base + eps * h) - exact_J(base - eps * h)) / (2 * eps)
    # <grad J, k(x, .)>_H = (grad J)(x) by the reproducing property
    torch.testing.assert_close(exact_gradient_at(actor, x)[0], fd, atol=1e-8, rtol=1e-6)


def test_shrinkage_is_the_gradient_of_the_norm_penalty():
    actor = make_actor()
    f = policy_of(actor).function
    old = f.like().copy_(f)
    eta, lam = 0.1, 0.5
    empty = FunctionalGradient(
        centres=torch.zeros(0, 1), coefficients=torch.zeros(0, 1), batch_size=[0]
    )
    stats = optimizer(actor, eta=eta, regularization=lam).step(empty)
    assert stats["shrink"] == pytest.approx(1 - eta * lam)
    # (f_new - f) / eta = -lam f, the functional gradient of -lam/2 ||f||^2: check it on a direction h
    h = old.like().add_(torch.tensor([[0.1]]), torch.tensor([[1.0]]))
    step = (
        old.like(capacity=old.capacity * 2)
        .copy_(f)
        .add_(old.active_centres, -old.active_coefficients)
    )
    e = 1e-6

    def penalty(sign):
        g = (
            old.like(capacity=old.capacity * 2)
            .copy_(old)
            .add_(h.active_centres, sign * e * h.active_coefficients)
        )
        return -lam / 2 * g.norm() ** 2

    fd = (penalty(1) - penalty(-1)) / (2 * e)
    torch.testing.assert_close(step.inner(h) / eta, fd, atol=1e-6, rtol=1e-5)


def make_g(n=200, d=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return (
        RBFKernel(0.4).double(),
        torch.rand(n, d, generator=gen, dtype=torch.float64),
        torch.randn(n, 2, generator=gen, dtype=torch.float64),
    )


def test_projection_residual_is_orthogonal_to_the_basis():
    kernel, c, a = make_g()
    basis = c[torch.randperm(200)[:40]]
    comp = project(kernel, c, a, basis, eps=0.0)
    # <g~ - g, k(b_i, .)>_H = g~(b_i) - g(b_i)
    residual_at_basis = kernel(basis, basis) @ comp.coefficients - kernel(basis, c) @ a
    assert residual_at_basis.abs().max() < 1e-7 * a.abs().max()
    assert 0 < comp.relative_residual < 1


@pytest.mark.parametrize("tol", [0.3, 0.1, 0.01])
def test_greedy_meets_its_residual_target(tol):
    kernel, c, a = make_g()
    comp = GreedyBasis(budget=200, tol=tol)(kernel, c, a)
    assert comp.relative_residual <= tol + 1e-6
    assert comp.centres.shape[0] < 200
    # and does better than a random basis of the same size
    random = RandomSubset(comp.centres.shape[0], generator=torch.Generator().manual_seed(0))(
        kernel, c, a
    )
    assert comp.relative_residual <= random.relative_residual


def test_greedy_stops_at_budget():
    kernel, c, a = make_g()
    comp = GreedyBasis(budget=25)(kernel, c, a)
    assert comp.centres.shape[0] == 25 and comp.relative_residual > 0


def test_importance_weights_are_one_on_policy():
    torch.manual_seed(2)
    actor = make_actor()
    td = sample_chain(actor, 500)
    plain = FunctionalReinforceLoss(actor, gamma=1.0, importance="plain")(td)
    none = FunctionalReinforceLoss(actor, gamma=1.0, importance="none")(td)
    torch.testing.assert_close(plain["gradient", "coefficients"], none["gradient"].coefficients)
    assert float(plain["ess"]) == pytest.approx(500, rel=1e-6)


@pytest.mark.parametrize("mode", ["plain", "self_normalized"])
def test_reweighted_old_data_matches_on_policy_in_expectation(mode):
    torch.manual_seed(3)
    old = make_actor()
    new = make_actor()
    policy_of(new).function.add_(torch.tensor([[0.0]]), torch.tensor([[0.7]]))
    kernel = policy_of(new).function.kernel
    loss = FunctionalReinforceLoss(new, gamma=1.0, baseline="none", importance=mode)
    est = torch.stack(
        [estimate_at(loss(sample_chain(old, 4000)), kernel, TEST_POINTS) for _ in range(20)]
    )
    mean, se = est.mean(0), est.std(0) / math.sqrt(len(est))
    exact = exact_gradient_at(new, TEST_POINTS)
    assert ((mean - exact).abs() <= 4 * se + 5e-3).all(), (mean, exact)


def test_per_step_ratios_weigh_each_step_by_its_own_ratio():
    """importance=per_step: each sample's coefficient and surrogate weight are the on-policy
    ones times its own mu_new(u_t|y_t) / mu_old(u_t|y_t), not its trajectory's product."""
    torch.manual_seed(3)
    old, new = make_actor(), make_actor()
    policy_of(new).function.add_(torch.tensor([[0.0]]), torch.tensor([[0.7]]))
    td = sample_chain(old, 300)
    per_step = FunctionalReinforceLoss(new, gamma=1.0, baseline="none", importance="per_step")(td)
    none = FunctionalReinforceLoss(new, gamma=1.0, baseline="none")(td)
    g = per_step["gradient"]
    geometry = HeadGeometry(new)
    values_old = policy_of(old).function(g.centres)
    ratio = (geometry.log_prob(g.outputs, g.action) - geometry.log_prob(values_old, g.action)).exp()
    assert not torch.allclose(ratio, torch.ones_like(ratio))
    torch.testing.assert_close(g.coefficients[:, 0], ratio * none["gradient"].coefficients[:, 0])
    torch.testing.assert_close(g.weight, ratio * none["gradient"].weight)
    assert float(per_step["ess"]) == pytest.approx(
        float(ratio.sum() ** 2 / (ratio**2).sum()), rel=1e-5
    )


def test_an_anchor_bounds_the_total_kl_of_several_steps():
    """Steps on one batch with an anchor (the values the first started from): each step's KL is
    within its own radius and the KL from the anchor within the total one, which the last
    steps meet from below; a step that starts at the total radius is not taken."""
    from kernel_rl.optim.optimizer import KL_RTOL

    torch.manual_seed(6)
    actor = make_actor()
    f, geometry = policy_of(actor).function, HeadGeometry(actor)
    batch = sample_chain(actor, 2000)
    loss = FunctionalReinforceLoss(actor, gamma=1.0, importance="per_step")
    opt = FunctionalOptimizer(
        f, geometry, NaturalDirection(1e-3), KLStep(max_kl=0.05), GridBasis(16)
    )
    anchor = None
    for _ in range(5):
        g = loss(batch)["gradient"]
        anchor = anchor if anchor is not None else (g.outputs.double(), 0.08)
        stats = opt.step(g, anchor=anchor if opt.iteration else None)
        total = float(geometry.kl(anchor[0], f(g.centres).double()).mean())
        assert stats["kl"] <= 0.05 and total <= 0.08, (stats, total)
        if "anchor_kl" in stats:
            assert stats["anchor_kl"] == pytest.approx(total, rel=1e-6)
    assert 0.08 * (1 - KL_RTOL) <= total  # the last steps stopped at the total radius
    assert stats["eta"] == 0.0
    with pytest.raises(ValueError, match="needs a KL step rule"):
        optimizer(actor, "norm", delta=0.1).step(g, anchor=anchor)


def test_an_annealed_trust_region_meets_its_shrinking_radius():
    """kl_decay: the k-th step's measured KL on the batch is max_kl / (1 + k / decay_steps), met
    from below to the optimizer's tolerance; the radius is logged and survives a state round trip."""
    from kernel_rl.optim.optimizer import KL_RTOL

    torch.manual_seed(6)
    actor = make_actor()
    f, geometry = policy_of(actor).function, HeadGeometry(actor)
    rule = KLDecayStep(max_kl=0.05, decay_steps=2.0, decay_power=1.0)
    opt = FunctionalOptimizer(f, geometry, NaturalDirection(1e-3), rule, GridBasis(16))
    loss = FunctionalReinforceLoss(actor, gamma=1.0)
    for k in range(4):
        g = loss(sample_chain(actor, 2000))["gradient"]
        before = f(g.centres).double()
        stats = opt.step(g)
        radius = 0.05 / (1 + k / 2.0)
        measured = float(geometry.kl(before, f(g.centres).double()).mean())
        assert rule.report() == {"max_kl": pytest.approx(radius)}
        assert radius * (1 - KL_RTOL) <= measured <= radius * (1 + 1e-9), (k, measured)
        assert stats["kl"] == pytest.approx(measured, rel=1e-6)
    fresh = KLDecayStep(max_kl=0.05, decay_steps=2.0)
    fresh.load_state_dict(rule.state_dict())
    assert fresh.radius == rule.radius


@pytest.mark.parametrize("bad", [{"decay_steps": 0.0}, {"decay_power": -1.0}, {"max_kl": 0.0}])
def test_bad_kl_decay_is_refused(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        KLDecayStep(**bad)


@pytest.mark.parametrize("compressor", [RandomSubset(50), GreedyBasis(50)])
def test_budget_is_never_exceeded(compressor):
    torch.manual_seed(4)
    actor = make_actor()
    f = policy_of(actor).function
    loss = FunctionalReinforceLoss(actor, gamma=1.0)
    opt = optimizer(actor, eta=0.3, regularization=0.01, compressor=compressor)
    ptr = f.centres.data_ptr()
    for _ in range(100):
        opt.step(loss(sample_chain(actor, 16))["gradient"])
        assert f.num_kernels <= 50
    assert f.centres.data_ptr() == ptr and f.capacity == 64


def test_step_rules():
    rule = STEP_RULES.get
    assert rule("constant")(eta=0.2).initial(5, 1.0, 1.0) == 0.2
    assert rule("decay")(eta=1.0, decay_steps=10, decay_power=1).initial(
        10, 1.0, 1.0
    ) == pytest.approx(0.5)
    assert rule("norm")(delta=0.5).initial(0, 2.0, 1.0) == pytest.approx(0.25)
    assert rule("norm_decay")(delta=0.5, decay_steps=4).initial(4, 2.0, 1.0) == pytest.approx(0.125)
    assert rule("kl")(max_kl=0.02).initial(0, 1.0, 4.0) == pytest.approx(0.1)
    assert rule("kl_decay")(max_kl=0.04, decay_steps=2).initial(2, 1.0, 4.0) == pytest.approx(0.1)
    own = [n for n in STEP_RULES.names() if "." not in n]  # (other tests register their own)
    needs = {n: (c.needs_norm, c.needs_fisher, c.adapts) for n, c in zip(
        own, map(STEP_RULES.get, own), strict=True)}  # fmt: skip
    assert needs == {
        "constant": (False, False, False), "decay": (False, False, False),
        "norm": (True, False, False), "norm_decay": (True, False, False),
        "kl": (False, True, False), "kl_decay": (False, True, False),
        "kl_adaptive": (False, True, True),
    }  # fmt: skip
    actor = make_actor()
    f = policy_of(actor).function
    out = FunctionalReinforceLoss(actor, gamma=1.0)(sample_chain(actor, 64))
    g = f.like(capacity=256).add_(out["gradient", "centres"], out["gradient", "coefficients"])
    before = f.like().copy_(f)
    optimizer(actor, "norm", delta=0.1).step(out["gradient"])
    diff = f.like(capacity=128).copy_(f).add_(before.active_centres, -before.active_coefficients)
    assert float(diff.norm()) == pytest.approx(0.1, rel=1e-6) and float(g.norm()) > 0


@pytest.mark.parametrize("rule", ["foo", "adam"])
def test_bad_step_rule_is_refused(rule):
    with pytest.raises(ValueError, match=f"unknown step rule '{rule}'.*known: constant"):
        STEP_RULES.get(rule)


@pytest.mark.parametrize("max_kl", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_max_kl_is_refused(max_kl):
    with pytest.raises(ValueError, match="max_kl"):
        KLStep(max_kl=max_kl)


def judge(rule, returns):
    """``assess`` the batch drawn after a step (the optimizer tells the rule it stepped)."""
    rule.step_taken()
    return rule.assess(returns)


def test_adaptive_trust_region_follows_the_measured_change_of_the_return():
    """kl_adaptive: the radius grows when the return rose beyond the noise, shrinks when it fell
    beyond it, stays otherwise, within [max_kl / span, max_kl * span]; kl leaves it alone."""
    rule = AdaptiveKLStep(max_kl=0.1, kl_growth=2.0, kl_span=4.0)
    noise = torch.tensor([-1.0, 1.0] * 50)  # standard error 0.1005
    assert rule.assess(noise)["max_kl"] == 0.1  # the first batch only sets the reference
    assert judge(rule, noise + 0.1)["max_kl"] == 0.1  # z = 0.70: within the noise
    assert judge(rule, noise + 0.4)["max_kl"] == pytest.approx(0.2)  # z = 2.1
    assert rule.initial(0, 1.0, 4.0) == pytest.approx(math.sqrt(2 * 0.2 / 4.0))
    for k in range(1, 5):
        judge(rule, noise + 0.4 + k)
    assert rule.radius == pytest.approx(0.4)  # capped at max_kl * span
    for k in range(1, 7):
        judge(rule, noise - k)
    assert rule.radius == pytest.approx(0.025)  # floored at max_kl / span
    assert rule.assess(noise + 100)["return_z"] == 0.0  # no step since: nothing to judge
    assert rule.radius == pytest.approx(0.025)
    state = rule.state_dict()
    fresh = AdaptiveKLStep(max_kl=0.1, kl_growth=2.0, kl_span=4.0)
    fresh.load_state_dict(state)
    assert (fresh.radius, fresh.last, fresh.pending) == (rule.radius, rule.last, rule.pending)
    fixed = KLStep(max_kl=0.1)
    assert fixed.assess(noise) == {} and fixed.assess(noise + 10) == {} and fixed.radius == 0.1


def test_reject_worse_rejects_a_significant_fall_and_keeps_the_reference():
    rule = KLStep(max_kl=0.1, reject_worse=True)
    noise = torch.tensor([-1.0, 1.0] * 50)  # standard error 0.1005
    assert rule.assess(noise + 5)["rejected"] == 0.0
    assert judge(rule, noise + 4.9)["rejected"] == 0.0  # within the noise: accepted
    out = judge(rule, noise + 4.5)  # z = -2.8 against the last accepted batch (4.9)
    assert out["rejected"] == 1.0 and out["return_z"] == pytest.approx(-2.81, abs=0.01)
    assert rule.last is not None and rule.last[0] == pytest.approx(4.9)  # the reference stays
    assert judge(rule, noise + 4.85)["rejected"] == 0.0 and rule.radius == 0.1
    with pytest.raises(ValueError, match="finite returns"):
        rule.assess(torch.tensor([1.0]))
    for bad in ({"kl_growth": 0.5}, {"kl_span": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            AdaptiveKLStep(**bad)


def test_the_batch_after_a_rejection_is_not_judged_but_becomes_the_reference():
    """After a rejection the next batch comes from the restored policy: there is no step to
    judge (comparing it with the reference of the same policy rejected ~16% of such batches, and
    took no step), so it is accepted and becomes the reference, unselected."""
    rule = KLStep(max_kl=0.1, reject_worse=True)
    noise = torch.tensor([-1.0, 1.0] * 50)
    rule.assess(noise + 5)
    assert judge(rule, noise + 4.0)["rejected"] == 1.0
    out = rule.assess(noise + 3.0)  # the restored policy's batch, far below the reference
    assert out == {"max_kl": 0.1, "return_z": 0.0, "rejected": 0.0, "retreat": 0.5}
    assert rule.last is not None and rule.last[0] == pytest.approx(3.0)
    assert judge(rule, noise + 2.5)["rejected"] == 1.0  # the next step is judged against it


@pytest.mark.parametrize("rule", ["kl", "norm"])
def test_a_rejected_step_is_not_retaken_unchanged(rule):
    """Each rejection halves the next step (a trust region's KL radius, a step rule's length;
    at most to 1/16), and a step that passes restores it: the learner's livelock of accept,
    worse, reject, the same step again, is broken. Measured on the optimizer's own steps."""
    actor = make_actor()
    rules = {"kl": KLStep(max_kl=0.05, reject_worse=True), "norm": NormStep(0.5, True)}
    step = rules[rule]
    opt = FunctionalOptimizer(
        policy_of(actor).function, HeadGeometry(actor), NaturalDirection(1e-3), step,
        GridBasis(16),
    )  # fmt: skip
    noise = torch.tensor([-1.0, 1.0] * 50)
    sizes = []
    batch = sample_chain(actor, 400)
    loss = FunctionalReinforceLoss(actor, gamma=1.0)
    # the learner's batches: each fall is rejected (the restored policy's next batch is not
    # judged and a smaller step is taken from it), five in a row, then a step that passes
    for returns in (5, 4, 4, 3, 3, 2, 2, 1, 1, 0, 0, 10):
        out = step.assess(noise + returns)
        if out["rejected"]:
            continue  # the learner restores the policy the step started from
        stats = opt.step(loss(batch)["gradient"])
        sizes.append((out["retreat"], stats["kl"] if rule == "kl" else stats["eta"]))
    retreats = [r for r, _ in sizes]
    assert retreats == [1.0, 0.5, 0.25, 0.125, 1 / 16, 1 / 16, 1.0]
    for (r0, s0), (r1, s1) in zip(sizes, sizes[1:], strict=False):
        if r1 < r0:  # a smaller step after a rejection
            assert s1 < s0
    if rule == "kl":  # the KL of the step meets the halved radius
        assert all(kl == pytest.approx(0.05 * r, rel=2e-3) for r, kl in sizes)


def exact_natural_alpha(actor, basis, lam):
    """alpha = (M + lam K_bb)^-1 K_bY dJ/df(Y), M = sum_s P(visit y_s) p_s (1 - p_s) phi_s phi_s^T."""
    f = policy_of(actor).function
    p = torch.sigmoid(f(Y)[:, 0])
    visit = torch.stack([torch.ones((), dtype=p.dtype), 1 - p[0], p[0]])
    phi = f.kernel(Y, basis)  # [3, B]
    m = phi.T @ ((visit * p * (1 - p))[:, None] * phi)
    fvals = f(Y)[:, 0].clone().requires_grad_(True)
    (d,) = torch.autograd.grad(exact_J(fvals), fvals)
    rhs = phi.T @ d
    return torch.linalg.solve(m + lam * f.kernel(basis, basis), rhs)


def test_natural_direction_matches_the_exact_natural_gradient():
    """The Monte-Carlo natural direction in a basis (Fisher weights by autograd) against the exact
    Fisher of the path distribution on the enumerable chain."""
    torch.manual_seed(5)
    actor = make_actor()
    f = policy_of(actor).function
    basis, lam = Y.clone(), 1e-2
    loss = FunctionalReinforceLoss(actor, gamma=1.0, baseline="none")
    geometry, natural = HeadGeometry(actor), NaturalDirection(lam)
    estimates = []
    for _ in range(20):
        g = loss(sample_chain(actor, 4000))["gradient"]
        fisher = geometry.fisher(g.outputs)
        design = Design(f.kernel, g.centres, basis)
        estimates.append(natural.solve(design, g.coefficients, fisher, g.scale)[:, 0])
    est = torch.stack(estimates)
    mean, se = est.mean(0), est.std(0) / math.sqrt(len(est))
    exact = exact_natural_alpha(actor, basis, lam)
    assert ((mean - exact).abs() <= 4 * se + 1e-3 * exact.abs().max()).all(), (mean, exact, se)
    # and the Fisher weights are p (1 - p) for the sigmoid head
    p = torch.sigmoid(g.outputs[:, 0])
    torch.testing.assert_close(fisher[:, 0, 0], p * (1 - p))


@pytest.mark.parametrize("max_kl", [0.01, 0.1])
def test_kl_step_meets_its_trust_region_and_improves_the_surrogate(max_kl):
    torch.manual_seed(6)
    actor = make_actor()
    geometry = HeadGeometry(actor)
    g = FunctionalReinforceLoss(actor, gamma=1.0)(sample_chain(actor, 2000))["gradient"]
    opt = FunctionalOptimizer(
        policy_of(actor).function,
        geometry,
        NaturalDirection(1e-3),
        KLStep(max_kl=max_kl),
        GridBasis(16),
    )
    stats = opt.step(g)
    new_values = policy_of(actor).function(g.centres)
    kl = float(geometry.kl(g.outputs, new_values).mean())
    assert kl == pytest.approx(max_kl, rel=0.1) and stats["kl"] == pytest.approx(kl, rel=1e-4)
    old_lp = geometry.log_prob(g.outputs, g.action)
    new_lp = geometry.log_prob(new_values, g.action)
    assert float((g.weight * (new_lp - old_lp).exp()).sum()) >= float(g.weight.sum())


@pytest.mark.parametrize("max_kl", [0.01, 0.1])
def test_the_trust_region_meets_its_radius_from_below_in_a_few_kl_evaluations(max_kl, monkeypatch):
    """The step's exact KL is the radius to KL_RTOL, never above it, found by regula falsi in
    at most 12 KL evaluations (bisection took about 45)."""
    from kernel_rl.optim.optimizer import KL_RTOL

    torch.manual_seed(6)
    actor = make_actor()
    geometry = HeadGeometry(actor)
    g = FunctionalReinforceLoss(actor, gamma=1.0)(sample_chain(actor, 2000))["gradient"]
    calls = []
    kl = HeadGeometry.kl

    def counted(self, old, new):
        calls.append(1)
        return kl(self, old, new)

    monkeypatch.setattr(HeadGeometry, "kl", counted)
    opt = FunctionalOptimizer(
        policy_of(actor).function, geometry, NaturalDirection(1e-3),
        KLStep(max_kl=max_kl), GridBasis(16),
    )  # fmt: skip
    stats = opt.step(g)
    assert max_kl * (1 - KL_RTOL) <= stats["kl"] <= max_kl
    assert len(calls) <= 12, len(calls)


def test_the_trust_region_with_a_parametric_part_and_shrinkage_meets_its_kl():
    """The KL model of a step shrinks f only (the update does not touch the MLP): the exact KL
    of the new total values f_new + mlp is the reported one (it was 0.0542 against 0.0500)."""
    from torchrl.modules import MLP

    torch.manual_seed(3)
    mlp = MLP(in_features=1, out_features=1, num_cells=[8]).double()
    actor = make_kernel_actor(
        Categorical(2), 1, RBFKernel(0.5), capacity=64, dtype=torch.float64, parametric=mlp
    )
    policy = policy_of(actor)
    policy.function.add_(torch.tensor([[0.3], [-0.5]]), torch.tensor([[2.0], [-3.0]]))
    geometry = HeadGeometry(actor)
    g = FunctionalReinforceLoss(actor, gamma=1.0)(sample_chain(actor, 2000))["gradient"]
    assert not torch.equal(g.outputs, g.f_values)  # the MLP's part is there
    opt = FunctionalOptimizer(
        policy.function, geometry, NaturalDirection(1e-3), KLStep(max_kl=0.05), GridBasis(16),
        regularization=0.5,
    )  # fmt: skip
    stats = opt.step(g)
    with torch.no_grad():
        f_new, parametric = policy.values(g.centres)
        kl = float(geometry.kl(g.outputs, f_new + parametric).mean())
    assert stats["shrink"] < 1 and stats["kl"] == pytest.approx(kl, rel=1e-6), (stats, kl)


def test_optimizer_state_round_trip():
    actor = make_actor()
    opt = optimizer(actor, "norm", basis="batch", delta=0.1)
    g = FunctionalReinforceLoss(actor, gamma=1.0)(sample_chain(actor, 64))["gradient"]
    opt.step(g)
    state = opt.state_dict()
    a = opt.basis(g.centres.double())
    opt.load_state_dict(state)
    torch.testing.assert_close(opt.basis(g.centres.double()), a)
    assert state["iteration"] == 1
    assert state["step_rule"] == {"last": None, "pending": True, "retreat": 1.0}


@pytest.mark.parametrize("gamma", [0.5, 0.9])
def test_discounted_reward_to_go_is_the_gradient_of_the_discounted_return(gamma):
    """J_gamma = E[sum_s gamma^s r_s] = gamma J on the chain (its reward comes at step 1): the
    gamma^t G_t weights estimate its gradient; the common G_t weights do not."""
    torch.manual_seed(7)
    actor = make_actor()
    kernel = policy_of(actor).function.kernel
    exact = gamma * exact_gradient_at(actor, TEST_POINTS)
    results = {}
    for returns in ("discounted_reward_to_go", "reward_to_go"):
        loss = FunctionalReinforceLoss(actor, gamma=gamma, returns=returns, baseline="none")
        est = torch.stack(
            [estimate_at(loss(sample_chain(actor, 4000)), kernel, TEST_POINTS) for _ in range(20)]
        )
        mean, se = est.mean(0), est.std(0) / math.sqrt(len(est))
        results[returns] = ((mean - exact).abs() <= 4 * se + 2e-3).all()
    assert results["discounted_reward_to_go"] and not results["reward_to_go"]


def test_set_keys_round_trip_and_errors():
    actor = make_actor()
    td = sample_chain(actor, 8)
    loss = FunctionalReinforceLoss(actor, gamma=1.0)
    expected = loss(td)["gradient", "coefficients"]
    renamed = td.clone().rename_key_("observation", "obs")
    loss.set_keys(observation="obs")
    assert loss.tensor_keys.observation == "obs"
    torch.testing.assert_close(loss(renamed)["gradient", "coefficients"], expected)
    with pytest.raises(KeyError, match="obs"):
        loss(td)
    loss.set_keys(observation="observation")
    bad = td.clone()
    bad["next", "reward"][0, 1] = float("nan")
    with pytest.raises(ValueError, match="reward"):
        loss(bad)
    with pytest.raises(KeyError, match="action_log_prob"):
        FunctionalReinforceLoss(actor, importance="clip")(td.exclude("action_log_prob"))
    with pytest.raises(ValueError, match="baseline"):
        FunctionalReinforceLoss(actor, baseline="nope")
    with pytest.raises(ValueError, match="gamma"):
        FunctionalReinforceLoss(actor, gamma=1.5)


def test_wrong_reward_shape_names_the_key():
    actor = make_actor()
    td = sample_chain(actor, 8)
    bad = TensorDict({k: v for k, v in td.items() if k != "next"}, batch_size=[8, 2])
    bad["next"] = TensorDict(
        {"reward": torch.zeros(8, 2, 3), "done": td["next", "done"]}, batch_size=[8, 2]
    )
    with pytest.raises(ValueError, match="reward"):
        FunctionalReinforceLoss(actor, gamma=1.0)(bad)


@pytest.mark.parametrize("capacity", [16, 1])
def test_gpomdp_follows_algorithm_1(capacity):
    """One env, T steps: Delta = (1/T) sum_t R_t sum_{s<=t} beta^(t-s) score_s, per kernel;
    buffers too small to start with grow (an episode may outlast any capacity given)."""
    torch.manual_seed(5)
    actor = make_actor()
    beta, T = 0.8, 6
    est = OnlineGPOMDP(actor, num_envs=1, beta=beta, capacity=capacity)
    obs = torch.randn(T, 1, 1, dtype=torch.float64)
    act = torch.randint(2, (T, 1))
    rew = torch.randn(T, 1, 1, dtype=torch.float64)
    f = policy_of(actor).function
    for t in range(T):
        step = TensorDict(
            {
                "observation": obs[t],
                "action": act[t],
                "next": {"reward": rew[t], "done": torch.zeros(1, 1, dtype=torch.bool)},
            },
            batch_size=[1],
        )
        est.step(step)
    p = torch.sigmoid(f(obs[:, 0])[:, 0])
    score = act[:, 0].double() - p  # d log mu / d f for the sigmoid policy (eq. 1)
    expected = torch.tensor(
        [sum(rew[t, 0, 0] * beta ** (t - s) * score[s] for t in range(s, T)) / T for s in range(T)]
    )
    torch.testing.assert_close(est.gradient().coefficients[:, 0], expected.double())
    est.restart()
    assert est.count <= T and (est.delta == 0).all()


def test_gpomdp_on_one_step_episodes_estimates_the_gradient():
    """Bandit at y0 (each step a whole episode, beta=0): the estimate's mean is grad J."""
    torch.manual_seed(6)
    actor = make_actor()
    f = policy_of(actor).function
    B, T = 512, 40
    est = OnlineGPOMDP(actor, num_envs=B, beta=0.0, capacity=B * T)
    pay = torch.tensor([0.3, 1.0], dtype=torch.float64)
    with torch.no_grad():
        p = torch.sigmoid(f(Y[:1])[0, 0])
    for _ in range(T):
        a = torch.bernoulli(p.expand(B)).long()
        est.step(
            TensorDict(
                {
                    "observation": Y[0].expand(B, 1),
                    "action": a,
                    "next": {
                        "reward": pay[a].unsqueeze(-1),
                        "done": torch.ones(B, 1, dtype=torch.bool),
                    },
                },
                batch_size=[B],
            )
        )
    g = est.gradient()
    value = float(g.coefficients.sum())  # all kernels sit at y0
    exact = float((pay[1] - pay[0]) * p * (1 - p))
    assert value == pytest.approx(exact, abs=0.02)


@pytest.mark.parametrize("kind", ["mlp", "kernel"])
def test_critic_baseline_keeps_the_gradient_unbiased(kind):
    from kernel_rl.objectives import KernelRidgeCritic, MLPCritic

    torch.manual_seed(7)
    actor = make_actor()
    if kind == "mlp":
        critic = MLPCritic(1, hidden=(8,)).double()
    else:
        critic = KernelRidgeCritic(RBFKernel(0.5), 1, ridge=1e-3, budget=8)
        critic.fit(torch.tensor([[0.0], [0.7], [-0.6]]), torch.tensor([0.5, 0.4, 0.3]))
    loss = FunctionalReinforceLoss(actor, gamma=1.0, baseline="critic", critic=critic)
    kernel = policy_of(actor).function.kernel
    outs = [loss(sample_chain(actor, 4000)) for _ in range(20)]
    est = torch.stack([estimate_at(o, kernel, TEST_POINTS) for o in outs])
    mean, se = est.mean(0), est.std(0) / math.sqrt(len(est))
    assert ((mean - exact_gradient_at(actor, TEST_POINTS)).abs() <= 4 * se + 2e-3).all()
    assert outs[0]["loss_critic"].requires_grad == (kind == "mlp")
    targets = outs[0]["critic", "value_target"]
    assert targets.shape == (8000, 1) and torch.isfinite(targets).all()


def test_kernel_critic_fits_returns():
    from kernel_rl.objectives import KernelRidgeCritic

    critic = KernelRidgeCritic(RBFKernel(0.3), 1, ridge=1e-8, budget=100)
    x = torch.linspace(-1, 1, 100).unsqueeze(-1)
    critic.fit(x, torch.sin(3 * x))
    out = critic(TensorDict({"observation": x}, [100]))["state_value"]
    assert (out - torch.sin(3 * x)).abs().max() < 1e-3


def test_kernel_critic_refit_reuses_its_design_and_reports_the_true_error():
    from kernel_rl.objectives import KernelRidgeCritic

    x = torch.rand(500, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    first, second = torch.sin(3 * x[:, 0]), x[:, 1] ** 2 - x[:, 0]
    swept = KernelRidgeCritic(RBFKernel(0.4), 2, ridge=1e-4, budget=40, max_samples=300)
    refit = swept.fitter(x, torch.Generator().manual_seed(1))
    refit(first)
    mse = refit(second)  # the second call: no new basis, no new Gram
    fresh = KernelRidgeCritic(RBFKernel(0.4), 2, ridge=1e-4, budget=40, max_samples=300)
    assert fresh.fit(x, second, torch.Generator().manual_seed(1)) == pytest.approx(mse, rel=1e-9)
    torch.testing.assert_close(swept.function.centres, fresh.function.centres, rtol=0, atol=0)
    torch.testing.assert_close(swept.function.coefficients, fresh.function.coefficients)
    keep = torch.randperm(500, generator=torch.Generator().manual_seed(1))[:300]
    value = swept(TensorDict({"observation": x[keep]}, [300]))["state_value"].double()
    direct = float(((value.squeeze(-1) - second[keep].double()) ** 2).mean())
    assert mse == pytest.approx(direct, rel=1e-6) and mse > 1e-4  # an error it really made


def test_kernel_critic_sketch_solver_agrees_with_the_direct_one_and_falls_back(monkeypatch):
    """solver=sketch (CG preconditioned by a row sketch) fits within its tol of solver=direct
    (same basis draw), counts its iterations, and where CG does not converge solves directly,
    saying so; a bad solver or tolerance is refused."""
    from kernel_rl.objectives import KernelRidgeCritic

    x = torch.rand(2000, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    y = torch.sin(3 * x[:, 0]) * x[:, 1]
    fits = {}
    for solver in ("direct", "sketch"):
        critic = KernelRidgeCritic(RBFKernel(0.3), 2, ridge=1e-3, budget=60, solver=solver,
                                   sketch_rows=200, tol=1e-3)  # fmt: skip
        mse = critic.fit(x, y, torch.Generator().manual_seed(1))
        value = critic(TensorDict({"observation": x}, [2000]))["state_value"].double()
        fits[solver] = (mse, value, dict(critic.last_solve))
    rms = float(y.double().square().mean().sqrt())
    assert fits["direct"][2] == {"solver": "direct", "iterations": 0}
    assert fits["sketch"][2]["solver"] == "sketch" and fits["sketch"][2]["iterations"] > 0
    gap = (fits["sketch"][1] - fits["direct"][1]).square().mean().sqrt()
    assert float(gap) <= 1e-3 * rms
    assert fits["sketch"][0] == pytest.approx(fits["direct"][0], rel=1e-2)
    monkeypatch.setattr(KernelRidgeCritic, "MAX_ITERATIONS", 0)
    stubborn = KernelRidgeCritic(RBFKernel(0.3), 2, ridge=1e-3, budget=60, sketch_rows=200,
                                 tol=1e-9)  # fmt: skip
    with pytest.warns(RuntimeWarning, match="solving its normal equations directly"):
        mse = stubborn.fit(x, y, torch.Generator().manual_seed(1))
    assert stubborn.last_solve["solver"] == "direct"
    assert mse == pytest.approx(fits["direct"][0], rel=1e-6)  # on its held float32 entries
    with pytest.raises(ValueError, match="solver must be one of"):
        KernelRidgeCritic(RBFKernel(0.3), 2, solver="cholesky")
    with pytest.raises(ValueError, match="tol > 0"):
        KernelRidgeCritic(RBFKernel(0.3), 2, tol=0.0)


def test_kernel_critic_values_at_its_held_design_equal_the_kernel_sum():
    """At the samples of the fit's held design V is the design's product with the coefficients
    (no kernel sum); elsewhere, after the design is gone, or after a refit on a new basis, the
    kernel sum. Both give the same values."""
    from kernel_rl.objectives import KernelRidgeCritic

    x = torch.rand(400, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1
    critic = KernelRidgeCritic(RBFKernel(0.4), 2, ridge=1e-4, budget=50)
    design = Design(critic.function.kernel, x.double(), x[:50].double(), hold=True,
                    products=torch.float64)  # fmt: skip
    critic.fitter(x, design=design)(torch.sin(3 * x[:, 0]))
    module = critic.module
    assert module.design() is design
    assert pickle.loads(pickle.dumps(critic)).module.design is None  # the reference stays here
    td = TensorDict({"observation": x.reshape(20, 20, 2)}, [20, 20])
    shortcut = critic(td.clone())["state_value"]
    exact = critic.function(x.double()).reshape(20, 20, 1).to(shortcut.dtype)
    torch.testing.assert_close(shortcut, exact, rtol=1e-6, atol=1e-9)
    other = x.flip(0)  # other points: the kernel sum
    torch.testing.assert_close(
        critic(TensorDict({"observation": other}, [400]))["state_value"],
        critic.function(other.double()).to(shortcut.dtype),
    )
    calls = []
    design.apply = lambda *a, **k: calls.append(1)  # the shortcut would call this
    critic.function.assign_(x[50:90].double(), torch.ones(40, 1, dtype=torch.float64))
    critic(td.clone())  # the centres moved: not the design's basis any more
    del design
    assert module.design() is None and not calls


def test_loss_reads_the_advantage_in_its_input_and_make_value_estimator_replaces_it():
    from kernel_rl.objectives import MeanBaseline, Returns

    actor = make_actor()
    td = sample_chain(actor, 64)
    loss = FunctionalReinforceLoss(actor, gamma=1.0, baseline="none")
    base = loss(td.clone())["gradient", "coefficients"]
    doubled = Returns(1.0)(td.clone())
    doubled["advantage"] = 2 * doubled["advantage"]
    torch.testing.assert_close(loss(doubled)["gradient", "coefficients"], 2 * base)
    loss.make_value_estimator(MeanBaseline(1.0))
    mean = FunctionalReinforceLoss(actor, gamma=1.0, baseline="mean")(td.clone())
    torch.testing.assert_close(
        loss(td.clone())["gradient", "coefficients"], mean["gradient", "coefficients"]
    )
    with pytest.raises(ValueError, match="needs a critic"):
        loss.make_value_estimator("gae")


def test_loss_works_under_no_grad():
    actor = make_actor()
    td = sample_chain(actor, 16)
    expected = FunctionalReinforceLoss(actor, gamma=1.0)(td)["gradient", "coefficients"]
    with torch.no_grad():
        out = FunctionalReinforceLoss(actor, gamma=1.0)(td)
    torch.testing.assert_close(out["gradient", "coefficients"], expected)


def test_value_targets_equal_the_forward_critic_table():
    torch.manual_seed(8)
    from kernel_rl.objectives import KernelRidgeCritic

    actor = make_actor()
    critic = KernelRidgeCritic(RBFKernel(0.5), 1, ridge=1e-3, budget=8)
    td = sample_chain(actor, 64)
    critic.fit(td["observation"].reshape(-1, 1), torch.rand(128))
    loss = FunctionalReinforceLoss(
        actor, gamma=0.9, baseline="critic", critic=critic, advantage="gae"
    )
    obs, target = loss.value_targets(td)
    out = loss(td)
    torch.testing.assert_close(obs, out["critic", "observation"], rtol=0, atol=0)
    torch.testing.assert_close(target, out["critic", "value_target"], rtol=0, atol=0)


def test_subsampled_fisher_is_close_to_the_full_one():
    """fisher_samples estimates the Fisher term on a uniform subsample (rescaled): on 8000 steps
    of the chain, half of them give nearly the same natural direction."""
    torch.manual_seed(9)
    actor = make_actor()
    f = policy_of(actor).function
    g = FunctionalReinforceLoss(actor, gamma=1.0)(sample_chain(actor, 4000))["gradient"]
    fisher = HeadGeometry(actor).fisher(g.outputs)
    args = (Design(f.kernel, g.centres, Y.clone()), g.coefficients, fisher, g.scale)
    full = NaturalDirection(1e-2).solve(*args)
    sub = NaturalDirection(1e-2, fisher_samples=4000, generator=torch.Generator().manual_seed(0))
    half = sub.solve(*args)
    assert float((half - full).norm() / full.norm()) < 0.1
    assert not torch.equal(half, full)  # the subsample was used


@pytest.mark.parametrize("basis, rule", [("grid", "norm"), ("samples", "norm"), ("batch", "kl")])
def test_update_through_the_grid_sums_matches_the_exact_one(basis, rule):
    """The update's plain kernel sums (g at the basis, d at the samples, norms) through the cutoff
    grid give the exact update up to the grid's tolerance."""
    from kernel_rl.rkhs.expansion import SumRule

    results = []
    for sums in (SumRule(), SumRule("grid", 1e-8)):
        actor = make_kernel_actor(
            Categorical(2), 2, RBFKernel(0.1), capacity=4000, dtype=torch.float64
        )
        f = policy_of(actor).function
        gen = torch.Generator().manual_seed(0)
        n = 3000
        y = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 2 - 1
        values = f(y)
        p = torch.sigmoid(values[:, 0])
        action = (torch.rand(n, generator=gen, dtype=torch.float64) < p).long()
        adv = torch.randn(n, generator=gen, dtype=torch.float64)
        g = FunctionalGradient(
            centres=y, coefficients=(adv * (action - p))[:, None] / n, outputs=values,
            action=action, weight=adv / n, scale=torch.full((n,), 1.0 / n), batch_size=[n],
        )  # fmt: skip
        direction = NaturalDirection(1e-3) if rule == "kl" else None
        opt = FunctionalOptimizer(
            f, HeadGeometry(actor), direction, KLStep(0.01) if rule == "kl" else NormStep(0.5),
            make_basis(basis, 100, torch.Generator().manual_seed(1)), sums=sums,
        )  # fmt: skip
        stats = opt.step(g)
        results.append((f(y), stats))
    (exact, s0), (grid, s1) = results
    torch.testing.assert_close(grid, exact, atol=1e-6 * exact.abs().max(), rtol=0)
    assert s0["eta"] == pytest.approx(s1["eta"], rel=1e-5)


def test_landmarks_reach_a_rare_region_that_random_points_miss():
    """basis=landmarks (k-means++ seeding): distinct visited points, at most ``size``; a far
    cluster of 10 points among 10,000 gets a landmark (a random subset of 20 includes one of
    them with probability 2%)."""
    from kernel_rl.optim.bases import LandmarkBasis, RandomBasis

    gen = torch.Generator().manual_seed(0)
    bulk = 0.1 * torch.randn(10_000, 3, generator=gen, dtype=torch.float64)
    far = 5.0 + 0.1 * torch.randn(10, 3, generator=gen, dtype=torch.float64)
    points = torch.cat([bulk, far])
    for seed in range(5):
        landmarks = LandmarkBasis(20, torch.Generator().manual_seed(seed))(points)
        assert landmarks.shape == (20, 3) and landmarks.unique(dim=0).shape[0] == 20
        assert (landmarks[:, None] == points[None]).all(-1).any(1).all()  # visited points
        assert (landmarks.norm(dim=1) > 4).any()
    random = RandomBasis(20, torch.Generator().manual_seed(0))(points)
    assert not (random.norm(dim=1) > 4).any()
    # fewer distinct points than the size: all of them; coinciding points are not repeated
    assert LandmarkBasis(50)(points[:7]).shape[0] == 7
    assert LandmarkBasis(5)(torch.zeros(30, 2)).shape[0] == 1


def test_the_trust_region_at_the_basis_bounds_the_change_off_the_data():
    """The batch's states alone leave f free off the data: a grid basis on [-1, 1] with visits
    at three points; without ``at_basis`` the step's mean KL at the grid exceeds the radius,
    with it both the batch's and the grid's KL are within it (one meets it)."""
    from kernel_rl.optim.optimizer import KL_RTOL

    kls = {}
    for at_basis in (False, True):
        torch.manual_seed(6)
        actor = make_actor()
        f, geometry = policy_of(actor).function, HeadGeometry(actor)
        g = FunctionalReinforceLoss(actor, gamma=1.0)(sample_chain(actor, 2000))["gradient"]
        grid = GridBasis(16)
        opt = FunctionalOptimizer(
            f, geometry, NaturalDirection(1e-3), KLStep(0.1, at_basis=at_basis), grid
        )
        centres = grid(g.centres.double()).to(f.centres.dtype)
        before = f(centres).clone()
        stats = opt.step(g)
        kls[at_basis] = float(geometry.kl(before, f(centres)).mean())
        if at_basis:
            assert stats["basis_kl"] == pytest.approx(kls[True], rel=1e-6)
            assert stats["kl"] <= 0.1 and kls[True] <= 0.1
            assert max(stats["kl"], kls[True]) >= 0.1 * (1 - KL_RTOL)
        else:
            assert "basis_kl" not in stats
    assert kls[False] > 0.1, kls  # the defect: the off-data change is outside the radius
