"""Stochastic-volatility portfolio (paper §4.2, after Ormoneit & Glynn), batched in torch.

The market (time in years, mean-adjusted so that the riskless asset pays nothing):

    dS = mu S dt + sqrt(v) S dB,        dv = kappa (v_hat - v) dt + sigma_v v dB~,

with independent Brownian motions B, B~ and the paper's mu = 1.03, v_hat = 0.3, kappa = 10,
sigma_v = 5.0. The seed text lost the symbols of the last two parameters and printed the drift of
v as "(v_hat - v) S dt" and its noise as "v dB~"; we read them as the mean-reversion speed
``kappa`` and the volatility-of-volatility ``sigma_v`` of a mean-reverting process with
multiplicative noise (the S in the drift is a garbled kappa: a drift proportional to the price
would not be mean-reverting).

Two readings of the volatility noise are offered (``vol_noise``):

- ``"multiplicative"`` (the default, as printed): sigma_v v dB~;
- ``"sqrt"`` (Heston / CIR style): sigma_v sqrt(v) dB~.

The scheme: exact in S given v over the step; in v, for ``multiplicative`` a splitting that keeps
it positive (the mean reversion solved exactly, then the multiplicative noise exactly):

    log S' = log S + (mu - v / 2) dt + sqrt(v dt) Z,
    v* = v_hat + (v - v_hat) exp(-kappa dt),   v' = v* exp(sigma_v sqrt(dt) Z~ - sigma_v^2 dt / 2);

for ``sqrt`` a log-normal draw matched to the CIR transition's exact conditional mean v* and
variance s2 = v sigma_v^2 e (1 - e) / kappa + v_hat sigma_v^2 (1 - e)^2 / (2 kappa),
e = exp(-kappa dt): v' = v* exp(w Z~ - w^2 / 2) with w^2 = log(1 + s2 / v*^2) (positive, and the
first two conditional moments exact).

Under both, E[v_t] = v_hat + (v_0 - v_hat) exp(-kappa t) and E[S_t / S_0] = exp(mu t) hold
exactly.

The investor holds a fraction A_t in {0, 0.1, ..., 1} of its wealth in the stock. Actions are
small changes of the position (by default -0.1, 0, +0.1), which makes the problem sequential.
Reward per step: log(1 + A_t (S_{t+1} - S_t) / S_t), so an episode's return is its log wealth.
An episode is a two-month window (1/6 year; 42 trading days at dt = 1/252).

Observation ``"observation"``: (v, A, fraction of time left) and optionally the last k stock log
returns (divided by sqrt(dt)). Also written at every step: ``"log_wealth"`` and
``"mean_volatility"`` (the mean of sqrt(v_t) over the episode so far), for the metrics below, and
``"reference_reward"``: the reward that buy-and-hold under the agent's rules (from the same start,
moving up one step at a time) earned on the same market path over the last step (0 at a reset).
The market does not depend on the actions, so it is an input-driven baseline
(``algorithm.baseline=reference``) that removes the market's own noise from the gradient.

The modified Sharpe ratio (§4.2): performance (log wealth) divided by the period's mean volatility
when it is a gain; a net loss is divided by the long-run mean volatility sqrt(v_hat) instead, so
that bad luck in a volatile period is not down-weighted ("it is better that our metric downweight
good luck, but not down-weight bad luck").
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded

from kernel_rl.envs.base import BatchedTorchEnv
from kernel_rl.envs.task import Task

__all__ = [
    "PortfolioEnv", "PortfolioTask", "baselines", "fixed_level_baselines", "fixed_rule",
    "merton_rule", "modified_sharpe", "move_towards", "paired", "simulate_rule",
]  # fmt: skip


def modified_sharpe(
    log_wealth: torch.Tensor, mean_volatility: torch.Tensor, v_hat: float = 0.3
) -> torch.Tensor:
    """The paper's modified Sharpe ratio, elementwise (see the module docstring)."""
    return torch.where(log_wealth >= 0, log_wealth / mean_volatility, log_wealth / math.sqrt(v_hat))


class PortfolioEnv(BatchedTorchEnv):
    """A batch of investors, each facing its own market path.

    Args:
        batch_size: number of independent paths.
        mu, v_hat, kappa, sigma_v: the SDE's parameters (paper values by default).
        dt: time step in years.
        window: episode length in years (1/6: two months).
        levels: number of investment levels (11: 0.0, 0.1, ..., 1.0).
        moves: position changes an action can make, in levels (default -1, 0, +1).
        initial_position: the starting fraction invested (rounded to a level); 1.0 by default,
            where the capped Merton fraction min(mu / v, 1) sits most of the time.
        initial_volatility: v_0, or ``"stationary"`` for a draw after a one-year burn-in.
        returns_window: k recent stock returns added to the observation (0: none).
        vol_noise: ``"multiplicative"`` or ``"sqrt"``: the reading of the volatility noise (see
            the module docstring).
        reward: ``"log"`` (the per-step log growth, additive: Figure 5) or ``"sharpe"`` (the
            episode's modified Sharpe ratio, paid at its last step: a path-dependent reward
            that policy search optimises directly, Figure 4).
        noise: False switches both Brownian motions off (deterministic paths, for tests).
        device, seed: see ``BatchedTorchEnv``.
    """

    state_names = (
        "v", "log_price", "log_wealth", "vol_sum", "ref_log_wealth", "ref_reward", "level",
        "ref_level", "returns",
    )  # fmt: skip

    env_name = "portfolio"

    def __init__(
        self,
        batch_size: int = 1,
        mu: float = 1.03,
        v_hat: float = 0.3,
        kappa: float = 10.0,
        sigma_v: float = 5.0,
        dt: float = 1 / 252,
        window: float = 1 / 6,
        levels: int = 11,
        moves: tuple[int, ...] = (-1, 0, 1),
        initial_position: float = 1.0,
        initial_volatility: float | str = "stationary",
        returns_window: int = 0,
        reward: str = "log",
        noise: bool = True,
        vol_noise: str = "multiplicative",
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ):
        for name, value in (("v_hat", v_hat), ("kappa", kappa), ("dt", dt), ("window", window)):
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if sigma_v < 0:
            raise ValueError(f"sigma_v must be >= 0, got {sigma_v}")
        # physical ranges: a step of at least 1e-5 years (the stationary draw's one-year burn-in
        # is 1 / dt steps, the window window / dt); a volatility noise of at most 3 per step
        # (10x the paper's 0.31; far beyond it, e.g. sigma_v = 1e6, the volatility overflows)
        if dt < 1e-5 or window / dt > 1e5:
            raise ValueError(
                f"dt={dt} with window={window}: {1 / dt:.3g} burn-in and {window / dt:.3g} window "
                "steps; dt must be >= 1e-5 years and window / dt <= 1e5"
            )
        if sigma_v * math.sqrt(dt) > 3:
            raise ValueError(
                f"sigma_v={sigma_v} with dt={dt}: sigma_v sqrt(dt) = {sigma_v * math.sqrt(dt):.3g} "
                f"per step, at most 3 is supported; sigma_v must be <= {3 / math.sqrt(dt):.3g} "
                "at this dt"
            )
        if not abs(mu) * dt <= 1:  # (NaN too) a drift of at most e per step of the log-price
            raise ValueError(
                f"mu={mu} with dt={dt:.3g}: a drift of {abs(mu) * dt:.3g} per step in log-price, at "
                f"most 1 is supported; |mu| must be <= {1 / dt:.3g} at this dt"
            )
        if levels < 2 or not moves or 0 not in moves:
            raise ValueError("levels must be >= 2 and moves must include 0 (hold)")
        if not 0 <= initial_position <= 1:
            raise ValueError(f"initial_position must be in [0, 1], got {initial_position}")
        if initial_volatility != "stationary" and not (
            isinstance(initial_volatility, int | float)
            and not isinstance(initial_volatility, bool)
            and initial_volatility > 0
        ):
            raise ValueError(
                f"initial_volatility must be > 0 or 'stationary', got {initial_volatility}"
            )
        if vol_noise not in ("multiplicative", "sqrt"):
            raise ValueError(f"vol_noise must be 'multiplicative' or 'sqrt', got {vol_noise!r}")
        self.vol_noise = vol_noise
        if reward not in ("log", "sharpe"):
            raise ValueError(f"reward must be 'log' or 'sharpe', got {reward!r}")
        self.reward_kind = reward
        self.options = {
            "mu": mu, "v_hat": v_hat, "kappa": kappa, "sigma_v": sigma_v, "dt": dt,
            "window": window, "levels": levels, "moves": tuple(moves),
            "initial_position": initial_position, "initial_volatility": initial_volatility,
            "returns_window": returns_window, "reward": reward, "noise": noise,
            "vol_noise": vol_noise,
        }  # fmt: skip
        if not 0 <= returns_window <= 1000:  # (each one an observation dimension)
            raise ValueError(
                f"returns_window must be in [0, 1000] (the observation has 3 + returns_window "
                f"dimensions), got {returns_window}"
            )
        self.mu, self.v_hat, self.kappa, self.sigma_v = mu, v_hat, kappa, sigma_v
        self.dt, self.levels = dt, int(levels)
        self.moves = torch.tensor(moves, dtype=torch.long)
        self.initial_level = round(initial_position * (levels - 1))
        self.initial_volatility, self.returns_window, self.noise = (
            initial_volatility,
            int(returns_window),
            bool(noise),
        )
        super().__init__(batch_size, max(1, round(window / dt)), device, seed)
        self.moves = self.moves.to(self.device)
        zeros = torch.zeros(self.batch_size, dtype=torch.float64, device=self.device)
        self.v, self.log_price, self.log_wealth, self.vol_sum = (zeros.clone() for _ in range(4))
        self.ref_log_wealth, self.ref_reward = zeros.clone(), zeros.clone()
        self.level = torch.zeros(self.batch_size, dtype=torch.long, device=self.device)
        self.ref_level = self.level.clone()
        self.returns = torch.zeros(
            *self.batch_size, self.returns_window, dtype=torch.float64, device=self.device
        )

    def task(self) -> PortfolioTask:
        """The modified Sharpe ratio against buy-and-hold and the best fixed level."""
        return PortfolioTask(
            plot_dims=(1, 0), plot_names=("position A", "volatility v"), options=self.options
        )

    def _make_specs(self) -> None:
        bs = self.batch_size
        obs_dim = 3 + self.returns_window
        scalar = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=self.device)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, obs_dim), dtype=torch.float32, device=self.device),
            log_wealth=scalar,
            mean_volatility=scalar.clone(),
            reference_reward=scalar.clone(),
            shape=bs,
        )
        self.action_spec = Categorical(len(self.moves), shape=bs, device=self.device)

    # ------------------------------------------------------------- market
    def _normal(self) -> torch.Tensor:
        if not self.noise:
            return torch.zeros(self.batch_size, dtype=torch.float64, device=self.device)
        return torch.randn(
            self.batch_size, generator=self.rng, dtype=torch.float64, device=self.device
        )

    def _market_step(self, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of the scheme from volatility v [B]: (log(S'/S), v'), both [B]."""
        dt = self.dt
        log_return = (self.mu - v / 2) * dt + torch.sqrt(v * dt) * self._normal()
        # Lie splitting: the mean reversion solved exactly, then the multiplicative noise exactly.
        # Both keep v > 0, neither blows up for small v, and E[v] is propagated exactly.
        e = math.exp(-self.kappa * dt)
        mean = self.v_hat + (v - self.v_hat) * e
        if not self.noise:
            return log_return, mean
        if self.vol_noise == "multiplicative":
            w2 = torch.full_like(v, self.sigma_v**2 * dt)
        else:  # the CIR transition's exact conditional variance, matched by a log-normal
            s2 = self.sigma_v**2 * (v * e * (1 - e) / self.kappa
                                    + self.v_hat * (1 - e) ** 2 / (2 * self.kappa))  # fmt: skip
            w2 = torch.log1p(s2 / mean**2)
        return log_return, mean * torch.exp(w2.sqrt() * self._normal() - w2 / 2)

    def _init_state(self, mask: torch.Tensor) -> None:
        v0 = torch.full_like(
            self.v,
            self.v_hat
            if self.initial_volatility == "stationary"
            else float(self.initial_volatility),
        )
        if self.initial_volatility == "stationary":
            for _ in range(round(1.0 / self.dt)):  # one-year burn-in towards the stationary law
                v0 = self._market_step(v0)[1]
        zero = torch.zeros_like(self.v)
        self.v = torch.where(mask, v0, self.v)
        self.log_price = torch.where(mask, zero, self.log_price)
        self.log_wealth = torch.where(mask, zero, self.log_wealth)
        self.vol_sum = torch.where(mask, zero, self.vol_sum)
        self.level = torch.where(mask, self.initial_level, self.level)
        self.ref_level = torch.where(mask, self.initial_level, self.ref_level)
        self.ref_log_wealth = torch.where(mask, zero, self.ref_log_wealth)
        self.ref_reward = torch.where(mask, zero, self.ref_reward)
        self.returns = torch.where(mask.unsqueeze(-1), 0.0, self.returns)

    def _moved(self, level: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        move = self.moves[action.reshape(self.batch_size).long()]
        return (level + move).clamp(0, self.levels - 1)

    def _growth(self, level: torch.Tensor, log_return: torch.Tensor) -> torch.Tensor:
        """log(1 + A (S'/S - 1)) per path, A the fraction at ``level``."""
        return torch.log1p(level.to(torch.float64) / (self.levels - 1) * torch.expm1(log_return))

    def _transition(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # the reference investor: buy-and-hold traded like any rule under the agent's moves
        top = torch.full_like(self.ref_level, self.levels - 1)
        self.ref_level = self._moved(self.ref_level, move_towards(self.ref_level, top, self.moves))
        self.level = self._moved(self.level, action)
        self.vol_sum = self.vol_sum + torch.sqrt(self.v)
        log_return, self.v = self._market_step(self.v)
        self.log_price = self.log_price + log_return
        ref_growth = self._growth(self.ref_level, log_return)
        self.ref_log_wealth = self.ref_log_wealth + ref_growth
        log_growth = self._growth(self.level, log_return)
        self.log_wealth = self.log_wealth + log_growth
        if self.returns_window:
            scaled = (log_return / math.sqrt(self.dt)).unsqueeze(-1)
            self.returns = torch.cat([self.returns[:, 1:], scaled], dim=-1)
        end = self.steps + 1 >= self.max_steps
        if self.reward_kind == "log":
            self.ref_reward = ref_growth
            return log_growth, end
        mean_vol = self.vol_sum / (self.steps + 1)
        ref_sharpe = modified_sharpe(self.ref_log_wealth, mean_vol, self.v_hat)
        self.ref_reward = torch.where(end, ref_sharpe, 0.0)
        sharpe = modified_sharpe(self.log_wealth, mean_vol, self.v_hat)
        return torch.where(end, sharpe, 0.0), end

    def _observe(self) -> TensorDictBase:
        fraction = self.level.to(torch.float64) / (self.levels - 1)
        time_left = 1.0 - self.steps.to(torch.float64) / self.max_steps
        obs = torch.cat([torch.stack([self.v, fraction, time_left], -1), self.returns], -1)
        mean_vol = torch.where(
            self.steps > 0, self.vol_sum / self.steps.clamp_min(1), torch.sqrt(self.v)
        )
        return self._td(
            observation=obs.to(torch.float32),
            log_wealth=self.log_wealth.to(torch.float32).unsqueeze(-1),
            mean_volatility=mean_vol.to(torch.float32).unsqueeze(-1),
            reference_reward=self.ref_reward.to(torch.float32).unsqueeze(-1),
        )


#: a baseline rule: (volatility v [P], current level [P], number of levels L) -> target level [P]
Rule = Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]


def move_towards(level: torch.Tensor, target: torch.Tensor, moves: torch.Tensor) -> torch.Tensor:
    """The action [P] whose move (of the sorted ``moves``, which include 0) takes each level [P]
    nearest to its target level [P]: how a rule trades under the agent's moves."""
    wanted = (target - level).clamp(int(moves.min()), int(moves.max()))
    return (moves.unsqueeze(0) - wanted.unsqueeze(-1)).abs().argmin(-1)


def fixed_rule(fraction: float) -> Rule:
    """Hold ``fraction`` of wealth in the stock (buy-and-hold: 1.0)."""
    return lambda v, level, n: torch.full_like(level, round(fraction * (n - 1)))


def merton_rule(mu: float) -> Rule:
    """The log-utility (Merton) fraction mu / v capped at 1, on the nearest level."""
    return lambda v, level, n: torch.round((mu / v).clamp(0, 1) * (n - 1)).long()


@torch.no_grad()
def simulate_rule(
    rule: Rule, num_paths: int, seed: int, constrained: bool, **env_kwargs
) -> dict[str, torch.Tensor]:
    """Log wealth and modified Sharpe [P] of a rule on the env's paths for ``seed`` (the market
    does not depend on actions, so every rule, and a policy evaluated with the same seed, sees
    the same paths). ``constrained``: from the env's ``initial_position``, under the env's moves
    (one level per step towards the target by default), like the agent; otherwise the rule sets
    its level freely at every step, from its first step on."""
    if not constrained:
        levels = env_kwargs.get("levels", 11)
        env_kwargs = {**env_kwargs, "moves": tuple(range(-(levels - 1), levels))}
    env = PortfolioEnv(num_paths, seed=seed, **env_kwargs)
    td = env.reset()
    for _ in range(env.max_steps):
        action = move_towards(env.level, rule(env.v, env.level, env.levels), env.moves)
        td = env.step(td.set("action", action))["next"]
    lw = td["log_wealth"].squeeze(-1).double().cpu()
    vol = td["mean_volatility"].squeeze(-1).double().cpu()
    return {"log_wealth": lw, "sharpe": modified_sharpe(lw, vol, env.v_hat)}


@torch.no_grad()
def fixed_level_baselines(num_paths: int, seed: int, **env_kwargs) -> dict[str, torch.Tensor]:
    """Log wealth and modified Sharpe of every fixed investment level, on the same paths.

    Each level l is held for the whole window (at l from the start); the market paths
    do not depend on the actions, so every level sees the same ``num_paths`` paths for a seed.

    Returns:
        ``levels`` [L], ``log_wealth`` [L, num_paths], ``sharpe`` [L, num_paths],
        ``buy_and_hold`` (the level-1.0 row index), ``best_fixed`` (the level with the best mean
        modified Sharpe).
    """
    n = env_kwargs.get("levels", 11)
    levels = torch.arange(n, dtype=torch.float64) / (n - 1)
    runs = [
        simulate_rule(fixed_rule(float(x)), num_paths, seed, False, **env_kwargs) for x in levels
    ]
    sharpe = torch.stack([r["sharpe"] for r in runs])
    return {
        "levels": levels,
        "log_wealth": torch.stack([r["log_wealth"] for r in runs]),
        "sharpe": sharpe,
        "buy_and_hold": torch.tensor(n - 1),
        "best_fixed": sharpe.mean(1).argmax(),
    }


@torch.no_grad()
def baselines(num_paths: int, seed: int, **env_kwargs) -> dict[str, dict[str, torch.Tensor]]:
    """The reference strategies on the same paths: buy-and-hold, the best fixed level (by mean
    modified Sharpe) and the capped Merton rule min(mu / v_t, 1), each free (at its level from
    the start) and ``_constrained`` (from the agent's start, under the agent's moves). Each is
    ``{"log_wealth": [P], "sharpe": [P]}`` (the best fixed level also has ``level``)."""
    fixed = fixed_level_baselines(num_paths, seed, **env_kwargs)
    best = int(fixed["best_fixed"])
    level = float(fixed["levels"][best])
    mu = env_kwargs.get("mu", 1.03)
    out: dict[str, dict[str, torch.Tensor]] = {}
    for name, rule in (
        ("buy_and_hold", fixed_rule(1.0)), ("best_fixed", fixed_rule(level)),
        ("merton", merton_rule(mu)),
    ):  # fmt: skip
        out[name] = simulate_rule(rule, num_paths, seed, False, **env_kwargs)
        out[f"{name}_constrained"] = simulate_rule(rule, num_paths, seed, True, **env_kwargs)
    for key in ("best_fixed", "best_fixed_constrained"):
        out[key]["level"] = torch.tensor(level)
    return out


def paired(x: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
    """Mean of x - y over paired samples [P] with a 95% normal interval."""
    d = (x - y).double()
    mean = float(d.mean())
    half = 1.96 * float(d.std()) / len(d) ** 0.5 if len(d) > 1 else float("nan")
    return {"mean": mean, "ci_low": mean - half, "ci_high": mean + half}


class PortfolioTask(Task):
    """Modified Sharpe and log wealth of the policy and of the reference strategies on the same
    paths (``baselines``, simulated once per (paths, seed) and cached), and the policy's paired
    gain over each: per path, policy minus baseline, with a 95% interval over the paths."""

    def __init__(self, options: dict, **kwargs):
        super().__init__(**kwargs)
        self.options = options
        self._baselines: dict[tuple[int, int], dict] = {}

    def metrics(self, rollout, mask, seed):
        n = mask.shape[0]
        last = mask.sum(1) - 1
        rows = torch.arange(n, device=mask.device)
        lw = rollout["next", "log_wealth"].reshape(mask.shape)[rows, last].double().cpu()
        vol = rollout["next", "mean_volatility"].reshape(mask.shape)[rows, last].double().cpu()
        sharpe = modified_sharpe(lw, vol, self.options["v_hat"])
        if (n, seed) not in self._baselines:
            self._baselines[(n, seed)] = baselines(n, seed, **self.options)
        out = {
            "sharpe": float(sharpe.mean()),
            "sharpe_se": float(sharpe.std() / n**0.5),
            "log_wealth": float(lw.mean()),
            "best_fixed_level": float(self._baselines[(n, seed)]["best_fixed"]["level"]),
        }
        for name, base in self._baselines[(n, seed)].items():
            out[f"{name}_sharpe"] = float(base["sharpe"].mean())
            out[f"{name}_log_wealth"] = float(base["log_wealth"].mean())
            for what, mine in (("sharpe", sharpe), ("log_wealth", lw)):
                for stat, value in paired(mine, base[what]).items():
                    out[f"paired/{name}/{what}_gain/{stat}"] = value
        return out

    def summary(self, metrics: dict) -> dict:
        names = [k.removesuffix("_log_wealth") for k in metrics if k.endswith("_log_wealth")]
        paired_out: dict = {}
        for key, value in metrics.items():
            if key.startswith("paired/"):
                _, name, gain, stat = key.split("/")
                paired_out.setdefault(name, {}).setdefault(gain, {})[stat] = value
        return {
            "sharpe": metrics["sharpe"],
            "log_wealth": metrics["log_wealth"],
            "baselines": {
                name: {
                    "sharpe": metrics[f"{name}_sharpe"],
                    "log_wealth": metrics[f"{name}_log_wealth"],
                }
                for name in names
            },
            "paired": paired_out,
        }
