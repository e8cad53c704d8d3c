"""One run's pieces: the acquisition, oracle and learner of a method, and the agents' loops."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from arl_wrappers.errors import ConfigurationError, ValueRangeError
from arl_wrappers.experiments.config import TASKS, Experiment, Method, Task

__all__ = [
    "RATER_KINDS",
    "check_method",
    "make_acquisition",
    "make_learner",
    "make_oracle",
    "train_agent",
    "train_sb3",
]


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
    """The acquisition object of ``method`` (``"none"``/``"naive"``: None): the
    library's :func:`~arl_wrappers.acquisition.make_acquisition` with ``method.params``,
    the experiment's ε (EPD) and the run's seed (EPD, GP-Hedge)."""
    from arl_wrappers.acquisition import make_acquisition as build

    if method.acquisition in ("none", "naive"):
        return None
    seeded = {"epd": {"epsilon": epsilon, "seed": seed}, "hedge": {"seed": seed}}
    return build(method.acquisition, **seeded.get(method.acquisition, {}), **method.params)


def make_pair_acquisition(method: Method, epsilon: float, seed: int) -> Any:
    """The comparison acquisition of ``method`` (``options["pair"]``: a ``kind`` of
    :func:`~arl_wrappers.pair_acquisition.make_pair_acquisition`, default ``"epd"``, and
    its parameters), with the experiment's ε (pair-EPD) and the run's seed (random
    pairs)."""
    from arl_wrappers.pair_acquisition import make_pair_acquisition as build

    pair = dict(method.options.get("pair", {"kind": "epd"}))
    kind = pair.pop("kind", "epd")
    if kind == "epd":
        pair.setdefault("epsilon", epsilon)
    if kind == "random":
        pair.setdefault("seed", seed)
    return build(kind, **pair)


#: the learners whose runs build a GP reward learner (:func:`make_learner`)
_GP_LEARNERS = ("reps", "hireps", "sb3", "transfer")


def check_method(method: Method, exp: Experiment) -> None:
    """Build ``method``'s reward learner once (seed 0: its acquisitions, oracle, GP and
    learner) and drop it, so that what they refuse is refused before any run starts
    (each run builds its own). The ``bo`` and ``irl`` learners build none: their
    options, ``params['l2']`` and ``max_queries`` are checked when the
    :class:`Method` is made, as are HiREPS ``n_options`` and the SB3 options.

    Raises:
        ConfigurationError, ValueRangeError: naming the argument, e.g. ``acquisition``
            or ``pair_acquisition`` (an unknown name or a parameter it does not take),
            ``options['rater']`` (a key its kind lacks or does not take), or
            ``acquisition`` ``"naive"`` on a task without a hand-coded reward.
    """
    if method.learner not in _GP_LEARNERS:
        return
    task = TASKS[method.task or exp.task]
    if method.acquisition == "naive" and task.naive is None:
        raise ConfigurationError(
            f"acquisition: 'naive' needs a task with a hand-coded reward; "
            f"{task.name!r} has none (method {method.label!r})"
        )
    make_learner(task, method, exp, 0)


#: each rater kind's (required, optional) keys besides ``kind``
_RATER_KEYS: dict[str, tuple[frozenset[str], frozenset[str]]] = {
    "noisy": (frozenset(), frozenset()),
    "skip": (frozenset({"skip_below"}), frozenset()),
    "mistake": (frozenset({"mistake_prob", "rating_range"}), frozenset({"mode"})),
    "quantised": (frozenset({"levels", "rating_range"}), frozenset()),
    "biased": (frozenset(), frozenset({"scale", "offset"})),
    "panel": (frozenset({"noise"}), frozenset()),
}

#: The ``Method.options["rater"]["kind"]`` values of :func:`make_oracle`.
RATER_KINDS: tuple[str, ...] = tuple(_RATER_KEYS)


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

    raw = method.options.get("rater", {"kind": "noisy"})
    if not isinstance(raw, Mapping):
        raise ConfigurationError(
            f"options['rater']: expected a mapping with a 'kind', got {raw!r} "
            f"(method {method.label!r})"
        )
    spec = dict(raw)
    kind = spec.pop("kind", "noisy")
    if kind not in _RATER_KEYS:
        raise ConfigurationError(f"rater: unknown kind {kind!r}; expected one of {RATER_KINDS}")
    required, optional = _RATER_KEYS[kind]
    missing, unknown = sorted(required - set(spec)), sorted(set(spec) - required - optional)
    if missing or unknown:
        raise ConfigurationError(
            f"options['rater']: kind {kind!r} needs {sorted(required)} and may take "
            f"{sorted(optional)}; missing {missing}, not taken {unknown} "
            f"(method {method.label!r})"
        )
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
    raise AssertionError(kind)  # pragma: no cover - every kind of _RATER_KEYS is built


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
    from arl_wrappers.learner import ActiveRewardLearner
    from arl_wrappers.reward_model import GPRewardModel

    acquisition = make_acquisition(method, exp.epsilon, seed)
    if acquisition is None:
        return None
    if task.expert_in_env:

        def rate(ep: Any) -> float:  # the env's reward is the expert rating
            if ep.true_return is None:  # the recorder's mark of a non-finite env return
                raise ValueRangeError(
                    f"true_return: episode {ep.episode_id!r} has no finite env return, "
                    f"which this task's expert rates by"
                )
            return float(ep.true_return)

    else:

        def rate(ep: Any) -> float:
            return float(task.true_reward({"outcomes": np.asarray(ep.outcome)[None]})[0])

    oracle = make_oracle(method, exp, rate, seed)
    opts = method.options
    extra: dict[str, Any] = {"max_queries_per_iteration": opts.get("max_queries_per_iteration")}
    if "query" in opts:  # comparisons: options query, pair {"kind", params}, effort
        extra["query"] = opts["query"]
        if opts["query"] != "rating":
            extra["pair_acquisition"] = make_pair_acquisition(method, exp.epsilon, seed)
        extra["effort"] = opts.get("effort")
    return ActiveRewardLearner(
        GPRewardModel(
            task.outcome_dim,
            seed=seed,
            hyperpriors=opts.get("hyperpriors"),
            rater_model=opts.get("rater_model", "affine"),
            ard=opts.get("ard", True),
            tie_comparison_noise=opts.get("tie_comparison_noise", True),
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
            agent_env = _NoisyRewards(true_env, task.naive, 0.0, seed)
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
            if task.expert_in_env:
                row["sample_true_reward"] = float(rec.get("true_reward", float("nan")))
                if learner is None:  # the env reward is naive/noisy: not the expert's
                    row["sample_true_reward"] = None
            else:
                true = task.true_reward({"outcomes": batch.outcomes})
                row["sample_true_reward"] = float(np.mean(true))
                row["best_sample_true_reward"] = float(np.max(true))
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
    reward (the task is deterministic). Only tasks with a ``step_env_id`` (the
    via-point tasks) have this wiring.
    """
    env_id = task.step_env_id
    if env_id is None:
        raise ConfigurationError(
            f"task: {task.name!r} has no step-based env (Task.step_env_id) for the SB3 runs"
        )
    from arl_wrappers._optional import optional_imports

    with optional_imports("sb3", feature="the SB3 PPO runs"):
        import gymnasium as gym
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.logger import Logger

    from arl_wrappers.acquisition import REPSPolicyUpdate
    from arl_wrappers.outcomes import info_final
    from arl_wrappers.sb3 import ActiveRewardCallback
    from arl_wrappers.wrappers import OutcomeWrapper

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
    # no output, no folder: SB3's default logger makes /tmp/SB3-<time> at every learn()
    model.set_logger(Logger(folder=None, output_formats=[]))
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
