"""Who answers the learner's queries: the oracle base classes and ready-made oracles.

:class:`Oracle` rates one episode, :class:`ComparisonOracle` compares two; both
carry the no-op hooks of :class:`OracleHooks` that the learner reads. Provided:
:class:`NoisyOracle` (the paper's programmed expert), :class:`ConsoleOracle` (a
person at a terminal), :class:`RaterPanel` and the simulated imperfect raters
sharing :class:`SimulatedRater`. Vocabulary, hooks and design: ``docs/oracles.md``.

Example:
    >>> import numpy as np
    >>> from arl_wrappers import Episode
    >>> from arl_wrappers.oracle import NoisyOracle
    >>> oracle = NoisyOracle(lambda ep: -float(np.sum(ep.outcome**2)), noise_std=0.0)
    >>> oracle.rate(Episode(outcome=[1.0, 2.0], episode_id="e0"))
    -5.0
"""

from __future__ import annotations

import math
from abc import ABCMeta, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import NotImplementedType
from typing import TYPE_CHECKING, Any

import numpy as np

from arl_wrappers._state import (
    check_state_keys,
    load_all_or_nothing,
    load_nested,
    load_numpy_rng,
    nested_state,
    numpy_rng_state,
)
from arl_wrappers._validation import (
    as_vector,
    check_finite_scalar,
    check_flag,
    check_int,
    check_name,
    check_positive,
    check_probability,
    check_range,
    parse_decimal,
)
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError

if TYPE_CHECKING:
    from arl_wrappers.store import RatingStore

__all__ = [
    "BiasedRater",
    "ComparisonOracle",
    "ConsoleOracle",
    "GaussianRater",
    "MistakeRater",
    "MyopicRater",
    "NoisyOracle",
    "Oracle",
    "OracleHooks",
    "QuantizedRater",
    "SimulatedRater",
    "RaterPanel",
    "SkippingRater",
    "as_oracle",
    "can_compare",
    "can_rate",
    "check_answer_range",
    "describe_episode",
    "rater_name",
]

RewardFn = Callable[[Episode], float]
SeedLike = int | np.random.Generator | None


class OracleHooks:
    """What :class:`~arl_wrappers.ActiveRewardLearner` reads from an oracle besides
    its answers, with defaults that do nothing.

    Subclass :class:`Oracle` (it rates) and/or :class:`ComparisonOracle` (it
    compares), not this class, and override a hook only when the oracle uses it.

    Attributes:
        name: the ``rater`` label of its answers; None (default): the class name
            (see :func:`rater_name`).
        store: the :class:`~arl_wrappers.store.RatingStore` the oracle itself writes
            its answers to, if any (default None).
        stores_ratings: True when ``rate`` commits each rating to :attr:`store`
            before returning it; the learner then calls ``rate(episode,
            metadata={"iteration": ..., "score": ...})`` and does not store the
            rating again (default False).
        stores_comparisons: the same for ``compare`` (default False).
        last_rater: the name of whoever gave the latest answer, when several people
            answer through one oracle; None (default): :func:`rater_name`.

    :meth:`resume_state` / :meth:`load_resume_state` carry the oracle's running state (a simulated
    rater's random generator, a panel's turn) that the learner keeps in the store's
    progress record, so that a resumed run gets the answers the run that never
    stopped would have got; a person (``ConsoleOracle``, ``WebOracle``) has none.
    """

    name: str | None = None
    store: RatingStore | None = None
    stores_ratings: bool = False
    stores_comparisons: bool = False
    last_rater: str | None = None

    def attach(self, learner: Any) -> None:
        """Called once by the learner at its construction, with the learner itself
        (e.g. to share its store and model). Does nothing by default."""
        return None

    def resume_state(self) -> dict[str, np.ndarray]:
        """The running state a resumed run needs to go on as this one: names
        (identifiers, or identifiers joined by ``/``) to numeric arrays, read without
        drawing. Kept under ``oracle/`` in the progress record. Default: ``{}``."""
        return {}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore a :meth:`resume_state` of an oracle like this one (checked first: a refused
        state changes nothing). Does nothing by default.

        Raises:
            ValueRangeError: (naming ``state``) keys or values that do not fit.
        """
        return None


_MISSING = object()


def _answers(klass: type, method: str) -> bool | NotImplementedType:
    """Structural test of ``klass`` for ``__subclasshook__``: True when it has a
    callable ``method``, False when ``method`` is set to something else (``None``),
    NotImplemented (ordinary subclass check) when it has none."""
    value = getattr(klass, method, _MISSING)
    if value is _MISSING:
        return NotImplemented
    return callable(value)


class Oracle(OracleHooks, metaclass=ABCMeta):
    """Base of the oracles that rate episodes: subclass it and define :meth:`rate`.

    ``isinstance(x, Oracle)`` is structural (as for :mod:`collections.abc`): it is
    True for any object whose class has a callable ``rate``, inherited or not. The
    learner also takes such duck-typed oracles; it gives them the defaults of
    :class:`OracleHooks` for the hooks they lack (:func:`as_oracle`).
    """

    @classmethod
    def __subclasshook__(cls, klass: type) -> bool | NotImplementedType:
        if cls is Oracle:
            return _answers(klass, "rate")
        return NotImplemented

    @abstractmethod
    def rate(self, episode: Episode) -> float | None:
        """Rate one episode: a finite float in rating units, or None (skipped)."""
        raise NotImplementedError(f"{type(self).__name__}.rate: an Oracle must define rate")


class ComparisonOracle(OracleHooks, metaclass=ABCMeta):
    """Base of the oracles that compare two episodes: define :meth:`compare`.

    ``compare(episode_a, episode_b)`` returns 1.0 when a is preferred, 0.0 when b
    is, 0.5 when they are equal, or None when the comparison is skipped. An oracle
    that also rates inherits both bases (as :class:`SimulatedRater` does).
    ``isinstance(x, ComparisonOracle)`` is structural, as for :class:`Oracle`; test
    an object with :func:`can_compare`.
    """

    @classmethod
    def __subclasshook__(cls, klass: type) -> bool | NotImplementedType:
        if cls is ComparisonOracle:
            return _answers(klass, "compare")
        return NotImplemented

    @abstractmethod
    def compare(self, episode_a: Episode, episode_b: Episode) -> float | None:
        """Compare two episodes: 1.0 (a preferred), 0.0 (b), 0.5 (equal), None (skipped)."""
        raise NotImplementedError(
            f"{type(self).__name__}.compare: a ComparisonOracle must define compare"
        )


def can_rate(oracle: Any) -> bool:
    """Whether ``oracle`` answers ratings: it has a callable ``rate``."""
    return callable(getattr(oracle, "rate", None))


def can_compare(oracle: Any) -> bool:
    """Whether ``oracle`` answers comparisons: it has a callable ``compare`` (a
    :class:`RaterPanel`: every one of its raters has)."""
    if isinstance(oracle, RaterPanel):
        return all(can_compare(member) for member in oracle.raters)
    return callable(getattr(oracle, "compare", None))


def _answer_bounds(oracle: Any) -> list[tuple[str, float, float]]:
    """``(rater, low, high)``: the interval each rating of ``oracle`` is known to lie in.

    Read from ``rating_range`` where it bounds the answers: a :class:`ConsoleOracle`'s
    (None: any finite number), a ``WebOracle``'s or any other oracle's that is no
    :class:`SimulatedRater` (the range of the answers it accepts from a person); a
    simulated rater's only when it clips into it (``clip=True``) or rounds to its grid
    (:class:`QuantizedRater`): otherwise its noisy ratings (and :class:`MistakeRater`'s
    mirrored slips) may leave it. A :class:`RaterPanel`: each rater's. Unknown: none.
    """
    if isinstance(oracle, RaterPanel):
        return [b for member in oracle.raters for b in _answer_bounds(member)]
    if isinstance(oracle, ConsoleOracle) and oracle.rating_range is None:
        return [(rater_name(oracle), -np.inf, np.inf)]
    if isinstance(oracle, SimulatedRater) and not (
        oracle.clip or isinstance(oracle, QuantizedRater)
    ):
        return []
    try:
        bounds = check_range(getattr(oracle, "rating_range", None), "rating_range")
    except ValueRangeError:  # not a (low, high) pair: says nothing about the answers
        return []
    return [] if bounds is None else [(rater_name(oracle), *bounds)]


def check_answer_range(oracle: Any, rating_range: tuple[float, float] | None) -> None:
    """Refuse, naming ``oracle``, an oracle whose ratings may fall outside a rating
    store's ``rating_range`` (None: no check): the store would refuse such an answer
    after the person gave it. Which oracles' ranges are known: :func:`_answer_bounds`.

    Raises:
        ConfigurationError: (naming ``oracle``) a known answer range is not inside
            ``rating_range``.
    """
    if rating_range is None:
        return
    low, high = rating_range
    for who, a, b in _answer_bounds(oracle):
        if a < low or b > high:
            raise ConfigurationError(
                f"oracle: {who!r} answers ratings in [{a:g}, {b:g}], not inside the rating "
                f"store's rating_range [{low:g}, {high:g}], which would refuse the rest; "
                "give the oracle a rating_range inside the store's"
            )


class _DuckOracle(OracleHooks):
    """A duck-typed oracle (one that does not inherit :class:`OracleHooks`) seen
    through the hooks: its own ``rate``, ``compare`` and hooks where it has them, the
    defaults of :class:`OracleHooks` where it has not. Read live, on every use (an
    oracle may change ``last_rater`` or ``store`` as it goes)."""

    def __init__(self, oracle: Any) -> None:
        self.oracle = oracle

    def _hook(self, hook: str) -> Any:
        return getattr(self.oracle, hook, getattr(OracleHooks, hook))

    @property
    def name(self) -> str | None:
        return self._hook("name")

    @property
    def store(self) -> RatingStore | None:
        return self._hook("store")

    @property
    def stores_ratings(self) -> bool:
        return bool(self._hook("stores_ratings"))

    @property
    def stores_comparisons(self) -> bool:
        return bool(self._hook("stores_comparisons"))

    @property
    def last_rater(self) -> str | None:
        return self._hook("last_rater")

    def attach(self, learner: Any) -> None:
        attach = getattr(self.oracle, "attach", None)
        if callable(attach):
            attach(learner)

    def resume_state(self) -> dict[str, np.ndarray]:
        get = getattr(self.oracle, "resume_state", None)
        return dict(get()) if callable(get) else {}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        load = getattr(self.oracle, "load_resume_state", None)
        if callable(load):
            load(state)
        elif state:
            raise ValueRangeError(f"state: the oracle keeps no state, got the keys {sorted(state)}")

    def rate(self, episode: Episode, **kwargs: Any) -> float | None:
        return self.oracle.rate(episode, **kwargs)

    def compare(self, episode_a: Episode, episode_b: Episode, **kwargs: Any) -> float | None:
        return self.oracle.compare(episode_a, episode_b, **kwargs)


def as_oracle(oracle: Any) -> OracleHooks:
    """``oracle`` as an object with every hook of :class:`OracleHooks`.

    An oracle inheriting :class:`Oracle` or :class:`ComparisonOracle` is returned as
    it is; a duck-typed one (a class with just ``rate``) is wrapped in a view that
    forwards ``rate``/``compare`` and gives each missing hook its no-op default.
    The one place where hooks are looked up by name.
    """
    return oracle if isinstance(oracle, OracleHooks) else _DuckOracle(oracle)


def _label_of(value_a: float, value_b: float) -> float:
    """The label of two perceived values: 1.0 if ``value_a`` is larger, 0.0 if
    smaller, 0.5 if exactly equal."""
    if value_a > value_b:
        return 1.0
    if value_a < value_b:
        return 0.0
    return 0.5


def rater_name(oracle: Any) -> str:
    """The ``rater`` label of an oracle: its ``name`` attribute, else its class name."""
    name = getattr(oracle, "name", None)
    return name if isinstance(name, str) and name else type(oracle).__name__


def _format_vector(vec: np.ndarray) -> str:
    return "[" + ", ".join(f"{float(x):.6g}" for x in vec) + "]"


def describe_episode(episode: Episode, video_path: str | Path | None = None) -> str:
    """A short multi-line text summary of an episode, for showing it to a rater.

    Lists the episode id, the outcome vector ``(d,)`` (6 significant digits), the
    env's own return when known, and ``video_path`` when given.
    """
    lines = [
        f"Episode {episode.episode_id}",
        f"  outcome (d={episode.outcome.shape[0]}): {_format_vector(episode.outcome)}",
    ]
    if episode.true_return is not None:
        lines.append(f"  true return: {episode.true_return:.6g}")
    if video_path is not None:
        lines.append(f"  video: {video_path}")
    return "\n".join(lines)


def _check_reward(value: Any) -> float:
    """A value returned by ``reward_fn(episode)`` as a finite float (errors name it)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueRangeError(
            f"reward_fn: expected a finite number from reward_fn(episode), got {value!r}"
        ) from exc
    if arr.size != 1 or not np.isfinite(arr).all():
        raise ValueRangeError(
            f"reward_fn: expected a finite number from reward_fn(episode), got {value!r}"
        )
    return float(arr.reshape(()))


def _finite_return(value: float, episode: Episode) -> float:
    """A return summed from finite per-step rewards, refused (naming ``step rewards``)
    when the sum overflows the float range."""
    if not math.isfinite(value):
        raise ValueRangeError(
            f"step rewards: the per-step rewards of episode {episode.episode_id!r} are finite "
            f"but their (weighted) sum is {value}: it overflows the float range"
        )
    return value


def _step_rewards(
    episode: Episode, step_reward_fn: Callable[[Episode], Any] | None, owner: str
) -> np.ndarray:
    """Per-step rewards ``(T >= 1,)`` of ``episode``: ``step_reward_fn(episode)``, or
    ``episode.trajectory.rewards`` when it is None; ``owner`` names the caller.

    Raises:
        ShapeError: (naming ``step_reward_fn``) it returned a single number (0-d), e.g.
            an episode's return, not the ``(T,)`` per-step rewards.
    """
    if step_reward_fn is not None:
        raw = step_reward_fn(episode)
        as_vector(raw, "step rewards", allow_empty=True)  # numbers (not None, not text)
        if np.ndim(raw) == 0:
            raise ShapeError(
                f"step_reward_fn: expected (T,) per-step rewards from step_reward_fn(episode), "
                f"got a single number {raw!r} (for {owner}; a return per episode is a "
                "reward_fn, not a step_reward_fn)"
            )
    else:
        if episode.trajectory is None:
            raise ValueRangeError(
                f"episode: {owner} needs episode.trajectory (per-step rewards) or a "
                f"step_reward_fn; episode {episode.episode_id!r} has no trajectory"
            )
        raw = episode.trajectory.rewards
    rewards = as_vector(raw, "step rewards", allow_empty=True)
    if rewards.shape[0] == 0:
        raise ValueRangeError(f"episode: episode {episode.episode_id!r} has no steps to rate")
    return rewards


def _myopic_weights(n_steps: int, gamma: float) -> np.ndarray:
    """Step weights ``w_t = γ^(T−1−t)``, shape ``(T,)``: the last step weighs 1."""
    return gamma ** np.arange(n_steps - 1, -1, -1, dtype=np.float64)


def _make_rng(seed: SeedLike) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
        raise ConfigurationError(
            f"seed: expected an int, a numpy Generator or None, got {type(seed).__name__}"
        )
    try:
        return np.random.default_rng(seed)
    except ValueError as exc:
        raise ConfigurationError(f"seed: {exc}") from exc


class SimulatedRater(Oracle, ComparisonOracle):
    """Base of the programmed raters: perceive a value, add noise, respond.

    ``rate(episode)`` computes :meth:`perceive` (the noiseless value the rater sees;
    by default ``reward_fn(episode)``), then :meth:`_respond`, which by default adds
    N(0, ``noise_std``²) noise and, with ``clip``, clips into ``rating_range``.
    Subclasses change one of these two steps. ``compare(a, b)`` compares the two
    ratings the rater gives (see :meth:`compare`).

    Args:
        reward_fn: ``reward_fn(episode) -> float``, the rater's notion of the true
            value of an episode; must return a finite number.
        noise_std: standard deviation of the additive Gaussian rating noise, in
            rating units (>= 0; 0 is noiseless). β = noise_std² in the paper.
        seed: int, a ``np.random.Generator`` (used as is, shared), or None (fresh
            entropy). All randomness comes from this generator (attribute ``rng``).
        rating_range: optional ``(low, high)`` of valid ratings.
        clip: clip ratings into ``rating_range`` (requires one). With ``clip=False``
            ratings outside the range are returned as they are — a
            :class:`~arl_wrappers.store.RatingStore` with the same range would then
            reject them.
        name: the ``rater`` label, a non-empty string; None: the class name.

    Raises:
        ConfigurationError: ``reward_fn`` not callable, bad ``seed``, ``clip``
            without ``rating_range``, or ``name`` not a non-empty string or None.
        ValueRangeError: ``noise_std`` negative or not finite, bad ``rating_range``.
    """

    def __init__(
        self,
        reward_fn: RewardFn,
        noise_std: float = 0.0,
        seed: SeedLike = None,
        rating_range: Sequence[float] | None = None,
        clip: bool = False,
        *,
        name: str | None = None,
    ) -> None:
        if not callable(reward_fn):
            raise ConfigurationError(
                "reward_fn: expected a callable reward_fn(episode) -> float, "
                f"got {type(reward_fn).__name__}"
            )
        self.reward_fn = reward_fn
        self.noise_std = check_positive(noise_std, "noise_std", strict=False)
        self.rating_range: tuple[float, float] | None = check_range(rating_range, "rating_range")
        clip = check_flag(clip, "clip")
        if clip and self.rating_range is None:
            raise ConfigurationError("clip: clip=True needs a rating_range")
        self.clip = clip
        self.rng = _make_rng(seed)
        self.name = check_name(name) or type(self).__name__

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, noise_std={self.noise_std})"

    def perceive(self, episode: Episode) -> float:
        """The noiseless value the rater assigns to ``episode`` (``reward_fn``'s)."""
        return _check_reward(self.reward_fn(episode))

    def rate(self, episode: Episode) -> float | None:
        """Rate one episode (None: skipped)."""
        return self._respond(self.perceive(episode))

    def compare(self, episode_a: Episode, episode_b: Episode) -> float | None:
        """Compare two episodes through their ratings: 1.0, 0.0, 0.5 or None.

        Rates ``episode_a`` then ``episode_b`` with :meth:`rate` (same random
        stream, one noise draw each), and answers 1.0 when a's rating is higher,
        0.0 when lower, 0.5 only when the two are exactly equal, None when either
        is skipped. For :class:`NoisyOracle` (noise σ > 0, no clipping) this is
        Thurstone's model, P(a ≻ b) = Φ((r_a − r_b) / (√2 σ)); clipped or
        quantized ratings can tie, and then answer 0.5.
        """
        rating_a = self.rate(episode_a)
        rating_b = self.rate(episode_b)
        if rating_a is None or rating_b is None:
            return None
        return _label_of(rating_a, rating_b)

    def _noisy(self, value: float) -> float:
        """``value`` plus one N(0, noise_std²) draw (no draw when noise_std is 0)."""
        if self.noise_std > 0:
            return value + float(self.rng.normal(0.0, self.noise_std))
        return value

    def _finish(self, value: float) -> float:
        """Last step of a rating: clip into the range when ``clip`` is set."""
        if self.clip and self.rating_range is not None:
            low, high = self.rating_range
            value = min(max(value, low), high)
        return float(value)

    def _respond(self, value: float) -> float | None:
        """Turn the perceived value into the rating given (default: noise, clip)."""
        return self._finish(self._noisy(value))

    def resume_state(self) -> dict[str, np.ndarray]:
        """``{"rng": (n,) uint8}``: the state of :attr:`rng` (a generator given as
        ``seed`` and shared with others is saved, and restored, all the same)."""
        return {"rng": numpy_rng_state(self.rng)}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        check_state_keys(state, ["rng"])
        load_numpy_rng(self.rng, state["rng"], "state['rng']")


class NoisyOracle(SimulatedRater):
    """The paper's programmed expert: ``reward_fn(episode) + N(0, noise_std²)``.

    Same arguments as :class:`SimulatedRater`; only the default ``noise_std`` (20,
    in rating units) differs. With ``clip=False`` and a ``rating_range``, noisy
    ratings outside the range are still returned.
    :data:`GaussianRater` is another name of this class (B-Pref-style).

    Example:
        >>> from arl_wrappers import Episode
        >>> oracle = NoisyOracle(lambda ep: 100.0, noise_std=20.0, seed=0)
        >>> round(oracle.rate(Episode(outcome=[0.0])), 3)
        102.515
    """

    def __init__(
        self,
        reward_fn: RewardFn,
        noise_std: float = 20.0,
        seed: SeedLike = None,
        rating_range: Sequence[float] | None = None,
        clip: bool = False,
        *,
        name: str | None = None,
    ) -> None:
        super().__init__(reward_fn, noise_std, seed, rating_range, clip, name=name)


#: An alias of :class:`NoisyOracle` (one class, two names), kept for the scripts
#: that use it: the name of B-Pref's "stochastic" teacher, for numeric ratings.
GaussianRater = NoisyOracle


class MyopicRater(SimulatedRater):
    """Weighs recent steps more: rating = Σ_t γ^(T−1−t) r_t (+ noise).

    The last step has weight 1, the one before γ, and so on, over the episode's
    ``T`` per-step rewards ``r`` (like B-Pref's myopic teacher).

    Args:
        step_reward_fn: ``step_reward_fn(episode) -> (T,)`` per-step rewards; None
            uses ``episode.trajectory.rewards`` (the env's own rewards).
        gamma: discount of older steps, in (0, 1]; 1 gives the plain return.
        normalize: rescale to the return's scale: ``T · Σ_t w_t r_t / Σ_t w_t``
            (a constant per-step reward r then rates ``T·r`` for every γ).
        noise_std, seed, rating_range, clip, name: as in :class:`SimulatedRater`.

    Raises:
        ValueRangeError: (from ``rate``, naming ``episode``) the episode has no
            trajectory or no steps while ``step_reward_fn`` is None; (naming
            ``step rewards``) non-finite per-step rewards.
    """

    def __init__(
        self,
        step_reward_fn: Callable[[Episode], Any] | None = None,
        gamma: float = 0.9,
        *,
        normalize: bool = False,
        noise_std: float = 0.0,
        seed: SeedLike = None,
        rating_range: Sequence[float] | None = None,
        clip: bool = False,
        name: str | None = None,
    ) -> None:
        if step_reward_fn is not None and not callable(step_reward_fn):
            raise ConfigurationError(
                "step_reward_fn: expected a callable step_reward_fn(episode) -> (T,) "
                f"or None, got {type(step_reward_fn).__name__}"
            )
        gamma = check_finite_scalar(gamma, "gamma")
        if not 0 < gamma <= 1:
            raise ValueRangeError(f"gamma: expected a number in (0, 1], got {gamma}")
        self.gamma = gamma
        self.step_reward_fn = step_reward_fn
        self.normalize = check_flag(normalize, "normalize")
        super().__init__(self._discounted_return, noise_std, seed, rating_range, clip, name=name)

    def step_rewards(self, episode: Episode) -> np.ndarray:
        """The episode's per-step rewards, ``(T,)`` float64."""
        return _step_rewards(episode, self.step_reward_fn, "MyopicRater")

    def weights(self, n_steps: int) -> np.ndarray:
        """Step weights ``w_t = γ^(T−1−t)``, shape ``(T,)`` for ``T = n_steps``."""
        return _myopic_weights(n_steps, self.gamma)

    def _discounted_return(self, episode: Episode) -> float:
        rewards = self.step_rewards(episode)
        w = self.weights(rewards.shape[0])
        value = float(w @ rewards)
        if self.normalize:
            value *= rewards.shape[0] / float(w.sum())
        return _finite_return(value, episode)


class SkippingRater(SimulatedRater):
    """Skips (returns None) episodes whose noiseless value is below ``skip_below``.

    Like B-Pref's skip teacher: the decision uses the perceived value *before*
    noise, so the same episode is always skipped or always rated.

    Args:
        reward_fn: as in :class:`SimulatedRater`.
        skip_below: threshold in rating units; values ``< skip_below`` are skipped.
        noise_std, seed, rating_range, clip, name: as in :class:`SimulatedRater`.
    """

    def __init__(
        self,
        reward_fn: RewardFn,
        skip_below: float,
        *,
        noise_std: float = 0.0,
        seed: SeedLike = None,
        rating_range: Sequence[float] | None = None,
        clip: bool = False,
        name: str | None = None,
    ) -> None:
        super().__init__(reward_fn, noise_std, seed, rating_range, clip, name=name)
        self.skip_below = check_finite_scalar(skip_below, "skip_below")

    def _respond(self, value: float) -> float | None:
        if value < self.skip_below:
            return None
        return super()._respond(value)


class MistakeRater(SimulatedRater):
    """With probability ``mistake_prob`` gives a wrong rating.

    Each call first computes the ordinary (noisy) rating ``y``, then flips a coin:
    with probability ``mistake_prob`` the rating is replaced by

    - ``mode="uniform"`` (default): a uniform draw from ``[low, high]``, unrelated to
      the episode;
    - ``mode="mirror"``: ``y`` mirrored about the middle of the range,
      ``low + high − y`` (good episodes rated bad and vice versa, like B-Pref's
      mistake teacher flipping a preference).

    Args:
        reward_fn: as in :class:`SimulatedRater`.
        mistake_prob: probability of a mistake, in [0, 1].
        rating_range: ``(low, high)``, required.
        mode: ``"uniform"`` or ``"mirror"``.
        noise_std, seed, clip, name: as in :class:`SimulatedRater`.
    """

    _MODES = ("uniform", "mirror")

    def __init__(
        self,
        reward_fn: RewardFn,
        mistake_prob: float,
        rating_range: Sequence[float],
        *,
        mode: str = "uniform",
        noise_std: float = 0.0,
        seed: SeedLike = None,
        clip: bool = False,
        name: str | None = None,
    ) -> None:
        if rating_range is None:
            raise ConfigurationError("rating_range: MistakeRater needs a (low, high) range")
        if mode not in self._MODES:
            raise ConfigurationError(f"mode: expected one of {self._MODES}, got {mode!r}")
        super().__init__(reward_fn, noise_std, seed, rating_range, clip, name=name)
        self.mistake_prob = check_probability(mistake_prob, "mistake_prob", open_interval=False)
        self.mode = mode

    def _respond(self, value: float) -> float | None:
        assert self.rating_range is not None
        low, high = self.rating_range
        rating = self._noisy(value)
        if self.rng.random() < self.mistake_prob:
            if self.mode == "uniform":
                rating = float(self.rng.uniform(low, high))
            else:
                rating = low + high - rating
        return self._finish(rating)


class QuantizedRater(SimulatedRater):
    """Answers on a scale of ``levels`` evenly spaced values (like a 1–5 star scale).

    The (noisy) rating is rounded to the nearest of ``np.linspace(low, high,
    levels)`` (attribute ``grid``); values outside the range go to the nearest end.

    Args:
        reward_fn: as in :class:`SimulatedRater`.
        levels: number of grid values, an int >= 2.
        rating_range: ``(low, high)``, the first and last grid value.
        noise_std, seed, name: as in :class:`SimulatedRater`.
    """

    def __init__(
        self,
        reward_fn: RewardFn,
        levels: int,
        rating_range: Sequence[float],
        *,
        noise_std: float = 0.0,
        seed: SeedLike = None,
        name: str | None = None,
    ) -> None:
        if rating_range is None:
            raise ConfigurationError("rating_range: QuantizedRater needs a (low, high) range")
        levels = check_int(levels, "levels", 2, error=ValueRangeError)
        super().__init__(reward_fn, noise_std, seed, rating_range, False, name=name)
        assert self.rating_range is not None
        self.levels = levels
        self.grid = np.linspace(*self.rating_range, self.levels)

    def _finish(self, value: float) -> float:
        return float(self.grid[int(np.argmin(np.abs(self.grid - value)))])


class BiasedRater(SimulatedRater):
    """A systematically biased rater: ``scale · reward_fn(episode) + offset`` (+ noise).

    Args:
        reward_fn: as in :class:`SimulatedRater`.
        scale: multiplicative bias a (finite; negative inverts the order).
        offset: additive bias b, in rating units.
        noise_std, seed, rating_range, clip, name: as in :class:`SimulatedRater`.
    """

    def __init__(
        self,
        reward_fn: RewardFn,
        scale: float = 1.0,
        offset: float = 0.0,
        *,
        noise_std: float = 0.0,
        seed: SeedLike = None,
        rating_range: Sequence[float] | None = None,
        clip: bool = False,
        name: str | None = None,
    ) -> None:
        super().__init__(reward_fn, noise_std, seed, rating_range, clip, name=name)
        self.scale = check_finite_scalar(scale, "scale")
        self.offset = check_finite_scalar(offset, "offset")

    def perceive(self, episode: Episode) -> float:
        value = super().perceive(episode)
        biased = self.scale * value + self.offset
        if not math.isfinite(biased):
            raise ValueRangeError(
                f"scale: {self.scale} * {value} + offset {self.offset} overflows the float range"
            )
        return biased


def _answer_names(member: Any) -> list[str]:
    """The rater names ``member``'s answers are labelled with (a panel: its members')."""
    if isinstance(member, RaterPanel):
        return [name for r in member.raters for name in _answer_names(r)]
    return [rater_name(member)]


def _refuse_self_storing(members: Sequence[Any]) -> None:
    """Refuse, naming ``raters``, a panel member that stores its own answers (see
    :class:`RaterPanel`: the learner stores each of the panel's answers)."""
    for member in members:
        hooks = as_oracle(member)
        if hooks.stores_ratings or hooks.stores_comparisons:
            raise ConfigurationError(
                f"raters: {rater_name(member)!r} stores its own answers (stores_ratings / "
                "stores_comparisons, e.g. a WebOracle with a store); in a RaterPanel the "
                "learner stores every answer, so they would be stored twice. For several "
                "people on the web page use one WebOracle(raters=[...]) instead of a panel"
            )


class RaterPanel(Oracle, ComparisonOracle):
    """Several raters answering in turn, as a team sharing one rating queue.

    Each question (a rating or a comparison) goes to the next rater (round robin, or
    a seeded random one with ``order="random"``); :attr:`last_rater` names who
    answered, so the learner stores and models the answer under that rater.

    The learner stores every answer the panel gives (the panel keeps
    ``store = None``, ``stores_ratings = stores_comparisons = False``), so that each
    answer is stored exactly once, under the rater who gave it. Hence a rater that
    stores its own answers (``stores_ratings`` or ``stores_comparisons`` true, e.g. a
    ``WebOracle`` with a store, or one that adopts the learner's store when
    attached) is refused: its answers would be stored twice. Several people on the
    web page are one ``WebOracle(raters=[...])``, not a panel. :meth:`attach` passes
    the learner on to each rater (``attach(learner)``), then checks this again.

    Args:
        raters: the raters, each with ``rate`` (and ``compare`` for comparisons), a
            distinct ``name``, and not storing its own answers.
        order: ``"round"`` (default) or ``"random"``.
        seed: seed of the random order.

    Raises:
        ConfigurationError: (naming ``raters``) no raters, names not distinct, a rater
            without ``rate``, or a rater that stores its own answers.

    Example:
        >>> panel = RaterPanel([NoisyOracle(lambda e: 1.0, 5.0, seed=0, name="a"),
        ...                     NoisyOracle(lambda e: 1.0, 60.0, seed=1, name="b")])
        >>> panel.name, [r.name for r in panel.raters]
        ('panel', ['a', 'b'])
    """

    def __init__(self, raters: Any, order: str = "round", seed: SeedLike = None) -> None:
        members = list(raters) if not isinstance(raters, str | bytes) else []
        if len(members) < 1:
            raise ConfigurationError("raters: expected a non-empty list of raters")
        # a nested panel's answers carry its members' names: those must be distinct too
        names = [name for r in members for name in _answer_names(r)]
        if len(set(names)) != len(names):
            raise ConfigurationError(f"raters: expected distinct names, got {names}")
        for r in members:
            if not can_rate(r):
                raise ConfigurationError(f"raters: {r!r} has no rate(episode)")
        _refuse_self_storing(members)
        if order not in ("round", "random"):
            raise ConfigurationError(f"order: expected 'round' or 'random', got {order!r}")
        self.raters = members
        self.order = order
        self.name = "panel"
        self.last_rater: str | None = None
        self._rng = _make_rng(seed)
        self._turn = 0

    def attach(self, learner: Any) -> None:
        """Pass ``learner`` on to each rater's ``attach`` (in order), then refuse, naming
        ``raters``, a rater that now stores its own answers (e.g. a ``WebOracle`` that
        adopted the learner's store): the learner stores the panel's answers."""
        for member in self.raters:
            as_oracle(member).attach(learner)
        _refuse_self_storing(self.raters)

    def resume_state(self) -> dict[str, np.ndarray]:
        """``turn`` (the round-robin counter, 0-d int64), ``rng`` (the random order's
        generator, ``(n,)`` uint8) and each rater's own state under ``member<j>/``."""
        out = {"turn": np.asarray(self._turn, dtype=np.int64), "rng": numpy_rng_state(self._rng)}
        for j, member in enumerate(self.raters):
            out.update(nested_state(as_oracle(member), f"member{j}"))
        return out

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        load_all_or_nothing(self, state)

    def _load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        turn = np.asarray(state["turn"])
        if turn.shape != () or turn.dtype.kind not in "iu" or int(turn) < 0:
            raise ValueRangeError(f"state['turn']: expected an int >= 0, got {turn!r}")
        load_numpy_rng(self._rng, state["rng"], "state['rng']")
        self._turn = int(turn)
        for j, member in enumerate(self.raters):
            load_nested(as_oracle(member), state, f"member{j}", "state")

    def _next(self) -> Any:
        if self.order == "random":
            member = self.raters[int(self._rng.integers(len(self.raters)))]
        else:
            member = self.raters[self._turn % len(self.raters)]
            self._turn += 1
        self.last_rater = rater_name(member)
        return member

    def rate(self, episode: Episode) -> float | None:
        """The next rater's rating of ``episode`` (None: skipped)."""
        member = self._next()
        return self._answered(member, member.rate(episode))

    def compare(self, episode_a: Episode, episode_b: Episode) -> float | None:
        """The next rater's comparison (that rater must be able to compare)."""
        member = self._next()
        if not can_compare(member):
            raise ConfigurationError(f"raters: {self.last_rater!r} cannot compare episodes")
        return self._answered(member, member.compare(episode_a, episode_b))

    def _answered(self, member: Any, answer: float | None) -> float | None:
        """A member that speaks for several raters (a panel of its own) names who
        answered in its ``last_rater``; the answer is labelled with that name."""
        who = getattr(member, "last_rater", None)
        if isinstance(who, str) and who:
            self.last_rater = who
        return answer

    def __repr__(self) -> str:
        return f"RaterPanel({[rater_name(r) for r in self.raters]}, order={self.order!r})"


class ConsoleOracle(Oracle):
    """A human rating at a terminal: shows an episode summary and reads a number.

    For each episode it prints :func:`describe_episode` (id, outcome, true return
    when known, and the video path when ``video_path_fn`` gives one), then asks for a
    rating until the answer is a finite number inside ``rating_range``, saying what
    is expected after each invalid answer. ``s`` or ``skip`` (any case) skips the
    episode (None); so does end of input (``input_fn`` raising ``EOFError``), and so
    does reaching ``max_attempts`` invalid answers.

    Args:
        rating_range: ``(low, high)`` of accepted ratings (inclusive), or None for
            any finite number.
        input_fn: ``input_fn(prompt) -> str``; the builtin ``input`` by default.
        print_fn: ``print_fn(text)``; the builtin ``print`` by default.
        max_attempts: invalid answers allowed per episode before it is skipped;
            None asks forever.
        video_path_fn: optional ``video_path_fn(episode) -> path | None`` (e.g. a
            renderer writing an mp4, such as ``arl_wrappers.ui.EpisodeRenderer``,
            which renders only the episodes asked about); a returned path is shown
            to the rater.
        name: the ``rater`` label, a non-empty string (None: the class name).

    An answer is read as a number only when it is a plain ASCII decimal (``"7"``,
    ``" -0.5 "``), as on the web page (:func:`~arl_wrappers._validation.parse_decimal`):
    ``float()``'s other forms (``"5_0"``, ``"1e2"``, ``"inf"``, full-width digits) are
    invalid answers.
    """

    def __init__(
        self,
        rating_range: Sequence[float] | None = (-1000, 1000),
        input_fn: Callable[[str], str] = input,
        print_fn: Callable[[str], Any] = print,
        max_attempts: int | None = None,
        video_path_fn: Callable[[Episode], str | Path | None] | None = None,
        *,
        name: str | None = "console",
    ) -> None:
        self.rating_range: tuple[float, float] | None = check_range(rating_range, "rating_range")
        for arg, fn in (("input_fn", input_fn), ("print_fn", print_fn)):
            if not callable(fn):
                raise ConfigurationError(f"{arg}: expected a callable, got {type(fn).__name__}")
        if video_path_fn is not None and not callable(video_path_fn):
            raise ConfigurationError(
                f"video_path_fn: expected a callable or None, got {type(video_path_fn).__name__}"
            )
        if max_attempts is not None and (
            isinstance(max_attempts, bool)
            or not isinstance(max_attempts, int | np.integer)
            or max_attempts < 1
        ):
            raise ValueRangeError(
                f"max_attempts: expected an int >= 1 or None, got {max_attempts!r}"
            )
        self.input_fn = input_fn
        self.print_fn = print_fn
        self.max_attempts = None if max_attempts is None else int(max_attempts)
        self.video_path_fn = video_path_fn
        self.name = check_name(name)

    def _expected(self) -> str:
        if self.rating_range is None:
            return "a finite number, or 's' to skip"
        low, high = self.rating_range
        return f"a number in [{low:g}, {high:g}], or 's' to skip"

    def _parse(self, answer: str) -> tuple[float | None, str | None]:
        """``(rating, None)`` for a valid answer, else ``(None, message)``."""
        value = parse_decimal(answer)
        if value is None:
            if answer.strip().lower().lstrip("+-") in ("inf", "infinity", "nan"):
                return None, f"{answer!r} is not a finite number; expected {self._expected()}."
            return None, (
                f"{answer!r} is not a number (a plain decimal such as 7 or -0.5); "
                f"expected {self._expected()}."
            )
        if not np.isfinite(value):
            return None, f"{answer!r} is not a finite number; expected {self._expected()}."
        if self.rating_range is not None:
            low, high = self.rating_range
            if not low <= value <= high:
                return None, f"{value:g} is outside the rating range; expected {self._expected()}."
        return value, None

    def rate(self, episode: Episode) -> float | None:
        """Show ``episode``, ask for its rating; None when skipped.

        A failing ``video_path_fn`` (e.g. rendering error) does not lose the query:
        the error is shown and the episode is rated from its summary.
        """
        video: str | Path | None = None
        problem = None
        if self.video_path_fn is not None:
            try:
                video = self.video_path_fn(episode)
            except Exception as exc:  # the rating can go on without a video
                problem = f"  (no video: {type(exc).__name__}: {exc})"
        self.print_fn(describe_episode(episode, video_path=video))
        if problem is not None:
            self.print_fn(problem)
        prompt = f"Rating for {episode.episode_id} ({self._expected()}): "
        invalid = 0
        while True:
            try:
                answer = str(self.input_fn(prompt)).strip()
            except EOFError:
                self.print_fn(f"No more input (end of file): skipping {episode.episode_id}.")
                return None
            if answer.lower() in ("s", "skip"):
                return None
            value, problem = self._parse(answer)
            if problem is None:
                return value
            self.print_fn(problem)
            invalid += 1
            if self.max_attempts is not None and invalid >= self.max_attempts:
                self.print_fn(f"{invalid} invalid answers: skipping {episode.episode_id}.")
                return None
