"""Simulated teachers that compare two episodes, after B-Pref (Lee et al., 2021).

An answer about episodes a and b is 1.0 (a preferred), 0.0 (b preferred), 0.5
(equal) or None (skipped). :class:`PreferenceTeacher` has B-Pref's knobs,
:func:`bpref_teacher` builds B-Pref's six teachers, and :class:`BoltzmannOracle` is
the Bradley-Terry teacher with a temperature.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from arl_wrappers._state import check_state_keys, load_numpy_rng, numpy_rng_state
from arl_wrappers._validation import (
    check_finite_scalar,
    check_name,
    check_positive,
    check_probability,
    refuse_non_real,
)
from arl_wrappers.episode import Episode
from arl_wrappers.errors import ConfigurationError, ValueRangeError
from arl_wrappers.oracle import (
    ComparisonOracle,
    RewardFn,
    SeedLike,
    _check_reward,
    _finite_return,
    _label_of,
    _make_rng,
    _myopic_weights,
    _step_rewards,
)

__all__ = ["BoltzmannOracle", "PreferenceTeacher", "bpref_teacher"]


def _logistic(z: float) -> float:
    """σ(z) = 1 / (1 + exp(−z)) for any float z, ±inf included, without overflow."""
    if z >= 0:
        return 1.0 / (1.0 + math.exp(-z))
    e = math.exp(z)
    return e / (1.0 + e)


def _check_beta(beta: Any) -> float:
    refuse_non_real(beta, "beta")
    try:
        value = float(beta)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ValueRangeError(f"beta: expected a number > 0 or inf, got {beta!r}") from exc
    if math.isnan(value) or value <= 0:
        raise ValueRangeError(f"beta: expected a number > 0 or inf, got {value}")
    return value


class PreferenceTeacher(ComparisonOracle):
    """B-Pref's simulated teacher: compares two episodes by their returns.

    ``compare(a, b)``, with plain returns ``R`` and myopic returns
    ``R_γ = Σ_t γ^(T−1−t) r_t`` (the last step weighs 1; ``R_γ = R`` when γ = 1):

    1. None (skipped) when both ``R_a`` and ``R_b`` are ``<= skip_threshold`` (B-Pref
       keeps a pair only when its larger return exceeds the threshold);
    2. 0.5 when ``|R_a − R_b| < equal_threshold`` (never flipped by a mistake);
    3. else 1.0 with probability ``σ(β (R_γa − R_γb))`` (σ the logistic function),
       0.0 otherwise; with ``beta=inf`` the larger ``R_γ`` wins, an exact tie is 0.5;
    4. that answer flipped (``1 − label``) with probability ``eps_mistake``.

    As in B-Pref, the thresholds look at the plain returns and γ only at the
    preference. Random draws (from ``rng``): one for step 3 when β is finite, one
    for step 4 when ``eps_mistake > 0``.

    Args:
        reward_fn: ``reward_fn(episode) -> float``, the return R (finite), or None to
            sum per-step rewards.
        beta: rationality β > 0, in 1 / return units; ``math.inf`` is deterministic.
        gamma: myopic discount in (0, 1]; < 1 needs per-step rewards, not reward_fn.
        eps_mistake: probability in [0, 1] that an answer is flipped.
        skip_threshold: return at or below which an episode is not worth a
            comparison (skipped when both are); None never skips.
        equal_threshold: return gap >= 0 under which the answer is 0.5.
        step_reward_fn: ``step_reward_fn(episode) -> (T,)`` per-step rewards, used
            when ``reward_fn`` is None; None uses ``episode.trajectory.rewards``.
        seed: int, a ``np.random.Generator`` (used as is, shared), or None.
        name: the ``rater`` label; defaults to the class name.

    Raises:
        ConfigurationError: a function that is not callable, both ``reward_fn`` and
            ``step_reward_fn``, ``gamma < 1`` with ``reward_fn``, bad ``seed`` or
            ``name``.
        ValueRangeError: ``beta``, ``gamma``, ``eps_mistake``, ``skip_threshold`` or
            ``equal_threshold`` out of range; (from ``compare``) a non-finite return
            (naming ``reward_fn``) or missing/non-finite per-step rewards.

    Example:
        >>> from arl_wrappers import Episode
        >>> teacher = PreferenceTeacher(lambda ep: float(ep.outcome[0]))
        >>> teacher.compare(Episode(outcome=[2.0]), Episode(outcome=[1.0]))
        1.0
    """

    def __init__(
        self,
        reward_fn: RewardFn | None = None,
        *,
        beta: float = math.inf,
        gamma: float = 1.0,
        eps_mistake: float = 0.0,
        skip_threshold: float | None = None,
        equal_threshold: float = 0.0,
        step_reward_fn: Callable[[Episode], Any] | None = None,
        seed: SeedLike = None,
        name: str | None = None,
    ) -> None:
        for arg, fn in (("reward_fn", reward_fn), ("step_reward_fn", step_reward_fn)):
            if fn is not None and not callable(fn):
                raise ConfigurationError(
                    f"{arg}: expected a callable {arg}(episode) or None, got {type(fn).__name__}"
                )
        if reward_fn is not None and step_reward_fn is not None:
            raise ConfigurationError(
                "step_reward_fn: give reward_fn (one return per episode) or step_reward_fn "
                "(per-step rewards), not both"
            )
        self.beta = _check_beta(beta)
        gamma = check_finite_scalar(gamma, "gamma")
        if not 0 < gamma <= 1:
            raise ValueRangeError(f"gamma: expected a number in (0, 1], got {gamma}")
        if gamma < 1 and reward_fn is not None:
            raise ConfigurationError(
                "gamma: gamma < 1 weighs per-step rewards, but reward_fn gives one number per "
                "episode; pass step_reward_fn (or neither, for episode.trajectory.rewards)"
            )
        self.gamma = gamma
        self.eps_mistake = check_probability(eps_mistake, "eps_mistake", open_interval=False)
        self.skip_threshold = (
            None
            if skip_threshold is None
            else check_finite_scalar(skip_threshold, "skip_threshold")
        )
        self.equal_threshold = check_positive(equal_threshold, "equal_threshold", strict=False)
        check_name(name)
        self.reward_fn = reward_fn
        self.step_reward_fn = step_reward_fn
        self.rng = _make_rng(seed)
        self.name = name if name else type(self).__name__

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(name={self.name!r}, beta={self.beta}, gamma={self.gamma}, "
            f"eps_mistake={self.eps_mistake}, skip_threshold={self.skip_threshold}, "
            f"equal_threshold={self.equal_threshold})"
        )

    def returns(self, episode: Episode) -> tuple[float, float]:
        """``(R, R_γ)`` of ``episode``: its plain and its myopic return."""
        if self.reward_fn is not None:
            value = _check_reward(self.reward_fn(episode))
            return value, value
        rewards = _step_rewards(episode, self.step_reward_fn, type(self).__name__)
        total = _finite_return(float(rewards.sum()), episode)
        if self.gamma == 1:
            return total, total
        weighted = float(_myopic_weights(rewards.shape[0], self.gamma) @ rewards)
        return total, _finite_return(weighted, episode)

    def preference_probability(self, return_a: float, return_b: float) -> float:
        """P(a ≻ b) = σ(β (return_a − return_b)) of step 3 (1.0, 0.0 or 0.5 for β = inf)."""
        gap = float(return_a) - float(return_b)
        if math.isinf(self.beta):
            return _label_of(gap, 0.0)
        return _logistic(self.beta * gap)

    def compare(self, episode_a: Episode, episode_b: Episode) -> float | None:
        """Compare two episodes: 1.0 (a preferred), 0.0 (b), 0.5 (equal), None (skipped)."""
        plain_a, myopic_a = self.returns(episode_a)
        plain_b, myopic_b = self.returns(episode_b)
        skip = self.skip_threshold
        if skip is not None and plain_a <= skip and plain_b <= skip:
            return None
        if abs(plain_a - plain_b) < self.equal_threshold:
            return 0.5
        p = self.preference_probability(myopic_a, myopic_b)
        label = p if math.isinf(self.beta) else float(self.rng.random() < p)
        if self.eps_mistake > 0 and self.rng.random() < self.eps_mistake:
            label = 1.0 - label
        return label

    def resume_state(self) -> dict[str, np.ndarray]:
        """``{"rng": (n,) uint8}``: the state of :attr:`rng` (a shared generator
        given as ``seed`` is saved, and restored, all the same)."""
        return {"rng": numpy_rng_state(self.rng)}

    def load_resume_state(self, state: Mapping[str, np.ndarray]) -> None:
        check_state_keys(state, ["rng"])
        load_numpy_rng(self.rng, state["rng"], "state['rng']")


class BoltzmannOracle(PreferenceTeacher):
    """Boltzmann-rational (Bradley-Terry) teacher: P(a ≻ b) = 1 / (1 + exp(−(r_a − r_b) / T)).

    :class:`PreferenceTeacher` with ``beta = 1 / temperature`` and no other
    imperfection. Exact ties are a fair coin for T > 0.

    Args:
        reward_fn: ``reward_fn(episode) -> float``, the return r (finite).
        temperature: T >= 0, finite, in return units; 0 is a perfect teacher (the
            larger return wins, an exact tie answers 0.5).
        seed: int, a ``np.random.Generator`` (used as is, shared), or None.

    Raises:
        ConfigurationError: ``reward_fn`` not callable, bad ``seed``.
        ValueRangeError: ``temperature`` negative or not finite; (from ``compare``)
            ``reward_fn`` returned a non-finite value.
    """

    def __init__(
        self, reward_fn: RewardFn, temperature: float = 1.0, seed: SeedLike = None
    ) -> None:
        if not callable(reward_fn):
            raise ConfigurationError(
                "reward_fn: expected a callable reward_fn(episode) -> float, "
                f"got {type(reward_fn).__name__}"
            )
        self.temperature = check_positive(temperature, "temperature", strict=False)
        beta = math.inf if self.temperature == 0 else 1.0 / self.temperature
        super().__init__(reward_fn, beta=beta, seed=seed)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, temperature={self.temperature})"


#: B-Pref's teachers: each changes one parameter of the perfectly rational "oracle"
_BPREF: dict[str, dict[str, float]] = {
    "oracle": {},
    "stochastic": {"beta": 1.0},
    "mistake": {"eps_mistake": 0.1},
    "myopic": {"gamma": 0.9},
    "skip": {},
    "equal": {},
}


def bpref_teacher(
    kind: str,
    reward_fn: RewardFn | None = None,
    *,
    step_reward_fn: Callable[[Episode], Any] | None = None,
    skip_threshold: float | None = None,
    equal_threshold: float | None = None,
    seed: SeedLike = None,
    name: str | None = None,
) -> PreferenceTeacher:
    """One of B-Pref's six simulated teachers, as a :class:`PreferenceTeacher`.

    ``kind``: ``"oracle"`` (β = inf), ``"stochastic"`` (β = 1), ``"mistake"``
    (``eps_mistake`` = 0.1), ``"myopic"`` (γ = 0.9; needs per-step rewards),
    ``"skip"`` (needs ``skip_threshold``), ``"equal"`` (needs ``equal_threshold``);
    every other parameter is the oracle's (β = inf, γ = 1, no mistakes, skips or
    equal answers). B-Pref scales its two thresholds with the returns; here they
    are in return units, and only the teacher of that kind takes one.

    Args:
        kind: one of the six names above.
        reward_fn, step_reward_fn, seed: as in :class:`PreferenceTeacher`.
        skip_threshold: for ``kind="skip"`` only (required there).
        equal_threshold: for ``kind="equal"`` only (required there).
        name: the ``rater`` label; defaults to ``"bpref-<kind>"``.

    Raises:
        ConfigurationError: unknown ``kind``, a threshold missing or given to the
            wrong kind, and what :class:`PreferenceTeacher` raises.
    """
    if not isinstance(kind, str) or kind not in _BPREF:
        raise ConfigurationError(f"kind: expected one of {tuple(_BPREF)}, got {kind!r}")
    params: dict[str, Any] = dict(_BPREF[kind])
    for arg, value, owner in (
        ("skip_threshold", skip_threshold, "skip"),
        ("equal_threshold", equal_threshold, "equal"),
    ):
        if kind == owner and value is None:
            raise ConfigurationError(f"{arg}: the {owner!r} teacher needs {arg}")
        if kind != owner and value is not None:
            raise ConfigurationError(
                f"{arg}: only the {owner!r} teacher takes {arg}, not {kind!r} "
                "(combine behaviours with PreferenceTeacher)"
            )
        if value is not None:
            params[arg] = value
    return PreferenceTeacher(
        reward_fn,
        step_reward_fn=step_reward_fn,
        seed=seed,
        name=name if name is not None else f"bpref-{kind}",
        **params,
    )
