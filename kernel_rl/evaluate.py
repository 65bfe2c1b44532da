"""Evaluate a saved policy from the command line:

    python -m kernel_rl.evaluate checkpoint=outputs/.../checkpoint.pt env=mountain_car
    python -m kernel_rl.evaluate checkpoint=outputs/.../checkpoint.pt env.name=Hopper-v5

An env name is routed to the group that names it (else ``env=gym``), as ``train.py`` does.

The episodes are seeded by ``eval.seed`` (default 12345): given the run's env and eval settings,
this reproduces the ``eval`` figures of the run's ``summary.json`` exactly. Writes ``eval.json``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from kernel_rl.policy_file import load_policy
from kernel_rl.run.builders import make_evaluator
from kernel_rl.run.cli import quiet_libraries, register_configs, route_env_name
from kernel_rl.run.validation import validate

#: the keys evaluate reads (a key under one of them included): the policy, its kernel sums and
#: normaliser included, comes from its file, and the discounted return uses ``algorithm.gamma``
#: unless ``eval.gamma`` is given
READS = ("checkpoint", "env", "eval", "device", "algorithm.gamma", "hydra")


def check_overrides(overrides: Sequence[str]) -> None:
    """ValueError naming the first command-line override that evaluate would not read."""
    for text in overrides:
        key = text.lstrip("~+").split("=", 1)[0].replace("/", ".").split("@")[0]
        if not any(key == r or key.startswith(f"{r}.") for r in READS):
            raise ValueError(
                f"{key}: python -m kernel_rl.evaluate does not read it (the policy comes from its "
                f"file, with its own settings; episodes are seeded by eval.seed); it reads "
                f"{', '.join(READS[:-1])}"
            )


@hydra.main(version_base="1.3", config_path="../configs", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    check_overrides(HydraConfig.get().overrides.task)
    quiet_libraries()
    cfg = validate(cfg)
    actor = load_policy(cfg.checkpoint, device=cfg.device)
    metrics = make_evaluator(cfg)(actor)
    print(json.dumps(metrics, indent=2))
    out = Path(HydraConfig.get().runtime.output_dir) / "eval.json"
    out.write_text(
        json.dumps({"checkpoint": cfg.checkpoint, "env": cfg.env.name, **metrics}, indent=2)
    )


register_configs()

if __name__ == "__main__":
    sys.argv[1:] = route_env_name(sys.argv[1:], "evaluate")  # env.name=Hopper-v5 -> also env=gym
    main()
