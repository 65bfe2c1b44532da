import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from kernel_rl.envs import (
    MountainCarEnv,
    PortfolioEnv,
    baselines,
    fixed_level_baselines,
    make_env,
    modified_sharpe,
    optimal_steps,
)
from kernel_rl.envs.portfolio import fixed_rule, merton_rule, simulate_rule
from kernel_rl.run.evaluation import first_episode_mask


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mountain_car_matches_gymnasium(seed):
    """Wall mode, 3 actions: the same transitions as gymnasium's MountainCar-v0."""
    rng = np.random.default_rng(seed)
    ref = gym.make("MountainCar-v0").unwrapped
    obs, _ = ref.reset(seed=seed)
    env = MountainCarEnv(
        1, num_actions=3, start="uniform", back="wall", reward="gym", max_steps=10_000
    )
    td = env.reset()
    env.set_state(torch.tensor(ref.state[0]), torch.tensor(ref.state[1]))
    for _ in range(500):
        a = int(rng.integers(3))
        obs, r, term, _, _ = ref.step(a)
        td = env.step(td.set("action", torch.tensor([a])))["next"]
        np.testing.assert_allclose(td["observation"][0].numpy(), obs, atol=1e-6, rtol=0)
        assert float(td["reward"]) == r and bool(td["terminated"]) == term
        if term:
            break


def test_mountain_car_back_penalty_ends_episode():
    env = MountainCarEnv(3, back="penalty")
    td = env.reset()
    env.set_state(torch.tensor([-1.19, -0.5, -0.5]), torch.tensor([-0.05, 0.0, 0.0]))
    td = env.step(td.set("action", torch.tensor([0, 0, 1])))["next"]
    assert td["reward"].squeeze(-1).tolist() == [-1.0, 0.0, 0.0]
    assert td["terminated"].squeeze(-1).tolist() == [True, False, False]


def test_mountain_car_goal_gives_plus_one():
    env = MountainCarEnv(1)
    td = env.reset()
    env.set_state(torch.tensor(0.49), torch.tensor(0.05))
    td = env.step(td.set("action", torch.tensor([1])))["next"]
    assert float(td["reward"]) == 1.0 and bool(td["terminated"])


def test_mountain_car_truncates_at_horizon():
    env = MountainCarEnv(2, max_steps=5)
    r = env.rollout(5, break_when_any_done=False)
    assert r["next", "truncated"][:, -1].all() and not r["next", "truncated"][:, :-1].any()


def test_reference_optimum_is_102_steps():
    assert optimal_steps((-0.5, 0.0), max_switches=3, horizon=120) == 102


def test_the_optimum_is_below_a_closed_loop_controller_run_in_the_env_itself():
    """Checked against the env's own step, not the search's simulation: pushing along the
    velocity (forward from rest) reaches the goal, in no fewer steps than the optimum."""
    env = MountainCarEnv(1, start="fixed", max_steps=300, seed=0)
    td, steps = env.reset(), 0
    while True:
        forward = td["observation"][:, 1] >= 0
        td, steps = env.step(td.set("action", forward.long())), steps + 1
        if td["next", "done"].any():
            break
        td = td["next"]
    assert td["next", "reward"].item() == 1.0 and steps >= 102, steps


@pytest.mark.slow
def test_one_more_switch_does_not_beat_the_optimum():
    """The search's switch limit is not what makes 102 optimal (about a minute)."""
    assert optimal_steps((-0.5, 0.0), max_switches=4, horizon=120) == 102


def test_portfolio_without_noise_full_investment_is_the_stock():
    env = PortfolioEnv(2, noise=False, initial_position=1.0, initial_volatility=0.5)
    td = env.reset()
    for _ in range(env.max_steps):
        td = env.step(td.set("action", torch.full((2,), 1)))["next"]  # hold
    torch.testing.assert_close(env.log_wealth, env.log_price)
    assert td["done"].all()
    # without noise the price is deterministic: S_T / S_0 = exp(int (mu - v/2) dt) > 1
    assert (env.log_price > 0).all()


@pytest.mark.parametrize("vol_noise", ["multiplicative", "sqrt"])
def test_portfolio_moments_match_the_sde(vol_noise):
    """E[v_t] = v_hat + (v_0 - v_hat) e^{-kappa t} and E[S_t / S_0] = e^{mu t}, at small dt."""
    n, dt, v0 = 20_000, 1 / 2520, 0.6
    env = PortfolioEnv(n, dt=dt, window=0.1, initial_volatility=v0, seed=0, vol_noise=vol_noise)
    env.reset()
    v, growth = [], []
    for _ in range(env.max_steps):
        log_return, env.v = env._market_step(env.v)
        env.log_price = env.log_price + log_return
    t = env.max_steps * dt
    v, growth = env.v, env.log_price.exp()
    ev = env.v_hat + (v0 - env.v_hat) * math.exp(-env.kappa * t)
    es = math.exp(env.mu * t)
    se_v, se_s = v.std() / math.sqrt(n), growth.std() / math.sqrt(n)
    assert abs(v.mean() - ev) < 4 * se_v + 0.01 * ev
    assert abs(growth.mean() - es) < 4 * se_s + 1e-3


@pytest.mark.parametrize("vol_noise", ["multiplicative", "sqrt"])
def test_portfolio_volatility_stays_positive(vol_noise):
    env = PortfolioEnv(
        4096, sigma_v=8.0, kappa=30.0, dt=1 / 52, window=2.0, seed=3, vol_noise=vol_noise
    )
    r = env.rollout(env.max_steps, break_when_any_done=False)
    assert (r["next", "observation"][..., 0] > 0).all()
    assert torch.isfinite(r["next", "reward"]).all()


@pytest.mark.parametrize("cls", [MountainCarEnv, PortfolioEnv])
def test_same_seed_same_paths(cls):
    kw = {"start": "uniform"} if cls is MountainCarEnv else {}

    def run(seed):
        torch.manual_seed(0)  # rollout's random actions come from torch's global generator
        return cls(8, seed=seed, **kw).rollout(30, break_when_any_done=False)

    a, b, c = run(5), run(5), run(6)
    torch.testing.assert_close(a["next", "observation"], b["next", "observation"])
    assert not torch.equal(a["next", "observation"], c["next", "observation"])


def test_partial_reset_keeps_other_elements():
    env = PortfolioEnv(3, seed=0)
    env.reset()
    td = env.rand_step(env.reset())
    v_before = env.v.clone()
    mask = torch.tensor([[True], [False], [False]])
    out = env.reset(td["next"].set("_reset", mask))
    assert torch.equal(env.v[1:], v_before[1:]) and out["observation"].shape == (3, 3)


def test_modified_sharpe():
    lw = torch.tensor([0.2, -0.2, 0.0])
    vol = torch.tensor([0.5, 2.0, 1.0])
    torch.testing.assert_close(modified_sharpe(lw, vol, v_hat=0.25), torch.tensor([0.4, -0.4, 0.0]))


def test_fixed_level_baselines_share_paths():
    b = fixed_level_baselines(256, seed=0, noise=True)
    assert b["sharpe"].shape == (11, 256) and (b["log_wealth"][0] == 0).all()
    # every level sees the same market: level 1.0's rewards are the stock's log returns r_t, and
    # level 0.3's log wealth is sum_t log(1 + 0.3 (e^{r_t} - 1)) on those same returns.
    env = PortfolioEnv(256, seed=0, initial_position=1.0)
    r = env.rollout(env.max_steps, lambda td: td.set("action", torch.full((256,), 1)))
    stock = r["next", "reward"].squeeze(-1).double()
    torch.testing.assert_close(b["log_wealth"][-1], stock.sum(1), atol=1e-4, rtol=0)
    torch.testing.assert_close(
        b["log_wealth"][3], torch.log1p(0.3 * torch.expm1(stock)).sum(1), atol=1e-4, rtol=0
    )
    assert int(b["best_fixed"]) == int(b["sharpe"].mean(1).argmax())


ENV_NAMES = [
    "mountain_car",
    "portfolio",
    "CartPole-v1",
    "Acrobot-v1",
    "Pendulum-v1",
    "kernel_rl/MountainCar-v0",
    "kernel_rl/Portfolio-v0",
]


@pytest.mark.parametrize("name", ENV_NAMES)
def test_check_env_specs(name):
    env = make_env(name, batch_size=1, seed=0)
    check_env_specs(env)


def test_batched_gym_env_and_bad_name():
    env = make_env("CartPole-v1", batch_size=3, seed=0)
    assert env.batch_size == (3,)
    with pytest.raises(ValueError, match="neither a project env nor a gymnasium id"):
        make_env("NoSuchEnv-v9")
    with pytest.raises(ValueError, match="num_actions"):
        make_env("mountain_car", num_actions=4)


def test_mountain_car_mixed_start():
    env = MountainCarEnv(6, start="mixed", seed=0)
    obs = env.reset()["observation"]
    assert (obs[:3] == torch.tensor([-0.5, 0.0])).all() and not (obs[3:, 1] == 0).all()


def test_mountain_car_task_counts_goals_by_termination_whatever_the_reward():
    """With gymnasium's -1-per-step reward a goal is still a goal (terminated at x >= 0.5)."""
    from kernel_rl.envs import task_of

    for reward in ("paper", "gym"):
        env = MountainCarEnv(2, start="fixed", reward=reward, max_steps=300, seed=0)
        task = task_of(env)
        assert task.deterministic and task.reference == {"optimal_steps": 102}
        # a bang-bang controller: push with the velocity (reaches the goal from (-0.5, 0))
        td = env.reset()
        steps = []
        for _ in range(300):
            v = td["observation"][:, 1]
            td = env.step(td.set("action", (v >= 0).long()))
            steps.append(td["next"].clone())
            td = td["next"]
        rollout = torch.stack(steps, 1)
        rollout = TensorDict({"next": rollout}, batch_size=rollout.shape)
        done = rollout["next", "done"].squeeze(-1)
        mask = (done.long().cumsum(1) - done.long()) == 0
        metrics = task.metrics(rollout, mask, seed=0)
        assert metrics["goal_rate"] == 1.0 and metrics["steps_to_goal"] < 300


def test_baselines_on_deterministic_paths_equal_their_closed_form():
    """Noise off: v stays at v_hat, the stock's log return per step is (mu - v/2) dt, and a
    fraction a earns log(1 + a (e^r - 1)) per step; Merton's min(mu / v, 1) is 1 here."""
    kw = dict(noise=False, initial_position=0.5, initial_volatility=0.3)
    out = baselines(8, seed=0, **kw)
    env = PortfolioEnv(1, **kw)
    r = (env.mu - env.v_hat / 2) * env.dt
    growth = lambda a: math.log1p(a * math.expm1(r))  # noqa: E731
    steps = env.max_steps

    def one(x):  # every path is the same; the env reports float32
        assert (x == x[0]).all()
        return float(x[0])

    assert one(out["buy_and_hold"]["log_wealth"]) == pytest.approx(steps * growth(1.0), rel=1e-6)
    assert one(out["merton"]["log_wealth"]) == pytest.approx(steps * growth(1.0), rel=1e-6)
    # constrained from 0.5: 0.6, 0.7, ..., 1.0 over the first five steps, then 1.0
    ramp = sum(growth(min(1.0, 0.5 + 0.1 * (t + 1))) for t in range(steps))
    assert one(out["buy_and_hold_constrained"]["log_wealth"]) == pytest.approx(ramp, rel=1e-6)
    assert float(out["best_fixed"]["level"]) == 1.0  # a positive drift: all in


def test_merton_rule_picks_the_capped_fraction_on_the_grid():
    v = torch.tensor([0.5, 1.03, 2.06, 10.3], dtype=torch.float64)
    target = merton_rule(1.03)(v, torch.zeros(4, dtype=torch.long), 11)
    assert target.tolist() == [10, 10, 5, 1]


def test_paired_gain_of_a_policy_with_itself_is_exactly_zero():
    """A policy that buys one level per step from the agent's start is the constrained
    buy-and-hold: on the evaluation's paths its paired gain is exactly 0."""
    n, seed = 64, 3
    env = PortfolioEnv(n, seed=seed, initial_position=0.5)
    r = env.rollout(env.max_steps, lambda td: td.set("action", torch.full((n,), 2)))
    mask = torch.ones(n, env.max_steps, dtype=torch.bool)
    m = env.task().metrics(r, mask, seed)
    for gain in ("sharpe_gain", "log_wealth_gain"):
        for stat in ("mean", "ci_low", "ci_high"):
            assert m[f"paired/buy_and_hold_constrained/{gain}/{stat}"] == 0.0
    s = env.task().summary(m)
    assert set(s) == {"sharpe", "log_wealth", "baselines", "paired"}
    for name, gains in s["paired"].items():
        for g in gains.values():
            assert g["ci_low"] <= g["mean"] <= g["ci_high"], name


@pytest.mark.parametrize("reward", ["log", "sharpe"])
def test_reference_reward_is_buy_and_hold_under_the_same_moves(reward):
    """Whatever the agent does, ``reference_reward`` sums to what the constrained buy-and-hold
    earns on the same path (log wealth, or its modified Sharpe paid at the last step)."""
    n, seed = 32, 5
    env = PortfolioEnv(n, seed=seed, initial_position=0.5, reward=reward)
    g = torch.Generator().manual_seed(0)
    r = env.rollout(
        env.max_steps, lambda td: td.set("action", torch.randint(0, 3, (n,), generator=g))
    )
    earned = r["next", "reference_reward"].squeeze(-1).double().sum(1)
    ref = simulate_rule(fixed_rule(1.0), n, seed, True, initial_position=0.5)
    want = ref["log_wealth"] if reward == "log" else ref["sharpe"]
    torch.testing.assert_close(earned, want, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(r["next", "reward"].squeeze(-1).double().sum(1), earned)


def test_sqrt_reading_matches_the_cir_conditional_variance():
    """One step of the sqrt reading from v: mean v* and the CIR variance, exactly in law."""
    n, dt, v = 200_000, 1 / 252, 0.2
    env = PortfolioEnv(n, dt=dt, initial_volatility=v, seed=1, vol_noise="sqrt")
    _, v1 = env._market_step(torch.full((n,), v, dtype=torch.float64))
    e = math.exp(-env.kappa * dt)
    mean = env.v_hat + (v - env.v_hat) * e
    var = env.sigma_v**2 * (
        v * e * (1 - e) / env.kappa + env.v_hat * (1 - e) ** 2 / (2 * env.kappa)
    )
    assert float(v1.min()) > 0
    assert float(v1.mean()) == pytest.approx(mean, abs=4 * math.sqrt(var / n))
    assert float(v1.var()) == pytest.approx(var, rel=0.05)


def test_energy_shaping_is_potential_based():
    """With gamma = 1 the shaped return of an episode is the raw return minus c Phi(s_0)
    (Phi = 0 after a termination), so every policy's value moves by the same start-only term."""
    from kernel_rl.envs.mountain_car import energy

    kw = dict(num_actions=3, start="uniform", back="wall", reward="gym", max_steps=300, seed=4)
    raw, shaped = MountainCarEnv(64, **kw), MountainCarEnv(64, shaping=10.0, **kw)
    policy = lambda td: td.set("action", (td["observation"][:, 1] > 0).long() * 2)  # noqa: E731
    r0 = raw.rollout(300, policy, break_when_any_done=False)
    r1 = shaped.rollout(300, policy, break_when_any_done=False)
    mask = first_episode_mask(r0["next", "done"])
    assert r0["next", "terminated"].reshape(64, -1).any(1).all()  # the energy pump gets there
    g0 = torch.where(mask, r0["next", "reward"].squeeze(-1).double(), 0.0).sum(1)
    g1 = torch.where(mask, r1["next", "reward"].squeeze(-1).double(), 0.0).sum(1)
    obs = r0["observation"][:, 0].double()
    torch.testing.assert_close(g1, g0 - 10.0 * energy(obs[:, 0], obs[:, 1]), atol=1e-4, rtol=0)
    assert float(energy(torch.tensor(0.5), torch.tensor(0.0))) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shaping"):
        MountainCarEnv(1, shaping=-1.0)


def test_shaping_follows_the_learners_gamma_and_evaluation_is_unshaped():
    """Configured shaping discounts by algorithm.gamma (0.99 here, with truncated episodes): the
    shaped discounted return is the raw one plus c (gamma^T Phi(s_T) - Phi(s_0)), the telescoped
    potential; the run's evaluation env has no shaping."""
    from kernel_rl.envs.mountain_car import energy
    from kernel_rl.run.builders import make_env as build_env
    from kernel_rl.run.cli import compose_config
    from kernel_rl.run.evaluation import discounted_return

    over = ["env=mountain_car_gym", "env.max_steps=50", "algorithm.gamma=0.99", "seed=3"]
    shaped = build_env(compose_config([*over, "env.options.shaping=10.0"]))
    raw = build_env(compose_config(over))
    assert shaped.shaping_gamma == 0.99 and raw.shaping == 0.0
    assert (
        build_env(compose_config([*over, "env.options.shaping=10.0"]), evaluation=True).shaping == 0
    )
    explicit = compose_config([*over, "env.options.shaping=10.0", "env.options.shaping_gamma=0.9"])
    assert build_env(explicit).shaping_gamma == 0.9
    policy = lambda td: td.set("action", (td["observation"][:, 1] > 0).long() * 2)  # noqa: E731
    r0 = raw.rollout(50, policy, break_when_any_done=False)
    r1 = shaped.rollout(50, policy, break_when_any_done=False)
    assert r0["next", "truncated"][:, -1].all() and not r0["next", "terminated"].any()
    mask = first_episode_mask(r0["next", "done"])
    g0 = discounted_return(r0["next", "reward"].squeeze(-1), mask, 0.99)
    g1 = discounted_return(r1["next", "reward"].squeeze(-1), mask, 0.99)
    first, last = r0["observation"][:, 0].double(), r0["next", "observation"][:, -1].double()
    potential = 0.99**50 * energy(last[:, 0], last[:, 1]) - energy(first[:, 0], first[:, 1])
    torch.testing.assert_close(g1 - g0, 10.0 * potential, atol=1e-4, rtol=0)
