"""Every gymnasium classic-control and MuJoCo id runs with every learner: read from gymnasium's
registry (not hand-picked), each id is either refused at validation naming why, or trains a
``debug=tiny`` iteration with ``algorithm=batch``, ``online``, ``sac`` and ``td3``. The whole
registry is an experiment-scale check (``-m slow``); the default suite takes one id of each
family (where only TD3 on discrete actions is refused)."""

import gymnasium as gym
import pytest

from kernel_rl.run.loop import run

FAMILIES = ("gymnasium.envs.classic_control", "gymnasium.envs.mujoco")
IDS = sorted(
    name
    for name, spec in gym.envs.registry.items()
    if isinstance(spec.entry_point, str) and spec.entry_point.startswith(FAMILIES)
)
#: one classic-control id with Box actions, one with discrete, and a float64-observing MuJoCo id
QUICK = ("Pendulum-v1", "CartPole-v1", "Hopper-v5")
LEARNERS = {
    "batch": ["algorithm=batch"],  # (Pendulum-v1's group picks sac)
    "online": ["algorithm=online", "algorithm.update_every=30"],
    "sac": ["algorithm=sac", "algorithm.learning_starts=40", "algorithm.batch_size=32",
            "algorithm.basis_size=16", "algorithm.hidden=[16]", "algorithm.utd=0.1"],
}  # fmt: skip
LEARNERS["td3"] = [*LEARNERS["sac"], "algorithm=td3"]


def train_or_refusal(name: str, learner: str, train_cfg) -> str | None:
    """Train one iteration; None, or the refusal at validation (which must say which env and
    why)."""
    try:
        run(train_cfg(f"env.name={name}", "algorithm.iterations=1", *LEARNERS[learner]))
    except ValueError as err:
        assert name in str(err) or "env." in str(err), err
        return str(err)
    return None


@pytest.mark.parametrize("learner", list(LEARNERS))
@pytest.mark.parametrize("name", QUICK)
def test_one_id_of_each_family_trains_with_each_learner(name, learner, train_cfg):
    assert name in IDS
    refusal = train_or_refusal(name, learner, train_cfg)
    assert (refusal is not None) == (learner == "td3" and name == "CartPole-v1"), refusal


@pytest.mark.slow
@pytest.mark.parametrize("learner", list(LEARNERS))
@pytest.mark.parametrize("name", IDS)
def test_every_registered_id_trains_or_is_refused_naming_why(name, learner, train_cfg):
    if (refusal := train_or_refusal(name, learner, train_cfg)) is not None:
        pytest.skip(f"{name} refused at validation: {refusal}")
