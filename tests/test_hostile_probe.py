"""Hostile inputs: the probe's cases (``tests/hostile_probe.py``) are each handled cleanly, the
probe tells its outcomes apart, and generated env options, policy files and API inputs are
either refused with a clear error or give a valid result."""

import math

import hostile_probe as hp
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from omegaconf import open_dict

from kernel_rl.policy_file import load_policy
from kernel_rl.run.cli import compose_config
from kernel_rl.run.loop import run

QUICK = hp.cases(tuple(g for g in hp.GROUPS if g not in hp.SLOW))
SLOW = hp.cases(hp.SLOW)


def ids(cases):
    return [f"{c.group}: {c.name}" for c in cases]


@pytest.mark.parametrize("case", QUICK, ids=ids(QUICK))
def test_a_hostile_input_is_refused_before_training_or_accepted_correctly(case, tmp_path):
    outcome, detail = hp.classify(case, tmp_path)
    assert outcome == "clean", detail


@pytest.mark.slow
@pytest.mark.parametrize("case", SLOW, ids=ids(SLOW))
def test_a_hostile_sweep_or_signal_loses_nothing(case, tmp_path):
    outcome, detail = hp.classify(case, tmp_path)
    assert outcome == "clean", detail


def test_the_probe_has_at_least_200_cases_in_every_group():
    counts = {g: sum(c.group == g for c in QUICK + SLOW) for g in hp.GROUPS}
    assert sum(counts.values()) >= 200 and min(counts.values()) >= 3, counts


def train_iteration():  # a frame with the training loop's name: what "late" detects
    raise ValueError("algorithm.gamma is wrong")


@pytest.mark.parametrize(
    "case, outcome",
    [
        (
            hp.Case("api", "refused", lambda f: hp.api(train_iteration)(f), "gamma", when="result"),
            "clean",
        ),
        (hp.Case("api", "late", lambda f: train_iteration(), "gamma"), "late"),
        (hp.Case("api", "wrong type", lambda f: 1 / 0, "gamma"), "unclear"),
        (hp.Case("api", "wrong message", lambda f: int("x"), "gamma"), "unclear"),
        (hp.Case("api", "accepted", lambda f: 1, "gamma"), "silent"),
        (hp.Case("api", "lost", lambda f: 1, None, lambda f, r: ("lost", "gone")), "lost"),
        (hp.Case("api", "fine", lambda f: 1, None, lambda f, r: None), "clean"),
    ],
    ids=lambda x: x.name if isinstance(x, hp.Case) else x,
)
def test_the_probe_tells_its_outcomes_apart(case, outcome, tmp_path):
    assert hp.classify(case, tmp_path)[0] == outcome


# ------------------------------------------------------------------ generated hostile inputs
MOUNTAIN_CAR_OPTIONS = ["num_actions", "start", "start_state", "back", "reward", "max_steps",
                        "shaping", "shaping_gamma", "bogus"]  # fmt: skip
VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.integers(-3, 10**6),
    st.booleans(),
    st.none(),
    st.sampled_from(["fixed", "mixed", "wall", "gym", "paper", "", "1.5", "true"]),
    st.lists(st.floats(-2, 2, width=32), max_size=3),
)
SLOW_SETTINGS = settings(
    max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@SLOW_SETTINGS
@given(option=st.sampled_from(MOUNTAIN_CAR_OPTIONS), value=VALUES)
def test_a_generated_env_option_is_refused_naming_it_or_trains(option, value, tmp_path_factory):
    cfg = compose_config([*hp.TINY, f"run_dir={tmp_path_factory.mktemp('opt')}"])
    with open_dict(cfg):
        cfg.env.options[option] = value
    try:
        result = run(cfg)
    except ValueError as err:
        assert f"env.options.{option}" in str(err) or "env.options:" in str(err), str(err)
        return
    assert math.isfinite(result)


def valid_action(policy, obs=(-0.5, 0.0)) -> None:
    from kernel_rl.policy import predict

    try:
        action = predict(policy, np.array(obs, dtype=np.float32))
    except FloatingPointError:  # a file whose normaliser maps obs far out: refused, not wrong
        return
    assert isinstance(action, int) and action in (0, 1)


RECORD_PATHS = [*(f"config/{k}" for k in ("capacity", "observation_dim", "head", "backend",
                                          "atol", "tol", "dtype", "init_log_std", "mean_bound",
                                          "observation_key", "parametric", "kernel",
                                          "action_space")),
                *(hp.STATE + k for k in ("function.centres", "function.coefficients",
                                         "function.count", "normalizer.loc", "normalizer.scale",
                                         "normalizer.bounded",
                                         "function.kernel.lengthscale"))]  # fmt: skip
REPLACEMENTS = st.one_of(
    VALUES,
    st.builds(
        lambda shape, fill: torch.full(shape, fill),
        st.lists(st.integers(0, 3), max_size=2).map(tuple),
        st.floats(allow_nan=True, allow_infinity=True, width=32),
    ),  # fmt: skip
    st.builds(lambda scale: ("scale", scale), st.floats(-2, 2)),
)


@SLOW_SETTINGS
@given(path=st.sampled_from(RECORD_PATHS), replacement=REPLACEMENTS)
# found by the random profile: a zero lengthscale buffer made every kernel value NaN
@example(path=hp.STATE + "function.kernel.lengthscale", replacement=("scale", 0.0))
def test_a_generated_policy_file_is_refused_or_predicts_a_valid_action(
    path, replacement, tmp_path_factory
):
    def change(record):
        *parents, last = path.split("/")
        node = record
        for p in parents:
            node = node[p]
        if isinstance(replacement, tuple):  # a scaled copy of the saved tensor (or the scale)
            old = node[last]
            node[last] = old * replacement[1] if isinstance(old, torch.Tensor) else replacement[1]
        else:
            node[last] = replacement

    saved = hp.write_tampered(tmp_path_factory.mktemp("file"), change)
    try:
        policy = load_policy(saved)
    except ValueError:
        return
    valid_action(policy)


@pytest.mark.filterwarnings("ignore:observation outside the env's declared bounds")
@settings(max_examples=60, deadline=None)
@given(obs=hnp.arrays(
    dtype=st.sampled_from([np.float32, np.float64, np.int64, np.bool_, np.complex64]),
    shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3),
))  # fmt: skip
def test_a_generated_observation_is_refused_or_predicts_valid_actions(obs):
    from kernel_rl.policy import predict

    policy = hp.actor()
    try:
        action = predict(policy, obs)
    except (ValueError, FloatingPointError):  # FloatingPointError: so far out that f overflows
        return
    assert obs.dtype.kind in "iuf" and np.isfinite(obs).all()
    if obs.ndim == 1:
        assert isinstance(action, int) and action in (0, 1)
    else:
        assert action.shape == obs.shape[:1] and set(action.tolist()) <= {0, 1}


@settings(max_examples=60, deadline=None)
@given(
    y=hnp.arrays(
        dtype=st.sampled_from([np.float32, np.float64, np.int64]),
        shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3),
    ),
    backend=st.sampled_from(["dense", "tree", "grid"]),
)
def test_f_of_a_generated_input_is_refused_or_finite(y, backend):
    f = hp.filled(backend)
    try:
        out = f(torch.as_tensor(y))
    except (ValueError, TypeError, FloatingPointError):
        return
    assert out.shape == (*y.shape[:-1], 1) and torch.isfinite(out).all()
