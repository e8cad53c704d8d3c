"""The experiments' declarative pieces: the paper's tasks, methods and experiments."""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from arl_wrappers._validation import MAX_SEED, check_int, check_positive, is_int
from arl_wrappers.errors import ConfigurationError, ValueRangeError

__all__ = [
    "LEARNERS",
    "MAX_SEED",
    "MAX_SEEDS",
    "METHOD_OPTIONS",
    "PESTLE_FAILING_PRESHAPE",
    "RECORD_KEYS",
    "TASKS",
    "Experiment",
    "Method",
    "RunResult",
    "Task",
]


#: The most seeds one :func:`run_experiment` call runs (the paper uses 10).
MAX_SEEDS: int = 10_000

#: Columns of the per-iteration CSVs (missing values are written empty).
RECORD_KEYS: tuple[str, ...] = (
    "method",
    "seed",
    "iteration",
    "episodes",
    "true_reward",
    "sample_true_reward",
    "best_sample_true_reward",
    "learned_reward",
    "queries",
    "total_queries",
    "lengthscale",
    "outputscale",
    "noise",
    "kl",
    "n_options",
    "grade",
    "seconds",
)


@dataclass(frozen=True)
class Task:
    """How to build one of the paper's tasks (all lazily imported from ``arl_envs``).

    Attributes:
        name: the task's key in :data:`TASKS`.
        outcome_dim: d, the outcome features' dimension.
        make_env: ``() -> env``, the episodic env (has ``rollout_batch``).
        true_reward: ``(rollout_batch output) -> (B,)`` the noiseless reward of the
            programmed expert (the oracle adds its noise).
        init: ``(d_omega) -> (mean (d_omega,), std)`` of the initial search Gaussian.
        expert_in_env: the env's own reward is the expert's rating (it depends on
            quantities the outcome does not hold: grasping's tilt and slip), so the
            programmed expert rates an episode by its return.
        naive: ``(rollout_batch output) -> (B,)`` a hand-coded reward (the
            ``"naive"`` acquisition's baseline), or None.
        step_env_id: the registered Gymnasium id of the task's *step-based* env (for
            the SB3 PPO runs, :func:`~arl_wrappers.experiments.training.train_sb3`),
            or None where the task has none.
        demonstrations: the task's env gives the imperfect demonstrations of the
            ``"irl"`` baseline (the via-point tasks on raw outcomes).
    """

    name: str
    outcome_dim: int
    make_env: Callable[[], Any]
    true_reward: Callable[[Mapping[str, Any]], np.ndarray]
    init: Callable[[int], tuple[np.ndarray, float]]
    expert_in_env: bool = False
    naive: Callable[[Mapping[str, Any]], np.ndarray] | None = None
    step_env_id: str | None = None
    demonstrations: bool = False


def _five_link_env() -> Any:
    from arl_envs.five_link import FiveLinkReachEpisodicEnv

    return FiveLinkReachEpisodicEnv()


def _five_link_reward(out: Mapping[str, Any]) -> np.ndarray:
    from arl_envs.five_link import true_reward

    return np.atleast_1d(np.asarray(true_reward(np.asarray(out["outcomes"])), dtype=float))


def _via_env(k: int) -> Callable[[], Any]:
    def make() -> Any:
        from arl_envs.via_points import ViaPointEpisodicEnv

        return ViaPointEpisodicEnv(k)

    return make


def _via_reward(out: Mapping[str, Any]) -> np.ndarray:
    from arl_envs.via_points import true_reward

    return np.atleast_1d(np.asarray(true_reward(np.asarray(out["outcomes"])), dtype=float))


def _via_squared_reward(out: Mapping[str, Any]) -> np.ndarray:
    """Table 2 under the squared reading: 1000 − 100 · Σ_v ‖y(t_v) − p_v‖² (flat at the
    optimum; issue 19), with the same scale as the task's own reward."""
    from arl_envs.via_points import REWARD_SCALE, via_point_distances

    dist = via_point_distances(np.asarray(out["outcomes"]))
    return np.atleast_1d(1000.0 - REWARD_SCALE * np.sum(np.square(dist), axis=-1))


class _FeatureOutcomes:
    """An episodic env whose outcomes are MaxEnt IRL's features ``[|o|, o²]`` of the
    env's own (Table 2: ARL on the features the IRL baseline gets; issue 19)."""

    def __init__(self, env: Any) -> None:
        self.env = env

    def __getattr__(self, name: str) -> Any:
        if name == "env":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def rollout_batch(self, omegas: Any, **kwargs: Any) -> dict[str, Any]:
        """The env's rollouts with ``outcomes`` ``(B, 2d)`` = ``[|o|, o²]``."""
        from arl_wrappers.experiments.irl import outcome_features

        out = dict(self.env.rollout_batch(omegas, **kwargs))
        out["outcomes"] = outcome_features(out["outcomes"])
        return out

    def step(self, action: Any) -> tuple[Any, ...]:
        """The env's step with ``info["outcome"]`` ``(2d,)`` = ``[|o|, o²]``."""
        from arl_wrappers.experiments.irl import outcome_features

        *head, info = self.env.step(action)
        if isinstance(info, dict) and "outcome" in info:
            info = {**info, "outcome": outcome_features(np.asarray(info["outcome"])[None])[0]}
        return (*head, info)


def _via_features_env(k: int) -> Callable[[], Any]:
    def make() -> Any:
        return _FeatureOutcomes(_via_env(k)())

    return make


def _via_features_reward(out: Mapping[str, Any]) -> np.ndarray:
    """The task's reward from the features: ``|o|`` (their first half) has the same
    via-point distances as ``o``."""
    f = np.atleast_2d(np.asarray(out["outcomes"], dtype=float))
    return _via_reward({"outcomes": f[:, : f.shape[1] // 2]})


def _pendulum_env() -> Any:
    from arl_envs.pendulum import PendulumSwingUpEpisodicEnv

    return PendulumSwingUpEpisodicEnv()


def _pendulum_reward(out: Mapping[str, Any]) -> np.ndarray:
    from arl_envs.pendulum import true_reward

    return np.atleast_1d(np.asarray(true_reward(np.asarray(out["outcomes"])), dtype=float))


def _grasp_env(obj: str) -> Callable[[], Any]:
    def make() -> Any:
        from arl_envs.grasping import GraspBoxEnv, GraspPestleEnv

        return GraspBoxEnv() if obj == "box" else GraspPestleEnv()

    return make


def _grasp_reward(out: Mapping[str, Any]) -> np.ndarray:
    # the expert rating depends on hidden quantities (tilt, slip): the env's reward
    return np.asarray(out["rewards"], dtype=float)


def _grasp_naive(out: Mapping[str, Any]) -> np.ndarray:
    from arl_envs.grasping import naive_reward

    return np.asarray(naive_reward(out["outcomes"]))


def _zero_init(std: float) -> Callable[[int], tuple[np.ndarray, float]]:
    return lambda d: (np.zeros(d), std)


def _grasp_init(
    preshape: Sequence[float] | None = None,
) -> Callable[[int], tuple[np.ndarray, float]]:
    """The grasping search Gaussian: ``preshape`` (one finger's normalised abduction,
    proximal, middle targets, repeated per finger; None: the env's ``INITIAL_MEAN``)
    with the env's ``EXPLORATION_SIGMA``."""

    def init(d: int) -> tuple[np.ndarray, float]:
        from arl_envs.grasping import EXPLORATION_SIGMA, INITIAL_MEAN

        mean = INITIAL_MEAN if preshape is None else preshape
        return np.resize(np.asarray(mean, dtype=float), d), float(EXPLORATION_SIGMA)

    return init


#: A pestle start as hard as the box's standard start: the half-closed preshape
#: ``INITIAL_MEAN`` = (0, 0.5, 0.7) already grasps the (thicker) pestle (its mean
#: grade +1, expert rating 502; 40 exploration grasps 55/20/25 % graded -1/0/+1), so
#: the pestle alone shows little learning from it. From (0, 0.3, 0.5) the mean fails
#: (-1, rating -850) and 40 exploration grasps are 72.5/20/7.5 % -1/0/+1 -- what the
#: box's standard start gives on the box (72.5/20/7.5 %, same probe, seed 0).
PESTLE_FAILING_PRESHAPE = (0.0, 0.3, 0.5)


#: The paper's tasks by name.
TASKS: dict[str, Task] = {
    "five_link": Task("five_link", 5, _five_link_env, _five_link_reward, _zero_init(1.0)),
    "via1": Task(
        "via1",
        2,
        _via_env(1),
        _via_reward,
        _zero_init(0.5),
        step_env_id="arl/ViaPoint1-v0",
        demonstrations=True,
    ),
    "via2": Task(
        "via2",
        4,
        _via_env(2),
        _via_reward,
        _zero_init(0.5),
        step_env_id="arl/ViaPoint2-v0",
        demonstrations=True,
    ),
    "via1_squared": Task(
        "via1_squared", 2, _via_env(1), _via_squared_reward, _zero_init(0.5), demonstrations=True
    ),
    "via1_features": Task(
        "via1_features", 4, _via_features_env(1), _via_features_reward, _zero_init(0.5)
    ),
    "pendulum": Task("pendulum", 1, _pendulum_env, _pendulum_reward, _zero_init(2.0)),
    "grasp_box": Task(
        "grasp_box", 5, _grasp_env("box"), _grasp_reward, _grasp_init(), True, _grasp_naive
    ),
    "grasp_pestle": Task(
        "grasp_pestle", 5, _grasp_env("pestle"), _grasp_reward, _grasp_init(), True, _grasp_naive
    ),
    "grasp_pestle_failing": Task(
        "grasp_pestle_failing",
        5,
        _grasp_env("pestle"),
        _grasp_reward,
        _grasp_init(PESTLE_FAILING_PRESHAPE),
        True,
        _grasp_naive,
    ),
}


# --------------------------------------------------------------------------- configs
#: The ``Method.learner`` values (see :func:`~arl_wrappers.experiments.runner.run_method`).
LEARNERS: tuple[str, ...] = ("reps", "hireps", "bo", "irl", "sb3", "transfer")

#: what the GP reward learner reads (``make_learner``): the rater, the query kind and
#: its pair rule, effort weights, the per-iteration caps and the GP's options
_GP_OPTIONS = frozenset(
    {
        "rater",
        "query",
        "pair",
        "effort",
        "max_queries_per_iteration",
        "hyperpriors",
        "rater_model",
        "ard",
        "tie_comparison_noise",
    }
)
_SEARCH_OPTIONS = frozenset({"warmup_iterations", "warmup_samples"})

#: The ``Method.options`` keys each learner reads; any other key is refused, so a
#: misspelt or misplaced option cannot be silently ignored.
METHOD_OPTIONS: dict[str, frozenset[str]] = {
    "reps": _GP_OPTIONS | _SEARCH_OPTIONS,
    "hireps": _GP_OPTIONS | _SEARCH_OPTIONS | {"n_options"},
    "bo": frozenset({"n_init", "n_candidates", "local_std"}),
    "irl": _SEARCH_OPTIONS,
    "sb3": _GP_OPTIONS | {"batch_size", "log_std_init"},
    "transfer": _GP_OPTIONS | _SEARCH_OPTIONS | {"targets"},
}


@dataclass(frozen=True)
class Method:
    """One curve of a figure (one row of a table).

    Attributes:
        label: legend label (also the CSV file stem, slugified).
        learner: ``"reps"``, ``"hireps"``, ``"bo"`` (direct BO over ω), ``"irl"``
            (MaxEnt IRL from demonstrations, then REPS), ``"transfer"`` (grasping:
            box run, then the pestle with the box ratings and no new queries).
        acquisition: ``"epd"``, ``"pi"``, ``"ei"``, ``"ucb"``, ``"hedge"``, or
            ``"none"`` (no reward model: the learner uses the noisy oracle's rating of
            every sample, the paper's vanilla REPS), or ``"naive"`` (the grasping
            task's hand-coded reward).
        params: the acquisition's parameters (``threshold`` λ, ``kappa`` κ,
            ``strategy``, ``n_samples`` ...).
        history: earlier iterations kept as candidates (None: all; 0: the current
            iteration only).
        sparse: the paper's sparse sampling.
        max_queries: total rating budget (None: unlimited); for ``"irl"`` the number of
            demonstrations.
        options: extra learner options (HiREPS ``n_options``, warm-up rollouts ...;
            ``hyperpriors``: the GP's log-normal hyper-priors, see
            :class:`~arl_wrappers.GPRewardModel`; ``ard``: False for one lengthscale;
            ``"transfer"``: ``targets``, the :data:`TASKS` learned with the box's
            ratings, default ``("grasp_pestle",)``); :data:`METHOD_OPTIONS` lists
            the keys each learner reads.
        task: a key of :data:`TASKS` that replaces the experiment's task for this
            method (None: the experiment's).

    Raises:
        ConfigurationError: (naming ``learner``) ``learner`` is not one of
            :data:`LEARNERS`; (naming ``options``) ``options`` is not a mapping,
            holds a key its learner does not read, or gives ``pair`` or ``effort``
            without ``query``, or an acquisition without a reward model (``"none"``,
            ``"naive"``) is given GP options; (naming ``task``, ``acquisition``,
            ``max_queries`` or the option) a task not in :data:`TASKS`, another
            acquisition than the BO / IRL baseline runs, a query budget without
            queries, transfer ``targets`` not in :data:`TASKS`; (naming ``params``) a
            ``"bo"`` method has params (its PI is BoTorch's) or an ``"irl"`` one has
            others than ``l2`` (the other learners' params are checked by the
            acquisition they build, :func:`~.training.check_method`).
        ValueRangeError: ``warmup_iterations`` < 0 or ``warmup_samples`` < 2; a
            count the learner reads is not an int >= 1 (hireps ``n_options``, bo
            ``n_init`` / ``n_candidates``, sb3 ``batch_size``, and ``max_queries`` of
            a ``"bo"`` or ``"irl"`` method: its queries / demonstrations); bo
            ``local_std`` is not a finite number > 0, sb3 ``log_std_init`` not a
            finite number, irl ``params['l2']`` not a finite number >= 0 (each
            named ``options['n_init']`` ..., bools refused).
    """

    label: str
    learner: str = "reps"
    acquisition: str = "epd"
    params: Mapping[str, Any] = field(default_factory=dict)
    history: int | None = 0
    sparse: bool = True
    max_queries: int | None = None
    options: Mapping[str, Any] = field(default_factory=dict)
    task: str | None = None

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ConfigurationError(
                f"learner: expected one of {LEARNERS}, got {self.learner!r} (method {self.label!r})"
            )
        if not isinstance(self.options, Mapping):
            raise ConfigurationError(
                f"options: expected a mapping, got {type(self.options).__name__} "
                f"(method {self.label!r})"
            )
        unknown = sorted(str(k) for k in self.options if k not in METHOD_OPTIONS[self.learner])
        if unknown:
            raise ConfigurationError(
                f"options: {unknown} are not read by the {self.learner!r} learner "
                f"(method {self.label!r}); it reads {sorted(METHOD_OPTIONS[self.learner])}"
            )
        reads = {"bo": set(), "irl": {"l2"}}.get(self.learner)
        if reads is not None and set(self.params) - reads:
            raise ConfigurationError(
                f"params: {sorted(set(self.params) - reads)} are not read by the "
                f"{self.learner!r} learner (method {self.label!r}); it reads {sorted(reads)}"
            )
        orphans = sorted(k for k in ("pair", "effort") if k in self.options)
        if orphans and self.options.get("query") not in ("comparison", "mixed"):
            raise ConfigurationError(
                f"options: {orphans} apply to comparison queries only; give 'query' "
                f"'comparison' or 'mixed' (method {self.label!r})"
            )
        if "effort" in self.options and self.options.get("query") != "mixed":
            raise ConfigurationError(
                f"options: 'effort' weighs the kinds of a mixed query only; got query "
                f"{self.options.get('query')!r} (method {self.label!r})"
            )
        self._check_learner_fields()

    def _check_learner_fields(self) -> None:
        """The fields only some learners read: the baselines' acquisition, the
        vanilla/naive methods' GP options, the warm-up and the transfer targets."""
        where = f"(method {self.label!r})"
        fixed = {"bo": "pi", "irl": "none"}.get(self.learner)
        if fixed is not None and self.acquisition != fixed:
            raise ConfigurationError(
                f"acquisition: the {self.learner!r} learner runs {fixed!r} only, got "
                f"{self.acquisition!r} {where}"
            )
        if self.task is not None and self.task not in TASKS:
            raise ConfigurationError(
                f"task: expected None or one of {sorted(TASKS)}, got {self.task!r} {where}"
            )
        if self.learner in ("reps", "hireps") and self.acquisition in ("none", "naive"):
            unread = sorted(set(self.options) & _GP_OPTIONS)
            if unread:
                raise ConfigurationError(
                    f"options: acquisition {self.acquisition!r} has no reward model, so "
                    f"{unread} would not be read {where}"
                )
            if self.max_queries is not None:
                raise ConfigurationError(
                    f"max_queries: acquisition {self.acquisition!r} asks no queries (vanilla "
                    f"REPS rates every sample), got {self.max_queries!r} {where}"
                )
        for key, least in (("warmup_iterations", 0), ("warmup_samples", 2)):
            value = self.options.get(key, least)
            if not (is_int(value) and value >= least):
                raise ValueRangeError(
                    f"options[{key!r}]: expected an int >= {least}, got {value!r} {where}"
                )
        self._check_learner_options(where)
        targets = self.options.get("targets", ("grasp_pestle",))
        if (
            isinstance(targets, str)
            or not isinstance(targets, Sequence)
            or not targets
            or any(t not in TASKS for t in targets)
        ):
            raise ConfigurationError(
                f"options['targets']: expected a non-empty sequence of {sorted(TASKS)}, "
                f"got {targets!r} {where}"
            )

    def _check_learner_options(self, where: str) -> None:
        """The counts, scales and budgets the ``hireps``, ``bo``, ``irl`` and ``sb3``
        learners read outside the GP reward learner (:func:`~.training.check_method`
        builds that one): refused here, when the method is made, not inside a run."""
        counts = {
            "hireps": ("n_options",),
            "bo": ("n_init", "n_candidates"),
            "sb3": ("batch_size",),
        }
        for key in counts.get(self.learner, ()):
            if key in self.options:
                _check_count(self.options[key], f"options[{key!r}]", where)
        if self.learner == "bo" and "local_std" in self.options:
            _check_real(self.options["local_std"], "options['local_std']", where, least=0.0)
        if self.learner == "sb3" and "log_std_init" in self.options:
            _check_real(self.options["log_std_init"], "options['log_std_init']", where)
        if self.learner == "irl" and "l2" in self.params:
            _check_real(self.params["l2"], "params['l2']", where, least=0.0, strict=False)
        if self.learner in ("bo", "irl") and self.max_queries is not None:
            what = "BO queries" if self.learner == "bo" else "demonstrations"
            _check_count(self.max_queries, "max_queries", f"({what}) {where}")


def _check_count(value: Any, name: str, where: str) -> int:
    """``value`` as an int >= 1 (bools and floats refused), else a ValueRangeError
    naming ``name`` (and ``where``)."""
    try:
        return int(check_int(value, name, 1, error=ValueRangeError))
    except ValueRangeError as exc:
        raise ValueRangeError(f"{exc} {where}") from None


def _check_real(
    value: Any, name: str, where: str, least: float | None = None, strict: bool = True
) -> float:
    """``value`` as a finite real number (bools and strings refused), ``> least``
    (``>= least`` when not ``strict``) where ``least`` is given, else a
    ValueRangeError naming ``name``."""
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_
    )
    number = float(value) if ok else float("nan")
    if ok and least is not None:
        ok = number > least if strict else number >= least
    if not (ok and math.isfinite(number)):
        bound = "" if least is None else f" {'>' if strict else '>='} {least:g}"
        raise ValueRangeError(f"{name}: expected a finite number{bound}, got {value!r} {where}")
    return number


#: The ``Experiment.kind`` values (the figure each draws).
_KINDS: tuple[str, ...] = ("curves", "queries", "table")


def method_slug(label: str) -> str:
    """The file stem of a method's CSVs: ``label``'s letters and digits, lower-cased,
    the runs of other characters turned into single ``_``."""
    keep = [c.lower() if c.isalnum() else "_" for c in label]
    return "_".join(s for s in "".join(keep).split("_") if s)


@dataclass(frozen=True)
class Experiment:
    """A declarative experiment: a task, methods, budgets, seeds.

    Attributes:
        name: the ``arl reproduce NAME``.
        title: figure title (names the paper's figure).
        task: key of :data:`TASKS`.
        methods: the compared methods.
        iterations / samples: policy-learning iterations and rollouts per iteration.
        quick_iterations / quick_samples: the ``--quick`` budget.
        seeds: default number of seeds (the paper: 10).
        epsilon: REPS / HiREPS KL bound.
        noise_std: the programmed expert's rating noise (rating units).
        kind: ``"curves"`` (reward and queries vs episodes), ``"queries"`` (reward vs
            queries, standard error: Fig. 8) or ``"table"`` (Table 2).
        paper: what the paper reports (for REPRODUCTION.md and ``--list``).

    Raises:
        ConfigurationError: (naming the field) ``name`` is not a plain folder name,
            ``task`` is not in :data:`TASKS`, ``methods`` is not a non-empty tuple of
            :class:`Method` or two labels name the same CSV files
            (:func:`method_slug`), ``kind`` is unknown.
        ValueRangeError: (naming the field) a budget or ``seeds`` is not an int >= 1
            (samples >= 2), ``epsilon`` is not > 0, ``noise_std`` not >= 0, or a
            method's ``warmup_iterations`` is not below ``iterations``.
    """

    name: str
    title: str
    task: str
    methods: tuple[Method, ...]
    iterations: int = 40
    samples: int = 50
    quick_iterations: int = 3
    quick_samples: int = 12
    seeds: int = 10
    epsilon: float = 0.5
    noise_std: float = 20.0
    kind: str = "curves"
    paper: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9][\w.-]*", self.name):
            raise ConfigurationError(
                f"name: expected letters, digits, '_', '.' or '-' (a folder name under "
                f"the results root), got {self.name!r}"
            )
        where = f"(experiment {self.name!r})"
        if self.task not in TASKS:
            raise ConfigurationError(
                f"task: expected one of {sorted(TASKS)}, got {self.task!r} {where}"
            )
        if (
            not isinstance(self.methods, tuple)
            or not self.methods
            or not all(isinstance(m, Method) for m in self.methods)
        ):
            raise ConfigurationError(
                f"methods: expected a non-empty tuple of Method, got {self.methods!r} {where}"
            )
        slugs: dict[str, str] = {}
        for m in self.methods:
            key = method_slug(m.label)
            if not key or key in slugs:
                raise ConfigurationError(
                    f"methods: the label {m.label!r} "
                    + (f"names the same files as {slugs[key]!r}" if key else "has no letter")
                    + f" ({key or '<empty>'}_seed*.csv); labels must differ in their "
                    f"letters or digits {where}"
                )
            slugs[key] = m.label
        for key, least in (
            ("iterations", 1),
            ("samples", 2),
            ("quick_iterations", 1),
            ("quick_samples", 2),
            ("seeds", 1),
        ):
            value = getattr(self, key)
            if not (is_int(value) and value >= least):
                raise ValueRangeError(f"{key}: expected an int >= {least}, got {value!r} {where}")
        check_positive(self.epsilon, "epsilon")
        check_positive(self.noise_std, "noise_std", strict=False)
        if self.kind not in _KINDS:
            raise ConfigurationError(f"kind: expected one of {_KINDS}, got {self.kind!r} {where}")
        self._check_methods_fit_task(where)
        for m in self.methods:
            warm = m.options.get("warmup_iterations", 0)
            if warm >= self.iterations:
                raise ValueRangeError(
                    f"options['warmup_iterations']: expected fewer than the experiment's "
                    f"{self.iterations} iterations (they are part of them), got {warm} "
                    f"(method {m.label!r}) {where}"
                )

    def _check_methods_fit_task(self, where: str) -> None:
        """Learners that need something of the task: refused here, not inside a run."""
        task = TASKS[self.task]
        box = TASKS["grasp_box"].outcome_dim
        for m in self.methods:
            which = f"(method {m.label!r}) {where}"
            if m.learner == "sb3" and task.step_env_id is None:
                raise ConfigurationError(
                    f"methods: learner 'sb3' needs a task with a step-based env "
                    f"(Task.step_env_id); task {self.task!r} has none {which}"
                )
            if m.learner == "irl" and not task.demonstrations:
                raise ConfigurationError(
                    f"methods: learner 'irl' needs a task with demonstrations (the "
                    f"via-point tasks); task {self.task!r} has none {which}"
                )
            if m.learner == "transfer":
                bad = [t for t in m.options.get("targets", ()) if TASKS[t].outcome_dim != box]
                if bad:
                    raise ConfigurationError(
                        f"options['targets']: a transfer learns the box's {box}-d "
                        f"outcomes, so targets need outcome_dim {box}; {bad} differ {which}"
                    )

    def budget(self, quick: bool) -> tuple[int, int]:
        """``(iterations, samples)`` of the full or the quick budget."""
        if quick:
            return self.quick_iterations, self.quick_samples
        return self.iterations, self.samples


@dataclass
class RunResult:
    """One (method, seed) run: its per-iteration records and wall time."""

    method: str
    seed: int
    records: list[dict[str, Any]]
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)
