"""Advantage estimators against returns worked out by hand on small batches."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from kernel_rl.objectives import CriticAdvantage, MeanBaseline, Returns

GAMMA = 0.5


class Linear(nn.Module):
    """V(y) = 2 y."""

    def forward(self, observation):
        return 2 * observation


CRITIC = TensorDictModule(Linear(), in_keys=["observation"], out_keys=["state_value"])


def batch(mask=None):
    """Two rows of four steps (the next observation is the following step's); row 0: an episode of 2 steps that terminates, then a cut one of
    2 steps (the row ends); row 1: an episode truncated at step 2, then one step."""
    reward = torch.tensor([[1.0, 2.0, 4.0, 8.0], [1.0, 1.0, 1.0, 1.0]], dtype=torch.float64)
    done = torch.tensor([[False, True, False, False], [False, False, True, False]])
    terminated = torch.tensor([[False, True, False, False], [False, False, False, False]])
    obs = torch.arange(8, dtype=torch.float64).reshape(2, 4, 1) / 10
    td = TensorDict(
        {
            "observation": obs,
            "next": {"observation": obs + 0.1, "reward": reward.unsqueeze(-1),
                     "done": done.unsqueeze(-1), "terminated": terminated.unsqueeze(-1)},
        },
        batch_size=[2, 4],
    )  # fmt: skip
    if mask is not None:
        td["collector", "mask"] = mask
    return td


# G_t by hand, gamma = 1/2, no bootstrap
G = torch.tensor([[1 + 0.5 * 2, 2, 4 + 0.5 * 8, 8], [1 + 0.5 + 0.25, 1 + 0.5, 1, 1]])


def test_returns_are_the_reward_to_go_and_the_total():
    out = Returns(GAMMA, "reward_to_go")(batch())
    torch.testing.assert_close(out["advantage"][..., 0], G.double())
    torch.testing.assert_close(out["value_target"][..., 0], G.double())
    total = Returns(GAMMA, "total")(batch())["advantage"][..., 0]
    expected = torch.tensor([[2.0, 2.0, 8.0, 8.0], [1.75, 1.75, 1.75, 1.0]], dtype=torch.float64)
    torch.testing.assert_close(total, expected)
    discounted = Returns(GAMMA, "discounted_reward_to_go")(batch())["advantage"][..., 0]
    step = torch.tensor([[0, 1, 0, 1], [0, 1, 2, 0]])
    torch.testing.assert_close(discounted, G.double() * GAMMA**step)


def test_mean_baseline_subtracts_the_mean_at_each_step_index():
    adv = MeanBaseline(GAMMA, "reward_to_go")(batch())["advantage"][..., 0]
    means = {0: (2 + 8 + 1.75 + 1) / 4, 1: (2 + 8 + 1.5) / 3, 2: 1.0}
    step = [[0, 1, 0, 1], [0, 1, 2, 0]]
    expected = torch.tensor([[G[r, t] - means[step[r][t]] for t in range(4)] for r in range(2)])
    torch.testing.assert_close(adv, expected.double())
    total = MeanBaseline(GAMMA, "total")(batch())["advantage"][..., 0]
    per_traj = torch.tensor([2.0, 8.0, 1.75, 1.0], dtype=torch.float64)  # r(tau), 4 trajectories
    expected = torch.tensor([[2.0, 2.0, 8.0, 8.0], [1.75, 1.75, 1.75, 1.0]]) - per_traj.mean()
    torch.testing.assert_close(total, expected.double())


def test_mc_critic_bootstraps_cuts_but_not_terminations():
    out = CriticAdvantage(CRITIC, GAMMA, estimator="mc")(batch())
    v_next = lambda r, t: 2 * ((4 * r + t) / 10 + 0.1)  # noqa: E731
    boot = G.double().clone()
    boot[0, 3] += GAMMA * v_next(0, 3)  # the row's end cuts the second episode
    boot[0, 2] += GAMMA**2 * v_next(0, 3)
    boot[1, 2] += GAMMA * v_next(1, 2)  # truncation
    boot[1, 1] += GAMMA**2 * v_next(1, 2)
    boot[1, 0] += GAMMA**3 * v_next(1, 2)
    boot[1, 3] += GAMMA * v_next(1, 3)
    value = 2 * batch()["observation"][..., 0]
    torch.testing.assert_close(out["return"][..., 0], boot)
    torch.testing.assert_close(out["advantage"][..., 0], boot - value)


def test_gae_with_lambda_one_is_mc_and_with_lambda_zero_is_td0():
    mc = CriticAdvantage(CRITIC, GAMMA, estimator="mc")(batch())
    one = CriticAdvantage(CRITIC, GAMMA, estimator="gae", lmbda=1.0)(batch())
    torch.testing.assert_close(one["advantage"], mc["advantage"])
    zero = CriticAdvantage(CRITIC, GAMMA, estimator="gae", lmbda=0.0)(batch())
    td = batch()
    v, v_next = 2 * td["observation"], 2 * td["next", "observation"]
    not_term = (~td["next", "terminated"]).double()
    td0 = td["next", "reward"] + GAMMA * not_term * v_next - v
    torch.testing.assert_close(zero["advantage"], td0)
    torch.testing.assert_close(zero["value_target"], td0 + v)


def test_invalid_samples_get_zero_and_end_their_trajectory():
    mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    out = Returns(GAMMA, "reward_to_go")(batch(mask))["advantage"][..., 0]
    assert out[0, 3] == 0 and out[0, 2] == 4.0  # no reward from the invalid step
    torch.testing.assert_close(out[1], G[1].double())


def test_normalize_standardises_the_valid_samples():
    out = MeanBaseline(GAMMA, "reward_to_go", normalize=True)(batch())["advantage"]
    assert float(out.mean()) == pytest.approx(0, abs=1e-12)
    assert float(out.std()) == pytest.approx(1, abs=1e-12)


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda: Returns(1.5), "gamma"),
        (lambda: Returns(0.9, "nope"), "returns"),
        (lambda: CriticAdvantage(CRITIC, 0.9, "total"), "reward-to-go"),
        (lambda: CriticAdvantage(CRITIC, 0.9, estimator="td"), "estimator"),
        (lambda: CriticAdvantage(CRITIC, 0.9, estimator="gae", lmbda=2.0), "lmbda"),
    ],
)
def test_bad_estimator_arguments_are_refused(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_missing_keys_are_named():
    with pytest.raises(KeyError, match="reward"):
        Returns(0.9)(batch().exclude(("next", "reward")))


def test_the_critic_is_evaluated_once_per_distinct_observation():
    """A next observation equal to the row's following observation takes that one's value; the
    others (here: an episode's last, whose next observation is not the reset one) are
    evaluated on their own, and every value is the critic's at its own observation."""
    seen = []

    class Counted(nn.Module):
        def forward(self, observation):
            seen.append(observation.reshape(-1, 1).shape[0])
            return 3 * observation + observation**2

    critic = TensorDictModule(Counted(), in_keys=["observation"], out_keys=["state_value"])
    td = batch()
    td["next", "observation"][:, :-1] = td["observation"][:, 1:]  # exactly (not 0.1 + 0.1)
    td["next", "observation"][0, 1] = 5.0  # a terminal state, not the reset observation after it
    out = CriticAdvantage(critic, GAMMA, estimator="gae", lmbda=0.5)(td.clone())
    assert seen == [8, 3]  # the 8 observations, then 3 next ones: (0, 1) and each row's last
    direct = lambda y: 3 * y + y**2  # noqa: E731
    v, v_next = direct(td["observation"][..., 0]), direct(td["next", "observation"][..., 0])
    reward, done = td["next", "reward"][..., 0], td["next", "done"][..., 0]
    terminated = td["next", "terminated"][..., 0]
    # GAE by hand: delta_t = r_t + gamma V(y'_t) (1 - terminated) - V(y_t), lambda-discounted
    # within each episode (a done ends the sum), the row's end bootstrapped by V(y'_t)
    delta = reward + GAMMA * v_next * (~terminated) - v
    adv = torch.zeros_like(delta)
    for r in range(2):
        running = 0.0
        for t in reversed(range(4)):
            running = delta[r, t] + (0.0 if done[r, t] or t == 3 else GAMMA * 0.5 * running)
            adv[r, t] = running
    torch.testing.assert_close(out["advantage"][..., 0], adv)
