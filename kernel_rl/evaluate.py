"""Evaluation of a kernel policy: seeded episodes, greedy or stochastic, with task metrics.

    python -m kernel_rl.evaluate checkpoint=outputs/.../checkpoint.pt env=mountain_car

Mountain Car adds the greedy steps to the goal from the fixed start and the reference optimum;
the portfolio adds the modified Sharpe ratio of the policy, buy-and-hold and the best fixed
level on the same held-out paths.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import ProbabilisticActor

import envs
from kernel_rl.builders import make_env
from kernel_rl.config import register_configs, validate
from kernel_rl.serialization import load_policy


def first_episode_mask(done: torch.Tensor) -> torch.Tensor:
    """[B, T] mask of each row's first episode (its steps up to and including the first done)."""
    done = done.reshape(done.shape[0], done.shape[1]).long()
    return (done.cumsum(1) - done) == 0


@torch.no_grad()
def rollout_episodes(actor: ProbabilisticActor, env, steps: int, greedy: bool) -> TensorDictBase:
    """One episode per env copy: a [B, steps] rollout with the first-episode mask under
    ``("collector", "mask")``."""
    mode = ExplorationType.DETERMINISTIC if greedy else ExplorationType.RANDOM
    with set_exploration_type(mode):
        td = env.rollout(steps, actor, break_when_any_done=False)
    td.set(("collector", "mask"), first_episode_mask(td["next", "done"]))
    return td


def optimum_for(cfg: DictConfig) -> int | None:
    """The reference optimum of the evaluation Mountain Car (within 200 steps, whatever the episode
    limit), if its start is fixed."""
    env = make_env(cfg, evaluation=True, batch_size=1)
    if not isinstance(env, envs.MountainCarEnv) or env.start != "fixed":
        return None
    return envs.optimal_steps(env.start_state, env.num_actions, env.back, horizon=200)


@torch.no_grad()
def evaluate_policy(actor: ProbabilisticActor, cfg: DictConfig, greedy: bool | None = None) -> dict:
    """Mean return and length of ``eval.episodes`` seeded episodes, plus task metrics."""
    greedy = cfg.eval.greedy if greedy is None else greedy
    n = cfg.eval.episodes
    env = make_env(cfg, evaluation=True, batch_size=n, seed=cfg.eval.seed)
    torch.manual_seed(cfg.eval.seed)
    td = rollout_episodes(actor, env, cfg.env.max_steps, greedy)
    mask = td["collector", "mask"]
    reward = td["next", "reward"].reshape(mask.shape)
    returns = torch.where(mask, reward, 0).sum(1)
    lengths = mask.sum(1).double()
    out = {"return": float(returns.mean()), "episode_length": float(lengths.mean())}
    if isinstance(env, envs.MountainCarEnv):
        reached = (torch.where(mask, reward, 0) > 0).any(1)
        out["goal_rate"] = float(reached.double().mean())
        out["steps_to_goal"] = float(lengths[reached].mean()) if reached.any() else None
    if isinstance(env, envs.PortfolioEnv):
        last = mask.sum(1) - 1
        rows = torch.arange(n)
        lw = td["next", "log_wealth"].reshape(*mask.shape)[rows, last]
        vol = td["next", "mean_volatility"].reshape(*mask.shape)[rows, last]
        sharpe = envs.modified_sharpe(lw.double(), vol.double(), env.v_hat)
        options = OmegaConf.to_container(cfg.env.options, resolve=True)
        options.update(OmegaConf.to_container(cfg.env.eval_options, resolve=True))
        base = envs.fixed_level_baselines(n, cfg.eval.seed, device=cfg.device, **options)
        best = int(base["best_fixed"])
        out.update(
            {
                "sharpe": float(sharpe.mean()),
                "sharpe_se": float(sharpe.std() / n**0.5),
                "log_wealth": float(lw.mean()),
                "buy_and_hold_sharpe": float(base["sharpe"][int(base["buy_and_hold"])].mean()),
                "best_fixed_sharpe": float(base["sharpe"][best].mean()),
                "best_fixed_level": float(base["levels"][best]),
            }
        )
    return out


@hydra.main(version_base="1.3", config_path="../configs", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    cfg = validate(cfg)
    actor = load_policy(cfg.checkpoint, device=cfg.device)
    metrics = evaluate_policy(actor, cfg)
    print(json.dumps(metrics, indent=2))
    out = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir) / "eval.json"
    out.write_text(
        json.dumps({"checkpoint": cfg.checkpoint, "env": cfg.env.name, **metrics}, indent=2)
    )


register_configs()

if __name__ == "__main__":
    main()
