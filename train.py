"""Train a kernel policy: `python train.py [group=option ...] [key=value ...]` (Hydra).

Examples:
    python train.py                                   # Mountain Car, the defaults
    python train.py experiment=portfolio_paper
    python train.py -m kernel.lengthscale=0.1,0.2 seed=0,1,2
"""

import hydra
from omegaconf import DictConfig

from kernel_rl.config import register_configs
from kernel_rl.train import run

register_configs()


@hydra.main(version_base="1.3", config_path="configs", config_name="train")
def main(cfg: DictConfig) -> float:
    return run(cfg)


if __name__ == "__main__":
    main()
