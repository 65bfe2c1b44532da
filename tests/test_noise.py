"""State-dependent exploration (``policy.noise=function``): the kernels' spectral samplers, the
noise's exact marginals and kernel correlation, the actions it draws, and its runs."""

import math

import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.data import Bounded, Categorical, OneHot
from torchrl.envs.utils import ExplorationType, set_exploration_type

from kernel_rl import load_policy, policy_of
from kernel_rl.noise import FunctionNoise
from kernel_rl.policy import make_kernel_actor
from kernel_rl.rkhs.kernels import LaplacianKernel, MaternKernel, RBFKernel
from kernel_rl.run.components import build
from kernel_rl.run.loop import run
from kernel_rl.run.validation import validate

KERNELS = [RBFKernel(0.7), LaplacianKernel(0.7), MaternKernel(0.7, 1.5), MaternKernel(0.7, 2.5)]


@pytest.mark.parametrize("kernel", KERNELS, ids=lambda k: repr(k))
def test_spectral_frequencies_reproduce_the_kernel(kernel):
    """Bochner: E cos(omega . delta / lengthscale) = k(delta), for offsets at several scaled
    distances and directions (2e5 frequencies: standard error below 0.0023)."""
    g = torch.Generator().manual_seed(0)
    omega = kernel.spectral_sample(200_000, 3, g)
    assert omega.shape == (200_000, 3) and omega.dtype == torch.float64
    offsets = torch.tensor([[0.2, 0.0, 0.0], [0.5, -0.5, 0.3], [0.0, 1.4, 0.0], [1.0, 1.0, 1.0]])
    offsets = offsets.double() * 0.7
    estimate = torch.cos(kernel.scale_inputs(offsets) @ omega.T).mean(-1)
    exact = kernel(offsets, torch.zeros(1, 3, dtype=torch.float64))[:, 0]
    torch.testing.assert_close(estimate, exact, atol=0.01, rtol=0)


def test_spectral_sample_refuses_bad_arguments():
    with pytest.raises(ValueError, match="n and dim"):
        RBFKernel(1.0).spectral_sample(0, 2)
    with pytest.raises(ValueError, match="d=2"):
        RBFKernel([1.0, 2.0]).spectral_sample(10, 3)
    summed = make_kernel_actor(OneHot(3), 2, RBFKernel(1.0) + LaplacianKernel(1.0))
    with pytest.raises(ValueError, match="SumKernel"):
        FunctionNoise(summed, copies=4)


def actor_with_f(spec, value: float, state_log_std: bool = False):
    """A kernel actor on d = 2 whose f is about ``value`` (every output) near the origin."""
    actor = make_kernel_actor(spec, 2, RBFKernel(5.0), state_log_std=state_log_std)
    f = policy_of(actor).function
    f.assign_(torch.zeros(1, 2), torch.full((1, f.output_dim), value))
    return actor


@pytest.mark.parametrize(
    ("kernel_lengthscale", "noise_lengthscale", "rho"), [(0.5, None, 1.0), (0.1, 0.5, 1.0),
                                                         (0.5, None, 0.4)]
)  # fmt: skip
def test_the_noise_is_standard_normal_at_each_state_and_correlated_as_the_kernel(
    kernel_lengthscale, noise_lengthscale, rho
):
    """Over the copies (each its own w), eps at one state is N(0, 1) (Kolmogorov-Smirnov), and
    eps at two states correlates as rho k(z, z') (2048 features: within 0.05), k of the noise's
    own lengthscale where one is given (0.5 here either way), rho its correlated share."""
    actor = make_kernel_actor(Bounded(-1.0, 1.0, shape=(1,)), 2, RBFKernel(kernel_lengthscale))
    noise = FunctionNoise(actor, copies=4000, features=2048, seed=3, lengthscale=noise_lengthscale,
                          correlation=rho)  # fmt: skip
    here, near, far = torch.zeros(2), torch.tensor([0.3, 0.0]), torch.tensor([1.5, 1.5])
    eps = {name: noise.noise(z.expand(4000, 2))[:, 0] for name, z in
           {"here": here, "near": near, "far": far}.items()}  # fmt: skip
    assert stats.kstest(eps["here"].numpy(), "norm").pvalue > 0.01
    for other, z in (("near", near), ("far", far)):
        k = rho * math.exp(-float(z.pow(2).sum()) / (2 * 0.5**2))
        corr = float(torch.corrcoef(torch.stack([eps["here"], eps[other]]))[0, 1])
        assert corr == pytest.approx(k, abs=0.05), (other, corr, k)


@pytest.mark.parametrize(("features", "bound"), [(256, 0.08), (2048, 0.03)])
def test_the_noise_correlation_approximates_the_kernel_within_its_quoted_error(features, bound):
    """For one draw of the features, the correlation of eps between two states (over w) is
    cos(phi(z), phi(z')); its RMS error against k over pairs of 400 uniform points in the box
    is about 1 / sqrt(D), the figure the module quotes (0.06 at D = 256, 0.02 at 2048)."""
    kernel = RBFKernel(0.1)
    actor = make_kernel_actor(Bounded(-1.0, 1.0, shape=(1,)), 2, kernel)
    errors = []
    for seed in range(5):
        noise = FunctionNoise(actor, copies=1, features=features, seed=seed)
        z = torch.rand(400, 2, dtype=torch.float64) * 2 - 1
        phi = torch.cos(kernel.scale_inputs(z) @ noise.omega.T + noise.phase)
        phi = phi / phi.norm(dim=-1, keepdim=True)
        errors.append(float((phi @ phi.T - kernel(z, z)).pow(2).mean().sqrt()))
    assert sum(errors) / len(errors) < bound, errors


@pytest.mark.parametrize("spec", [OneHot(3), Categorical(2)], ids=["softmax", "sigmoid"])
def test_discrete_actions_follow_the_heads_probabilities(spec):
    """Gumbel-max on the noise: over 20000 copies at one state the action frequencies are the
    head's softmax (3 standard errors), and the log-probability written is the head's."""
    actor = actor_with_f(spec, 0.8)
    noise = FunctionNoise(actor, copies=20_000, features=64, seed=1)
    td = TensorDictSequential(actor, noise)(TensorDict({"observation": torch.zeros(20_000, 2)},
                                                       [20_000]))  # fmt: skip
    dist = actor.module[-1].get_dist(td)
    p = dist.probs[0]
    index = td["action"].argmax(-1) if isinstance(spec, OneHot) else td["action"]
    freq = torch.bincount(index, minlength=p.numel()).double() / 20_000
    se = (p * (1 - p) / 20_000).sqrt()
    assert ((freq - p).abs() < 3 * se + 1e-3).all(), (freq, p)
    torch.testing.assert_close(td["action_log_prob"], dist.log_prob(td["action"]))


@pytest.mark.parametrize("state_log_std", [False, True])
def test_gaussian_actions_are_the_heads_law_and_evaluation_is_untouched(state_log_std):
    """The Gaussian head's actions, mapped back through the tanh, are loc + scale N(0, 1) (one
    noise channel per action dimension, a state-dependent log-std's too); the written
    log-probability is the head's; deterministic interaction keeps the actor's mode."""
    actor = actor_with_f(Bounded(-2.0, 2.0, shape=(1,)), 0.5, state_log_std)
    noise = FunctionNoise(actor, copies=5000, features=64, seed=2)
    assert noise.channels == 1
    seq = TensorDictSequential(actor, noise)
    td = seq(TensorDict({"observation": torch.zeros(5000, 2)}, [5000]))
    dist = actor.module[-1].get_dist(td)
    pre = torch.atanh(td["action"][:, 0].double() / 2)
    std = ((pre - td["loc"][:, 0]) / td["scale"][:, 0]).detach()
    assert stats.kstest(std.numpy(), "norm").pvalue > 0.01
    torch.testing.assert_close(td["action_log_prob"], dist.log_prob(td["action"]))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        mode = seq(TensorDict({"observation": torch.zeros(5000, 2)}, [5000]))["action"]
        plain = actor(TensorDict({"observation": torch.zeros(5000, 2)}, [5000]))["action"]
    torch.testing.assert_close(mode, plain)


def test_redraws_are_reproducible_and_the_copies_are_checked():
    actor = make_kernel_actor(OneHot(3), 2, RBFKernel(0.5))
    noise = FunctionNoise(actor, copies=4, features=16, seed=0)
    y = torch.rand(4, 2)
    noise.redraw_(7)
    a = noise.noise(y)
    noise.redraw_(8)
    assert not torch.equal(a, noise.noise(y))
    noise.redraw_(7)
    torch.testing.assert_close(a, noise.noise(y), atol=0, rtol=0)
    with pytest.raises(ValueError, match="4 env copies"):
        noise.noise(torch.rand(5, 2))
    with pytest.raises(ValueError, match="features"):
        FunctionNoise(actor, copies=4, features=0)
    with pytest.raises(ValueError, match="copies"):
        FunctionNoise(actor, copies=0)
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="lengthscale"):
            FunctionNoise(actor, copies=4, lengthscale=bad)
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="correlation"):
            FunctionNoise(actor, copies=4, correlation=bad)


def repeat_share(batch) -> float:
    """The share of steps whose action is the previous step's (same copy, same episode)."""
    action = batch["action"]  # [copies, T]: Mountain Car's action index
    same_episode = ~batch["next", "done"][:, :-1, 0]
    return float((action[:, 1:] == action[:, :-1])[same_episode].double().mean())


def test_a_collected_batch_explores_alike_in_nearby_states(tmp_path, train_cfg):
    """Mountain Car's first batch (f = 0: each of its n actions 1/n): white noise repeats the
    previous action a share 1/n of the time; function noise, whose eps barely moves between two
    consecutive states, far more often."""
    share, n = {}, 0
    for noise in ("white", "function"):
        cfg = validate(train_cfg(f"policy.noise={noise}", "env.batch_size=16", run=noise))
        components = build(cfg, tmp_path / noise)
        batch = next(components.batches)
        components.collector.shutdown()
        share[noise] = repeat_share(batch)
        n = policy_of(components.actor).action_space.n
    assert share["white"] == pytest.approx(1 / n, abs=0.05)
    assert share["function"] > 0.8, share


@pytest.mark.parametrize("rho", [1.0, 0.5])
def test_a_run_with_function_noise_resumes_as_if_uninterrupted(tmp_path, train_cfg, rho):
    """The functions are redrawn from (seed, iteration), the white share from torch's generator
    seeded per batch: 2 + 1 iterations equal 3."""
    base = ["policy.noise=function", "compression.budget=150", "policy.capacity=300",
            f"policy.noise_correlation={rho}"]  # fmt: skip
    run(train_cfg(*base, "algorithm.iterations=3", run="full"))
    run(train_cfg(*base, "algorithm.iterations=2", run="half"))
    run(train_cfg(*base, "algorithm.iterations=3", f"resume={tmp_path / 'half'}", run="resumed"))
    a, b = (policy_of(load_policy(tmp_path / r)).function for r in ("full", "resumed"))
    assert a.active_centres.shape[0] > 0
    torch.testing.assert_close(a.active_coefficients, b.active_coefficients, atol=0, rtol=0)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["policy.noise=pink"], "policy.noise"),
        (["policy.noise=function", "collector=multi_sync"], "collector=sync"),
        (["policy.noise=function", "policy.noise_features=0"], "noise_features"),
        (["policy.noise=function", "policy.noise_lengthscale=0"], "noise_lengthscale"),
        (["policy.noise_lengthscale=1.0"], "would be ignored"),
        (["policy.noise_correlation=0.5"], "would be ignored"),
        (["policy.noise=function", "policy.noise_correlation=0"], "noise_correlation"),
    ],
)
def test_bad_noise_configs_are_refused(train_cfg, overrides, match):
    with pytest.raises(ValueError, match=match):
        validate(train_cfg(*overrides))
