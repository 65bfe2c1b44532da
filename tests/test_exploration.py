"""The count-based exploration bonus (``exploration=density``)."""

import pytest
import torch

from kernel_rl.objectives.exploration import DensityBonus
from kernel_rl.rkhs.kernels import RBFKernel
from kernel_rl.run.checkpoint import load_checkpoint
from kernel_rl.run.cli import compose_config
from kernel_rl.run.loop import run
from kernel_rl.run.validation import validate


def test_the_bonus_is_its_scale_where_nothing_was_visited_and_falls_with_the_visits():
    kernel = RBFKernel(0.2)
    bonus = DensityBonus(kernel, scale=0.5, memory=1000)
    y = torch.tensor([[0.0, 0.0], [3.0, 3.0]], dtype=torch.float64)
    torch.testing.assert_close(bonus(y), torch.full((2,), 0.5, dtype=torch.float64))
    visits = 0.05 * torch.randn(200, 2, generator=torch.Generator().manual_seed(0)).double()
    bonus.update_(visits)  # all kept (T <= M): n(y) is the sum of the kernels of the visits
    n = kernel(y, visits).sum(1)
    torch.testing.assert_close(bonus.pseudo_counts(y), n)
    torch.testing.assert_close(bonus(y), 0.5 / (1 + n).sqrt())
    assert bonus(y)[0] < 0.05 and bonus(y)[1] == pytest.approx(0.5)
    bonus.update_(visits)  # the same region again: lower still
    assert bonus(y)[0] < 0.5 / (1 + n[0]).sqrt()


def test_the_reservoir_is_a_uniform_sample_of_every_visit():
    """T = 20,000 visits kept in M = 2,048 slots, fed in batches: the kept states are visits,
    and their mean is the visits' mean to within 5 standard errors; n(y) scales by T / M."""
    bonus = DensityBonus(
        RBFKernel(1.0), 1.0, memory=2048, generator=torch.Generator().manual_seed(1)
    )
    visits = torch.arange(20_000, dtype=torch.float64)[:, None]
    for chunk in visits.split(3000):
        bonus.update_(chunk)
    assert bonus.seen == 20_000 and bonus.points.shape == (2048, 1)
    assert torch.isin(bonus.points[:, 0], visits[:, 0]).all()
    se = 20_000 / (12 * 2048) ** 0.5
    assert abs(float(bonus.points.mean()) - 9999.5) < 5 * se
    y = torch.tensor([[5000.0]], dtype=torch.float64)
    kept = RBFKernel(1.0)(y, bonus.points).sum()
    torch.testing.assert_close(bonus.pseudo_counts(y)[0], kept * 20_000 / 2048)


def test_the_bonus_state_round_trips_and_bad_arguments_are_refused():
    bonus = DensityBonus(RBFKernel(0.3), 1.0, memory=16, generator=torch.Generator().manual_seed(2))
    bonus.update_(torch.randn(40, 3, dtype=torch.float64))
    other = DensityBonus(RBFKernel(0.3), 1.0, memory=16)
    other.load_state_dict(bonus.state_dict())
    q = torch.randn(5, 3, dtype=torch.float64)
    torch.testing.assert_close(other(q), bonus(q))
    more = torch.randn(40, 3, dtype=torch.float64)
    bonus.update_(more), other.update_(more)  # the generator's state came along
    torch.testing.assert_close(other.points, bonus.points)
    for bad in (0.0, -1.0, float("inf"), "1"):
        with pytest.raises(ValueError, match="scale"):
            DensityBonus(RBFKernel(0.3), bad)
    with pytest.raises(ValueError, match="memory"):
        DensityBonus(RBFKernel(0.3), 1.0, memory=0)
    with pytest.raises(ValueError, match="finite"):
        bonus.update_(torch.full((2, 3), float("nan"), dtype=torch.float64))


def test_the_bonus_enters_the_training_rewards_only(tmp_path, train_cfg):
    """Same seed with and without the bonus: the first batch (from the same initial policy) has
    the same env return and judged returns, the bonus of its steps is the full scale (nothing
    visited before), and the checkpoint keeps the visit counts."""
    runs = {}
    for name, extra in {"off": [], "on": ["exploration=density", "exploration.scale=1000"]}.items():
        run(validate(train_cfg("algorithm.iterations=1", *extra, run=name)))
        runs[name] = load_checkpoint(tmp_path / name)
    off, on = (runs[n]["state"].history[0] for n in ("off", "on"))
    assert on["train/return_mean"] == off["train/return_mean"]
    assert on["train/bonus_mean"] == pytest.approx(1000.0) and "train/bonus_mean" not in off
    counts = runs["on"]["learner"]["optimizers"]["exploration"]
    assert (
        counts["seen"] == on["train/used_steps"]
        and "exploration" not in runs["off"]["learner"]["optimizers"]
    )
    with pytest.raises(ValueError, match="exploration=density with algorithm=online"):
        validate(
            compose_config(
                [
                    "exploration=density",
                    "algorithm=online",
                ]
            )
        )
