"""The generic experiment runner behind ``arl reproduce``.

An experiment (:class:`Experiment`) is a small declarative config: a task name (see
:data:`TASKS`), the methods to compare (:class:`Method`: policy learner, acquisition
function and its parameters, history window, sparse sampling, query budget), the
budgets (iterations x rollouts per iteration, full and ``--quick``), the oracle noise
and the number of seeds. :func:`run_experiment` runs every (method, seed) pair in its
own process (``concurrent.futures`` with the ``spawn`` start method, default 2
workers), with a tqdm progress bar over runs, and writes under ``OUT/NAME/``:

- ``runs/<method>_seed<k>.csv``: one row per iteration (:data:`RECORD_KEYS`:
  episodes, true reward of the policy mean, mean true reward of the samples, mean
  learned reward μ(o), queries, cumulative queries, GP hyper-parameters, ...);
- ``records.csv``: all of them, with ``method`` and ``seed`` columns;
- ``summary.json``: per method the final true reward, the best true reward the
  policy reached, total queries and (grasping) the final grade, each mean ± std over
  seeds; the config, the wall time and ``code_sha256`` (:func:`code_digest`);
- ``NAME.png``: the figure in the paper's style (mean ± std over seeds of true reward
  vs episodes, and cumulative queries vs episodes), or what :attr:`Experiment.kind`
  asks for.

Process-level work is plain functions of picklable arguments (the experiment config,
the method, the seed), so it works with ``spawn``. The torch thread count of each
worker is set to 1 (two workers on two cores).
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from arl_wrappers._atomic import atomic_open
from arl_wrappers.errors import StoreError

__all__ = [
    "MAX_SEED",
    "MAX_SEEDS",
    "RATER_KINDS",
    "RECORD_KEYS",
    "TASKS",
    "Experiment",
    "Method",
    "RunResult",
    "Task",
    "make_oracle",
    "read_records",
    "run_experiment",
    "run_method",
    "seed_list",
    "summarize",
]

#: The largest seed value (every seeded component, SB3's ``np.random.seed`` included,
#: accepts 0 .. 2**32 - 1).
MAX_SEED: int = 2**32 - 1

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


# --------------------------------------------------------------------------- tasks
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
    """

    name: str
    outcome_dim: int
    make_env: Callable[[], Any]
    true_reward: Callable[[Mapping[str, Any]], np.ndarray]
    init: Callable[[int], tuple[np.ndarray, float]]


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
    "via1": Task("via1", 2, _via_env(1), _via_reward, _zero_init(0.5)),
    "via2": Task("via2", 4, _via_env(2), _via_reward, _zero_init(0.5)),
    "pendulum": Task("pendulum", 1, _pendulum_env, _pendulum_reward, _zero_init(2.0)),
    "grasp_box": Task("grasp_box", 5, _grasp_env("box"), _grasp_reward, _grasp_init()),
    "grasp_pestle": Task("grasp_pestle", 5, _grasp_env("pestle"), _grasp_reward, _grasp_init()),
    "grasp_pestle_failing": Task(
        "grasp_pestle_failing",
        5,
        _grasp_env("pestle"),
        _grasp_reward,
        _grasp_init(PESTLE_FAILING_PRESHAPE),
    ),
}


# --------------------------------------------------------------------------- configs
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
            :class:`~arl_wrappers.GPRewardModel`; ``"transfer"``: ``targets``, the
            :data:`TASKS` learned with the box's ratings, default ``("grasp_pestle",)``).
        task: a key of :data:`TASKS` that replaces the experiment's task for this
            method (None: the experiment's).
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
        refit_from: hold the GP hyper-parameters at the model's defaults until it has
            this many ratings (see the field's docstring).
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
    refit_from: int = 0
    """GP hyper-parameters stay at the model's defaults until it holds this many
    ratings (0: re-fit after every iteration with new ratings, the library's default).
    Measured on fig10 (10 seeds): 5 made EPD stop after 2-3 ratings (741 +- 153), so
    the paper experiments keep 0."""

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


# --------------------------------------------------------------------------- one run
class _NoisyRewards:
    """Env proxy whose ``rollout_batch`` rewards are the oracle's noisy ratings.

    Vanilla REPS "queries the programmed expert for every sample": its training signal
    is the true reward plus N(0, noise_std²) (or ``reward_fn(out)`` for a hand-coded
    reward, noise 0).
    """

    def __init__(
        self,
        env: Any,
        reward_fn: Callable[[Mapping[str, Any]], np.ndarray],
        noise_std: float,
        seed: int,
    ) -> None:
        self.env = env
        self.reward_fn = reward_fn
        self.noise_std = float(noise_std)
        self.rng = np.random.default_rng(10_000 + seed)
        self.action_space = env.action_space
        self.observation_space = env.observation_space

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        return self.env.reset(*args, **kwargs)

    def step(self, action: Any) -> Any:  # pragma: no cover - the batch path is used
        return self.env.step(action)

    def rollout_batch(self, omegas: Any) -> dict[str, Any]:
        out = dict(self.env.rollout_batch(omegas))
        r = np.asarray(self.reward_fn(out), dtype=float)
        out["rewards"] = r + self.noise_std * self.rng.standard_normal(r.shape)
        return out


def make_acquisition(method: Method, epsilon: float, seed: int) -> Any:
    """The acquisition object of ``method`` (``"none"``/``"naive"``: None)."""
    from arl_wrappers import acquisition as acq

    p = dict(method.params)
    name = method.acquisition
    if name in ("none", "naive"):
        return None
    if name == "epd":
        return acq.EPD(
            kappa=p.get("kappa", 0.02),
            strategy=p.get("strategy", "sigma"),
            n_samples=p.get("n_samples", 10),
            epsilon=epsilon,
            seed=seed,
        )
    threshold = p.get("threshold", 1.1)
    if name == "pi":
        return acq.PI(xi=p.get("xi", 0.01), threshold=threshold)
    if name == "ei":
        return acq.EI(xi=p.get("xi", 0.01), threshold=threshold)
    if name == "ucb":
        return acq.UCB(delta=p.get("delta", 0.1), threshold=threshold)
    if name == "hedge":
        return acq.Hedge(threshold=threshold, seed=seed)
    from arl_wrappers.errors import ConfigurationError

    raise ConfigurationError(f"acquisition: unknown {name!r}")


#: The ``Method.options["rater"]["kind"]`` values of :func:`make_oracle`.
RATER_KINDS: tuple[str, ...] = ("noisy", "skip", "mistake", "quantised", "biased", "panel")


def make_oracle(method: Method, exp: Experiment, rate: Callable[[Any], float], seed: int) -> Any:
    """The programmed expert of ``method``: by default the paper's noisy oracle.

    ``method.options["rater"]`` (a mapping with a ``kind`` of :data:`RATER_KINDS` and
    that rater's arguments) picks one of the imperfect raters of
    :mod:`arl_wrappers.oracle` instead (the Fig. 7 substitute). Every rater adds the
    experiment's N(0, ``noise_std``²) noise, so its imperfection is the only
    difference to the noisy oracle:

    - ``skip``: :class:`~arl_wrappers.oracle.SkippingRater`, ``skip_below``;
    - ``mistake``: :class:`~arl_wrappers.oracle.MistakeRater`, ``mistake_prob``,
      ``rating_range``, ``mode``;
    - ``quantised``: :class:`~arl_wrappers.oracle.QuantizedRater`, ``levels``,
      ``rating_range``;
    - ``biased``: :class:`~arl_wrappers.oracle.BiasedRater`, ``scale``, ``offset``;
    - ``panel``: a :class:`~arl_wrappers.oracle.RaterPanel` of noisy oracles taking
      turns, one per entry of ``noise`` (their noise stds, instead of the
      experiment's), named ``rater-<std>``.
    """
    from arl_wrappers import oracle as orc
    from arl_wrappers.errors import ConfigurationError

    spec = dict(method.options.get("rater", {"kind": "noisy"}))
    kind = spec.pop("kind", "noisy")
    common: dict[str, Any] = {"noise_std": exp.noise_std, "seed": seed, "name": f"{kind}-rater"}
    if kind == "noisy":
        return orc.NoisyOracle(rate, exp.noise_std, seed=seed, name="noisy-oracle")
    if kind == "panel":
        members = [
            orc.NoisyOracle(rate, float(s), seed=1000 * seed + k, name=f"rater-{float(s):g}")
            for k, s in enumerate(spec["noise"])
        ]
        return orc.RaterPanel(members)
    if kind == "skip":
        return orc.SkippingRater(rate, float(spec["skip_below"]), **common)
    if kind == "mistake":
        return orc.MistakeRater(
            rate,
            float(spec["mistake_prob"]),
            tuple(spec["rating_range"]),
            mode=str(spec.get("mode", "uniform")),
            **common,
        )
    if kind == "quantised":
        return orc.QuantizedRater(rate, int(spec["levels"]), tuple(spec["rating_range"]), **common)
    if kind == "biased":
        return orc.BiasedRater(
            rate, float(spec.get("scale", 1.0)), float(spec.get("offset", 0.0)), **common
        )
    raise ConfigurationError(f"rater: unknown kind {kind!r}; expected one of {RATER_KINDS}")


def make_learner(
    task: Task,
    method: Method,
    exp: Experiment,
    seed: int,
    *,
    store: Any = None,
    seed_ratings: list[str] | None = None,
    max_queries: int | None = None,
) -> Any:
    """An :class:`~arl_wrappers.ActiveRewardLearner` for ``method`` (None: vanilla)."""
    from arl_wrappers.reward_model import GPRewardModel

    acquisition = make_acquisition(method, exp.epsilon, seed)
    if acquisition is None:
        return None
    if task.name.startswith("grasp"):

        def rate(ep: Any) -> float:  # the env's reward is the expert rating
            return float(ep.true_return)

    else:

        def rate(ep: Any) -> float:
            return float(task.true_reward({"outcomes": np.asarray(ep.outcome)[None]})[0])

    oracle = make_oracle(method, exp, rate, seed)
    opts = method.options
    extra: dict[str, Any] = {}
    if "query" in opts:  # comparisons: options query, pair {"kind", params}, effort
        from arl_wrappers.pair_acquisition import make_pair_acquisition

        pair = dict(opts.get("pair", {"kind": "epd"}))
        kind = pair.pop("kind", "epd")
        if kind == "epd":
            pair.setdefault("epsilon", exp.epsilon)
        if kind == "random":
            pair.setdefault("seed", seed)
        extra = {
            "query": opts["query"],
            "pair_acquisition": make_pair_acquisition(kind, **pair),
            "effort": opts.get("effort"),
            "max_queries_per_iteration": opts.get("max_queries_per_iteration"),
        }
    return _DelayedRefitLearner(
        exp.refit_from,
        GPRewardModel(
            task.outcome_dim,
            seed=seed,
            hyperpriors=opts.get("hyperpriors"),
            rater_model=opts.get("rater_model", "affine"),
        ),
        oracle,
        acquisition=acquisition,
        store=store,
        history=method.history,
        sparse=method.sparse,
        max_queries=method.max_queries if max_queries is None else max_queries,
        seed_ratings=seed_ratings,
        **extra,
    )


def _delayed_refit_class() -> type:
    from arl_wrappers.learner import ActiveRewardLearner

    class DelayedRefitLearner(ActiveRewardLearner):
        """:class:`ActiveRewardLearner` that starts re-fitting the GP's hyper-parameters
        only once it holds ``refit_from`` ratings (see :attr:`Experiment.refit_from`)."""

        def __init__(self, refit_from: int, *args: Any, **kwargs: Any) -> None:
            self.refit_from = int(refit_from)
            super().__init__(*args, **kwargs)

        def update(self, episodes: Any, policy_update: Any = None) -> Any:
            ready = self.model.n_ratings >= self.refit_from
            self.refit = ready
            queries = super().update(episodes, policy_update=policy_update)
            if not ready and self.model.n_ratings >= self.refit_from:
                self.model.fit()
            return queries

    return DelayedRefitLearner


def _DelayedRefitLearner(refit_from: int, *args: Any, **kwargs: Any) -> Any:  # noqa: N802
    return _delayed_refit_class()(refit_from, *args, **kwargs)


def _hyper(learner: Any) -> dict[str, Any]:
    m = getattr(learner, "model", None)
    if m is None or m.n_ratings == 0:
        return {}
    ls = np.atleast_1d(m.lengthscale.detach().cpu().numpy())
    return {
        "lengthscale": " ".join(f"{v:.4g}" for v in ls),
        "outputscale": m.outputscale,
        "noise": m.noise,
    }


def _policy_point(policy: Any) -> np.ndarray:
    mode = getattr(policy, "mode_mean", None)
    if callable(mode):  # HiREPS mixture: the most probable option's mean
        return np.asarray(mode(), dtype=float)
    return np.asarray(policy.mean, dtype=float)


def train_agent(
    task: Task,
    exp: Experiment,
    method: Method,
    seed: int,
    quick: bool,
    learner: Any,
    env: Any | None = None,
    hook: Any = None,
) -> tuple[list[dict[str, Any]], Any]:
    """Run REPS or HiREPS on ``task`` with ``learner`` (None: vanilla); returns
    ``(records, agent)``. Records have the :data:`RECORD_KEYS`. ``hook`` (if given)
    gets ``hook.policy_fn = lambda: agent.policy`` (the IRL baseline's sampling
    densities)."""
    from arl_wrappers.policy_search import REPS, GaussianPolicy, HiREPS

    iterations, samples = exp.budget(quick)
    true_env = task.make_env() if env is None else env
    agent_env = true_env
    if learner is None:
        if method.acquisition == "naive":
            from arl_envs.grasping import naive_reward

            agent_env = _NoisyRewards(
                true_env, lambda o: np.asarray(naive_reward(o["outcomes"])), 0.0, seed
            )
        else:
            agent_env = _NoisyRewards(true_env, task.true_reward, exp.noise_std, seed)
    d = true_env.action_space.shape[0]
    mean, std = task.init(d)
    opts = dict(method.options)
    if method.learner == "hireps":
        agent: Any = HiREPS(
            agent_env,
            epsilon=exp.epsilon,
            n_samples=samples,
            n_options=int(opts.get("n_options", 100)),
            reward_learner=learner,
            init_mean=mean,
            init_std=std,
            seed=seed,
        )
    else:
        policy = GaussianPolicy(mean, std**2 * np.eye(d), diagonal=True)
        agent = REPS(
            agent_env,
            epsilon=exp.epsilon,
            n_samples=samples,
            policy=policy,
            reward_learner=learner,
            m_step="ml",  # the paper's weighted-ML update, whatever REPS defaults to
            seed=seed,
        )
    if hook is not None:
        hook.policy_fn = lambda: agent.policy
    records: list[dict[str, Any]] = []

    def record(local: dict[str, Any]) -> None:
        rec = dict(local["record"])
        batch = local.get("batch")
        out = true_env.rollout_batch(_policy_point(agent.policy)[None])
        row: dict[str, Any] = {
            "method": method.label,
            "seed": seed,
            "iteration": rec.get("iteration"),
            "episodes": rec.get("episodes"),
            "true_reward": float(task.true_reward(out)[0]),
            "learned_reward": rec.get("learned_reward"),
            "queries": rec.get("queries"),
            "total_queries": rec.get("total_queries"),
            "kl": rec.get("kl"),
            "n_options": rec.get("n_options"),
            "seconds": rec.get("seconds"),
        }
        if method.acquisition == "naive":  # a hand-coded reward: no expert queries
            row["queries"], row["total_queries"] = 0, 0
        if "grades" in out:
            row["grade"] = int(np.asarray(out["grades"])[0])
        if batch is not None and getattr(batch, "outcomes", None) is not None:
            if task.name.startswith("grasp"):
                row["sample_true_reward"] = float(rec.get("true_reward", float("nan")))
                if learner is None:  # the env reward is naive/noisy: not the expert's
                    row["sample_true_reward"] = None
            else:
                true = task.true_reward({"outcomes": batch.outcomes})
                row["sample_true_reward"] = float(np.mean(true))
        row.update(_hyper(learner))
        if "rater" in method.options and learner is not None and learner.logs:
            row["skipped"] = len(learner.logs[-1].skipped)  # episodes the rater passed over
        records.append(row)

    warm_iters = int(opts.get("warmup_iterations", 0)) if not quick else 0
    warm_samples = int(opts.get("warmup_samples", samples))
    if warm_iters:
        agent.n_samples = warm_samples
        agent.learn(warm_iters * warm_samples, callback=record)
        agent.n_samples = samples
        iterations -= warm_iters
    if iterations > 0:
        agent.learn(iterations * samples, callback=record)
    return records, agent


def train_sb3(
    task: Task, exp: Experiment, method: Method, seed: int, quick: bool
) -> list[dict[str, Any]]:
    """An SB3 PPO agent on the task's *step-based* env through
    :class:`~arl_wrappers.ActiveRewardCallback` (Fig. 9's second policy learner).

    One PPO rollout = ``samples`` episodes = one learner iteration (as one REPS
    iteration); after each, the deterministic policy is rolled out once on the true
    reward (the task is deterministic). Only the via-point tasks have this wiring.
    """
    from arl_wrappers._optional import optional_imports

    with optional_imports("sb3", feature="the SB3 PPO runs"):
        import gymnasium as gym
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env

    from arl_wrappers.acquisition import REPSPolicyUpdate
    from arl_wrappers.epd_callback import ActiveRewardCallback
    from arl_wrappers.outcomes import info_final
    from arl_wrappers.wrappers import OutcomeWrapper

    env_id = {"via1": "arl/ViaPoint1-v0", "via2": "arl/ViaPoint2-v0"}[task.name]
    iterations, samples = exp.budget(quick)
    horizon = 100
    venv = make_vec_env(
        lambda: gym.make(env_id),
        n_envs=1,
        seed=seed,
        wrapper_class=OutcomeWrapper,
        wrapper_kwargs={"outcome_fn": info_final("outcome", dim=task.outcome_dim)},
    )
    learner = make_learner(task, method, exp, seed)
    callback = ActiveRewardCallback(
        learner, policy_update=REPSPolicyUpdate(exp.epsilon), bootstrap_truncated=False
    )
    n_steps = samples * horizon
    opts = dict(method.options)
    model = PPO(
        "MlpPolicy",
        venv,
        n_steps=n_steps,
        batch_size=int(opts.get("batch_size", min(n_steps, 500))),
        seed=seed,
        policy_kwargs={"log_std_init": float(opts.get("log_std_init", -1.0))},
        device="cpu",
    )
    eval_env = gym.make(env_id)
    records: list[dict[str, Any]] = []
    for it in range(iterations):
        t0 = time.perf_counter()
        model.learn(n_steps, callback=callback, reset_num_timesteps=(it == 0))
        obs, _ = eval_env.reset(seed=seed)
        done, info = False, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, term, trunc, info = eval_env.step(action)
            done = term or trunc
        row: dict[str, Any] = {
            "method": method.label,
            "seed": seed,
            "iteration": it,
            "episodes": (it + 1) * samples,
            "true_reward": float(task.true_reward({"outcomes": info["outcome"][None]})[0]),
            "queries": len(callback.iteration_queries),
            "total_queries": learner.total_queries,
            "seconds": time.perf_counter() - t0,
        }
        row.update(_hyper(learner))
        records.append(row)
    venv.close()
    eval_env.close()
    return records


def _slug(label: str) -> str:
    keep = [c.lower() if c.isalnum() else "_" for c in label]
    return "_".join(s for s in "".join(keep).split("_") if s)


def run_method(exp: Experiment, method: Method, seed: int, quick: bool, out: str) -> RunResult:
    """Run one (method, seed) of ``exp`` (in a worker process); writes its CSV."""
    import torch

    import arl_envs  # noqa: F401  (registers the ids)

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    task = TASKS[method.task or exp.task]
    extra: dict[str, Any] = {}
    if method.learner == "bo":
        from arl_wrappers.experiments.bo import run_bo

        records = run_bo(task, exp, method, seed, quick)
    elif method.learner == "irl":
        from arl_wrappers.experiments.irl import run_irl

        records = run_irl(task, exp, method, seed, quick)
    elif method.learner == "sb3":
        records = train_sb3(task, exp, method, seed, quick)
    elif method.learner == "transfer":
        records, extra = _run_transfer(exp, method, seed, quick, out)
    else:
        learner = make_learner(task, method, exp, seed)
        records, _ = train_agent(task, exp, method, seed, quick, learner)
    wall = time.perf_counter() - t0
    path = Path(out) / exp.name / "runs" / f"{_slug(method.label)}_seed{seed}.csv"
    _write_csv(path, records)
    return RunResult(method.label, seed, records, wall, extra)


def _run_transfer(
    exp: Experiment, method: Method, seed: int, quick: bool, out: str
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Grasping: learn the box with ARL, then each of ``method.options["targets"]``
    (default the pestle) from the box's stored ratings only, with no new queries."""
    from arl_wrappers.store import RatingStore

    folder = Path(out) / exp.name / "stores"
    folder.mkdir(parents=True, exist_ok=True)
    db = folder / f"{_slug(method.label)}_seed{seed}.db"
    if db.exists():
        db.unlink()
    box_run = f"box-seed{seed}"
    box_task = TASKS["grasp_box"]
    store = RatingStore(db, run_id=box_run, outcome_dim=box_task.outcome_dim)
    box_method = replace(method, label=f"{method.label} box")
    learner = make_learner(box_task, box_method, exp, seed, store=store)
    records, _ = train_agent(box_task, exp, box_method, seed, quick, learner)
    n_box = learner.total_queries
    store.close()
    for name in method.options.get("targets", ("grasp_pestle",)):
        target = TASKS[name]
        suffix = _TRANSFER_LABELS.get(name, name)
        store = RatingStore(
            db, run_id=f"{_slug(suffix)}-seed{seed}", outcome_dim=target.outcome_dim
        )
        target_method = replace(method, label=f"{method.label} {suffix}")
        learner = make_learner(
            target, target_method, exp, seed, store=store, seed_ratings=[box_run], max_queries=0
        )
        target_records, _ = train_agent(target, exp, target_method, seed, quick, learner)
        store.close()
        for r in target_records:
            r["transferred_ratings"] = n_box
        records += target_records
    return records, {"box_ratings": n_box, "store": str(db)}


#: How :func:`_run_transfer` labels a target task's curve (after the method's label).
_TRANSFER_LABELS = {"grasp_pestle": "pestle", "grasp_pestle_failing": "pestle, failing start"}


# --------------------------------------------------------------------------- I/O
def _write_csv(path: Path, records: Sequence[Mapping[str, Any]]) -> Path:
    """Write ``records`` to ``path`` atomically (the previous file survives a failure)."""
    _make_folder(path.parent)
    keys = list(RECORD_KEYS)
    for r in records:
        keys += [k for k in r if k not in keys]
    with atomic_open(path, "w", name="out", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        for r in records:
            writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})
    return path


def _make_folder(folder: Path) -> None:
    """``mkdir -p folder``; an OSError becomes a :class:`StoreError` naming ``out``."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"out: cannot create folder {str(folder)!r}: {exc}") from exc


def _check_out(out: str | Path) -> Path:
    """``out`` as a Path, refused (naming ``out``) unless it is or can become a folder.

    Creates nothing: a missing ``out`` passes when its nearest existing ancestor is a
    writable folder.
    """
    if not isinstance(out, str | os.PathLike):
        raise StoreError(f"out: expected a str or os.PathLike, got {type(out).__name__}")
    folder = Path(out)
    if not os.fspath(folder).strip():
        raise StoreError(f"out: expected a folder path, got {os.fspath(out)!r}")
    probe = folder
    while not probe.exists() and probe != probe.parent:
        if probe.is_symlink():  # a dangling link cannot become a folder
            raise StoreError(f"out: {str(probe)!r} is a broken symbolic link")
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise StoreError(f"out: {str(probe)!r} is a file, expected a folder")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise StoreError(f"out: folder {str(probe)!r} is not writable")
    return folder


def seed_list(seeds: Any, name: str = "seeds") -> list[int]:
    """The seeds of a run: a count K (seeds ``0..K-1``) or explicit seeds.

    Args:
        seeds: an int K in ``[1, MAX_SEEDS]`` or a non-empty sequence (iterable) of
            at most :data:`MAX_SEEDS` distinct ints in ``[0, MAX_SEED]``.
        name: the argument name used in error messages.

    Returns:
        The seeds, in the given order.

    Raises:
        ValueRangeError: (naming ``name``) anything else -- a count < 1 would run
            nothing and overwrite the results with empty ones.
    """
    from arl_wrappers.errors import ValueRangeError

    def is_int(v: Any) -> bool:
        return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)

    if is_int(seeds):
        count = int(seeds)
        if not 1 <= count <= MAX_SEEDS:
            raise ValueRangeError(f"{name}: expected a seed count in [1, {MAX_SEEDS}], got {count}")
        return list(range(count))
    if isinstance(seeds, str | bytes | Mapping) or not isinstance(seeds, Iterable):
        raise ValueRangeError(
            f"{name}: expected a seed count or a sequence of seeds, got {type(seeds).__name__}"
        )
    values = list(seeds)
    if not values:
        raise ValueRangeError(f"{name}: expected at least one seed, got none")
    if len(values) > MAX_SEEDS:
        raise ValueRangeError(f"{name}: expected at most {MAX_SEEDS} seeds, got {len(values)}")
    out: list[int] = []
    for v in values:
        if not is_int(v):
            raise ValueRangeError(f"{name}: expected integer seeds, got {v!r}")
        if not 0 <= int(v) <= MAX_SEED:
            raise ValueRangeError(f"{name}: expected seeds in [0, {MAX_SEED}], got {int(v)}")
        if int(v) in out:
            raise ValueRangeError(f"{name}: seed {int(v)} is given twice")
        out.append(int(v))
    return out


def read_records(path: str | Path) -> list[dict[str, Any]]:
    """Rows of a CSV written by the runner, numbers parsed (empty cells: None)."""
    rows = []
    with Path(path).open(newline="") as fh:
        for row in csv.DictReader(fh):
            parsed: dict[str, Any] = {}
            for k, v in row.items():
                if v == "":
                    parsed[k] = None
                    continue
                try:
                    parsed[k] = float(v) if k not in ("method", "lengthscale") else v
                except ValueError:
                    parsed[k] = v
            rows.append(parsed)
    return rows


def _mean_std(values: Iterable[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def summarize(exp: Experiment, results: Sequence[RunResult]) -> dict[str, Any]:
    """Per curve, mean ± std over seeds: the final true reward of the policy, the best
    true reward its policy reached over the run (``best_true_reward``: Table 2 reports
    "the best policy reached" after k user interactions), and total queries."""
    walls: dict[str, list[float]] = {}
    for r in results:
        walls.setdefault(r.method, []).append(r.wall_s)
    out: dict[str, Any] = {}
    for label, runs in _groups(results).items():
        last = [run[-1] for run in runs if run]
        parent = label if label in walls else next((m for m in walls if label.startswith(m)), label)
        out[label] = {
            "final_true_reward": _mean_std(rec["true_reward"] for rec in last),
            "best_true_reward": _mean_std(
                max(float(rec["true_reward"]) for rec in run) for run in runs if run
            ),
            "total_queries": _mean_std(float(rec.get("total_queries") or 0.0) for rec in last),
            "seeds": sorted(int(rec["seed"]) for rec in last),
            "wall_s": _mean_std(walls.get(parent, [])),
        }
        if any(rec.get("grade") is not None for rec in last):
            out[label]["final_grade"] = _mean_std(rec.get("grade") for rec in last)
    return out


def _groups(results: Sequence[RunResult]) -> dict[str, list[list[dict[str, Any]]]]:
    groups: dict[str, dict[int, list[dict[str, Any]]]] = {}
    for r in results:
        for rec in r.records:
            groups.setdefault(str(rec.get("method", r.method)), {}).setdefault(r.seed, []).append(
                rec
            )
    return {k: [v[s] for s in sorted(v)] for k, v in groups.items()}


def plot_experiment(exp: Experiment, results: Sequence[RunResult], path: str | Path) -> Path:
    """The experiment's figure (see :attr:`Experiment.kind`)."""
    from arl_wrappers import plots

    groups = _groups(results)
    if exp.kind == "queries":
        return plots.plot_reward_vs_queries(groups, path, title=exp.title)
    if exp.kind == "table":
        return plots.plot_table_bars(groups, path, title=exp.title)
    return plots.plot_learning_curves(groups, path, title=exp.title)


def run_experiment(
    exp: Experiment,
    seeds: int | Sequence[int] | None = None,
    *,
    quick: bool = False,
    out: str | Path = "results",
    workers: int = 2,
    progress_bar: bool = True,
    methods: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Run every (method, seed) of ``exp`` in parallel and write CSVs, figure, summary.

    Args:
        exp: the experiment.
        seeds: a count (seeds ``0..K-1``) or explicit seeds; default ``exp.seeds``.
        quick: the reduced ``--quick`` budget.
        out: results root; files go to ``out/exp.name/``.
        workers: worker processes (``spawn``); 1 runs in this process.
        progress_bar: a tqdm bar over runs.
        methods: only these method labels (default all).

    Returns:
        ``{"summary": ..., "figure": path, "records": path, "wall_s": ...}``.

    Raises:
        ValueRangeError: ``seeds`` (see :func:`seed_list`) or ``workers`` (an int
            >= 1) is out of range.
        ConfigurationError: ``exp`` is not an :class:`Experiment`, or ``methods``
            names no method of it.
        StoreError: ``out`` is a file or cannot be created or written.

    Every argument is checked before anything runs or is written. The per-run CSVs
    are written as their runs finish; ``records.csv``, the figure and
    ``summary.json`` only once every run has finished, each atomically (a failure
    leaves the previous file as it was).
    """
    from arl_wrappers.errors import ConfigurationError, ValueRangeError

    if not isinstance(exp, Experiment):
        raise ConfigurationError(f"exp: expected an Experiment, got {type(exp).__name__}")
    seeds_ = seed_list(exp.seeds if seeds is None else seeds)
    if isinstance(workers, bool) or not isinstance(workers, int | np.integer) or workers < 1:
        raise ValueRangeError(f"workers: expected an int >= 1, got {workers!r}")
    labels = [m.label for m in exp.methods]
    if methods is not None:
        if isinstance(methods, str) or not all(isinstance(m, str) for m in methods):
            raise ConfigurationError(f"methods: expected a sequence of labels, got {methods!r}")
        unknown = [m for m in methods if m not in labels]
        if not methods:
            raise ConfigurationError(f"methods: expected at least one of {labels}, got none")
        if unknown:
            raise ConfigurationError(
                f"methods: no method {unknown[0]!r} in {exp.name!r}; expected labels of {labels}"
            )
    folder = _check_out(out) / exp.name
    chosen = [m for m in exp.methods if methods is None or m.label in methods]
    jobs = [(m, s) for m in chosen for s in seeds_]
    _make_folder(folder)
    t0 = time.perf_counter()
    results: list[RunResult] = []
    bar = None
    if progress_bar:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), unit="run", desc=exp.name)
    try:
        if workers <= 1:
            for m, s in jobs:
                results.append(run_method(exp, m, s, quick, str(out)))
                if bar is not None:
                    bar.update(1)
        else:
            import multiprocessing as mp

            os.environ.setdefault("OMP_NUM_THREADS", "1")
            with ProcessPoolExecutor(
                max_workers=workers, mp_context=mp.get_context("spawn")
            ) as pool:
                futures: list[Future[RunResult]] = [
                    pool.submit(run_method, exp, m, s, quick, str(out)) for m, s in jobs
                ]
                for f in futures:
                    results.append(f.result())
                    if bar is not None:
                        bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    all_records = [rec for r in results for rec in r.records]
    # summary and figure first: a failure there leaves records.csv as it was
    summary = summarize(exp, results)
    figure = plot_experiment(exp, results, folder / f"{exp.name}.png")
    records_path = _write_csv(folder / "records.csv", all_records)
    doc = {
        "experiment": exp.name,
        "title": exp.title,
        "quick": quick,
        "seeds": seeds_,
        "budget": dict(zip(("iterations", "samples"), exp.budget(quick), strict=True)),
        "wall_s": wall,
        "methods": summary,
        "extra": {f"{r.method}/seed{r.seed}": r.extra for r in results if r.extra},
        "config": _config_doc(exp),
        "code_sha256": code_digest(),
    }
    with atomic_open(folder / "summary.json", "w", name="out") as fh:
        json.dump(doc, fh, indent=2, default=str)
    return {"summary": summary, "figure": figure, "records": records_path, "wall_s": wall}


def code_digest(root: str | Path | None = None) -> str:
    """SHA-256 over the source files that determine an experiment's numbers.

    Covers every ``*.py`` of ``arl_wrappers`` (except ``cli.py``, ``demo.py`` and the
    ``ui`` rating page: no experiment imports them) and every ``*.py`` / ``*.json``
    of ``arl_envs``, in path order.
    ``summary.json`` stores it as ``code_sha256``: a result was produced by the code
    of a checkout exactly when its digest equals ``code_digest()`` there.

    Args:
        root: a checkout (the folder holding ``arl_wrappers`` and ``envs/arl_envs``);
            default: the packages as imported.
    """
    import hashlib

    if root is None:
        import arl_envs
        import arl_wrappers

        pkg = Path(arl_wrappers.__file__).resolve().parent
        envs = Path(arl_envs.__file__).resolve().parent
    else:
        pkg, envs = Path(root) / "arl_wrappers", Path(root) / "envs" / "arl_envs"
    files = [
        (f.relative_to(pkg.parent), f)
        for f in sorted(pkg.rglob("*.py"))
        if f.name not in ("cli.py", "demo.py") and f.relative_to(pkg).parts[0] != "ui"
    ]
    files += [
        (f.relative_to(envs.parent), f)
        for f in sorted(envs.rglob("*"))
        if f.suffix in (".py", ".json") and "__pycache__" not in f.parts
    ]
    h = hashlib.sha256()
    for rel, f in files:
        h.update(rel.as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


def _config_doc(exp: Experiment) -> dict[str, Any]:
    d = asdict(exp)
    d["methods"] = [
        {**asdict(m), "params": dict(m.params), "options": dict(m.options)} for m in exp.methods
    ]
    return d
