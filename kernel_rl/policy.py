"""Stochastic policies whose logits (or Gaussian means) are functions in an RKHS (paper §2).

``KernelPolicy`` is a ``TensorDictModule``: observation -> normalised point y -> f(y) (+ an optional
parametric part, §5) -> distribution parameters. ``make_kernel_actor`` wraps it in a torchrl
``ProbabilisticActor`` for an action space:

- ``sigmoid`` (two actions, the paper's policy): one function f, logits (0, f(y)), so that
  mu(u=1 | y) = sigmoid(f(y)) = 1 / (1 + e^{-f(y)}). The paper writes mu(u=1 | y) = 1/(1 + e^{f(y)})
  (eq. 1): the sign of f is flipped here, so its eq. 1 reads
  d log mu(u_t | y_t) / d f = sign(u_t) (1 - mu(u_t | y_t)) k(y_t, .) with u in {-1, +1};
- ``softmax`` (n actions): one function per action, mu(u | y) = exp f_u(y) / sum_a exp f_a(y);
- ``gaussian`` (Box actions): the mean in the RKHS and a learned log-std, squashed into the
  action bounds by a tanh (torchrl's ``TanhNormal``). The log-std is state-independent, or
  (``state_log_std``) a second RKHS output per action dimension: f has 2A outputs, the means
  first, and log sigma(y) = b + s tanh(g(y) / s) about the learned b within ``LOG_STD_SPAN``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass
from typing import Any, Literal, cast

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Bounded, Categorical, OneHot, TensorSpec
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, OneHotCategorical, ProbabilisticActor, TanhNormal

from kernel_rl.gradient import record
from kernel_rl.rkhs.function import Backend, RKHSFunction
from kernel_rl.rkhs.kernels import Kernel

__all__ = [
    "ActionSpace",
    "check_fits",
    "ObservationNormalizer",
    "KernelPolicy",
    "make_kernel_actor",
    "parametric_mlp",
    "policy_of",
    "predict",
    "resolve_head",
]

Head = Literal["sigmoid", "softmax", "gaussian"]

#: a state-dependent log-std moves at most this far (in nats) from its learned offset b
LOG_STD_SPAN = 2.0


@dataclass(frozen=True)
class ActionSpace:
    """What a policy needs to know of an action spec, in plain (serialisable) values.

    Attributes:
        encoding: ``"one_hot"`` or ``"categorical"`` (discrete, ``n`` actions) or ``"box"``.
        n: number of discrete actions, or the action dimension for a box.
        low, high: the box's bounds (one value per dimension), None for discrete actions.
    """

    encoding: Literal["one_hot", "categorical", "box"]
    n: int
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None

    def __post_init__(self):
        if self.encoding not in ("one_hot", "categorical", "box"):
            raise ValueError(f"encoding must be one_hot, categorical or box, got {self.encoding!r}")
        if self.n < 1 or (self.encoding != "box" and self.n < 2):
            raise ValueError(f"n must be >= 2 for discrete actions, >= 1 for a box; got {self.n}")
        if self.encoding == "box":
            if self.low is None or self.high is None:
                raise ValueError("a box action space needs low and high")
            if len(self.low) != self.n or len(self.high) != self.n:
                raise ValueError("low and high must have one value per action dimension")
            if not all(lo < hi for lo, hi in zip(self.low, self.high, strict=True)):
                raise ValueError("every low must be < high")

    @classmethod
    def from_spec(cls, spec: TensorSpec) -> ActionSpace:
        """Read a torchrl action spec (``OneHot``, ``Categorical`` or ``Bounded``)."""
        if isinstance(spec, OneHot):
            return cls("one_hot", int(spec.space.n))
        if isinstance(spec, Categorical):
            return cls("categorical", int(spec.space.n))
        if isinstance(spec, Bounded) and spec.dtype.is_floating_point:
            low = spec.space.low.reshape(-1, spec.shape[-1])[0]
            high = spec.space.high.reshape(-1, spec.shape[-1])[0]
            return cls("box", int(spec.shape[-1]), tuple(low.tolist()), tuple(high.tolist()))
        raise TypeError(
            f"unsupported action spec {type(spec).__name__}: use OneHot, Categorical or Bounded"
        )

    @property
    def discrete(self) -> bool:
        return self.encoding != "box"


class OneHotCategoricalArgmax(OneHotCategorical):
    """torchrl's ``OneHotCategorical`` whose mode is the one-hot of the first argmax.

    torchrl marks every tied maximum (``probs == max``), which is not a valid one-hot action: an
    empty kernel policy ties all actions.
    """

    @property
    def mode(self) -> Tensor:
        return nn.functional.one_hot(self.logits.argmax(-1), self.logits.shape[-1]).to(torch.long)

    @property
    def deterministic_sample(self) -> Tensor:
        return self.mode


class ObservationNormalizer(nn.Module):
    """A fixed affine map z = (y - loc) / scale, applied before the kernel.

    ``from_bounds`` maps a box [low, high] onto [-1, 1]^d; unbounded dimensions are left as they
    are, or (``fit_unbounded=True``) are set once from data by ``fit_``: the mean maps to 0 and
    ``DATA_SPREAD`` standard deviations to +-1, so that lengthscales are in units of the visited
    spread there too. ``bounded`` [d] marks the dimensions with a declared box (``outside``
    tests against it); ``to_fit`` [d] the dimensions ``fit_`` has yet to set (its statistics are
    buffers: saved with the policy, used by ``predict``).
    """

    #: standard deviations of the fitted data that map to +-1
    DATA_SPREAD = 2.0

    loc: Tensor
    scale: Tensor
    bounded: Tensor
    to_fit: Tensor

    def __init__(
        self,
        loc: Tensor,
        scale: Tensor,
        bounded: Tensor | None = None,
        to_fit: Tensor | None = None,
    ):
        super().__init__()
        loc, scale = torch.as_tensor(loc).flatten(), torch.as_tensor(scale).flatten()
        if loc.shape != scale.shape:
            raise ValueError(f"loc {tuple(loc.shape)} and scale {tuple(scale.shape)} differ")
        if not (torch.isfinite(loc).all() and torch.isfinite(scale).all()) or (scale <= 0).any():
            raise ValueError("normaliser scale must be finite and > 0, loc finite")
        self.register_buffer("loc", loc.to(torch.get_default_dtype()))
        self.register_buffer("scale", scale.to(torch.get_default_dtype()))
        mask = torch.zeros(loc.shape, dtype=torch.bool) if bounded is None else bounded.bool()
        self.register_buffer("bounded", mask.flatten().to(loc.device))
        fit = torch.zeros(loc.shape, dtype=torch.bool) if to_fit is None else to_fit.bool()
        self.register_buffer("to_fit", fit.flatten().to(loc.device))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # a normaliser saved before ``bounded`` / ``to_fit`` existed (its loc without them): no
        # declared box, nothing left to fit. A partial load (e.g. only the kernels' buffers)
        # leaves them as they are.
        if prefix + "loc" in state_dict:
            state_dict.setdefault(prefix + "bounded", torch.zeros_like(self.bounded))
            state_dict.setdefault(prefix + "to_fit", torch.zeros_like(self.to_fit))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @torch.no_grad()
    def fit_(self, y: Tensor) -> bool:
        """Set the dimensions still ``to_fit`` from observations y [N, d] (their mean to 0,
        ``DATA_SPREAD`` standard deviations to +-1; a constant dimension keeps scale 1), once:
        later calls do nothing. Returns whether anything was set."""
        if not bool(self.to_fit.any()):
            return False
        y = y.reshape(-1, self.loc.numel()).to(self.loc.dtype)
        if y.shape[0] < 2 or not bool(y.isfinite().all()):
            raise ValueError(
                f"fitting the normaliser needs >= 2 finite observations, got {y.shape[0]}"
            )
        std = y.std(0) * self.DATA_SPREAD
        scale = torch.where(std > 1e-12, std, torch.ones_like(std))
        self.loc.copy_(torch.where(self.to_fit, y.mean(0), self.loc))
        self.scale.copy_(torch.where(self.to_fit, scale, self.scale))
        self.to_fit.zero_()
        return True

    def outside(self, y: Tensor, tol: float = 1e-6) -> Tensor:
        """[...] whether y [..., d] lies outside the declared box in some dimension."""
        z = self(y)
        return (self.bounded & (z.abs() > 1 + tol)).any(-1)

    @classmethod
    def from_bounds(
        cls, low: Tensor, high: Tensor, fit_unbounded: bool = False
    ) -> ObservationNormalizer:
        """The box [low, high] onto [-1, 1]^d; unbounded dimensions left as they are, or to be
        set from data (``fit_``) with ``fit_unbounded``."""
        low = torch.as_tensor(low, dtype=torch.float64).flatten()
        high = torch.as_tensor(high, dtype=torch.float64).flatten()
        loc, scale = (high + low) / 2, (high - low) / 2
        # unbounded dimensions (infinite or float-max bounds) are left as they are
        bounded = torch.isfinite(loc) & torch.isfinite(scale) & (scale > 0) & (scale < 1e30)
        loc = torch.where(bounded, loc, torch.zeros_like(loc))
        scale = torch.where(bounded, scale, torch.ones_like(scale))
        return cls(loc, scale, bounded, ~bounded if fit_unbounded else None)

    @classmethod
    def identity(cls, dim: int) -> ObservationNormalizer:
        return cls(torch.zeros(dim), torch.ones(dim))

    def forward(self, y: Tensor) -> Tensor:
        return (y - self.loc.to(y.dtype)) / self.scale.to(y.dtype)


def parametric_mlp(d: int, output_dim: int, hidden: list[int]) -> MLP:
    """The semi-parametric part ``python train.py`` builds (``policy.parametric_hidden``): an MLP
    [..., d] -> [..., output_dim] with tanh activations and ``hidden`` widths (``[]``: a linear
    map), its last layer zero so that the policy starts as f alone. A policy file that records
    ``hidden`` rebuilds it (``load_policy`` needs no module then)."""
    mlp = MLP(in_features=d, out_features=output_dim, num_cells=list(hidden),
              activation_class=nn.Tanh)  # fmt: skip
    nn.init.zeros_(mlp[-1].weight)
    nn.init.zeros_(mlp[-1].bias)
    return mlp


def _check_parametric(module: nn.Module, d: int, output_dim: int) -> None:
    """ValueError unless ``module`` maps a [1, d] input to [1, output_dim] (f's outputs)."""
    weight = next(module.parameters(), None)
    z = torch.zeros(1, d) if weight is None else weight.new_zeros(1, d)
    try:
        with torch.no_grad():
            shape = tuple(module(z).shape)
    except Exception as err:
        raise ValueError(f"parametric cannot map a [1, {d}] observation: {err}") from err
    if shape != (1, output_dim):
        raise ValueError(
            f"parametric maps a [1, {d}] observation to {list(shape)}, the head needs "
            f"[1, {output_dim}] (f's outputs)"
        )


class _KernelHead(nn.Module):
    """observation -> distribution parameters, through z = normalise(y) and f(z) (+ parametric(z))."""

    def __init__(
        self,
        function: RKHSFunction,
        normalizer: ObservationNormalizer,
        head: Head,
        parametric: nn.Module | None,
        init_log_std: float,
        mean_bound: float | None = None,
        state_log_std: bool = False,
    ):
        super().__init__()
        self.mean_bound, self.state_log_std = mean_bound, state_log_std
        self.function, self.normalizer, self.head, self.parametric = (
            function,
            normalizer,
            head,
            parametric,
        )
        if head == "gaussian":
            actions = function.output_dim // (2 if state_log_std else 1)
            self.log_std = nn.Parameter(torch.full((actions,), float(init_log_std)))

    def features(self, observation: Tensor) -> Tensor:
        return self.normalizer(observation)

    def values(self, z: Tensor) -> tuple[Tensor, Tensor | None]:
        """(f(z), parametric(z) or None): the RKHS part evaluated without a graph (inside an open
        ``FunctionCapture``, with grad enabled, a recorded leaf: ``kernel_rl.gradient``), the
        parametric part with one."""
        with torch.no_grad():
            fz = self.function(z)
        p = None if self.parametric is None else self.parametric(z)
        return record(self.function, z, fz, p), p

    def link(self, f: Tensor) -> tuple[Tensor, ...]:
        """Distribution parameters from the function values f [..., A_f]."""
        if self.head == "sigmoid":
            return (torch.cat([torch.zeros_like(f), f], dim=-1),)
        if self.head == "softmax":
            return (f,)
        log_std = self.log_std.to(f.dtype)
        if self.state_log_std:
            f, g = f.chunk(2, dim=-1)
            log_std = log_std + LOG_STD_SPAN * torch.tanh(g / LOG_STD_SPAN)
        c = self.mean_bound
        loc = f if c is None else c * torch.tanh(f / c)
        return loc, log_std.exp().expand_as(f)

    def forward(self, observation: Tensor) -> tuple[Tensor, ...]:
        fz, p = self.values(self.features(observation))
        fz = fz.to(observation.dtype)
        return self.link(fz if p is None else fz + p)


class KernelPolicy(TensorDictModule):
    """A TensorDictModule from observations to the parameters of mu_f(u | y).

    Reads ``in_keys`` (default ``["observation"]``), writes ``["logits"]`` for discrete heads and
    ``["loc", "scale"]`` for the Gaussian head.

    Args:
        function: the RKHS function f on normalised observations (output_dim 1 for ``sigmoid``,
            n for ``softmax``, the action dimension A for ``gaussian``, 2A with
            ``state_log_std``).
        head: ``"sigmoid"``, ``"softmax"`` or ``"gaussian"``.
        normalizer: the fixed observation map (identity if None).
        parametric: optional ``nn.Module`` from the normalised observation [..., d] to
            [..., output_dim], added to f (the semi-parametric policy of §5).
        init_log_std: initial log standard deviation of the Gaussian head.
        in_keys: the observation key(s) (one key).
        mean_bound: the Gaussian head's pre-tanh mean is c tanh(f / c) for this c > 0, so that f
            cannot push the mean deep into the squashing tanh's flat tails (where every sample
            lands on an action bound and the score vanishes); None: the mean is f.
        state_log_std: (Gaussian head) f's last A outputs g move the log-std:
            log sigma(y) = b + s tanh(g(y) / s), b the learned offset, s = ``LOG_STD_SPAN``.
    """

    def __init__(
        self,
        function: RKHSFunction,
        head: Head,
        normalizer: ObservationNormalizer | None = None,
        parametric: nn.Module | None = None,
        init_log_std: float = 0.0,
        in_keys: list | None = None,
        mean_bound: float | None = None,
        state_log_std: bool = False,
    ):
        if mean_bound is not None and not (math.isfinite(mean_bound) and mean_bound > 0):
            raise ValueError(f"mean_bound must be finite and > 0 (or None), got {mean_bound}")
        if head not in ("sigmoid", "softmax", "gaussian"):
            raise ValueError(f"head must be sigmoid, softmax or gaussian, got {head!r}")
        if head == "sigmoid" and function.output_dim != 1:
            raise ValueError(f"the sigmoid head needs output_dim=1, got {function.output_dim}")
        if state_log_std and (head != "gaussian" or function.output_dim % 2):
            raise ValueError(
                "state_log_std needs the Gaussian head and f with 2A outputs (means, then "
                f"log-std terms), got head={head!r}, output_dim={function.output_dim}"
            )
        if not math.isfinite(init_log_std):
            raise ValueError(f"init_log_std must be finite, got {init_log_std}")
        if parametric is not None:
            _check_parametric(parametric, function.input_dim, function.output_dim)
        normalizer = normalizer or ObservationNormalizer.identity(function.input_dim)
        if normalizer.loc.numel() != function.input_dim:
            raise ValueError(
                f"normaliser has d={normalizer.loc.numel()}, function has d={function.input_dim}"
            )
        in_keys = list(in_keys or ["observation"])
        if len(in_keys) != 1:
            raise ValueError(f"KernelPolicy reads one observation key, got in_keys={in_keys}")
        out_keys: list[NestedKey] = ["loc", "scale"] if head == "gaussian" else ["logits"]
        module = _KernelHead(
            function, normalizer, head, parametric, init_log_std, mean_bound, state_log_std
        )
        super().__init__(module, in_keys=in_keys, out_keys=out_keys)
        #: set by ``make_kernel_actor``: the action space, and what ``load_policy`` rebuilds from
        self.action_space: ActionSpace | None = None
        self.build_config: dict | None = None
        self.warned_outside = False  # predict's once-per-policy warning

    #: read-only views of the head's parts: nn.Module would register an assigned module as a
    #: new child that the property shadows and the forward never reads (a silent no-op)
    _VIEWS = frozenset({"function", "normalizer", "parametric", "head", "log_std", "state_log_std"})

    def __setattr__(self, name: str, value: Any) -> None:
        if name in self._VIEWS:
            raise AttributeError(
                f"KernelPolicy.{name} is read-only; change f in place "
                "(policy.function.assign_(centres, coefficients) or .copy_(other)) "
                "or build another policy"
            )
        super().__setattr__(name, value)

    @property
    def _head(self) -> _KernelHead:
        return cast(_KernelHead, self.module)

    @property
    def function(self) -> RKHSFunction:
        return self._head.function

    @property
    def head(self) -> Head:
        return self._head.head

    @property
    def normalizer(self) -> ObservationNormalizer:
        return self._head.normalizer

    @property
    def parametric(self) -> nn.Module | None:
        return self._head.parametric

    @property
    def log_std(self) -> nn.Parameter | None:
        """The Gaussian head's log standard deviation [A] (None otherwise): with
        ``state_log_std``, the offset b that f's log-std outputs move."""
        return getattr(self._head, "log_std", None)

    @property
    def state_log_std(self) -> bool:
        """Whether f's last half sets the Gaussian log-std per state."""
        return self._head.state_log_std

    def features(self, observation: Tensor) -> Tensor:
        """The normalised points y where kernels are centred, [..., d]."""
        return self._head.features(observation)

    def values(self, z: Tensor) -> tuple[Tensor, Tensor | None]:
        """(f(z) without a graph, or a recorded leaf inside a ``FunctionCapture``; parametric(z)
        with grad or None), each [..., output_dim]."""
        return self._head.values(z)

    def link(self, f: Tensor) -> tuple[Tensor, ...]:
        """Distribution parameters from f [..., output_dim], in ``out_keys`` order."""
        return self._head.link(f)


def policy_of(actor: ProbabilisticActor) -> KernelPolicy:
    """The KernelPolicy inside an actor built by ``make_kernel_actor``."""
    for m in actor.modules():
        if isinstance(m, KernelPolicy):
            return m
    raise TypeError("this actor holds no KernelPolicy")


def resolve_head(
    space: ActionSpace, head: Head | Literal["auto"] = "auto", state_log_std: bool = False
) -> tuple[Head, int]:
    """The head for an action space (``auto``: sigmoid for 2 actions, softmax for more, gaussian
    for a box) and the output dimension of f it needs (2A for a Gaussian ``state_log_std``)."""
    if head == "auto":
        head = "gaussian" if not space.discrete else ("sigmoid" if space.n == 2 else "softmax")
    if space.discrete == (head == "gaussian") or (head == "sigmoid" and space.n != 2):
        raise ValueError(f"head={head!r} does not fit the action space {space}")
    if state_log_std and head != "gaussian":
        raise ValueError(f"state_log_std needs the Gaussian head (Box actions), got {head!r}")
    return head, 1 if head == "sigmoid" else space.n * (2 if state_log_std else 1)


def make_kernel_actor(
    action_space: ActionSpace | TensorSpec,
    observation_dim: int,
    kernel: Kernel,
    *,
    capacity: int = 10_000,
    head: Head | Literal["auto"] = "auto",
    normalizer: ObservationNormalizer | None = None,
    parametric: nn.Module | list[int] | None = None,
    init_log_std: float = 0.0,
    mean_bound: float | None = 3.0,
    state_log_std: bool = False,
    observation_key: str = "observation",
    backend: Backend = "dense",
    atol: float = 0.0,
    tol: float = 0.0,
    rtol: float = 0.0,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> ProbabilisticActor:
    """A torchrl ``ProbabilisticActor`` over an empty kernel policy (f = 0: uniform / centred).

    Args:
        action_space: an ``ActionSpace`` or a torchrl action spec.
        observation_dim: d.
        kernel: the kernel on normalised observations.
        capacity: the kernel budget of f.
        head: ``"auto"`` picks sigmoid for 2 actions, softmax for more, gaussian for a box.
        normalizer, parametric, init_log_std, mean_bound, state_log_std, observation_key: see
            ``KernelPolicy`` (``mean_bound`` and ``state_log_std``: the Gaussian head only);
            ``parametric`` may also be a list of hidden widths: ``parametric_mlp``'s, which the
            policy's file records (``load_policy`` rebuilds it).
        backend, atol, tol, rtol: how f is evaluated (see ``RKHSFunction``).

    Returns:
        An actor writing ``"action"`` (in the spec's encoding) and ``"action_log_prob"``.
    """
    if not (isinstance(observation_key, str) and observation_key):
        raise ValueError(f"observation_key must be a non-empty str, got {observation_key!r}")
    if isinstance(action_space, ActionSpace):
        space = action_space
    elif isinstance(action_space, TensorSpec):
        space = ActionSpace.from_spec(action_space)
    else:
        raise TypeError(
            f"action_space must be an ActionSpace or a torchrl TensorSpec, got {action_space!r}"
        )
    head, output_dim = resolve_head(space, head, state_log_std)
    hidden: list[int] | None = None
    if isinstance(parametric, list):  # train.py's MLP, its widths recorded for load_policy
        hidden = [int(w) for w in parametric]
        part = parametric_mlp(observation_dim, output_dim, hidden)
    else:
        part = parametric
    function = RKHSFunction(
        kernel,
        observation_dim,
        output_dim,
        capacity,
        dtype=dtype,
        device=device,
        backend=backend,
        atol=atol,
        tol=tol,
        rtol=rtol,
    )
    policy = KernelPolicy(
        function,
        head,
        normalizer,
        part,
        init_log_std,
        [observation_key],
        mean_bound,
        state_log_std,
    )
    policy.action_space = space
    #: what ``load_policy`` needs to rebuild this actor, in plain values.
    policy.build_config = {
        "action_space": asdict(space),
        "observation_dim": int(observation_dim),
        "kernel": kernel.config(),
        "capacity": int(capacity),
        "head": head,
        "init_log_std": float(init_log_std),
        "mean_bound": None if mean_bound is None else float(mean_bound),
        "state_log_std": bool(state_log_std),
        "observation_key": observation_key,
        "backend": backend,
        "atol": float(atol),
        "tol": float(tol),
        "rtol": float(rtol),
        "dtype": str(function.centres.dtype).removeprefix("torch."),
        "parametric": part is not None,
        "parametric_hidden": hidden,
    }
    if space.encoding == "box":
        dist_class = TanhNormal
        dist_kwargs = {
            "low": torch.tensor(space.low, device=device),
            "high": torch.tensor(space.high, device=device),
            "tanh_loc": False,
        }
    else:
        dist_class = (
            OneHotCategoricalArgmax
            if space.encoding == "one_hot"
            else torch.distributions.Categorical
        )
        dist_kwargs = {}
    actor = ProbabilisticActor(
        policy,
        in_keys=policy.out_keys,
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )
    return actor.to(device) if device is not None else actor


def check_fits(actor: ProbabilisticActor, env: EnvBase) -> None:
    """ValueError unless the actor (built by ``make_kernel_actor``) reads the env's observation
    size and acts in its action space: a policy evaluated on another env is refused. An actor
    holding no ``KernelPolicy`` (any other torchrl actor) is not checked."""
    policy = next((m for m in actor.modules() if isinstance(m, KernelPolicy)), None)
    if policy is None:
        return
    key = policy.in_keys[0]
    if key not in env.observation_spec.keys(True):
        raise ValueError(f"the env has no {key!r} observation for the policy to read")
    d = int(env.observation_spec[key].shape[-1])
    single = env.action_spec[(0,) * env.batch_dims] if env.batch_dims else env.action_spec
    space = ActionSpace.from_spec(single)
    mine = policy.action_space
    if d != policy.function.input_dim or (mine is not None and mine != space):
        raise ValueError(
            f"the policy (observation size {policy.function.input_dim}, action space {mine}) "
            f"does not fit the env (observation size {d}, action space {space})"
        )


@torch.no_grad()
def predict(
    actor: ProbabilisticActor, observation: np.ndarray | Tensor, deterministic: bool = True
) -> int | np.ndarray:
    """Actions for a numpy observation [d] or batch [B, d], in gymnasium's encoding.

    Returns an ``int`` for one observation and a discrete space, an int64 array [B] for a batch;
    a float array [n] (or [B, n]) for a box; an empty batch [0, d] gives [0] or [0, n]. ``deterministic`` takes the mode (greedy) action.
    Raises ``ValueError`` on NaN or inf, or input that is not numbers of shape [d] / [B, d];
    ``FloatingPointError`` on an observation so far out that f's kernel arithmetic overflows;
    warns once per policy on observations outside the env's declared bounds.
    """
    policy = policy_of(actor)
    d = policy.function.input_dim
    if isinstance(observation, Tensor) and observation.is_meta:
        raise ValueError("observation is a meta tensor (a shape without values): pass real data")
    array = (
        observation.cpu().numpy() if isinstance(observation, Tensor) else np.asarray(observation)
    )
    if array.dtype.kind not in "iuf":
        raise ValueError(f"observation must be real numbers, got {array.dtype} ({array!r:.60})")
    if not np.isfinite(array).all():
        raise ValueError("observation contains NaN or inf")
    dtype = policy.function.centres.dtype
    obs = torch.as_tensor(array, dtype=dtype)
    if obs.shape[-1:] != (d,) or obs.ndim > 2:
        raise ValueError(f"observation must have shape [{d}] or [B, {d}], got {tuple(obs.shape)}")
    if not torch.isfinite(obs).all():  # finite numbers beyond the policy's dtype
        raise ValueError(
            f"observation holds values beyond the range of the policy's {dtype} "
            f"(|x| up to {float(np.abs(array).max()):.3g}, at most {torch.finfo(dtype).max:.3g})"
        )
    single = obs.ndim == 1
    obs = obs.reshape(-1, d).to(policy.function.centres.device)
    if not policy.warned_outside and policy.normalizer.outside(obs).any():
        policy.warned_outside = True
        warnings.warn(
            "observation outside the env's declared bounds: the policy extrapolates there",
            stacklevel=2,
        )
    empty = obs.shape[0] == 0  # one row acted on for the actions' dtype and shape, none returned
    if empty:
        obs = torch.zeros(1, d, dtype=obs.dtype, device=obs.device)
    td = TensorDict({policy.in_keys[0]: obs}, batch_size=[obs.shape[0]])
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with set_exploration_type(mode):
        action = actor(td)["action"]
    space = policy.action_space
    if space is None:
        raise TypeError(
            "predict needs an actor built by make_kernel_actor (it knows the action space)"
        )
    if space.encoding == "one_hot":
        action = action.argmax(-1)
    action = action.cpu().numpy()[: 0 if empty else None]
    if space.discrete:
        action = action.astype(np.int64)
        return int(action[0]) if single else action
    return action[0] if single else action
