"""Train a kernel policy: `python train.py [group=option ...] [key=value ...]` (Hydra).

Examples:
    python train.py                                   # Mountain Car, the defaults
    python train.py experiment=portfolio_paper
    python train.py env.name=CartPole-v1              # that env's group (env=cartpole)
    python train.py -m kernel.lengthscale=0.1,0.2 seed=0,1,2
"""

import sys

import hydra
from omegaconf import DictConfig

from kernel_rl.run.cli import check_plugins, quiet_libraries, register_configs, route_env_name
from kernel_rl.run.loop import run

register_configs()


@hydra.main(version_base="1.3", config_path="configs", config_name="train")
def main(cfg: DictConfig) -> float:
    quiet_libraries()  # torchrl's INFO lines only with hydra.verbose=torchrl
    return run(cfg)


if __name__ == "__main__":
    try:
        check_plugins(sys.argv[1:])
    except ValueError as err:
        sys.exit(f"Error: {err}")
    sys.argv[1:] = route_env_name(sys.argv[1:])  # env.name=CartPole-v1 -> also env=cartpole
    main()
