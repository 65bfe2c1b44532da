"""TorchRL's PPO on the same Mountain Car, as the peer of the kernel method.

``ClipPPOLoss`` with GAE and an MLP actor-critic (2 x 64 tanh), with the hyper-parameters of
torchrl's PPO examples for discrete control (sota-implementations/ppo, Atari config): Adam at
2.5e-4, clip 0.1, gamma 0.99, lambda 0.95, entropy 0.01, critic coefficient 1.0, 3 epochs of
minibatches of 1024 per batch. The env, its batch and horizon, and the greedy evaluation from
the standard start are the kernel run's own.
"""

from __future__ import annotations

import time

import torch
from omegaconf import DictConfig
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from kernel_rl.policy import ObservationNormalizer
from kernel_rl.run import builders
from kernel_rl.run.builders import make_evaluator


class _Logits(nn.Module):
    def __init__(self, normalizer: ObservationNormalizer, d: int, n: int):
        super().__init__()
        self.normalizer, self.mlp = (
            normalizer,
            MLP(in_features=d, out_features=n, num_cells=[64, 64], activation_class=nn.Tanh),
        )

    def forward(self, observation):
        return self.mlp(self.normalizer(observation))


def train_ppo(cfg: DictConfig, env_steps: int, near: float = 1.05) -> dict:
    """PPO for ``env_steps`` on the kernel run's env config; greedy evaluation every batch.

    Returns per-batch ``history`` (env_steps, wall_s, steps_to_goal) and the env steps and wall
    time at which the greedy policy first needs at most ``near`` x the optimum.
    """
    from tensordict.nn import InteractionType, TensorDictModule

    torch.manual_seed(cfg.seed)
    env = builders.make_env(cfg)
    d = builders.observation_dim(env)
    n = int(env.action_spec.space.n)
    norm = builders.make_normalizer(cfg, env)
    actor = ProbabilisticActor(
        TensorDictModule(_Logits(norm, d, n), in_keys=["observation"], out_keys=["logits"]),
        in_keys=["logits"],
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )
    value_net = MLP(in_features=d, out_features=1, num_cells=[64, 64], activation_class=nn.Tanh)
    critic = ValueOperator(
        nn.Sequential(builders.make_normalizer(cfg, env), value_net), in_keys=["observation"]
    )
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=0.1,
        entropy_coeff=0.01,
        critic_coeff=1.0,
        normalize_advantage=True,
    )
    gae = GAE(gamma=cfg.algorithm.gamma, lmbda=0.95, value_network=critic, average_gae=False)
    optim = torch.optim.Adam(loss.parameters(), lr=2.5e-4)
    frames = cfg.env.batch_size * cfg.env.max_steps
    collector = Collector(
        env,
        actor,
        frames_per_batch=frames,
        total_frames=env_steps,
        auto_register_policy_transforms=False,
    )
    evaluator = make_evaluator(cfg)
    optimum = evaluator.task.reference.get("optimal_steps")
    history, first = [], None
    steps, start = 0, time.perf_counter()
    for batch in collector:
        with torch.no_grad():
            gae(batch)
        flat = batch.reshape(-1)
        for _ in range(3):
            for idx in torch.randperm(flat.numel()).split(1024):
                out = loss(flat[idx])
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                optim.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(loss.parameters(), 0.5)
                optim.step()
        collector.update_policy_weights_()
        steps += batch.numel()
        ev = evaluator(actor, greedy=True)
        wall = time.perf_counter() - start
        history.append(
            {
                "env_steps": steps,
                "wall_s": wall,
                "steps_to_goal": ev.get("steps_to_goal"),
                "return": ev["return"],
            }
        )
        if (
            first is None
            and optimum
            and ev.get("goal_rate") == 1.0
            and ev["steps_to_goal"] <= near * optimum
        ):
            first = {"env_steps": steps, "wall_s": wall}
    collector.shutdown()
    return {"history": history, "near_optimal": first, "optimum": optimum}
