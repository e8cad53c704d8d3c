"""Step features ψ_t = ψ(s_t, a_t, s_{t+1}): what a :class:`~arl_wrappers.StepRewardModel` sees.

A step-feature function maps one transition to a vector of p numbers::

    features(obs, action, next_obs) -> np.ndarray, shape (p,)

Any callable with that signature works (wrap it in :class:`StepFunction` to state p).
:class:`FlatStepFeatures`, the default, concatenates the flattened observation s_t
and action a_t (Box flattened, Discrete one-hot, Dict/Tuple flattened in order); the
reward model standardises them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from arl_wrappers._validation import check_flag, check_int
from arl_wrappers.episode import Trajectory
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError

__all__ = ["FlatStepFeatures", "StepFeatures", "StepFunction", "compute_step", "trajectory_steps"]


class StepFeatures:
    """Base class of step-feature functions: ``__call__(obs, action, next_obs) -> (p,)``.

    Attributes:
        dim: p when known in advance, else None.
    """

    dim: int | None = None

    def __call__(self, obs: Any, action: Any, next_obs: Any) -> np.ndarray:
        raise NotImplementedError


class StepFunction(StepFeatures):
    """A user callable ``fn(obs, action, next_obs) -> (p,)`` with its dimension.

    Args:
        fn: the function.
        dim: p, or None when not known in advance.
        name: shown in messages.
    """

    def __init__(self, fn: Callable[[Any, Any, Any], Any], dim: int | None = None, name: str = ""):
        if not callable(fn):
            raise ConfigurationError(f"fn: expected a callable, got {type(fn).__name__}")
        self.fn = fn
        self.dim = check_int(dim, "dim", optional=True)
        self.name = name or getattr(fn, "__name__", "step_fn")

    def __call__(self, obs: Any, action: Any, next_obs: Any) -> np.ndarray:
        return np.asarray(self.fn(obs, action, next_obs), dtype=np.float64).reshape(-1)

    def __repr__(self) -> str:
        return f"StepFunction({self.name}, dim={self.dim})"


class FlatStepFeatures(StepFeatures):
    """ψ_t = [flatten(s_t), flatten(a_t)] for Gymnasium spaces (the default features).

    Args:
        observation_space: the env's observation space (Box, Discrete, MultiBinary,
            MultiDiscrete, Dict, Tuple).
        action_space: the env's action space (same kinds).
        next_observation: also append flatten(s_{t+1}).
    """

    def __init__(
        self, observation_space: Any, action_space: Any, next_observation: bool = False
    ) -> None:
        from gymnasium import spaces

        for name, space in (
            ("observation_space", observation_space),
            ("action_space", action_space),
        ):
            if not isinstance(space, spaces.Space):
                raise ConfigurationError(
                    f"{name}: expected a gymnasium space, got {type(space).__name__}"
                )
            try:
                spaces.flatdim(space)
            except (NotImplementedError, ValueError) as exc:
                raise ConfigurationError(f"{name}: cannot be flattened: {exc}") from exc
        self.observation_space = observation_space
        self.action_space = action_space
        self.next_observation = check_flag(next_observation, "next_observation")
        n_obs = spaces.flatdim(observation_space)
        self.dim = n_obs * (2 if self.next_observation else 1) + spaces.flatdim(action_space)

    @classmethod
    def for_env(cls, env: Any, next_observation: bool = False) -> FlatStepFeatures:
        """The default features of a Gymnasium env (its observation and action spaces)."""
        return cls(env.observation_space, env.action_space, next_observation=next_observation)

    def __call__(self, obs: Any, action: Any, next_obs: Any) -> np.ndarray:
        from gymnasium import spaces

        parts = [
            spaces.flatten(self.observation_space, obs),
            spaces.flatten(self.action_space, _action(self.action_space, action)),
        ]
        if self.next_observation:
            parts.append(spaces.flatten(self.observation_space, next_obs))
        return np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1) for p in parts])

    def __repr__(self) -> str:
        return f"FlatStepFeatures(dim={self.dim}, next_observation={self.next_observation})"


def _action(space: Any, action: Any) -> Any:
    """Discrete actions as plain ints (SB3 hands them over as 0-d or (1,) arrays)."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return int(np.asarray(action).reshape(-1)[0])
    return action


def compute_step(
    fn: Callable[..., Any], obs: Any, action: Any, next_obs: Any, dim: int | None
) -> np.ndarray:
    """``fn(obs, action, next_obs)`` checked: a finite float64 ``(p,)`` vector (p = ``dim``)."""
    try:
        out = np.asarray(fn(obs, action, next_obs), dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise ValueRangeError(f"step_features: {fn!r} returned a non-numeric value: {exc}") from exc
    if dim is not None and out.shape[0] != dim:
        raise ShapeError(f"step_features: {fn!r} returned {out.shape[0]} entries, expected {dim}")
    if out.shape[0] == 0:
        raise ShapeError(f"step_features: {fn!r} returned no entries")
    if not np.all(np.isfinite(out)):
        raise ValueRangeError(f"step_features: {fn!r} returned NaN/inf entries {out.tolist()}")
    return out


def trajectory_steps(
    fn: Callable[..., Any], traj: Trajectory, dim: int | None = None
) -> np.ndarray:
    """The ``(T, p)`` step features of a recorded trajectory."""
    obs = traj.observations
    rows = [compute_step(fn, obs[t], traj.actions[t], obs[t + 1], dim) for t in range(len(traj))]
    if not rows:
        raise ShapeError("traj: an episode without steps has no step features")
    return np.stack(rows)
