"""Online non-parametric policy search (paper Algorithm 1, GPOMDP in an RKHS).

For each step t of a trajectory, with y_t, u_t and reward R_t:

    e_i <- beta e_i                      (shrink every eligibility coefficient)
    add kernel k(y_t, .) with e_new = d log mu_f(u_t | y_t) / d f(y_t)   (eq. 1, by autograd)
    Delta_i <- Delta_i (1 - 1/(t+1)) + R_t e_i / (t+1)

and the gradient estimate is sum_i Delta_i k(y_i, .). Here B environments step in lockstep:
each kernel belongs to one env, whose reward drives it; the estimate is the mean over envs.
``restart()`` starts a new estimate after the policy has been updated (during a trajectory if
wished) and keeps the kernels whose eligibility still matters for the running trajectories.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.modules import ProbabilisticActor

from kernel_rl.gradient import FunctionalGradient
from kernel_rl.objectives.score import functional_gradient, score_terms
from kernel_rl.policy import policy_of

__all__ = ["OnlineGPOMDP"]


class OnlineGPOMDP:
    """Algorithm 1 over B lockstep environments, in buffers that double when full.

    Args:
        actor: a ``make_kernel_actor`` actor (the current policy mu_f).
        num_envs: B.
        beta: eligibility discount in [0, 1) (the bias/variance trade-off of GPOMDP).
        capacity: the kernels the buffers first hold (they double when a step finds them full:
            an episode in progress may outlast any bound given here).
        keys: (observation, action, reward, done) keys of the step tensordicts.
    """

    def __init__(
        self,
        actor: ProbabilisticActor,
        num_envs: int,
        beta: float = 0.95,
        capacity: int = 100_000,
        keys: tuple = ("observation", "action", ("next", "reward"), ("next", "done")),
    ):
        if not 0 <= beta < 1:
            raise ValueError(f"beta must be in [0, 1), got {beta}")
        if num_envs < 1 or capacity < num_envs:
            raise ValueError("num_envs must be >= 1 and capacity >= num_envs")
        f = policy_of(actor).function
        self.actor, self.beta, self.num_envs, self.keys = actor, float(beta), int(num_envs), keys
        dtype, device = f.centres.dtype, f.centres.device
        self.centres = torch.zeros(capacity, f.input_dim, dtype=dtype, device=device)
        self.eligibility = torch.zeros(capacity, f.output_dim, dtype=dtype, device=device)
        self.delta = torch.zeros(capacity, f.output_dim, dtype=dtype, device=device)
        self.env = torch.zeros(capacity, dtype=torch.long, device=f.centres.device)
        self.t = torch.zeros(num_envs, dtype=torch.long, device=f.centres.device)
        self.count = 0

    @property
    def capacity(self) -> int:
        return self.centres.shape[0]

    def step(self, td: TensorDictBase) -> None:
        """Take one step of every env: ``td`` has batch [B] (observation, action, next reward/done)."""
        obs_k, act_k, rew_k, done_k = self.keys
        if td.batch_size != (self.num_envs,):
            raise ValueError(
                f"expected a step tensordict of batch [{self.num_envs}], got {list(td.batch_size)}"
            )
        reward = td.get(rew_k).reshape(self.num_envs).to(self.delta.dtype)
        if not torch.isfinite(reward).all():
            raise ValueError(f"{rew_k!r} contains NaN or inf")
        n, b = self.count, self.num_envs
        if n + b > self.capacity:
            self._grow(max(2 * self.capacity, n + b))
        with torch.enable_grad():  # the score comes from autograd, whatever the caller's mode
            terms = score_terms(self.actor, td.get(obs_k), td.get(act_k))
            score = functional_gradient(terms.log_prob.sum(), terms, retain_graph=False).detach()
        live = slice(0, n + b)
        self.eligibility[:n] *= self.beta
        self.centres[n : n + b] = terms.centres
        self.eligibility[n : n + b] = score
        self.delta[n : n + b] = 0
        self.env[n : n + b] = torch.arange(b, device=self.env.device)
        self.count = n + b
        tt = (self.t[self.env[live]] + 1).to(self.delta.dtype).unsqueeze(-1)  # t + 1
        r = reward[self.env[live]].unsqueeze(-1)
        self.delta[live] = self.delta[live] * (1 - 1 / tt) + r * self.eligibility[live] / tt
        self.t += 1
        done = td.get(done_k).reshape(b).bool()
        if done.any():  # a new trajectory starts with empty eligibility
            self.eligibility[live][done[self.env[live]]] = 0

    def _grow(self, capacity: int) -> None:
        """Room for ``capacity`` kernels, the ones held kept."""
        for name in ("centres", "eligibility", "delta", "env"):
            old = getattr(self, name)
            new = old.new_zeros((capacity, *old.shape[1:]))
            new[: self.count] = old[: self.count]
            setattr(self, name, new)

    #: the optional ``FunctionalGradient`` fields ``gradient`` fills (none: Algorithm 1 keeps
    #: the kernels and their coefficients only)
    provides: frozenset[str] = frozenset()

    def gradient(self) -> FunctionalGradient:
        """The estimate as kernel terms: ``centres`` [n, d], ``coefficients`` = Delta / B [n, A]."""
        n = self.count
        return FunctionalGradient(
            centres=self.centres[:n].clone(),
            coefficients=self.delta[:n] / self.num_envs,
            batch_size=[n],
        )

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The kernels held for the trajectories in progress (after ``restart``: their centres,
        eligibilities, envs and the estimate's Delta and t), for a checkpoint."""
        n = self.count
        return {"centres": self.centres[:n].clone(), "eligibility": self.eligibility[:n].clone(),
                "delta": self.delta[:n].clone(), "env": self.env[:n].clone(), "t": self.t.clone()}  # fmt: skip

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        n = int(state["centres"].shape[0])
        if state["t"].shape != self.t.shape or state["centres"].shape[1:] != self.centres.shape[1:]:
            raise ValueError(
                f"the saved traces are of {tuple(state['t'].shape)} envs and kernels of "
                f"{tuple(state['centres'].shape[1:])}, not {self.num_envs} and "
                f"{tuple(self.centres.shape[1:])}"
            )
        if n > self.capacity:
            self._grow(n)
        for name in ("centres", "eligibility", "delta", "env"):
            getattr(self, name)[:n] = state[name]
        self.delta[n:] = 0
        self.t.copy_(state["t"])
        self.count = n

    def restart(self, tol: float = 1e-6) -> None:
        """A fresh estimate (Delta = 0, t = 0), keeping the kernels with |e| > tol * max |e|."""
        mag = self.eligibility[: self.count].abs().amax(-1)
        keep = (
            (mag > tol * mag.max()).nonzero().squeeze(-1) if self.count else mag.new_zeros(0).long()
        )
        m = keep.numel()
        for buf in (self.centres, self.eligibility, self.env):
            buf[:m] = buf[keep]
        self.delta.zero_()
        self.t.zero_()
        self.count = m
