"""TorchRL integration: an outcome/reward :class:`~torchrl.envs.Transform` and batch relabelling.

Import it explicitly (``from arl_wrappers.torchrl import ActiveRewardTransform,
relabel``); ``import arl_wrappers`` never imports TorchRL.

Rationale and details: docs/integrations.md, "The TorchRL transform and relabelling".
"""

from __future__ import annotations

import copy
import hashlib
import math
import multiprocessing
import os
import secrets
import uuid
import warnings
import weakref
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from arl_wrappers._optional import optional_imports
from arl_wrappers._validation import check_int

with optional_imports("torchrl", feature="arl_wrappers.torchrl"):
    from tensordict import TensorDictBase
    from torchrl.data import (
        Categorical,
        Composite,
        Unbounded,
    )
    from torchrl.envs.transforms import Transform

from arl_wrappers.episode import Episode, Trajectory
from arl_wrappers.errors import ConfigurationError, ShapeError
from arl_wrappers.outcomes import OutcomeFn, compute_outcome
from arl_wrappers.outcomes import outcome_dim as _outcome_fn_dim
from arl_wrappers.step_features import FlatStepFeatures, StepFeatures, compute_step
from arl_wrappers.torchrl_features import (
    _STEP_FEATURES_HINT,
    GymStepFeatures,
    SpecStepFeatures,
    _GymValue,
)

if TYPE_CHECKING:
    from arl_wrappers.acquisition import PolicyUpdate
    from arl_wrappers.learner import ActiveRewardLearner, Query

__all__ = [
    "END_KEY",
    "OUTCOME_KEY",
    "RETURN_KEY",
    "EPISODE_UID_KEY",
    "STEP_COUNT_KEY",
    "STEP_KEY",
    "ActiveRewardTransform",
    "RelabelResult",
    "relabel",
]

OUTCOME_KEY = "arl_outcome"
"""Observation entry with the episode's outcome ``(*batch, d)`` float64 (0 off episode ends)."""
RETURN_KEY = "arl_env_return"
"""Observation entry with the env's own return ``(*batch, 1)`` float64 (0 off episode ends)."""
STEP_KEY = "arl_step"
"""Observation entry with the step features ψ_t ``(*batch, p)`` float64 (0 after a reset)."""
STEP_COUNT_KEY = "arl_step_count"
"""Observation entry ``(*batch, 1)`` int64: the step's number within its episode (1 … T; 0
after a reset); :func:`relabel` finds where an episode began with it."""
EPISODE_UID_KEY = "arl_episode_uid"
"""Observation entry ``(*batch, 1)`` int64 (with step features): a random 63-bit id of the
step's episode (at a reset: of the episode it begins), drawn where the transform runs, so
unique across workers and processes; :func:`relabel` groups a step model's steps by it
(the collectors' trajectory ids repeat across Ray workers)."""
END_KEY = "arl_episode_end"
"""Observation entry ``(*batch, 1)`` bool: True at the steps where the transform saw the
episode end (its ``done_key``) and wrote the outcome; :func:`relabel` refuses done steps
without it (a transform after this one ended the episode, e.g. a ``StepCounter``)."""

#: entries of an observation key that make the outcome (never None: see outcomes.Index)
EntryIndex = int | slice | Sequence[int]
NestedKey = str | tuple[str, ...]


def _entry(td: TensorDictBase, key: Any, name: str, where: str = "batch") -> torch.Tensor:
    """``td[key]``; refuses (naming ``name``) a key ``td`` lacks, which TensorDict's
    ``get`` answers with None (failing later, far from the cause)."""
    value = td.get(key, None)
    if value is None:
        keys = sorted(str(k) for k in td.keys(True, True))
        raise ConfigurationError(f"{name}: {key!r} is not in the {where} (keys {keys})")
    return value


def _is_index(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, int | np.integer | slice):
        return True
    return (
        isinstance(value, Sequence)
        and not isinstance(value, str)
        and all(isinstance(v, int | np.integer) for v in value)
    )


def _index_len(index: EntryIndex, key: Any, shape: tuple[int, ...], where: str = "the env") -> int:
    """How many entries ``index`` picks of the flattened final observation ``key`` of
    ``shape``; refuses (naming ``outcome_fn``) an index that reaches past it or picks
    nothing (what would otherwise be an IndexError at the first episode end)."""
    size = math.prod(shape)
    try:
        picked = int(np.arange(size)[index].size)
    except IndexError as exc:
        raise ConfigurationError(
            f"outcome_fn: index {index!r} is out of range for the final observation "
            f"{key!r} of {where}, which has {size} entries (shape {shape})"
        ) from exc
    if picked == 0:
        raise ConfigurationError(
            f"outcome_fn: index {index!r} selects no entries of the final observation "
            f"{key!r} of {where}, which has {size} entries (shape {shape})"
        )
    return picked


def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy().copy()


@dataclass
class _Record:
    """Per-env state of the current episode."""

    traj: Trajectory = field(default_factory=Trajectory)
    ret: float = 0.0
    steps: list[np.ndarray] = field(default_factory=list)
    prev_obs: Any = None
    n: int = 0  # steps recorded
    uid: int = field(default_factory=lambda: secrets.randbits(63))  # EPISODE_UID_KEY


def _uids(records: list[_Record], batch: Any, device: Any) -> torch.Tensor:
    """The records' episode ids as :data:`EPISODE_UID_KEY` ``(*batch, 1)`` int64."""
    return torch.tensor([r.uid for r in records], dtype=torch.int64, device=device).reshape(
        *batch, 1
    )


class ActiveRewardTransform(Transform):
    """Adds the episode outcome and replaces the reward by a sparse terminal μ(o)
    (or, with a step model, a per-step μ_f(ψ_t)).

    Args:
        outcome_fn: ``fn(traj) -> (d,)`` over the accumulated
            :class:`~arl_wrappers.Trajectory`, an index (int / slice / ints) into
            the flattened final observation of ``observation_keys[0]``, or None (only
            when step features are recorded): the outcome is the mean of the episode's
            step features (d = p).
        learner: an :class:`~arl_wrappers.ActiveRewardLearner` (frozen or updated by
            the trainer) whose μ(o) rewards each episode's last step — with a
            :class:`~arl_wrappers.StepRewardModel`, whose ``step_reward(ψ_t)`` rewards
            every step (plus ``model.episode_offset`` at the last) —; None for the
            outcome-only mode (reward 0 everywhere; :func:`relabel` writes the rewards).
        outcome_dim: d; default the learner's ``model.outcome_dim`` (outcome models),
            else what the outcome function states, else resolved from the observation spec.
        observation_keys: tensordict entries recorded as observations.
        action_key: the action entry recorded as the trajectory's actions.
        info_keys: ``"next"`` entries recorded into each step's info dict.
        reward_key: the reward entry replaced (``in_keys``).
        done_key: the entry marking an episode's last step.
        step_features: record ψ_t = ψ(s_t, a_t, s_{t+1}) at each step: a
            :class:`~arl_wrappers.step_features.StepFeatures` / callable
            ``fn(obs, action, next_obs) -> (p,)`` (``obs`` as recorded: one observation
            key -> its array, several -> a dict; ``action`` the tensordict's action as
            an array), True for the default features (see the module docs), or None:
            the default features when the learner's model is a StepRewardModel, no step
            features otherwise. Needed (True is enough) on outcome-only workers whose
            batches a step-model learner relabels.
        keep_episodes: how many of the latest finished episodes :meth:`pop_episodes`
            keeps (older ones are dropped).

    The learner is used in place (never copied; :meth:`clone` and ``copy.deepcopy``
    share it): updates the trainer makes to it apply from the next episode end (step
    model: the next step) on. A transform holding a learner refuses to run
    (:class:`~arl_wrappers.errors.ConfigurationError`) inside a ``SerialEnv`` /
    ``ParallelEnv`` worker and in any process other than its learner's (a
    ``MultiSyncCollector`` / ``MultiaSyncCollector`` worker holds a copy of the learner
    that the trainer never updates): use the outcome-only mode there and
    :func:`relabel` in the trainer.

    Order inside a ``Compose``: put transforms that end episodes (``StepCounter(max_steps)``,
    other time limits) before this one; an episode end it does not see gets no outcome
    (:data:`END_KEY` stays False there, :func:`relabel` refuses such done steps and a
    reset of an episode whose end it missed warns).

    Writes into each step's ``"next"`` data: ``reward_key`` ``(*batch, 1)``,
    :data:`OUTCOME_KEY` ``(*batch, d)`` float64 and :data:`RETURN_KEY`
    ``(*batch, 1)`` float64 (the env's own return, monitoring only), :data:`END_KEY`
    ``(*batch, 1)`` bool; with step features also :data:`STEP_KEY` ``(*batch, p)``
    float64, :data:`STEP_COUNT_KEY` ``(*batch, 1)`` int64 and :data:`EPISODE_UID_KEY`
    ``(*batch, 1)`` int64.
    """

    def __init__(
        self,
        outcome_fn: OutcomeFn | EntryIndex | None = None,
        learner: ActiveRewardLearner | None = None,
        *,
        outcome_dim: int | None = None,
        observation_keys: Sequence[NestedKey] = ("observation",),
        action_key: NestedKey = "action",
        info_keys: Sequence[NestedKey] = (),
        reward_key: NestedKey = "reward",
        done_key: NestedKey = "done",
        step_features: StepFeatures | Callable[[Any, Any, Any], Any] | bool | None = None,
        keep_episodes: int = 1024,
    ) -> None:
        super().__init__(in_keys=[reward_key], out_keys=[reward_key])
        if isinstance(observation_keys, str):
            observation_keys = (observation_keys,)
        if not observation_keys:
            raise ConfigurationError("observation_keys: expected at least one key")
        self.observation_keys = list(observation_keys)
        self.action_key = action_key
        self.info_keys = list(info_keys)
        self.reward_key = reward_key
        self.done_key = done_key
        if learner is not None and not callable(getattr(learner, "reward", None)):
            raise ConfigurationError("learner: expected an ActiveRewardLearner (or None)")
        self.learner = learner
        #: the process this transform got its learner in: it refuses to run in another
        #: (a pickled copy in a worker process holds a copy of the learner)
        self._learner_pid: int | None = os.getpid() if learner is not None else None
        self._checked_pid: int | None = None  # the process last found to be the learner's
        #: the reward at each step is the learner's μ_f(ψ_t) (a StepRewardModel learner)
        self.step_reward = learner is not None and bool(getattr(learner, "per_step", False))
        if self.step_reward and not callable(getattr(learner, "step_reward", None)):
            raise ConfigurationError(
                "learner: a per-step learner must provide step_reward(features)"
            )
        self._step_fn: Callable[[Any, Any, Any], Any] | None = None
        self._step_dim: int | None = None
        if step_features is None:
            self.records_steps = self.step_reward
        elif step_features is True:
            self.records_steps = True
        elif callable(step_features) and not isinstance(step_features, bool):
            self.records_steps = True
            self._step_fn = step_features
            dim = getattr(step_features, "dim", None)
            self._step_dim = check_int(dim, "step_features.dim", optional=True)
        else:
            raise ConfigurationError(
                "step_features: expected a StepFeatures / callable fn(obs, action, next_obs) "
                f"-> (p,), True (the default features) or None, got {step_features!r}"
            )
        if self.step_reward:
            model_p = getattr(learner.model, "outcome_dim", None)  # type: ignore[union-attr]
            if model_p is not None:
                self._set_step_dim(int(model_p), "the learner's model step_dim")
        if (
            isinstance(keep_episodes, bool)
            or not isinstance(keep_episodes, int)
            or keep_episodes < 0
        ):
            raise ConfigurationError(f"keep_episodes: expected an int >= 0, got {keep_episodes!r}")
        self.keep_episodes = keep_episodes
        self.final_index: EntryIndex | None = None
        self.outcome_fn: Callable[[Trajectory], Any] | None = None
        if outcome_fn is None:
            if not self.records_steps:
                raise ConfigurationError(
                    "outcome_fn: required unless step features are recorded (a "
                    "StepRewardModel learner, or step_features=...); got None"
                )
        elif _is_index(outcome_fn):
            self.final_index = outcome_fn  # type: ignore[assignment]
        elif callable(outcome_fn):
            self.outcome_fn = outcome_fn
        else:
            raise ConfigurationError(
                f"outcome_fn: expected a callable or an index, got {outcome_fn!r}"
            )
        #: the outcome is the mean of the episode's step features
        self.outcome_from_steps = outcome_fn is None
        dims = {
            "outcome_dim": outcome_dim,
            "learner.model.outcome_dim": (
                int(learner.model.outcome_dim)
                if learner is not None and not self.step_reward
                else None
            ),
            # an extractor whose length depends on the observation space (output_dim)
            # is checked against the spec instead (_resolve_dim)
            "outcome_fn.dim": (
                _outcome_fn_dim(self.outcome_fn)
                if self.outcome_fn is not None and not hasattr(self.outcome_fn, "output_dim")
                else None
            ),
            "the step features' p (the outcome is their mean)": (
                self._step_dim if self.outcome_from_steps else None
            ),
        }
        known = {k: v for k, v in dims.items() if v is not None}
        if len(set(known.values())) > 1:
            raise ShapeError(f"outcome_dim: inconsistent outcome lengths {known}")
        self._dim: int | None = next(iter(known.values()), None)
        self._records: list[_Record] | None = None
        self._new_episodes()

    def _new_episodes(self) -> None:
        self._episodes: deque[Episode] = deque(maxlen=self.keep_episodes)
        self._id_prefix = f"trl-{uuid.uuid4().hex[:8]}"
        self._n_episodes = 0

    def _set_step_dim(self, p: int, source: str) -> None:
        if self._step_dim is not None and p != self._step_dim:
            raise ShapeError(
                f"step_features: the step features have {self._step_dim} entries, but "
                f"{source} is {p}"
            )
        self._step_dim = p

    # ------------------------------------------------------------------ specs
    @property
    def outcome_dim(self) -> int | None:
        """d, or None until the observation spec resolves it."""
        return self._dim

    @property
    def step_dim(self) -> int | None:
        """p, the step-feature length (None without step features or until resolved)."""
        return self._step_dim

    @property
    def step_features(self) -> Callable[[Any, Any, Any], Any] | None:
        """The step-feature function in use (None until resolved or without steps)."""
        return self._step_fn

    def _action_spec(self) -> Composite:
        if self.parent is None:
            raise ConfigurationError(
                "step_features: the default features need the env's action spec, but the "
                f"transform has no parent env; {_STEP_FEATURES_HINT}"
            )
        return self.parent.full_action_spec

    def _gym_step_features(self, observation_spec: Composite) -> GymStepFeatures | None:
        """FlatStepFeatures of the parent GymEnv's spaces, when its entries match them."""
        parent = self.parent
        if parent is None:
            return None
        from torchrl.envs import GymWrapper, TransformedEnv

        base = parent.base_env if isinstance(parent, TransformedEnv) else parent
        if not isinstance(base, GymWrapper):  # batched envs forward attributes: not asked
            return None
        gym_env = base.__dict__.get("_env")
        obs_space = getattr(gym_env, "observation_space", None)
        act_space = getattr(gym_env, "action_space", None)
        try:
            from gymnasium import spaces
        except ImportError:  # pragma: no cover - torchrl's extra installs gymnasium
            return None
        if not isinstance(obs_space, spaces.Space) or not isinstance(act_space, spaces.Space):
            return None
        action_spec = self._action_spec()
        if self.action_key != "action" or "action" not in action_spec:
            return None
        action = _GymValue(act_space, action_spec["action"], len(action_spec.shape))
        batch_dims = len(observation_spec.shape)
        if isinstance(obs_space, spaces.Dict):
            if (
                not all(isinstance(k, str) for k in self.observation_keys)
                or set(self.observation_keys) != set(obs_space.spaces)
                or len(self.observation_keys) < 2
            ):
                return None
            if not all(k in observation_spec for k in self.observation_keys):
                return None
            obs: Any = {
                k: _GymValue(obs_space[k], observation_spec[k], batch_dims)
                for k in obs_space.spaces
            }
            kinds = [v.kind for v in obs.values()]
        else:
            if self.observation_keys != ["observation"]:
                return None
            if "observation" not in observation_spec:
                return None
            obs = _GymValue(obs_space, observation_spec["observation"], batch_dims)
            kinds = [obs.kind]
        if action.kind is None or any(k is None for k in kinds):
            return None
        try:
            flat = FlatStepFeatures(obs_space, act_space)
        except ConfigurationError:
            return None
        return GymStepFeatures(flat, obs, action)

    def _zeros(self, spec: Any, batch_dims: int) -> np.ndarray:
        """One env's zero value of a spec entry (the batch dimensions dropped)."""
        return _numpy(spec.zero().reshape(-1, *spec.shape[batch_dims:])[0])

    def _probe_step_dim(self, observation_spec: Composite) -> int:
        """p of a user function that does not state it: ψ of the specs' zero values."""
        try:
            batch_dims = len(observation_spec.shape)
            if len(self.observation_keys) == 1:
                obs: Any = self._zeros(observation_spec[self.observation_keys[0]], batch_dims)
            else:
                obs = {
                    k: self._zeros(observation_spec[k], batch_dims) for k in self.observation_keys
                }
            action_spec = self._action_spec()
            action = self._zeros(action_spec[self.action_key], len(action_spec.shape))
            psi = compute_step(self._step_fn, obs, action, obs, None)  # type: ignore[arg-type]
        except ConfigurationError:
            raise
        except Exception as exc:
            raise ConfigurationError(
                f"step_features: cannot tell the length p of {self._step_fn!r} (calling it on "
                f"the specs' zero values failed: {exc}); pass StepFunction(fn, dim=p)"
            ) from exc
        return int(psi.shape[0])

    def _resolve_steps(self, observation_spec: Composite) -> None:
        """Picks the default step features (when needed) and p."""
        if not self.records_steps:
            return
        if self._step_fn is None:
            fn: StepFeatures | None = self._gym_step_features(observation_spec)
            if fn is None:
                fn = SpecStepFeatures(
                    observation_spec, self._action_spec(), self.observation_keys, self.action_key
                )
            self._set_step_dim(int(fn.dim), f"the default features' {fn!r} length")  # type: ignore[arg-type]
            self._step_fn = fn
        elif self._step_dim is None:
            self._step_dim = self._probe_step_dim(observation_spec)

    def _resolve_dim(self, observation_spec: Composite) -> int:
        self._resolve_steps(observation_spec)
        batch = observation_spec.shape
        shapes = {}
        for key in self.observation_keys:
            if key not in observation_spec.keys(True, True):
                raise ConfigurationError(
                    f"observation_keys: {key!r} is not in the observation spec "
                    f"(keys {list(observation_spec.keys(True, True))})"
                )
            shapes[key] = tuple(observation_spec[key].shape[len(batch) :])
        if self.final_index is not None:
            key = self.observation_keys[0]
            dim = _index_len(self.final_index, key, shapes[key])
        elif self.outcome_from_steps:
            dim = self._step_dim
        else:

            class _Space:
                def __init__(self, shape: tuple[int, ...]) -> None:
                    self.shape = shape

            space: Any = (
                _Space(shapes[self.observation_keys[0]])
                if len(shapes) == 1
                else {k: _Space(s) for k, s in shapes.items()}
            )
            try:
                dim = _outcome_fn_dim(self.outcome_fn, space)  # type: ignore[arg-type]
            except ConfigurationError:
                dim = None
        if self._dim is not None:
            if dim is not None and dim != self._dim:
                what = (
                    "the step features give"
                    if self.outcome_from_steps
                    else "the outcome function gives"
                )
                raise ShapeError(
                    f"outcome_dim: {self._dim} but {what} {dim} on this observation spec"
                )
            return self._dim
        if dim is None:
            raise ConfigurationError(
                "outcome_dim: cannot tell the outcome length in advance; pass outcome_dim=d"
            )
        self._dim = int(dim)
        return self._dim

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds :data:`OUTCOME_KEY` ``(*batch, d)``, :data:`RETURN_KEY` ``(*batch, 1)`` and
        :data:`END_KEY` ``(*batch, 1)`` bool (with step features also :data:`STEP_KEY`
        ``(*batch, p)``, :data:`STEP_COUNT_KEY` and :data:`EPISODE_UID_KEY` ``(*batch, 1)``)."""
        dim = self._resolve_dim(observation_spec)
        batch = tuple(observation_spec.shape)
        device = observation_spec.device
        observation_spec[OUTCOME_KEY] = Unbounded(
            shape=(*batch, dim), dtype=torch.float64, device=device
        )
        observation_spec[RETURN_KEY] = Unbounded(
            shape=(*batch, 1), dtype=torch.float64, device=device
        )
        observation_spec[END_KEY] = Categorical(
            2, shape=(*batch, 1), dtype=torch.bool, device=device
        )
        if self.records_steps:
            observation_spec[STEP_KEY] = Unbounded(
                shape=(*batch, self._step_dim), dtype=torch.float64, device=device
            )
            observation_spec[STEP_COUNT_KEY] = Unbounded(
                shape=(*batch, 1), dtype=torch.int64, device=device
            )
            observation_spec[EPISODE_UID_KEY] = Unbounded(
                shape=(*batch, 1), dtype=torch.int64, device=device
            )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        """The reward becomes unbounded (μ(o) has no a-priori range); shape/dtype kept."""
        if self.reward_key not in reward_spec.keys(True, True):
            keys = sorted(str(k) for k in reward_spec.keys(True, True))
            raise ConfigurationError(
                f"reward_key: {self.reward_key!r} is not in the env's reward spec (keys {keys})"
            )
        old = reward_spec[self.reward_key]
        reward_spec[self.reward_key] = Unbounded(
            shape=old.shape, dtype=old.dtype, device=old.device
        )
        return reward_spec

    # ------------------------------------------------------------------ state
    def _check_batched_worker_compat(self) -> None:
        if self.learner is not None:
            raise ConfigurationError(
                "ActiveRewardTransform: a transform inside a SerialEnv/ParallelEnv worker "
                "must not hold a learner (the reward model lives in the trainer): use "
                "learner=None there and arl_wrappers.torchrl.relabel on the collected "
                "batch, or put the transform with a learner outside the batched env"
            )

    def _check_process(self) -> None:
        """Refuses to run with a learner in another process than the learner's.

        Two signs of a copy: the transform got its learner in another process (it was
        pickled to this one), or — in a ``multiprocessing`` child — the learner says it
        was built in another process (``learner._pid``; e.g. an env factory given the
        trainer's learner and called in a ``MultiSyncCollector`` worker).
        """
        if self.learner is None:
            return
        pid = os.getpid()
        if pid == self._checked_pid:
            return
        origin = self._learner_pid
        built = getattr(self.learner, "_pid", None)
        if (
            isinstance(built, int)
            and not isinstance(built, bool)
            and built != pid
            and multiprocessing.parent_process() is not None
        ):
            origin = built
        if origin is not None and origin != pid:
            raise ConfigurationError(
                f"ActiveRewardTransform: this transform runs in process {pid}, but its "
                f"learner belongs to process {origin}: it holds a copy (e.g. in a "
                "MultiSyncCollector / MultiaSyncCollector worker) whose rewards and "
                "updates the trainer never sees. Use learner=None in the workers' envs and "
                "arl_wrappers.torchrl.relabel on the collected batch in the trainer"
            )
        self._checked_pid = pid

    def clone(self) -> ActiveRewardTransform:
        """A copy sharing the learner, with fresh per-episode state."""
        out = super().clone()
        out._records = None
        out._new_episodes()
        return out

    def __deepcopy__(self, memo: dict[int, Any]) -> ActiveRewardTransform:
        """A deep copy sharing the learner (as :meth:`clone` does); the rest (records,
        kept episodes) is copied, and the copy's new episodes get their own ids."""
        if self.learner is not None:
            memo[id(self.learner)] = self.learner
        cls = type(self)
        out = cls.__new__(cls)
        memo[id(self)] = out
        out.__setstate__(copy.deepcopy(self.__getstate__(), memo))
        out._id_prefix = f"trl-{uuid.uuid4().hex[:8]}"
        out._n_episodes = 0
        return out

    def pop_episodes(self) -> list[Episode]:
        """The episodes finished since the last call (at most ``keep_episodes``), oldest first.

        Each :class:`~arl_wrappers.Episode` holds the outcome, the env's return as
        ``true_return``, ``info={"env": flat env index}`` and — with step features —
        its ``(T, p)`` ``steps``. For a transform inside a batched env's workers these
        stay in the workers: use :func:`relabel`, which rebuilds them from the batch.
        """
        out = list(self._episodes)
        self._episodes.clear()
        return out

    def _current_dim(self) -> int:
        """d, resolving it (and p) from the parent's observation spec on first use."""
        if self._dim is None or (self.records_steps and self._step_dim is None):
            if self.parent is None:
                raise ConfigurationError("outcome_dim: unknown outside an env; pass outcome_dim=d")
            self._resolve_dim(self.parent.observation_spec)
        return self._dim  # type: ignore[return-value]

    def _ensure_records(self, n: int) -> list[_Record]:
        if self._records is None or len(self._records) != n:
            self._records = [_Record() for _ in range(n)]
        return self._records

    def _observation(self, td: TensorDictBase, n: int, i: int) -> Any:
        if len(self.observation_keys) == 1:
            value = td.get(self.observation_keys[0])
            return _numpy(value.reshape(n, *value.shape[td.batch_dims :])[i])
        out = {}
        for key in self.observation_keys:
            value = td.get(key)
            out[key] = _numpy(value.reshape(n, *value.shape[td.batch_dims :])[i])
        return out

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        """Starts a new record for each reset env; outcome/return (/step) entries are 0.

        Warns when a reset mask (TorchRL's ``"_reset"``, set from the done flags by the
        auto-reset of rollouts and collectors) resets an episode whose end this transform
        did not see: something after it (a later transform in the ``Compose``, e.g.
        ``StepCounter``, or a collector's ``max_frames_per_traj``) ended it, and it gets
        no outcome.
        """
        self._check_process()
        batch = tensordict_reset.batch_size
        n = math.prod(batch)
        records = self._ensure_records(n)
        reset_key = self.parent.reset_keys[0] if self.parent is not None else "_reset"
        mask = tensordict.get(reset_key, None) if tensordict is not None else None
        if mask is None:
            flat = torch.ones(n, dtype=torch.bool)
        else:
            flat = mask.reshape(n, -1).any(-1).cpu()
        dim = self._current_dim()
        missed = 0
        for i in torch.nonzero(flat).flatten().tolist():
            if mask is not None and records[i].n:
                missed += 1
            records[i] = _Record()
            if self.outcome_fn is not None or self.records_steps:
                obs = self._observation(tensordict_reset, n, i)
                if self.outcome_fn is not None:
                    records[i].traj.observations.append(obs)
                records[i].prev_obs = obs
        device = tensordict_reset.device
        tensordict_reset.set(
            OUTCOME_KEY, torch.zeros((*batch, dim), dtype=torch.float64, device=device)
        )
        tensordict_reset.set(
            RETURN_KEY, torch.zeros((*batch, 1), dtype=torch.float64, device=device)
        )
        tensordict_reset.set(END_KEY, torch.zeros((*batch, 1), dtype=torch.bool, device=device))
        if self.records_steps:
            tensordict_reset.set(
                STEP_KEY,
                torch.zeros((*batch, self._step_dim), dtype=torch.float64, device=device),
            )
            tensordict_reset.set(
                STEP_COUNT_KEY, torch.zeros((*batch, 1), dtype=torch.int64, device=device)
            )
            tensordict_reset.set(EPISODE_UID_KEY, _uids(records, batch, device))
        if missed:
            warnings.warn(
                f"ActiveRewardTransform: {missed} episode(s) were reset before this transform "
                f"saw them end ({self.done_key!r}), so they got no outcome and no reward: "
                "something after it ended them. Put transforms that end episodes "
                "(StepCounter(max_steps), time limits) before ActiveRewardTransform in the "
                "Compose, and use them rather than a collector's max_frames_per_traj",
                stacklevel=3,
            )
        return tensordict_reset

    def _reset_on_native_autoreset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._reset(tensordict, tensordict_reset)

    # ------------------------------------------------------------------- step
    def _outcome(self, record: _Record, next_td: TensorDictBase, n: int, i: int) -> np.ndarray:
        if self.final_index is not None:
            obs = next_td.get(self.observation_keys[0])
            flat = _numpy(obs.reshape(n, -1)[i]).astype(np.float64)
            out = np.asarray(flat[self.final_index], dtype=np.float64).reshape(-1)
            if self._dim is not None and out.shape[0] != self._dim:
                raise ShapeError(f"outcome: got length {out.shape[0]}, expected {self._dim}")
            return out
        if self.outcome_fn is None:  # the mean of the episode's step features
            return np.mean(np.stack(record.steps), axis=0)
        return compute_outcome(self.outcome_fn, record.traj, dim=self._dim)

    def _step_features(self, record: _Record, action: np.ndarray, next_obs: Any) -> np.ndarray:
        if record.prev_obs is None:
            raise ConfigurationError(
                "ActiveRewardTransform: a step without a preceding reset (the step features "
                "need s_t); reset the env first"
            )
        psi = compute_step(self._step_fn, record.prev_obs, action, next_obs, self._step_dim)  # type: ignore[arg-type]
        record.steps.append(psi)
        record.prev_obs = next_obs
        return psi

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Records the step; at episode ends writes the outcome, return and μ(o).

        ``tensordict`` holds the action at t, ``next_tensordict`` the data at t+1
        (batch ``(*batch,)``; reward and done ``(*batch, 1)``). With step features it
        also writes ψ_t (and, with a step-model learner, μ_f(ψ_t) as the reward).
        """
        self._check_process()
        batch = next_tensordict.batch_size
        n = math.prod(batch)
        records = self._ensure_records(n)
        reward = _entry(next_tensordict, self.reward_key, "reward_key", "step's tensordict")
        env_reward = reward.reshape(n, -1).sum(-1).detach().cpu().double()
        done = _entry(next_tensordict, self.done_key, "done_key", "step's tensordict")
        done = done.reshape(n, -1).any(-1).cpu()
        action = tensordict.get(self.action_key, None)
        if action is None and (self.records_steps or self.final_index is None):
            # the step features and trajectory outcome functions read the actions (an
            # index into the final observation does not)
            action = _entry(tensordict, self.action_key, "action_key", "step's tensordict")
        dim = self._current_dim()
        outcomes = torch.zeros((n, dim), dtype=torch.float64)
        returns = torch.zeros((n, 1), dtype=torch.float64)
        p = self._step_dim if self.records_steps else 0
        psi = np.zeros((n, p), dtype=np.float64)
        counts = torch.zeros((n, 1), dtype=torch.int64)
        uids = _uids(records, batch, device=None) if self.records_steps else None
        for i in range(n):
            record = records[i]
            record.ret += float(env_reward[i])
            record.n += 1
            act_i = (
                _numpy(action.reshape(n, *action.shape[len(batch) :])[i])
                if action is not None
                else None
            )
            next_obs = None
            if self.outcome_fn is not None:
                traj = record.traj
                next_obs = self._observation(next_tensordict, n, i)
                traj.observations.append(next_obs)
                if act_i is not None:
                    traj.actions.append(act_i)
                traj.rewards.append(float(env_reward[i]))
                info = {}
                for key in self.info_keys:
                    value = _entry(next_tensordict, key, "info_keys", "step's tensordict")
                    info[key] = _numpy(value.reshape(n, *value.shape[len(batch) :])[i])
                traj.infos.append(info)
            if self.records_steps:
                if next_obs is None:
                    next_obs = self._observation(next_tensordict, n, i)
                psi[i] = self._step_features(record, act_i, next_obs)  # type: ignore[arg-type]
                counts[i, 0] = len(record.steps)
            if bool(done[i]):
                outcome = self._outcome(record, next_tensordict, n, i)
                outcomes[i] = torch.from_numpy(outcome)
                returns[i, 0] = record.ret
                self._finish(record, outcome, i)
                records[i] = _Record()  # the reset adds the next episode's first observation
        new_reward = torch.zeros_like(reward)
        if self.step_reward:
            r = np.asarray(self.learner.step_reward(psi), dtype=np.float64).reshape(n)  # type: ignore[union-attr]
            r = r + np.where(done.numpy(), float(self.learner.model.episode_offset), 0.0)  # type: ignore[union-attr]
            flat = new_reward.reshape(n, -1)
            flat[:] = torch.from_numpy(r).to(flat).unsqueeze(-1).expand(-1, flat.shape[-1])
            new_reward = flat.reshape(reward.shape)
        elif self.learner is not None and bool(done.any()):
            mu = self.learner.reward(outcomes[done].numpy()).detach()
            flat = new_reward.reshape(n, -1)
            flat[done.to(flat.device)] = mu.to(flat).unsqueeze(-1).expand(-1, flat.shape[-1])
            new_reward = flat.reshape(reward.shape)
        device = next_tensordict.device
        next_tensordict.set(self.reward_key, new_reward)
        next_tensordict.set(OUTCOME_KEY, outcomes.reshape(*batch, dim).to(device))
        next_tensordict.set(RETURN_KEY, returns.reshape(*batch, 1).to(device))
        next_tensordict.set(END_KEY, done.reshape(*batch, 1).to(device))
        if self.records_steps:
            next_tensordict.set(STEP_KEY, torch.from_numpy(psi).reshape(*batch, p).to(device))
            next_tensordict.set(STEP_COUNT_KEY, counts.reshape(*batch, 1).to(device))
            next_tensordict.set(EPISODE_UID_KEY, uids.to(device))  # type: ignore[union-attr]
        return next_tensordict

    def _finish(self, record: _Record, outcome: np.ndarray, i: int) -> None:
        """Keeps the finished episode's record for :meth:`pop_episodes`."""
        if self.keep_episodes == 0:
            return
        self._episodes.append(
            Episode(
                outcome=outcome,
                episode_id=f"{self._id_prefix}-{self._n_episodes}",
                true_return=record.ret if math.isfinite(record.ret) else None,
                info={"env": i},
                steps=np.stack(record.steps) if record.steps else None,
            )
        )
        self._n_episodes += 1

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Batch / replay-buffer use: rewrite ``("next", reward)`` from stored outcomes
        (with a step model: from the stored step features).

        Needs a learner; does not update it (see :func:`relabel` for that). The steps
        of ``tensordict`` need not be whole episodes (a replay buffer's sample, any
        order): with a step model each step's reward is μ_f(ψ_t) (+ the episode offset
        at done steps), and no episodes are built. A done step the transform that
        recorded it did not see end (:data:`END_KEY` False) is refused, as in
        :func:`relabel`.
        """
        if self.learner is None:
            raise ConfigurationError("forward: this transform has no learner to compute μ(o)")
        reward_key = ("next", *_key(self.reward_key))
        done_key = ("next", *_key(self.done_key))
        if getattr(self.learner, "per_step", False):
            # rewards only: a sample's steps need not be episodes (no carry, no warning)
            _relabel_steps(
                tensordict,
                self.learner,
                update=False,
                policy_update=None,
                reward_key=reward_key,
                done_key=done_key,
                outcome_key=("next", OUTCOME_KEY),
                return_key=("next", RETURN_KEY),
                id_prefix=None,
                step_key=("next", STEP_KEY),
                step_count_key=("next", STEP_COUNT_KEY),
                carry=None,
                end_key=("next", END_KEY),
                build_episodes=False,
            )
        else:
            relabel(
                tensordict, self.learner, update=False, reward_key=reward_key, done_key=done_key
            )
        return tensordict

    def __repr__(self) -> str:
        if self.final_index is not None:
            fn: Any = f"final[{self.final_index}]"
        elif self.outcome_fn is None:
            fn = "mean of the steps"
        else:
            fn = self.outcome_fn
        mode = "outcome-only" if self.learner is None else "learner"
        if self.step_reward:
            mode = "learner, per-step reward"
        steps = f", steps p={self._step_dim}" if self.records_steps else ""
        return f"{type(self).__name__}(outcome={fn}, d={self._dim}{steps}, mode={mode})"


@dataclass
class RelabelResult:
    """What :func:`relabel` did.

    Attributes:
        episodes: one :class:`~arl_wrappers.Episode` per finished episode in the
            batch, in row-major order of the batch's done steps (with a step model:
            only the episodes wholly inside the batch, each with its ``steps``).
        queries: the learner's queries (empty when ``update=False``).
        rewards: ``(M,)`` float64 μ(o) written at the M done steps; with a step
            model, the sum of the rewards written over each of ``episodes``' steps,
            offset included: its predicted rating with ``aggregate="sum"``, T times
            it with ``"mean"`` (T: the episode's length).
        step_rewards: with a step model, the ``batch.batch_size`` float64 rewards
            written at every step (before the cast to the reward's dtype); else None.
        partial: with a step model, the episodes ending in the batch that began
            before it and could not be completed from ``carry`` (rewarded per step,
            but not handed to the learner); else 0.
    """

    episodes: list[Episode]
    queries: list[Query]
    rewards: torch.Tensor
    step_rewards: torch.Tensor | None = None
    partial: int = 0


def _key(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


@dataclass
class _EpisodeSpec:
    """One episode :func:`relabel` hands over, before it is named ``{prefix}-{number}``."""

    number: int  # the episode's done step's number among the batch's done steps
    outcome: np.ndarray
    true_return: float | None
    index: tuple[int, ...]
    steps: np.ndarray | None = None

    def episode(self, prefix: str) -> Episode:
        """The :class:`~arl_wrappers.Episode`, with id ``{prefix}-{number}``."""
        return Episode(
            outcome=self.outcome,
            episode_id=f"{prefix}-{self.number}",
            true_return=self.true_return,
            info={"index": self.index},
            steps=self.steps,
        )


def _digest(specs: Sequence[_EpisodeSpec]) -> str:
    """A digest of the episodes' content (numbers, positions, returns, outcomes, steps)."""
    h = hashlib.blake2b(digest_size=16)
    for spec in specs:
        steps = spec.steps
        shapes = (spec.outcome.shape, None if steps is None else steps.shape)
        h.update(repr((spec.number, spec.index, spec.true_return, shapes)).encode())
        h.update(np.ascontiguousarray(spec.outcome, dtype=np.float64).tobytes())
        if steps is not None:
            h.update(np.ascontiguousarray(steps, dtype=np.float64).tobytes())
    return h.hexdigest()


#: per learner, the last :func:`relabel` call that raised once it had handed its episodes
#: to ``learner.update``: (the digest of those episodes, their id prefix)
_FAILED_CALLS: weakref.WeakKeyDictionary[Any, tuple[str, str]] = weakref.WeakKeyDictionary()


def _failed_call(learner: Any) -> tuple[str, str] | None:
    try:
        return _FAILED_CALLS.get(learner)
    except TypeError:  # a learner that cannot be weakly referenced (or hashed)
        return None


class _Naming:
    """The id prefix of a :func:`relabel` call's episodes.

    ``id_prefix`` when given; else the prefix of the learner's last failed call when
    that call had the same episodes (a retry of an interrupted batch: the learner
    continues its iteration, and asks nobody twice, only if it gets the same ids);
    else a fresh random one.
    """

    def __init__(self, learner: Any, id_prefix: str | None, specs: Sequence[_EpisodeSpec]) -> None:
        self.learner = learner
        self.specs = specs
        self._digest: str | None = None
        failed = _failed_call(learner) if id_prefix is None and specs else None
        if id_prefix is not None:
            self.prefix = id_prefix
        elif failed is not None and failed[0] == self.digest():
            self.prefix = failed[1]
        else:
            self.prefix = f"trl-{uuid.uuid4().hex[:8]}"

    def digest(self) -> str:
        """:func:`_digest` of the call's episodes (computed once)."""
        if self._digest is None:
            self._digest = _digest(self.specs)
        return self._digest

    def episodes(self) -> list[Episode]:
        """The call's episodes, named."""
        return [spec.episode(self.prefix) for spec in self.specs]

    @contextmanager
    def updating(self, active: bool) -> Iterator[None]:
        """Around ``learner.update`` and the rest of the call (``active``: the call
        updates the learner): a call that raises is remembered (its digest and prefix),
        one that returns forgets the learner's failed call."""
        if not active:
            yield
            return
        try:
            yield
        except BaseException:
            with suppress(TypeError):  # a learner that cannot be weakly referenced
                _FAILED_CALLS[self.learner] = (self.digest(), self.prefix)
            raise
        with suppress(TypeError):
            _FAILED_CALLS.pop(self.learner, None)


def relabel(
    batch: TensorDictBase,
    learner: ActiveRewardLearner,
    *,
    update: bool = True,
    policy_update: PolicyUpdate | None = None,
    reward_key: NestedKey = ("next", "reward"),
    done_key: NestedKey = ("next", "done"),
    outcome_key: NestedKey = ("next", OUTCOME_KEY),
    return_key: NestedKey | None = ("next", RETURN_KEY),
    id_prefix: str | None = None,
    step_key: NestedKey = ("next", STEP_KEY),
    step_count_key: NestedKey | None = ("next", STEP_COUNT_KEY),
    carry: dict[Any, np.ndarray] | None = None,
    end_key: NestedKey | None = ("next", END_KEY),
    episode_uid_key: NestedKey | None = ("next", EPISODE_UID_KEY),
) -> RelabelResult:
    """Trainer-side relabelling of a collected batch (in place).

    Args:
        batch: a collector batch, shape ``(*B, T)`` (e.g. ``(T,)`` from a
            ``SyncDataCollector`` over one env, ``(n_envs, T)`` over a batched env),
            with ``done_key`` ``(*B, T, 1)`` bool and ``outcome_key`` ``(*B, T, d)``
            written by an :class:`ActiveRewardTransform` (outcome-only mode is fine).
            A step model also reads flat ``(frames,)`` batches of several workers
            (``MultiSyncCollector(cat_results=0)``) and ``split_trajs=True`` batches
            (rows padded, ``("collector", "mask")`` False at the padding): the steps are
            grouped by episode (``episode_uid_key``), else by the collector's trajectory
            (``("collector", "traj_ids")``) where the batch has them, else by row.
        learner: the trainer's :class:`~arl_wrappers.ActiveRewardLearner`.
        update: run ``learner.update(episodes, policy_update)`` once over the batch's
            finished episodes before computing μ (skipped when there are none).
        policy_update: passed to ``learner.update``.
        reward_key: the reward entry overwritten: μ(o) at done steps, 0 elsewhere.
        done_key: the entry marking episode ends.
        outcome_key: where the outcomes are.
        return_key: where the env's own returns are (``Episode.true_return``), or None.
        id_prefix: episode id prefix (default a random one per call; a retry of the
            learner's last call that raised, with the same episodes, reuses that call's
            prefix: see below).
        step_key: with a step-model learner (``learner.per_step``), where the step
            features ψ ``(*B, T, p)`` are (the transform needs step features).
        step_count_key: with a step model, the steps' numbers within their episodes
            (where each finished episode began); None or absent: an episode begins
            after the previous done step of its row, or at the batch's first step.
        carry: with a step model, one dict passed to every call over a collector
            (``carry = {}`` before the loop): the step features of episodes still
            running at a batch's end are kept there, and an episode that began in an
            earlier batch is handed to the learner whole when it ends. Keyed by the
            episode's id (``episode_uid_key``), else the collector's trajectory id
            (``("collector", "traj_ids")``: these repeat across Ray workers) where the
            batch has one, else by batch row (the same env in every batch). None: such
            episodes are rewarded per step but not handed to the learner (``partial``;
            a warning says so, as it does when ``carry`` lacks an episode's earlier steps).
        end_key: the transform's :data:`END_KEY` (True where it saw an episode end);
            a done step without it is refused. None or absent: not checked.
        episode_uid_key: with a step model, the transform's :data:`EPISODE_UID_KEY` (an
            id of each step's episode, unique across workers). None or absent: the steps
            are grouped by trajectory id or row as above.

    Episodes that have not ended inside the batch get no reward here (their steps
    are 0); their end, and μ, falls into a later batch.

    A call that raises once it has handed its episodes to ``learner.update`` (Ctrl-C
    while the person rates, an oracle's error) can be run again on the same batch:
    episodes of the same content (outcomes, steps, returns, done positions) get that
    call's ids again (without ``id_prefix``), so the learner continues its interrupted
    iteration and asks nobody twice; any other batch, and a batch relabelled again
    after a call that returned, gets a fresh prefix. ``carry`` is changed only when the
    call returns, so a retry with it hands the same episodes.

    With a step model every step's reward is rewritten — μ_f(ψ_t), all steps in one
    batched ``learner.step_reward`` call, plus ``learner.model.episode_offset`` at done
    steps — and the learner is updated with the episodes wholly inside the batch, and
    with ``carry`` also those that began in an earlier batch (without it, or when the
    carried steps do not add up to the episode's step count, they are counted in
    ``partial``).

    Raises:
        ConfigurationError: (naming ``carry``) ``carry`` is not None or a dict; a done
            step the transform did not see end an episode (no outcome there: a
            transform after it, such as ``StepCounter``, ended it); with a step model, a
            batch row without trajectory ids whose step counts jump mid-episode (it is
            not one env's timeline).
    """
    if getattr(learner, "per_step", False):
        return _relabel_steps(
            batch,
            learner,
            update=update,
            policy_update=policy_update,
            reward_key=reward_key,
            done_key=done_key,
            outcome_key=outcome_key,
            return_key=return_key,
            id_prefix=id_prefix,
            step_key=step_key,
            step_count_key=step_count_key,
            carry=carry,
            end_key=end_key,
            episode_uid_key=episode_uid_key,
        )
    done = _entry(batch, _key(done_key), "done_key")
    mask = done.reshape(*batch.batch_size, -1).any(-1)
    _check_ends(batch, mask, end_key, done_key)
    outcomes = _entry(batch, _key(outcome_key), "outcome_key")[mask].detach().cpu().double()
    returns = None
    if return_key is not None and _key(return_key) in batch.keys(True, True):
        returns = batch.get(_key(return_key))[mask].reshape(-1).detach().cpu().double()
    positions = torch.nonzero(mask).tolist()
    specs = [
        _EpisodeSpec(
            number=k,
            outcome=outcomes[k].numpy(),
            true_return=float(returns[k]) if returns is not None else None,
            index=tuple(positions[k]),
        )
        for k in range(outcomes.shape[0])
    ]
    naming = _Naming(learner, id_prefix, specs)
    episodes = naming.episodes()
    queries: list[Query] = []
    with naming.updating(update and bool(episodes)):
        if update and episodes:
            queries = learner.update(episodes, policy_update=policy_update)
        rewards = (
            learner.reward(outcomes.numpy()).detach().cpu().double()
            if episodes
            else torch.empty(0, dtype=torch.float64)
        )
        old = _entry(batch, _key(reward_key), "reward_key")
        new = torch.zeros_like(old)
        if episodes:
            target = new[mask]
            new[mask] = rewards.to(new).reshape(-1, *([1] * (target.ndim - 1))).expand_as(target)
        batch.set(_key(reward_key), new)
    return RelabelResult(episodes=episodes, queries=queries, rewards=rewards)


def _check_ends(
    batch: TensorDictBase, mask: torch.Tensor, end_key: NestedKey | None, done_key: NestedKey
) -> None:
    """Refuses done steps (``mask``, the batch's shape) the transform did not mark ended."""
    if end_key is None or _key(end_key) not in batch.keys(True, True):
        return
    ended = batch.get(_key(end_key)).reshape(*batch.batch_size, -1).any(-1)
    missed = int((mask & ~ended.to(mask.device)).sum())
    if missed:
        raise ConfigurationError(
            f"batch: {missed} done step(s) ({done_key!r}) are episode ends the "
            f"ActiveRewardTransform did not see ({end_key!r} is False there), so it wrote no "
            "outcome for them: a transform after it ended those episodes. Put transforms "
            "that end episodes, like StepCounter(max_steps), before ActiveRewardTransform in "
            "the Compose (or pass relabel the transform's own done_key)"
        )


def _relabel_steps(
    batch: TensorDictBase,
    learner: ActiveRewardLearner,
    *,
    update: bool,
    policy_update: PolicyUpdate | None,
    reward_key: NestedKey,
    done_key: NestedKey,
    outcome_key: NestedKey,
    return_key: NestedKey | None,
    id_prefix: str | None,
    step_key: NestedKey,
    step_count_key: NestedKey | None,
    carry: dict[Any, np.ndarray] | None,
    end_key: NestedKey | None,
    build_episodes: bool = True,
    episode_uid_key: NestedKey | None = ("next", EPISODE_UID_KEY),
) -> RelabelResult:
    """:func:`relabel` for a step-model learner: a reward at every step.

    ``build_episodes=False`` (:meth:`ActiveRewardTransform.forward`, replay-buffer
    samples): the rewards only, no episodes (and no warning about them).
    """
    if carry is not None and not isinstance(carry, dict):
        raise ConfigurationError(
            f"carry: expected None or a dict kept across calls, got {type(carry).__name__}"
        )
    keys = batch.keys(True, True)
    if _key(step_key) not in keys:
        raise ConfigurationError(
            f"step_key: {step_key!r} is not in the batch; a StepRewardModel learner rewards "
            "each step from the step features an ActiveRewardTransform records (give the "
            "workers' transforms step_features=True)"
        )
    shape = tuple(batch.batch_size)
    if not shape:
        raise ShapeError("batch: expected a batch with a time dimension, got batch_size ()")
    rows, horizon = math.prod(shape[:-1]), shape[-1]
    feats = batch.get(_key(step_key)).detach().cpu().double()
    p = int(feats.shape[-1])
    flat = feats.reshape(rows * horizon, p)
    mask = _entry(batch, _key(done_key), "done_key").reshape(*shape, -1).any(-1).cpu()
    valid = None  # split_trajs=True batches: False at the padding
    if ("collector", "mask") in keys:
        valid = batch.get(("collector", "mask")).reshape(*shape, -1).all(-1).cpu().bool()
        mask = mask & valid
    _check_ends(batch, mask, end_key, done_key)
    specs: list[_EpisodeSpec] = []
    spans: list[Any] = []
    earlier: list[np.ndarray] = []
    queries: list[Query] = []
    partial = 0
    # carry changes only once the call has returned: a retry of a call that raised (in
    # learner.update: Ctrl-C, an oracle's error) finds the carry it had
    work = dict(carry) if carry is not None else None
    if build_episodes:
        specs, spans, earlier, partial = _step_episodes(
            batch,
            flat,
            mask,
            valid,
            work,
            outcome_key=outcome_key,
            return_key=return_key,
            step_count_key=step_count_key,
            episode_uid_key=episode_uid_key,
        )
        if partial and carry is None:
            warnings.warn(
                f"relabel: {partial} episode(s) began in an earlier batch and were not "
                "handed to the learner; pass carry={} (one dict for every batch of the "
                "collector) to hand them over whole",
                stacklevel=3,
            )
        elif partial:
            warnings.warn(
                f"relabel: {partial} episode(s) ending in this batch were not handed to the "
                "learner: their earlier steps are not in carry (carry began mid-episode, a "
                "batch was skipped, or the steps are not one trajectory's)",
                stacklevel=3,
            )
    naming = _Naming(learner, id_prefix, specs)
    episodes = naming.episodes()
    with naming.updating(update and bool(episodes)):
        if update and episodes:
            queries = learner.update(episodes, policy_update=policy_update)
        done = mask.reshape(rows, horizon)
        step_r = torch.as_tensor(
            np.asarray(learner.step_reward(flat.numpy()), dtype=np.float64)
        ).reshape(rows, horizon)
        step_r[done] += float(learner.model.episode_offset)
        if valid is not None:
            step_r[~valid.reshape(rows, horizon)] = 0.0
        flat_r = step_r.reshape(rows * horizon)
        rewards = torch.tensor([float(flat_r[sel].sum()) for sel in spans], dtype=torch.float64)
        for j, head in enumerate(earlier):  # the steps of earlier batches, as now rewarded
            if len(head):
                rewards[j] += float(np.sum(learner.step_reward(head)))
        old = _entry(batch, _key(reward_key), "reward_key")
        written = step_r.reshape(shape)
        new = written.to(old).reshape(*shape, *([1] * (old.ndim - len(shape)))).expand_as(old)
        batch.set(_key(reward_key), new.clone())
        if carry is not None and work is not None:
            carry.clear()
            carry.update(work)
    return RelabelResult(
        episodes=episodes,
        queries=queries,
        rewards=rewards,
        step_rewards=written,
        partial=partial,
    )


def _step_episodes(
    batch: TensorDictBase,
    flat: torch.Tensor,
    mask: torch.Tensor,
    valid: torch.Tensor | None,
    carry: dict[Any, np.ndarray] | None,
    *,
    outcome_key: NestedKey,
    return_key: NestedKey | None,
    step_count_key: NestedKey | None,
    episode_uid_key: NestedKey | None = None,
) -> tuple[list[_EpisodeSpec], list[Any], list[np.ndarray], int]:
    """The episodes ending in a step-model batch, each with exactly its own steps.

    The batch's N steps (``flat`` ``(N, p)`` float64, row-major) are grouped by
    episode — by ``episode_uid_key`` where the batch has it, else by ``("collector",
    "traj_ids")`` where the batch has them (a flat batch of several workers,
    ``split_trajs`` rows), else by row — with the padding (``valid``
    False) left out, each group in row-major (= time) order. An episode is the run of
    its group's steps up to a done step (``mask``, the batch's shape) from the previous
    done step, the group's first step or (with step counts) a break in the counts; one
    from its group's first step is completed from ``carry`` when the counts say so.

    ``carry`` is updated in place (the caller passes a copy).

    Returns:
        the episodes, not yet named (in row-major order of their done steps; each
        numbered by its done step among the batch's done steps); per episode the index
        of its steps into ``flat`` (a slice where contiguous) and its steps from earlier
        batches ``(h, p)``; the number of episodes dropped as partial.

    Raises:
        ConfigurationError: (naming ``batch``) without trajectory ids, a row whose step
            counts jump mid-episode.
    """
    keys = batch.keys(True, True)
    shape = tuple(batch.batch_size)
    n_steps, p = int(flat.shape[0]), int(flat.shape[1])
    feats = flat.numpy()
    done_f = mask.reshape(n_steps).numpy()
    ok = valid.reshape(n_steps).numpy() if valid is not None else np.ones(n_steps, dtype=bool)
    idx = np.flatnonzero(ok)
    by = None
    if episode_uid_key is not None and _key(episode_uid_key) in keys:
        kind, by = "episode", _key(episode_uid_key)
    elif ("collector", "traj_ids") in keys:
        kind, by = "traj", ("collector", "traj_ids")
    if by is not None:
        tid = batch.get(by).detach().cpu().reshape(n_steps).numpy()[idx]
        order = np.argsort(tid, kind="stable")
        seq, group = idx[order], tid[order]
    else:
        kind = "row"
        seq, group = idx, idx // shape[-1]
    m = len(seq)
    first = np.ones(m, dtype=bool)  # a group's first step
    first[1:] = group[1:] != group[:-1]
    d = done_f[seq]
    cut = first.copy()  # a run of steps (an episode's) starts here
    cut[1:] |= d[:-1]
    cnt = None
    if step_count_key is not None and _key(step_count_key) in keys:
        cnt = batch.get(_key(step_count_key)).detach().cpu().reshape(n_steps).numpy()[seq]
        jump = np.zeros(m, dtype=bool)
        jump[1:] = (cnt[1:] != cnt[:-1] + 1) & ~cut[1:]
        bad = np.flatnonzero(jump & (cnt != 1))
        if kind == "row" and len(bad):
            at = np.unravel_index(int(seq[bad[0]]), shape)
            raise ConfigurationError(
                f"batch: the step counts of row {tuple(int(i) for i in at[:-1])} jump from "
                f"{int(cnt[bad[0] - 1])} to {int(cnt[bad[0]])} at step {int(at[-1])} without "
                "an episode end: the row is not one env's timeline (e.g. a flat batch of "
                "several workers, MultiSyncCollector(cat_results=0)); keep the collector's "
                "('collector', 'traj_ids') in the batch (relabel then groups the steps by "
                "trajectory), or relabel each env's steps as one row"
            )
        cut |= jump
    run_start = np.maximum.accumulate(np.where(cut, np.arange(m), 0)) if m else cut
    where = np.empty(n_steps, dtype=np.int64)  # flat index -> position in seq
    where[seq] = np.arange(m)

    def steps_of(a: int, b: int) -> tuple[Any, np.ndarray]:
        """seq[a : b + 1]: its index into ``flat`` and its steps ``(b - a + 1, p)``."""
        lo, hi = int(seq[a]), int(seq[b])
        if hi - lo == b - a:  # contiguous in the batch
            return slice(lo, hi + 1), feats[lo : hi + 1]
        sel = seq[a : b + 1]
        return torch.from_numpy(sel), feats[sel]

    outcomes = _entry(batch, _key(outcome_key), "outcome_key")
    outcomes = outcomes.detach().cpu().double().reshape(n_steps, -1)
    returns = None
    if return_key is not None and _key(return_key) in keys:
        returns = batch.get(_key(return_key)).detach().cpu().double().reshape(n_steps)
    specs: list[_EpisodeSpec] = []
    spans: list[Any] = []
    earlier: list[np.ndarray] = []
    partial = 0
    for k, f in enumerate(np.flatnonzero(done_f).tolist()):  # row-major
        j = int(where[f])
        a = int(run_start[j])
        length = j - a + 1
        head = np.zeros((0, p))
        if first[a] and carry is not None:  # began in an earlier batch?
            head = carry.pop((kind, int(group[j])), head)
        if cnt is not None:
            c = int(cnt[j])
            if c == length:
                head = np.zeros((0, p))
            elif not (first[a] and len(head) and c == len(head) + length):
                partial += 1
                continue
        sel, steps = steps_of(a, j)
        specs.append(
            _EpisodeSpec(
                number=k,
                outcome=outcomes[f].numpy(),
                true_return=float(returns[f]) if returns is not None else None,
                index=tuple(int(i) for i in np.unravel_index(f, shape)),
                steps=np.concatenate([head, steps]) if len(head) else steps,
            )
        )
        spans.append(sel)
        earlier.append(head)
    if carry is not None and m:  # the episodes still running at the batch's end
        for e in np.flatnonzero(np.append(first[1:], True)).tolist():  # each group's last
            if d[e]:
                continue
            a = int(run_start[e])
            tail = steps_of(a, e)[1]
            slot = (kind, int(group[e]))
            head = carry.pop(slot, None) if first[a] else None
            carry[slot] = tail if head is None else np.concatenate([head, tail])
    return specs, spans, earlier, partial
