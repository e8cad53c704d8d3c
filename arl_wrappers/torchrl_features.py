"""TorchRL step features: ψ_t from a ``GymEnv``'s Gymnasium spaces or from TorchRL specs.

The defaults :class:`~arl_wrappers.torchrl.ActiveRewardTransform` records for a
:class:`~arl_wrappers.StepRewardModel` (``step_features=True``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from arl_wrappers._optional import optional_imports

with optional_imports("torchrl", feature="arl_wrappers.torchrl"):
    from torchrl.data import Binary, Categorical, Composite, MultiCategorical, NonTensor

from arl_wrappers.errors import ConfigurationError
from arl_wrappers.step_features import FlatStepFeatures, StepFeatures

__all__ = ["GymStepFeatures", "SpecStepFeatures"]

NestedKey = str | tuple[str, ...]

_STEP_FEATURES_HINT = (
    "pass step_features=StepFunction(fn, dim=p) with fn(obs, action, next_obs) -> (p,) "
    "(obs as the transform records it: one observation key -> its array, several -> a "
    "dict {key: array}; the action as the tensordict holds it)"
)


class _SpecLeaf:
    """How one spec entry becomes part of ψ: flattened, or one-hot for Categorical."""

    def __init__(self, name: str, spec: Any, batch_dims: int) -> None:
        if isinstance(spec, Composite | NonTensor):
            raise ConfigurationError(
                f"step_features: the default features cannot flatten {name} "
                f"({type(spec).__name__}); {_STEP_FEATURES_HINT}"
            )
        self.shape = tuple(int(s) for s in spec.shape[batch_dims:])
        if any(s < 0 for s in self.shape):
            raise ConfigurationError(
                f"step_features: {name} has a dynamic shape {self.shape}; {_STEP_FEATURES_HINT}"
            )
        self.n: int | None = None
        self.nvec: list[int] | None = None
        size = math.prod(self.shape)
        if isinstance(spec, MultiCategorical) and len(self.shape) == 1:
            self.nvec = [int(v) for v in torch.as_tensor(spec.nvec).reshape(-1).tolist()]
            if len(self.nvec) != self.shape[0]:
                self.nvec = None
            else:
                size = sum(self.nvec)
        elif isinstance(spec, Categorical) and not isinstance(spec, Binary | MultiCategorical):
            self.n = int(spec.space.n)
            size *= self.n
        self.size = int(size)

    def encode(self, value: Any) -> np.ndarray:
        arr = np.asarray(value)
        if self.nvec is not None:
            idx = arr.reshape(-1).astype(np.int64)
            return np.concatenate(
                [np.eye(n, dtype=np.float64)[i] for n, i in zip(self.nvec, idx, strict=True)]
            )
        if self.n is not None:
            idx = arr.reshape(-1).astype(np.int64)
            return np.eye(self.n, dtype=np.float64)[idx].reshape(-1)
        return arr.astype(np.float64).reshape(-1)


class SpecStepFeatures(StepFeatures):
    """ψ_t = [flatten(s_t), flatten(a_t)] over TorchRL specs (the fallback default).

    Each observation entry (in ``observation_keys`` order) and the action are flattened
    to float64; a ``Categorical`` entry becomes its one-hot (``MultiCategorical``: one
    one-hot per component), ``OneHot`` entries are kept as they are.

    Args:
        observation_spec: a ``Composite`` holding ``observation_keys``.
        action_spec: a ``Composite`` holding ``action_key``.
        observation_keys: the observation entries (one: ``obs`` is its array; several:
            a dict ``{key: array}``, as the transform records them).
        action_key: the action entry.
    """

    def __init__(
        self,
        observation_spec: Composite,
        action_spec: Composite,
        observation_keys: Sequence[NestedKey],
        action_key: NestedKey,
    ) -> None:
        self.observation_keys = list(observation_keys)
        obs_dims = len(observation_spec.shape)
        self.obs = []
        for key in self.observation_keys:
            if key not in observation_spec.keys(True, True):
                raise ConfigurationError(
                    f"step_features: observation entry {key!r} is not in the observation "
                    f"spec; {_STEP_FEATURES_HINT}"
                )
            self.obs.append(_SpecLeaf(f"observation {key!r}", observation_spec[key], obs_dims))
        if action_key not in action_spec.keys(True, True):
            raise ConfigurationError(
                f"step_features: action entry {action_key!r} is not in the action spec "
                f"(keys {list(action_spec.keys(True, True))}); {_STEP_FEATURES_HINT}"
            )
        self.action = _SpecLeaf(
            f"action {action_key!r}", action_spec[action_key], len(action_spec.shape)
        )
        self.dim = sum(leaf.size for leaf in self.obs) + self.action.size

    def __call__(self, obs: Any, action: Any, next_obs: Any) -> np.ndarray:
        if len(self.obs) == 1:
            parts = [self.obs[0].encode(obs)]
        else:
            pairs = zip(self.observation_keys, self.obs, strict=True)
            parts = [leaf.encode(obs[k]) for k, leaf in pairs]
        parts.append(self.action.encode(action))
        return np.concatenate(parts)

    def __repr__(self) -> str:
        return f"SpecStepFeatures(dim={self.dim})"


class _GymValue:
    """Converts a tensordict value (NumPy) into the Gymnasium space's format."""

    def __init__(self, space: Any, spec: Any, batch_dims: int) -> None:
        from gymnasium import spaces

        shape = tuple(int(s) for s in spec.shape[batch_dims:])
        self.kind: str | None = None
        if isinstance(space, spaces.Box | spaces.MultiBinary):
            if math.prod(shape) == math.prod(space.shape):
                self.kind = "array"
                self.shape = tuple(space.shape)
        elif isinstance(space, spaces.Discrete) and int(space.start) == 0:
            if shape == (int(space.n),):
                self.kind = "onehot"
            elif math.prod(shape) == 1:
                self.kind = "index"

    def __call__(self, value: Any) -> Any:
        arr = np.asarray(value)
        if self.kind == "array":
            return arr.reshape(self.shape)
        if self.kind == "onehot":
            return int(np.argmax(arr.reshape(-1)))
        return int(arr.reshape(-1)[0])


class GymStepFeatures(StepFeatures):
    """:class:`~arl_wrappers.step_features.FlatStepFeatures` of a ``GymEnv``'s spaces,
    fed with the transform's recorded values (one-hot Discrete entries as indices).

    Attributes:
        flat: the underlying FlatStepFeatures (``flat(obs, action, next_obs)`` with
            values in the Gymnasium spaces' format).
    """

    def __init__(self, flat: FlatStepFeatures, obs: Any, action: _GymValue) -> None:
        self.flat = flat
        self.dim = flat.dim
        self._obs = obs  # a _GymValue, or {key: _GymValue} for a Dict space
        self._action = action

    def _observation(self, value: Any) -> Any:
        if isinstance(self._obs, dict):
            return {k: conv(value[k]) for k, conv in self._obs.items()}
        return self._obs(value)

    def __call__(self, obs: Any, action: Any, next_obs: Any) -> np.ndarray:
        return self.flat(self._observation(obs), self._action(action), self._observation(next_obs))

    def __repr__(self) -> str:
        return f"GymStepFeatures(dim={self.dim})"
