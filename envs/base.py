"""A batched, stateful torch environment base: one tensor of state per batch element.

Subclasses hold their state in tensors of shape ``batch_size`` and implement:

- ``_make_specs()``: set ``observation_spec`` and ``action_spec`` (``reward_spec`` and the done
  specs are set here);
- ``_init_state(mask)``: draw the initial state of the elements where ``mask`` is True;
- ``_transition(action) -> (reward, terminated)``: advance every element by one step;
- ``_observe() -> TensorDict``: the observation entries of the current state.

The base class handles seeding (one ``torch.Generator`` per env), partial resets through the
``"_reset"`` mask that torchrl collectors send, the step counter and truncation at ``max_steps``.
A subclass that names its state tensors (``state_names``) can save its episodes in progress and
continue them (``episode_state`` / ``load_episode_state``: a checkpoint of a learner whose
episodes run across batches).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from kernel_rl.registry import Registry

#: the project's envs (and any other ``BatchedTorchEnv`` that sets ``env_name``), by that name
ENVS: Registry[BatchedTorchEnv] = Registry("env", attribute="env_name", package=__package__)


class BatchedTorchEnv(EnvBase):
    """Base of the project's batched torch environments.

    Args:
        batch_size: number of independent copies (an int).
        max_steps: truncation horizon (episodes end with ``truncated=True`` after it).
        device: torch device of the state and of every output.
        seed: seed of the env's generator (None: drawn from torch's global generator).
    """

    batch_locked = True
    #: options that shape training only (e.g. a reward-shaping term): the evaluation env of a run
    #: is built without them (``envs.evaluation_options``), so it is judged on the task's reward
    training_only: tuple[str, ...] = ()
    #: the name ``env.name`` picks the env by (a class that sets one registers itself in
    #: ``ENVS``; outside this package, prefixed by its module: ``mypackage.envs.my_env``)
    env_name: str | None = None
    #: the attributes holding the copies' state (tensors of leading shape ``batch_size``) besides
    #: the step counter; None: not declared, so the episodes in progress cannot be saved
    state_names: tuple[str, ...] | None = None

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "env_name" in cls.__dict__:
            ENVS.add(cls)

    def __init__(
        self,
        batch_size: int = 1,
        max_steps: int = 200,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ):
        if int(batch_size) != batch_size or batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size}")
        if int(max_steps) != max_steps or max_steps < 1:
            raise ValueError(f"max_steps must be a positive integer, got {max_steps}")
        super().__init__(device=device, batch_size=torch.Size([int(batch_size)]))
        self.max_steps = int(max_steps)
        self.steps = torch.zeros(self.batch_size, dtype=torch.long, device=self.device)
        self._make_specs()
        shape = (*self.batch_size, 1)
        self.reward_spec = Unbounded(shape=shape, dtype=torch.float32, device=self.device)
        flag = Categorical(2, shape=shape, dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=self.batch_size
        )
        self.rng = torch.Generator(device=self.device)
        self.set_seed(seed if seed is not None else int(torch.randint(2**31, ()).item()))

    # -------------------------------------------------------- to implement
    def _make_specs(self) -> None:
        raise NotImplementedError

    def _init_state(self, mask: torch.Tensor) -> None:
        raise NotImplementedError

    def _transition(self, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def _observe(self) -> TensorDictBase:
        raise NotImplementedError

    # ------------------------------------------------------------ episodes
    def episode_state(self) -> dict[str, torch.Tensor]:
        """The copies' mid-episode state: the step counters, every ``state_names`` tensor and
        the generator's state (copies: the env steps on unchanged)."""
        if self.state_names is None:
            raise TypeError(f"{type(self).__name__} does not declare its state_names")
        names = ("steps", *self.state_names)
        return {"rng": self.rng.get_state(), **{n: getattr(self, n).clone() for n in names}}

    def load_episode_state(self, state: Mapping[str, torch.Tensor]) -> None:
        """Continue the episodes ``episode_state`` saved (of an env of the same batch size);
        ValueError naming a missing or misshapen entry."""
        names = ("steps", *(self.state_names or ()))
        for name in names:
            saved, own = state.get(name), getattr(self, name)
            if not isinstance(saved, torch.Tensor) or saved.shape != own.shape:
                got = tuple(saved.shape) if isinstance(saved, torch.Tensor) else saved
                raise ValueError(
                    f"the saved episode state's {name} is {got}, not {tuple(own.shape)}"
                )
        for name in names:
            setattr(self, name, state[name].to(getattr(self, name)))
        self.rng.set_state(state["rng"].cpu())

    # -------------------------------------------------------------- EnvBase
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            self.rng.seed()  # a fresh random seed
        else:
            self.rng.manual_seed(int(seed))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = (
            torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
            if mask is None
            else mask.reshape(self.batch_size).to(self.device)
        )
        self._init_state(mask)
        self.steps = torch.where(mask, 0, self.steps)
        out = self._observe()
        false = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        reward, terminated = self._transition(tensordict["action"])
        self.steps = self.steps + 1
        truncated = (self.steps >= self.max_steps) & ~terminated
        out = self._observe()
        out.update(
            {
                "reward": reward.to(torch.float32).unsqueeze(-1),
                "terminated": terminated.unsqueeze(-1),
                "truncated": truncated.unsqueeze(-1),
                "done": (terminated | truncated).unsqueeze(-1),
            }
        )
        return out

    def _td(self, **entries: torch.Tensor) -> TensorDict:
        return TensorDict(entries, batch_size=self.batch_size, device=self.device)
