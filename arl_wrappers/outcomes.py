"""Outcome functions: what low-dimensional vector o = φ(τ) an episode is rated by.

An outcome function maps an :class:`arl_wrappers.Trajectory` to a ``(d,)`` array; the
extractors here know their ``dim`` where they can and combine with :class:`Concat`.

Rationale and details: docs/integrations.md, "Outcome functions".

An observation extractor's ``dim`` assumes a flat (1-D) observation; the wrappers
resolve the exact length with the env's observation space (:func:`outcome_dim`), since
NumPy indexing of a ``(4, 3)`` observation with ``index=0`` picks a row of 3.

Example:
    >>> import numpy as np
    >>> from gymnasium.spaces import Box
    >>> from arl_wrappers import Trajectory
    >>> traj = Trajectory(
    ...     observations=[np.array([0.0, 1.0, 2.0]), np.array([3.0, 4.0, 5.0])],
    ...     actions=[np.array([0.5])], rewards=[-1.0], infos=[{"dist": 0.25}])
    >>> fn = Concat(FinalObservation(index=slice(1, 3)), info_sum("dist"), EpisodeLength())
    >>> fn.dim, outcome_dim(fn, Box(-10, 10, (3,))), fn(traj).tolist()
    (4, 4, [4.0, 5.0, 0.25, 1.0])
"""

from __future__ import annotations

import reprlib
import sys
from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from arl_wrappers._validation import _check_kind, check_int, is_int
from arl_wrappers.episode import Trajectory
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError

__all__ = [
    "Concat",
    "EpisodeLength",
    "Extractor",
    "FinalGoalOffset",
    "FinalObservation",
    "InfoStatistic",
    "ObservationStatistic",
    "OutcomeFn",
    "OutcomeFunction",
    "compute_outcome",
    "info_final",
    "info_mean",
    "info_sum",
    "outcome_dim",
]

Index = int | slice | Sequence[int] | None

_STATISTICS = ("final", "initial", "sum", "mean", "min", "max")


@runtime_checkable
class OutcomeFn(Protocol):
    """The protocol of an outcome function: ``(traj) -> (d,)`` numbers.

    An optional ``dim`` attribute (int, or None when unknown) states d in advance.
    """

    def __call__(self, traj: Trajectory) -> Any: ...


def _index_dim(
    index: Index, shape: tuple[int, ...] | None, where: str = "the observation"
) -> int | None:
    """Length of ``np.zeros(shape)[index].ravel()``; without ``shape``, the length on a
    flat (1-D) observation long enough for ``index`` where ``index`` alone tells it,
    else None.

    Only ``shape`` makes it exact: NumPy indexing picks whole rows of a
    multi-dimensional observation (``index=0`` on a ``(4, 3)`` observation gives 3
    numbers), and a slice is cut at the end of a shorter one.

    Raises:
        ShapeError: (naming ``index``, ``where`` and ``shape``) ``index`` does not fit
            an observation of ``shape`` (e.g. 7 on a ``(4,)`` observation).
    """
    if shape is not None:
        probe = np.zeros(shape)
        if index is None:
            return int(probe.size)
        try:
            return int(np.asarray(probe[index]).size)
        except IndexError as exc:
            raise ShapeError(
                f"index: {index!r} is out of range for {where}, of shape {shape} ({exc})"
            ) from exc
    if index is None:
        return None
    if is_int(index):
        return 1
    if isinstance(index, slice):
        start, stop, step = index.start, index.stop, index.step
        if stop is None or stop < 0 or (start is not None and start < 0) or (step or 1) < 0:
            return None  # depends on the length of the observation
        return len(range(start or 0, stop, step or 1))
    return len(index)


def _check_index(index: Index, name: str) -> Index:
    """``index`` checked: None, an int, a slice of int/None bounds with a step other
    than 0, or a sequence of ints (returned as a list).

    Bools and floats are refused (a mask ``[True, False, True]`` read as positions
    ``[1, 0, 1]``, or ``2.2`` truncated to 2, would pick other entries than NumPy's
    boolean or integer indexing), as are nested sequences, naming ``name``.
    """
    want = "None, an int, a slice or a sequence of ints"
    if index is None or is_int(index):
        return index
    if isinstance(index, slice):
        for part in ("start", "stop", "step"):
            bound = getattr(index, part)
            if bound is not None and not is_int(bound):
                raise ConfigurationError(
                    f"{name}: expected a slice of ints or None, got {part} {bound!r} in {index!r}"
                )
        if index.step == 0:
            raise ConfigurationError(f"{name}: a slice step must not be zero, got {index!r}")
        return index
    if isinstance(index, str | bytes | bool | np.bool_ | float | np.floating):
        raise ConfigurationError(f"{name}: expected {want}, got {index!r}")
    try:
        entries = list(index)  # type: ignore[arg-type]
    except TypeError as exc:
        raise ConfigurationError(f"{name}: expected {want}, got {index!r}") from exc
    for entry in entries:
        if not is_int(entry):
            raise ConfigurationError(
                f"{name}: expected a sequence of ints (positions), got the entry {entry!r} "
                f"in {index!r} (booleans and floats are not positions; for a boolean mask "
                "pass np.flatnonzero(mask))"
            )
    return [int(i) for i in entries]


def _composite_kind(space: Any) -> str | None:
    """``"Dict"``/``"Tuple"`` for a Gymnasium Dict/Tuple space, else None.

    Gymnasium is optional here: a space can only be one of its spaces when it has been
    imported.
    """
    gym_spaces = sys.modules.get("gymnasium.spaces")
    if gym_spaces is None:
        return None
    if isinstance(space, gym_spaces.Dict):
        return "Dict"
    if isinstance(space, gym_spaces.Tuple):
        return "Tuple"
    return None


def _subspace_shape(
    observation_space: Any, key: str | None, name: str = "key", who: str = "the extractor"
) -> tuple[int, ...] | None:
    """Shape of the (keyed) observation space, or None when it has none.

    A Tuple space of scalar entries (Blackjack's ``Tuple(Discrete, Discrete,
    Discrete)``) reads as a vector of one number per entry. A Dict space without a key,
    and a Dict entry or Tuple of arrays (which give no array of numbers), are refused.

    Args:
        observation_space: the env's observation space, or None.
        key: the Dict entry to read, or None for the whole observation.
        name: the argument that gave ``key`` (``"key"``, ``"achieved_key"``, ...).
        who: the extractor, for the messages.

    Raises:
        ConfigurationError: (naming ``name``) ``key`` is not a key of the space, or its
            entry is a Dict or a Tuple of arrays; (naming ``key``) a Dict space without
            ``key``; (naming ``observation_space``) a Tuple space of arrays.
    """
    if observation_space is None:
        return None
    space = observation_space
    if key is not None:
        try:
            space = observation_space[key]
        except (KeyError, TypeError) as exc:
            raise ConfigurationError(
                f"{name}: {key!r} is not a key of the observation space {observation_space}"
            ) from exc
    shape = getattr(space, "shape", None)
    if shape is not None:
        return tuple(shape)
    kind = _composite_kind(space)
    if kind is None:
        return None
    if kind == "Tuple" and all(getattr(s, "shape", None) == () for s in space.spaces):
        return (len(space.spaces),)  # a tuple of scalars reads as a vector
    if key is None and kind == "Dict":
        raise ConfigurationError(
            f"key: the observation space is a Dict (keys {sorted(space.keys())}); pass "
            f"key=... to pick the entry {who} reads"
        )
    hint = (
        "pass an outcome_fn of your own (e.g. OutcomeFunction(lambda traj: ..., dim=d)) or "
        "flatten the observations (gymnasium.wrappers.FlattenObservation inside the wrapper)"
    )
    if key is None:
        raise ConfigurationError(
            f"observation_space: {who} reads an array of numbers, but the observation "
            f"space is {space}, a Tuple whose entries are not all scalars; {hint}"
        )
    raise ConfigurationError(
        f"{name}: the observation entry {key!r} is a {kind} space ({space}), not an array "
        f"of numbers that {who} can read; {hint}"
    )


def _select(obs: Any, key: str | None, what: str, name: str = "key") -> Any:
    """The ``key`` entry of a Dict observation (or ``obs`` itself when key is None);
    errors name ``name``, the argument that gave ``key``."""
    if key is None:
        if isinstance(obs, dict):
            raise ConfigurationError(
                f"key: the {what} is a dict (keys {sorted(obs)}); pass key=... to pick one"
            )
        return obs
    if not isinstance(obs, dict) or key not in obs:
        have = sorted(obs) if isinstance(obs, dict) else type(obs).__name__
        raise ConfigurationError(f"{name}: {key!r} not found in the {what} (got {have})")
    return obs[key]


class Extractor:
    """Base class of the ready-made outcome functions.

    Attributes:
        dim: the output length d when it is known without the env, else None.
    """

    dim: int | None = None

    def __call__(self, traj: Trajectory) -> np.ndarray:
        """The outcome ``(d,)`` float64 of one episode."""
        raise NotImplementedError

    def output_dim(self, observation_space: Any = None) -> int | None:
        """d, resolved with the env's observation space where ``dim`` alone is None."""
        return self.dim


class ObservationStatistic(Extractor):
    """A statistic over the episode of an observation (or an index/slice of it).

    Args:
        index: which entries of each (flattened-by-indexing) observation to keep:
            None (all), an int, a slice, or a sequence of ints; applied with NumPy
            indexing to the observation array (e.g. ``slice(8, 10)``).
        key: for Dict observations, the entry to read (e.g. ``"achieved_goal"``).
        statistic: ``"final"`` (the last observation, the default), ``"initial"``
            (the reset observation), ``"mean"``, ``"sum"``, ``"min"`` or ``"max"``
            over the T+1 observations.

    Output: ``(d,)`` with d the size of ``obs[index]`` (a new array, not a view of the
    observation). ``dim`` is d on a flat (1-D) observation where ``index`` tells it
    (None otherwise); :meth:`output_dim` with the env's observation space is exact.

    A Tuple observation of scalars (Blackjack's) reads as a vector of its entries.

    Raises:
        ConfigurationError: (naming ``index``) bool or float entries, a slice step of
            0, or another kind of index; (naming ``statistic``) an unknown statistic.
            With the env's observation space (:meth:`output_dim`, when a wrapper is
            built): (naming ``key``) a Dict space without ``key``, an unknown key or a
            Dict entry; (naming ``observation_space``) a Tuple of arrays.
        ShapeError: (naming ``index``, with the observation space) an ``index``
            outside the observation.
    """

    def __init__(self, index: Index = None, key: str | None = None, statistic: str = "final"):
        if statistic not in _STATISTICS:
            raise ConfigurationError(f"statistic: expected one of {_STATISTICS}, got {statistic!r}")
        self.index = _check_index(index, "index")
        self.key = key
        self.statistic = statistic
        self.dim = _index_dim(self.index, None)  # on a flat observation; see output_dim

    def output_dim(self, observation_space: Any = None) -> int | None:
        """d on ``observation_space``; refuses what the space shows cannot work.

        Raises:
            ConfigurationError: (naming ``key``) a Dict space without ``key``, or a
                ``key`` that is no key of it or picks a Dict entry; (naming
                ``observation_space``) a Tuple space of arrays.
            ShapeError: (naming ``index``) ``index`` does not fit the observation.
        """
        shape = _subspace_shape(observation_space, self.key, who=type(self).__name__)
        if shape is None:
            return self.dim
        where = "the observation" if self.key is None else f"the observation entry {self.key!r}"
        return _index_dim(self.index, shape, where)

    def _take(self, obs: Any) -> np.ndarray:
        """``obs[index]`` flattened, ``(d,)`` float64: a copy, never a view of ``obs``."""
        arr = np.asarray(_select(obs, self.key, "observation"), dtype=np.float64)
        if self.index is not None:
            arr = np.asarray(arr[self.index])
        return arr.reshape(-1).copy()

    def __call__(self, traj: Trajectory) -> np.ndarray:
        observations = traj.observations
        if len(observations) == 0:
            raise ValueRangeError("traj: the trajectory holds no observations")
        if self.statistic == "final":
            return self._take(observations[-1])
        if self.statistic == "initial":
            return self._take(observations[0])
        stacked = np.stack([self._take(o) for o in observations])  # (T+1, d)
        return getattr(np, self.statistic)(stacked, axis=0)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(index={self.index!r}, key={self.key!r}, "
            f"statistic={self.statistic!r})"
        )


class FinalObservation(ObservationStatistic):
    """The final observation (or an index/slice of it): ``obs_T[index]``, ``(d,)``.

    Args:
        index: as in :class:`ObservationStatistic` (e.g. ``slice(8, 10)``: Reacher's
            fingertip-minus-target vector).
        key: the entry of a Dict observation to read.

    Example:
        >>> import numpy as np
        >>> from arl_wrappers import Trajectory
        >>> traj = Trajectory(observations=[np.zeros(4), np.arange(4.0)])
        >>> FinalObservation(index=[3, 1])(traj).tolist()
        [3.0, 1.0]
    """

    def __init__(self, index: Index = None, key: str | None = None) -> None:
        super().__init__(index=index, key=key, statistic="final")

    def __repr__(self) -> str:
        return f"FinalObservation(index={self.index!r}, key={self.key!r})"


class FinalGoalOffset(Extractor):
    """``achieved_goal − desired_goal`` of the final Dict observation, ``(d,)``.

    The natural outcome of goal-conditioned envs (Gymnasium-Robotics Fetch and
    friends): how far, and in which direction, the episode ended from its goal.

    Args:
        achieved_key: the key of the achieved goal.
        desired_key: the key of the desired goal.

    Raises:
        ConfigurationError: (naming ``achieved_key``/``desired_key``) a key that is not
            in the observation (space).
        ShapeError: (naming both keys and shapes) goals of different shapes, from the
            observation space when a wrapper is built, else when called.
    """

    def __init__(self, achieved_key: str = "achieved_goal", desired_key: str = "desired_goal"):
        self.achieved_key = achieved_key
        self.desired_key = desired_key
        self.dim = None

    def output_dim(self, observation_space: Any = None) -> int | None:
        """d on ``observation_space`` (the size of the achieved goal).

        Raises:
            ConfigurationError: (naming ``achieved_key``/``desired_key``) a key that is
                no key of the observation space, or picks no array entry.
            ShapeError: (naming both keys and shapes) the two goals' shapes differ.
        """
        who = type(self).__name__
        shape = _subspace_shape(observation_space, self.achieved_key, "achieved_key", who)
        desired = _subspace_shape(observation_space, self.desired_key, "desired_key", who)
        if shape is not None and desired is not None and shape != desired:
            raise ShapeError(self._mismatch(shape, desired))
        return None if shape is None else int(np.prod(shape))

    def _mismatch(self, achieved: tuple[int, ...], desired: tuple[int, ...]) -> str:
        return (
            f"achieved_key, desired_key: the achieved goal {self.achieved_key!r} has shape "
            f"{achieved} but the desired goal {self.desired_key!r} has shape {desired}; "
            "achieved − desired needs the same shape"
        )

    def __call__(self, traj: Trajectory) -> np.ndarray:
        final = traj.observations[-1]
        achieved = _select(final, self.achieved_key, "observation", "achieved_key")
        desired = _select(final, self.desired_key, "observation", "desired_key")
        achieved, desired = np.asarray(achieved, np.float64), np.asarray(desired, np.float64)
        if achieved.shape != desired.shape:
            raise ShapeError(self._mismatch(achieved.shape, desired.shape))
        return (achieved - desired).reshape(-1)

    def __repr__(self) -> str:
        return f"FinalGoalOffset({self.achieved_key!r}, {self.desired_key!r})"


class InfoStatistic(Extractor):
    """A statistic of a numeric ``info`` key over the episode's T step infos.

    Args:
        key: the info key (its value a number or a fixed-size array).
        statistic: ``"sum"``, ``"mean"``, ``"final"``, ``"initial"``, ``"min"`` or
            ``"max"`` over the T steps.
        dim: the value's size when it is not a scalar (default 1: a number); an int
            >= 1 (not a bool).

    Output: ``(dim,)``.

    Raises:
        ShapeError: (when called, naming ``dim``) the info value does not have ``dim``
            numbers (e.g. a 3-vector with the default ``dim=1``).

    Example:
        >>> from arl_wrappers import Trajectory
        >>> traj = Trajectory(infos=[{"cost": 1.0}, {"cost": 3.0}])
        >>> InfoStatistic("cost", "mean")(traj).tolist()
        [2.0]
    """

    def __init__(self, key: str, statistic: str = "sum", dim: int = 1) -> None:
        if statistic not in _STATISTICS:
            raise ConfigurationError(f"statistic: expected one of {_STATISTICS}, got {statistic!r}")
        self.key = key
        self.statistic = statistic
        self.dim = check_int(dim, "dim")

    def _values(self, infos: list[dict[str, Any]]) -> np.ndarray:
        """``(len(infos), dim)`` values of the key."""
        try:
            raw = [info[self.key] for info in infos]
        except KeyError:
            keys = next(sorted(i) for i in infos if self.key not in i)
            raise ConfigurationError(
                f"key: info key {self.key!r} missing from a step info (keys {keys})"
            ) from None
        values = np.asarray(raw, dtype=np.float64).reshape(len(infos), -1)
        if values.shape[1] != self.dim:
            raise ShapeError(
                f"dim: {self!r} declares {self.dim} number(s) but info key {self.key!r} "
                f"holds {values.shape[1]}; pass dim={values.shape[1]}"
            )
        return values

    def __call__(self, traj: Trajectory) -> np.ndarray:
        if not traj.infos:
            raise ValueRangeError("traj: the trajectory holds no step infos")
        if self.statistic == "final":
            return self._values(traj.infos[-1:])[0]
        if self.statistic == "initial":
            return self._values(traj.infos[:1])[0]
        return getattr(np, self.statistic)(self._values(traj.infos), axis=0)  # (dim,)

    def __repr__(self) -> str:
        return f"InfoStatistic({self.key!r}, statistic={self.statistic!r}, dim={self.dim})"


def info_sum(key: str, dim: int = 1) -> InfoStatistic:
    """Σ_t info_t[key] over the episode, ``(dim,)``."""
    return InfoStatistic(key, "sum", dim)


def info_mean(key: str, dim: int = 1) -> InfoStatistic:
    """(1/T) Σ_t info_t[key], ``(dim,)``."""
    return InfoStatistic(key, "mean", dim)


def info_final(key: str, dim: int = 1) -> InfoStatistic:
    """info_T[key] of the last step, ``(dim,)``."""
    return InfoStatistic(key, "final", dim)


class EpisodeLength(Extractor):
    """T, the number of steps of the episode, ``(1,)``."""

    dim = 1

    def __call__(self, traj: Trajectory) -> np.ndarray:
        return np.array([float(len(traj.actions))])

    def __repr__(self) -> str:
        return "EpisodeLength()"


class OutcomeFunction(Extractor):
    """A user callable over the episode record, with a stated output length.

    Args:
        fn: ``fn(traj) -> (d,)`` numbers (e.g. a function of ``traj.observations``,
            ``traj.actions`` and ``traj.infos``).
        dim: d, if known (recommended: the wrappers check it against the model).
        name: a label for error messages (default: ``fn.__name__``).

    Example:
        >>> import numpy as np
        >>> from arl_wrappers import Trajectory
        >>> energy = OutcomeFunction(lambda t: [np.sum(np.square(t.actions))], dim=1)
        >>> energy(Trajectory(actions=[np.array([1.0, 2.0])])).tolist()
        [5.0]
    """

    def __init__(self, fn: Callable[[Trajectory], Any], dim: int | None = None, name: str = ""):
        if not callable(fn):
            raise ConfigurationError(f"fn: expected a callable fn(traj), got {type(fn).__name__}")
        if dim is not None and (not isinstance(dim, int) or dim < 1):
            raise ConfigurationError(f"dim: expected None or an int >= 1, got {dim!r}")
        self.fn = fn
        self.dim = dim
        self.name = name or getattr(fn, "__name__", type(fn).__name__)

    def __call__(self, traj: Trajectory) -> np.ndarray:
        return compute_outcome(self.fn, traj, self.dim, name=self.name)

    def __repr__(self) -> str:
        return f"OutcomeFunction({self.name}, dim={self.dim})"


class Concat(Extractor):
    """Several outcome functions side by side: ``[f1(traj), f2(traj), ...]``.

    Args:
        *parts: outcome functions; ``dim`` is the sum of theirs when all are known.
    """

    def __init__(self, *parts: Callable[[Trajectory], Any]) -> None:
        if not parts:
            raise ConfigurationError("parts: expected at least one outcome function")
        for i, part in enumerate(parts):
            if not callable(part):
                raise ConfigurationError(f"parts: item {i} is not callable ({part!r})")
        self.parts = parts
        dims = [getattr(p, "dim", None) for p in parts]
        self.dim = None if any(d is None for d in dims) else int(sum(dims))  # type: ignore[arg-type]

    def output_dim(self, observation_space: Any = None) -> int | None:
        dims = [outcome_dim(p, observation_space) for p in self.parts]
        return None if any(d is None for d in dims) else int(sum(dims))  # type: ignore[arg-type]

    def __call__(self, traj: Trajectory) -> np.ndarray:
        return np.concatenate([compute_outcome(p, traj) for p in self.parts])

    def __repr__(self) -> str:
        return f"Concat({', '.join(repr(p) for p in self.parts)})"


def outcome_dim(
    outcome_fn: Callable[[Trajectory], Any], observation_space: Any = None
) -> int | None:
    """d of ``outcome_fn`` if it can be known before an episode, else None.

    Uses ``outcome_fn.output_dim(observation_space)`` when defined (the extractors
    here), else its ``dim`` attribute.
    """
    resolve = getattr(outcome_fn, "output_dim", None)
    if callable(resolve):
        return resolve(observation_space)
    dim = getattr(outcome_fn, "dim", None)
    return int(dim) if dim is not None else None


def compute_outcome(
    outcome_fn: Callable[[Trajectory], Any],
    traj: Trajectory,
    dim: int | None = None,
    name: str | None = None,
) -> np.ndarray:
    """``outcome_fn(traj)`` as a checked finite float64 vector ``(d,)``.

    Args:
        outcome_fn: the outcome function.
        traj: the episode's record.
        dim: the expected length d, or None to accept any length ≥ 1.
        name: how to call the function in error messages (default its repr/name).

    Raises:
        ShapeError: the output is not a vector of length ``dim``.
        ValueRangeError: the output holds NaN/inf or is not numeric (strings such as
            ``"2.5"`` and None included).
    """
    label = name or getattr(outcome_fn, "__name__", None) or repr(outcome_fn)
    value = outcome_fn(traj)
    try:  # text ("2.5") would parse, None become NaN, complex lose its imaginary part
        _check_kind(value, "outcome_fn")
    except ValueRangeError as exc:
        raise ValueRangeError(
            f"outcome_fn: {label} returned {reprlib.repr(value)}, expected numbers"
        ) from exc
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueRangeError(
            f"outcome_fn: {label} returned {type(value).__name__}, expected numbers"
        ) from exc
    if out.ndim == 0:
        out = out.reshape(1)
    if out.ndim != 1 or out.shape[0] == 0:
        raise ShapeError(f"outcome_fn: {label} returned shape {out.shape}, expected (d,)")
    if dim is not None and out.shape[0] != dim:
        raise ShapeError(f"outcome_fn: {label} returned shape {out.shape}, expected ({dim},)")
    if not np.all(np.isfinite(out)):
        raise ValueRangeError(f"outcome_fn: {label} returned non-finite values {out}")
    return out
