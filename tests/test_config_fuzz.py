"""Every numeric config key, drawn at random (nan, inf, 0, negatives, huge): either validation
refuses it naming the key, or a 1-iteration tiny run completes. Never a late failure."""

import math

import pytest
from hydra.errors import ConfigCompositionException
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from kernel_rl.run.checkpoint import load_checkpoint
from kernel_rl.run.cli import compose_config
from kernel_rl.run.learners import LEARNERS
from kernel_rl.run.loop import run
from kernel_rl.run.schemas import TrainConfig
from kernel_rl.run.validation import ranges_of, validate

TINY = ["env.batch_size=2", "env.max_steps=30", "eval.episodes=1", "logger.progress=false",
        "plots=false", "algorithm.iterations=1", "eval.every=1"]  # fmt: skip
SCHEMA = OmegaConf.structured(TrainConfig())
#: nodes checked by the class they build (its constructor), not by ``RANGES``
OPEN = ("kernel.", "env.options.", "env.eval_options.", "algorithm.step.", "algorithm.direction.")
RANGES = ranges_of("batch")  # the default run's keys
KEYS = sorted([*RANGES, "kernel.lengthscale", "algorithm.step.max_kl",
               "algorithm.direction.fisher_regularization", "algorithm.direction.fisher_samples"])  # fmt: skip
FLOATS = [math.nan, math.inf, -math.inf, -1.0, 0.0, 1e-12, 0.5, 1e12]
INTS = [-1, 0, 1, 2, 10**12]


OPTIONAL_INTS = {"algorithm.direction.fisher_samples", "critic.max_samples"}  # default null


def is_int(key: str) -> bool:
    default = OmegaConf.select(SCHEMA, key)
    return key in OPTIONAL_INTS or (isinstance(default, int) and not isinstance(default, bool))


@st.composite
def key_and_value(draw):
    key = draw(st.sampled_from(KEYS))
    return key, draw(st.sampled_from(INTS if is_int(key) else FLOATS))


def check(key, value, run_dir) -> None:
    try:
        cfg = validate(compose_config([*TINY, f"run_dir={run_dir}", f"{key}={value}"]))
    except (ValueError, ConfigCompositionException) as err:
        assert key in str(err) or key.split(".")[-1] in str(err), (key, value, str(err))
        return
    assert math.isfinite(run(cfg)), (key, value)
    # the run trained with the value drawn, to the end
    saved = load_checkpoint(run_dir)
    assert OmegaConf.select(OmegaConf.create(saved["config"]), key) == value, (key, value)
    assert saved["state"].iteration == 1 and (run_dir / "summary.json").is_file()


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(case=key_and_value())
# found by the random profile: one env copy gives step rejection one return to judge by
@example(case=("env.batch_size", 1))
def test_a_numeric_value_is_refused_naming_its_key_or_trains(case, tmp_path_factory):
    key, value = case
    check(key, value, tmp_path_factory.mktemp("fuzz"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "key, value", [(k, v) for k in KEYS for v in (INTS if is_int(k) else FLOATS)]
)
def test_the_whole_grid(key, value, tmp_path):
    """Every key x every value of the strategy above (279 cases, about a minute)."""
    check(key, value, tmp_path)


@pytest.mark.parametrize("learner", LEARNERS.names())
def test_every_numeric_key_has_a_range(learner):
    def numeric(node, prefix=""):
        for k, v in node.items():
            path = f"{prefix}{k}"
            if isinstance(v, dict):
                yield from numeric(v, f"{path}.")
            elif isinstance(v, int | float) and not isinstance(v, bool) or path in OPTIONAL_INTS:
                yield path

    schema = OmegaConf.to_container(
        OmegaConf.structured(TrainConfig(algorithm=LEARNERS.get(learner).Config())),
        throw_on_missing=False,
    )
    ranges = ranges_of(learner)
    missing = [k for k in numeric(schema) if k not in ranges and not k.startswith(OPEN)]
    assert not missing, missing


@pytest.mark.parametrize("value", ["nan", "inf", "-1"])
def test_env_options_are_checked_for_finiteness(value):
    if value == "-1":  # a finite option is the env's to judge
        validate(compose_config(["env.options.num_actions=2"]))
        return
    with pytest.raises(ValueError, match="env.options.dt"):
        validate(compose_config(["env=portfolio", f"env.options.dt={value}"]))
