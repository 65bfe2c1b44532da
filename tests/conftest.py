import os

import pytest
import torch
from hypothesis import settings

from kernel_rl.run.cli import compose_config

# the test size: configs/debug/tiny.yaml (tiny batches, short episodes, quiet), as users get it
TEST_SIZE = ("debug=tiny",)

# Property tests: the default profile is derandomized (the same examples on every machine and run,
# no example database), so the test command's verdict never depends on chance. To explore, run
# HYPOTHESIS_PROFILE=random (fresh random examples, 100 per test) or =thorough (500); add what
# they find with @example, so that the deterministic run keeps it.
settings.register_profile("ci", max_examples=30, deadline=None, derandomize=True, database=None)
settings.register_profile("random", max_examples=100, deadline=None, database=None)
settings.register_profile("thorough", max_examples=500, deadline=None, database=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


@pytest.fixture
def test_size() -> list[str]:
    """The test-size overrides, for ``train.py`` command lines."""
    return list(TEST_SIZE)


@pytest.fixture
def train_cfg(tmp_path):
    """``train_cfg(*overrides, run=".", test_size=True)``: the train config composed with the
    test-size overrides (unless ``test_size=False``), its ``run_dir`` at ``tmp_path / run``."""

    def make(*overrides: str, run: str = ".", test_size: bool = True):
        size = TEST_SIZE if test_size else ()
        return compose_config([*size, f"run_dir={tmp_path / run}", *overrides])

    return make
