"""Evaluate a saved policy from the command line:

    python -m kernel_rl.evaluate checkpoint=outputs/.../checkpoint.pt env=mountain_car

The episodes are seeded by ``eval.seed`` (default 12345): given the run's env and eval settings,
this reproduces the ``eval`` figures of the run's ``summary.json`` exactly. Writes ``eval.json``.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from kernel_rl.policy_file import load_policy
from kernel_rl.run.builders import make_evaluator
from kernel_rl.run.cli import register_configs
from kernel_rl.run.validation import validate


@hydra.main(version_base="1.3", config_path="../configs", config_name="evaluate")
def main(cfg: DictConfig) -> None:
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
    main()
