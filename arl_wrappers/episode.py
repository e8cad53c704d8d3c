"""The episode record that flows from the env to the learner.

An :class:`Episode` is what an integration hands to
:meth:`arl_wrappers.ActiveRewardLearner.update`: the low-dimensional outcome
vector the reward model sees, an id, the env's own return when it is known (for
monitoring only — it never reaches the reward model), and what is needed to show
the episode to a human again (a :class:`Replay` handle and, optionally, the
recorded :class:`Trajectory`).
"""

from __future__ import annotations

import itertools
import os
import uuid
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np

from arl_wrappers._validation import as_vector, check_finite_scalar
from arl_wrappers.errors import ShapeError, ValueRangeError

__all__ = ["EPISODE_KEY", "Episode", "Replay", "Trajectory"]

#: the ``info`` key under which a finished episode's :class:`Episode` record travels
#: from the env (``OutcomeWrapper``) to the integrations (SB3 callback, TorchRL).
EPISODE_KEY = "arl_episode"

_counter = itertools.count()


def new_episode_id() -> str:
    """pid, a process-local counter and 32 random bits: unique across workers and runs."""
    return f"{os.getpid()}-{next(_counter)}-{uuid.uuid4().hex[:8]}"


@dataclass
class Trajectory:
    """What happened in one episode, step by step.

    Attributes:
        observations: ``T+1`` observations (the reset observation first).
        actions: ``T`` actions.
        rewards: ``(T,)`` the env's own rewards.
        infos: ``T`` info dicts, one per step.
    """

    observations: list[Any] = field(default_factory=list)
    actions: list[Any] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class Replay:
    """How to re-simulate an episode in a fresh env.

    Attributes:
        seed: the seed passed to ``env.reset(seed=...)``, or None.
        actions: ``T`` actions in the order they were taken.
        initial_state: optional simulator state (e.g. MuJoCo ``qpos``/``qvel``) to
            restore after the reset, for envs whose reset is not seedable.
        env_id: optional registered id of the env that produced the episode.
        reset_options: the ``options`` passed to ``env.reset``.
        env_kwargs: the ``gym.make`` keywords the env was made with (its
            ``env.spec.kwargs`` without ``render_mode``, plus ``max_episode_steps``
            when its time limit is not the registered one), or None when they are not
            known (a handle made by hand or by an older version). The default replay
            factory makes the env with them.
        env_wrappers: the Gymnasium wrappers between ``gym.make``'s env and the
            recorder (``env.spec.additional_wrappers``: ``WrapperSpec`` s, e.g. a
            ``RescaleAction``), which the default replay factory applies again; None
            when there are none, or when one cannot be made again from its spec.
    """

    seed: int | None = None
    actions: list[Any] = field(default_factory=list)
    initial_state: Any = None
    env_id: str | None = None
    reset_options: dict[str, Any] | None = None
    env_kwargs: dict[str, Any] | None = None
    env_wrappers: tuple[Any, ...] | None = None


def as_steps(steps: Any, name: str) -> np.ndarray:
    """``steps`` as a finite float64 ``(T >= 1, p >= 1)`` array; errors name ``name``."""
    try:
        arr = np.array(steps, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueRangeError(f"{name}: expected a (T, p) array of numbers: {exc}") from exc
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ShapeError(f"{name}: expected shape (T >= 1, p >= 1), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueRangeError(f"{name}: expected finite values, got NaN/inf entries")
    return arr


@dataclass
class Episode:
    """One finished episode as the reward learner sees it.

    Attributes:
        outcome: ``(d,)`` float64 outcome vector o = φ(τ) (a copy of the array given).
        episode_id: unique id (a string); generated when not given (``ep-`` + pid, a
            counter and 32 random bits: unique across processes, e.g. a resumed run
            or workers).
        true_return: the env's own return (monitoring only), or None.
        trajectory: the recorded :class:`Trajectory`, or None.
        replay: a :class:`Replay` handle, or None.
        info: free-form metadata (iteration, env index, ...).
        steps: ``(T, p)`` float64 per-step features ψ_t (what a
            :class:`~arl_wrappers.StepRewardModel` is rated on), or None.

    Equality (``==``) compares the content, not the label: two records of the same
    class are equal when every field but ``episode_id`` is equal (arrays element-wise
    and exactly, NaN equal to NaN; the trajectory, replay and info recursively). So a
    seeded re-run of an episode equals the first run although each record gets a new
    id (Gymnasium's ``check_env`` compares the step infos of two seeded runs). Code
    that needs *the same* episode compares ids (the learner and the stores do) or
    ``is``. Records stay unhashable, as dataclasses with ``eq``.
    """

    outcome: np.ndarray
    episode_id: str | None = None
    true_return: float | None = None
    trajectory: Trajectory | None = None
    replay: Replay | None = None
    info: dict[str, Any] = field(default_factory=dict)
    steps: np.ndarray | None = None

    def __post_init__(self) -> None:
        # a copy (as ``steps``): the record must not share memory with the caller's
        # array (a reused buffer would rewrite earlier episodes)
        self.outcome = as_vector(self.outcome, "outcome").copy()
        if self.steps is not None:
            self.steps = as_steps(self.steps, "steps")
        if self.episode_id is None:
            self.episode_id = f"ep-{new_episode_id()}"  # unique across processes
        elif not isinstance(self.episode_id, str) or not self.episode_id:
            raise ValueRangeError(
                f"episode_id: expected a non-empty string, got {self.episode_id!r}"
            )
        if self.true_return is not None:
            self.true_return = check_finite_scalar(self.true_return, "true_return")

    def __eq__(self, other: object) -> bool:
        """Same class and equal content, ``episode_id`` aside (see the class docstring)."""
        if other.__class__ is not self.__class__:
            return NotImplemented
        assert isinstance(other, Episode)
        return all(
            _same(getattr(self, f.name), getattr(other, f.name))
            for f in fields(self)
            if f.name != "episode_id"
        )

    @property
    def outcome_dim(self) -> int:
        """Length d of the outcome vector."""
        return int(self.outcome.shape[0])


def _same(a: Any, b: Any) -> bool:
    """Exact equality of record content: arrays element-wise (NaN == NaN), dicts,
    lists, tuples and dataclasses (Trajectory, Replay) recursively, anything else by
    ``==`` (an ``==`` that raises or gives no single truth value counts as unequal)."""
    if a is b:
        return True
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        if a.shape != b.shape or a.dtype != b.dtype:
            return False
        if a.dtype == object:
            return all(_same(x, y) for x, y in zip(a.ravel(), b.ravel(), strict=True))
        return bool(np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    containers = (dict, list, tuple)
    if isinstance(a, containers) or isinstance(b, containers) or is_dataclass(a):
        if type(a) is not type(b):
            return False
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
        if isinstance(a, list | tuple):
            return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
        if not isinstance(a, type):  # a dataclass instance: field by field
            return all(_same(getattr(a, f.name), getattr(b, f.name)) for f in fields(a))
    try:
        return bool(a == b)
    except (TypeError, ValueError):
        return False
