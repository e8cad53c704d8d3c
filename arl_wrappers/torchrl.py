"""TorchRL integration: an outcome/reward :class:`~torchrl.envs.Transform` and batch relabelling.

Import it explicitly (``from arl_wrappers.torchrl import ActiveRewardTransform,
relabel``); ``import arl_wrappers`` never imports TorchRL.

Two pieces, matching the two ways TorchRL runs envs:

- :class:`ActiveRewardTransform` — append it to a ``TransformedEnv``. Every step it
  records what the outcome function needs; at an episode's last step (``done``:
  terminated or truncated) it writes the outcome o = φ(τ) under ``"arl_outcome"`` and
  the env's own return under ``"arl_env_return"`` of the step's ``"next"`` data (both
  zero at every other step and after a reset). The reward the agent sees is replaced:
  0 inside an episode, and — when the transform holds a learner — μ(o) at the
  episode's last step (a sparse terminal reward). Without a learner (the
  *outcome-only* mode, for env workers) the reward is 0 at every step and the
  trainer writes μ(o) with :func:`relabel`.
- :func:`relabel` — trainer side, for batches from ``Collector`` /
  ``MultiSyncCollector`` (TorchRL 0.14 names of the former ``SyncDataCollector`` /
  ``MultiSyncDataCollector``; multi-process rollouts are TorchRL's own engine). The
  worker envs carry the outcome-only transform (no reward model in workers); the
  trainer reads the episode ends (``("next", "done")``) and outcomes from the batch,
  runs ``learner.update(episodes)`` once, and writes μ(o) into
  ``("next", "reward")`` at the episode ends, 0 elsewhere.

Outcome functions, two modes:

- an outcome function ``fn(traj) -> (d,)`` (e.g. any extractor of
  :mod:`arl_wrappers.outcomes`): the transform accumulates, per env of the batch, an
  :class:`arl_wrappers.Trajectory` from the tensordict — ``observations`` (T+1: the
  reset observation first) read from ``observation_keys`` (default
  ``("observation",)``; one key: each observation is that entry as a NumPy array;
  several keys: a dict ``{key: array}``, so extractors with ``key=...`` work),
  ``actions`` (T) from ``action_key``, ``rewards`` (T) the env's own rewards, and
  ``infos`` (T dicts holding the ``info_keys`` entries of each step's ``"next"``
  data, e.g. what a ``GymEnv`` info-dict reader writes);
- an index (int, slice or sequence of ints): the *final-observation-slice* mode,
  o = ``next[observation_keys[0]].flatten()[index]`` at the last step — no
  trajectory is stored.

Batched envs: the transform works on any batch size (its state is one record per
env of the batch, flattened row-major), so it can sit outside a ``SerialEnv`` /
``ParallelEnv`` (in the main process, with a learner) or inside each worker's
``TransformedEnv`` (outcome-only; holding a learner there raises). Steps with a
partial ``"_step"`` mask are not supported.
"""

from __future__ import annotations

import math
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from arl_wrappers._optional import optional_imports

with optional_imports("torchrl", feature="arl_wrappers.torchrl"):
    from tensordict import TensorDictBase
    from torchrl.data import Composite, Unbounded
    from torchrl.envs.transforms import Transform

from arl_wrappers.episode import Episode, Trajectory
from arl_wrappers.errors import ConfigurationError, ShapeError
from arl_wrappers.outcomes import compute_outcome
from arl_wrappers.outcomes import outcome_dim as _outcome_fn_dim

if TYPE_CHECKING:
    from arl_wrappers.acquisition import PolicyUpdate
    from arl_wrappers.learner import ActiveRewardLearner, Query

__all__ = [
    "OUTCOME_KEY",
    "RETURN_KEY",
    "ActiveRewardTransform",
    "RelabelResult",
    "relabel",
]

OUTCOME_KEY = "arl_outcome"
"""Observation entry with the episode's outcome ``(*batch, d)`` float64 (0 off episode ends)."""
RETURN_KEY = "arl_env_return"
"""Observation entry with the env's own return ``(*batch, 1)`` float64 (0 off episode ends)."""

Index = int | slice | Sequence[int]
NestedKey = str | tuple[str, ...]


def _is_index(value: Any) -> bool:
    if isinstance(value, int | np.integer | slice):
        return True
    return (
        isinstance(value, Sequence)
        and not isinstance(value, str)
        and all(isinstance(v, int | np.integer) for v in value)
    )


def _index_len(index: Index, size: int) -> int:
    return int(np.arange(size)[index].size)


def _numpy(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy().copy()


@dataclass
class _Record:
    """Per-env state of the current episode."""

    traj: Trajectory = field(default_factory=Trajectory)
    ret: float = 0.0


class ActiveRewardTransform(Transform):
    """Adds the episode outcome and replaces the reward by a sparse terminal μ(o).

    Args:
        outcome_fn: ``fn(traj) -> (d,)`` over the accumulated
            :class:`~arl_wrappers.Trajectory`, or an index (int / slice / ints) into
            the flattened final observation of ``observation_keys[0]``.
        learner: an :class:`~arl_wrappers.ActiveRewardLearner` (frozen or updated by
            the trainer) whose μ(o) rewards each episode's last step; None for the
            outcome-only mode (reward 0 everywhere; :func:`relabel` writes μ(o)).
        outcome_dim: d; default the learner's ``model.outcome_dim``, else what the
            outcome function states, else resolved from the observation spec.
        observation_keys: tensordict entries recorded as observations.
        action_key: the action entry recorded as the trajectory's actions.
        info_keys: ``"next"`` entries recorded into each step's info dict.
        reward_key: the reward entry replaced (``in_keys``).
        done_key: the entry marking an episode's last step.

    The learner is used in place (never copied; :meth:`clone` shares it): updates the
    trainer makes to it apply from the next episode end on. Inside a
    ``SerialEnv``/``ParallelEnv`` worker a transform holding a learner is refused
    (:class:`~arl_wrappers.errors.ConfigurationError`): use the outcome-only mode
    there and :func:`relabel` in the trainer.

    Writes into each step's ``"next"`` data: ``reward_key`` ``(*batch, 1)``,
    :data:`OUTCOME_KEY` ``(*batch, d)`` float64 and :data:`RETURN_KEY`
    ``(*batch, 1)`` float64 (the env's own return, monitoring only).
    """

    def __init__(
        self,
        outcome_fn: Callable[[Trajectory], Any] | Index,
        learner: ActiveRewardLearner | None = None,
        *,
        outcome_dim: int | None = None,
        observation_keys: Sequence[NestedKey] = ("observation",),
        action_key: NestedKey = "action",
        info_keys: Sequence[NestedKey] = (),
        reward_key: NestedKey = "reward",
        done_key: NestedKey = "done",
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
        self.final_index: Index | None = None
        self.outcome_fn: Callable[[Trajectory], Any] | None = None
        if _is_index(outcome_fn):
            self.final_index = outcome_fn  # type: ignore[assignment]
        elif callable(outcome_fn):
            self.outcome_fn = outcome_fn
        else:
            raise ConfigurationError(
                f"outcome_fn: expected a callable or an index, got {outcome_fn!r}"
            )
        if learner is not None and not callable(getattr(learner, "reward", None)):
            raise ConfigurationError("learner: expected an ActiveRewardLearner (or None)")
        self.learner = learner
        dims = {
            "outcome_dim": outcome_dim,
            "learner.model.outcome_dim": (
                int(learner.model.outcome_dim) if learner is not None else None
            ),
            "outcome_fn.dim": (
                _outcome_fn_dim(self.outcome_fn) if self.outcome_fn is not None else None
            ),
        }
        known = {k: v for k, v in dims.items() if v is not None}
        if len(set(known.values())) > 1:
            raise ShapeError(f"outcome_dim: inconsistent outcome lengths {known}")
        self._dim: int | None = next(iter(known.values()), None)
        self._records: list[_Record] | None = None

    # ------------------------------------------------------------------ specs
    @property
    def outcome_dim(self) -> int | None:
        """d, or None until the observation spec resolves it."""
        return self._dim

    def _resolve_dim(self, observation_spec: Composite) -> int:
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
            dim = _index_len(self.final_index, math.prod(shapes[self.observation_keys[0]]))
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
                raise ShapeError(
                    f"outcome_dim: {self._dim} but the outcome function gives {dim} "
                    "on this observation spec"
                )
            return self._dim
        if dim is None:
            raise ConfigurationError(
                "outcome_dim: cannot tell the outcome length in advance; pass outcome_dim=d"
            )
        self._dim = int(dim)
        return self._dim

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds :data:`OUTCOME_KEY` ``(*batch, d)`` and :data:`RETURN_KEY` ``(*batch, 1)``."""
        dim = self._resolve_dim(observation_spec)
        batch = tuple(observation_spec.shape)
        device = observation_spec.device
        observation_spec[OUTCOME_KEY] = Unbounded(
            shape=(*batch, dim), dtype=torch.float64, device=device
        )
        observation_spec[RETURN_KEY] = Unbounded(
            shape=(*batch, 1), dtype=torch.float64, device=device
        )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        """The reward becomes unbounded (μ(o) has no a-priori range); shape/dtype kept."""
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

    def clone(self) -> ActiveRewardTransform:
        """A copy sharing the learner, with fresh per-episode state."""
        out = super().clone()
        out._records = None
        return out

    def _current_dim(self) -> int:
        """d, resolving it from the parent's observation spec on first use."""
        if self._dim is None:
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
        """Starts a new record for each reset env; outcome/return entries are 0."""
        batch = tensordict_reset.batch_size
        n = math.prod(batch)
        records = self._ensure_records(n)
        reset_key = self.parent.reset_keys[0] if self.parent is not None else "_reset"
        mask = tensordict.get(reset_key, None) if tensordict is not None else None
        if mask is None:
            flat = torch.ones(n, dtype=torch.bool)
        else:
            flat = mask.reshape(n, -1).any(-1).cpu()
        for i in torch.nonzero(flat).flatten().tolist():
            records[i] = _Record()
            if self.final_index is None:
                records[i].traj.observations.append(self._observation(tensordict_reset, n, i))
        dim = self._current_dim()
        device = tensordict_reset.device
        tensordict_reset.set(
            OUTCOME_KEY, torch.zeros((*batch, dim), dtype=torch.float64, device=device)
        )
        tensordict_reset.set(
            RETURN_KEY, torch.zeros((*batch, 1), dtype=torch.float64, device=device)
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
        return compute_outcome(self.outcome_fn, record.traj, dim=self._dim)  # type: ignore[arg-type]

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        """Records the step; at episode ends writes the outcome, return and μ(o).

        ``tensordict`` holds the action at t, ``next_tensordict`` the data at t+1
        (batch ``(*batch,)``; reward and done ``(*batch, 1)``).
        """
        batch = next_tensordict.batch_size
        n = math.prod(batch)
        records = self._ensure_records(n)
        reward = next_tensordict.get(self.reward_key)
        env_reward = reward.reshape(n, -1).sum(-1).detach().cpu().double()
        done = next_tensordict.get(self.done_key).reshape(n, -1).any(-1).cpu()
        action = tensordict.get(self.action_key, None)
        dim = self._current_dim()
        outcomes = torch.zeros((n, dim), dtype=torch.float64)
        returns = torch.zeros((n, 1), dtype=torch.float64)
        for i in range(n):
            record = records[i]
            record.ret += float(env_reward[i])
            if self.final_index is None:
                traj = record.traj
                traj.observations.append(self._observation(next_tensordict, n, i))
                if action is not None:
                    traj.actions.append(_numpy(action.reshape(n, *action.shape[len(batch) :])[i]))
                traj.rewards.append(float(env_reward[i]))
                info = {}
                for key in self.info_keys:
                    value = next_tensordict.get(key)
                    info[key] = _numpy(value.reshape(n, *value.shape[len(batch) :])[i])
                traj.infos.append(info)
            if bool(done[i]):
                outcomes[i] = torch.from_numpy(self._outcome(record, next_tensordict, n, i))
                returns[i, 0] = record.ret
                records[i] = _Record()  # the reset adds the next episode's first observation
        new_reward = torch.zeros_like(reward)
        if self.learner is not None and bool(done.any()):
            mu = self.learner.reward(outcomes[done].numpy()).detach()
            flat = new_reward.reshape(n, -1)
            flat[done.to(flat.device)] = mu.to(flat).unsqueeze(-1).expand(-1, flat.shape[-1])
            new_reward = flat.reshape(reward.shape)
        device = next_tensordict.device
        next_tensordict.set(self.reward_key, new_reward)
        next_tensordict.set(OUTCOME_KEY, outcomes.reshape(*batch, dim).to(device))
        next_tensordict.set(RETURN_KEY, returns.reshape(*batch, 1).to(device))
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Batch / replay-buffer use: rewrite ``("next", reward)`` from stored outcomes.

        Needs a learner; does not update it (see :func:`relabel` for that).
        """
        if self.learner is None:
            raise ConfigurationError("forward: this transform has no learner to compute μ(o)")
        relabel(
            tensordict,
            self.learner,
            update=False,
            reward_key=("next", *_key(self.reward_key)),
            done_key=("next", *_key(self.done_key)),
        )
        return tensordict

    def __repr__(self) -> str:
        fn = self.outcome_fn if self.final_index is None else f"final[{self.final_index}]"
        mode = "outcome-only" if self.learner is None else "learner"
        return f"{type(self).__name__}(outcome={fn}, d={self._dim}, mode={mode})"


@dataclass
class RelabelResult:
    """What :func:`relabel` did.

    Attributes:
        episodes: one :class:`~arl_wrappers.Episode` per finished episode in the
            batch, in row-major order of the batch's done steps.
        queries: the learner's queries (empty when ``update=False``).
        rewards: ``(M,)`` float64 μ(o) written at the M done steps.
    """

    episodes: list[Episode]
    queries: list[Query]
    rewards: torch.Tensor


def _key(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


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
) -> RelabelResult:
    """Trainer-side relabelling of a collected batch (in place).

    Args:
        batch: a collector batch, shape ``(*B, T)`` (e.g. ``(T,)`` from a
            ``SyncDataCollector`` over one env, ``(n_envs, T)`` over a batched env),
            with ``done_key`` ``(*B, T, 1)`` bool and ``outcome_key`` ``(*B, T, d)``
            written by an :class:`ActiveRewardTransform` (outcome-only mode is fine).
        learner: the trainer's :class:`~arl_wrappers.ActiveRewardLearner`.
        update: run ``learner.update(episodes, policy_update)`` once over the batch's
            finished episodes before computing μ (skipped when there are none).
        policy_update: passed to ``learner.update``.
        reward_key: the reward entry overwritten: μ(o) at done steps, 0 elsewhere.
        done_key: the entry marking episode ends.
        outcome_key: where the outcomes are.
        return_key: where the env's own returns are (``Episode.true_return``), or None.
        id_prefix: episode id prefix (default a random one per call).

    Episodes that have not ended inside the batch get no reward here (their steps
    are 0); their end, and μ, falls into a later batch.
    """
    done = batch.get(_key(done_key))
    mask = done.reshape(*batch.batch_size, -1).any(-1)
    outcomes = batch.get(_key(outcome_key))[mask].detach().cpu().double()
    returns = None
    if return_key is not None and _key(return_key) in batch.keys(True, True):
        returns = batch.get(_key(return_key))[mask].reshape(-1).detach().cpu().double()
    prefix = id_prefix if id_prefix is not None else f"trl-{uuid.uuid4().hex[:8]}"
    positions = torch.nonzero(mask).tolist()
    episodes = [
        Episode(
            outcome=outcomes[k].numpy(),
            episode_id=f"{prefix}-{k}",
            true_return=float(returns[k]) if returns is not None else None,
            info={"index": tuple(positions[k])},
        )
        for k in range(outcomes.shape[0])
    ]
    queries: list[Query] = []
    if update and episodes:
        queries = learner.update(episodes, policy_update=policy_update)
    rewards = (
        learner.reward(outcomes.numpy()).detach().cpu().double()
        if episodes
        else torch.empty(0, dtype=torch.float64)
    )
    old = batch.get(_key(reward_key))
    new = torch.zeros_like(old)
    if episodes:
        target = new[mask]
        new[mask] = rewards.to(new).reshape(-1, *([1] * (target.ndim - 1))).expand_as(target)
    batch.set(_key(reward_key), new)
    return RelabelResult(episodes=episodes, queries=queries, rewards=rewards)
