"""``arl demo``: REPS + EPD on five-link reaching, with the paper's noisy oracle or a person.

The first end-to-end run of the product (paper Section 6.2.1): a 100-parameter DMP
policy on the simulated five-link arm learns from a Gaussian-process reward model over
the final joint angles (5-D); a programmed expert (the true reward plus N(0, 20²)
noise) rates only the episodes that the expected policy divergence picks. Writes, under
``--out``:

- ``ratings.db`` — every rating (SQLite, committed before use);
- ``demo.png`` — true reward (of the samples and of the policy mean) and cumulative
  queries vs episodes;
- ``history.csv`` — one row per iteration;
- with ``oracle="web"`` also ``agent.json`` (the agent after the last finished
  iteration) and ``ratings-media/`` (the videos shown on the page);

and prints a one-line summary (final true reward of the policy mean, ratings used,
wall time).

Settings (measured on 2-core machines, see REPRODUCTION.md): 50 rollouts per
iteration, 40 iterations, REPS ε = 0.5 with a *diagonal* Gaussian over the 100 DMP
weights (σ₀ = 1 rad; the full weighted covariance of 50 samples in 100-D has rank
≤ 49 and collapses), EPD κ = 0.02 with sigma points, GP re-fitted after each
iteration's queries.

A seed gives the same numbers on one machine whatever its core count (the run uses
``threads`` = 1 torch / BLAS threads); the BLAS kernels picked for the CPU and the
library versions still change them (the summary's ``environment`` lists both).

``query``: ``"rating"`` (default), ``"comparison"`` (two episodes, chosen by pair-EPD;
the noisy oracle compares two noisy ratings) or ``"mixed"`` (whichever scores higher).

A person in the loop (``oracle="web"``, ``arl demo --oracle web``): a
:class:`~arl_wrappers.ui.WebOracle` serves the rating page (one URL per rater, each
with the rater's token, printed before the first query); every queried episode is
replayed in the step-based ``arl/FiveLinkReach-v0`` (:func:`as_step_episode`) and shown
as a video, with the outcome as "joint k angle (rad)". Every answer is committed to
``ratings.db`` before the page confirms it. The run is resumable: its run id is
``demo-web-seed{seed}``, the learner reloads that run's stored ratings and comparisons
(``resume=True``), and after every iteration the agent is saved atomically to
``agent.json``; a restarted run loads it (:meth:`REPS.load`) and goes on with the
remaining iterations. The restored generator gives the same episodes (same ids, same
outcomes) after the checkpoint, so an episode rated or a pair compared before the
crash is not asked about again: its stored answer is already in the model. (The
reward model itself is rebuilt from the stored answers, with the outcome-scaling
statistics and the fitted hyper-parameters of the last finished iteration (the store's
progress record), and the interrupted iteration's stored answers are added to it as
the stopped run had added them. In one scripted run of 3 iterations × 20 samples, a
crash after one answer of iteration 1 resumed to the same 5 questions and the same
final reward as the run that never stopped (660.2). Before the record kept the rating
scale the fit was made in, that resumed run ended at 594.6; before it kept the
hyper-parameters, the model was re-fitted from its defaults and the run asked 21.)
"""

from __future__ import annotations

import contextlib
import csv
import os
import platform
import time
import uuid
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from arl_wrappers.oracle import ComparisonOracle, Oracle

__all__ = [
    "FIVE_LINK_OUTCOME_NAMES",
    "STEP_ENV_ID",
    "WEB_RATING_RANGE",
    "DemoConfig",
    "as_step_episode",
    "run_demo",
    "step_episode",
]

_MAX_THREADS = 1024
_ORACLES = ("noisy", "web")
_QUERIES = ("rating", "comparison", "mixed")
_MAX_VIDEO = 1024

#: the step-based five-link env the page replays episodes in (100 position targets)
STEP_ENV_ID = "arl/FiveLinkReach-v0"
#: names of the five outcome entries (final joint angles), as the page shows them
FIVE_LINK_OUTCOME_NAMES = [f"joint {k} angle (rad)" for k in range(1, 6)]
#: the rating page's slider: 0 (the tip far from the target) to 100 (on it)
WEB_RATING_RANGE = (0.0, 100.0)


@dataclass
class DemoConfig:
    """Configuration of ``arl demo``."""

    out: str = "results/demo"
    """output folder (ratings.db, demo.png, history.csv)"""
    seed: int = 0
    """seed of the policy, the oracle noise and the GP restarts"""
    iterations: int = 40
    """REPS iterations"""
    samples: int = 50
    """rollouts per iteration"""
    epsilon: float = 0.5
    """REPS KL bound"""
    kappa: float = 0.02
    """EPD query threshold"""
    noise_std: float = 20.0
    """the programmed expert's rating noise (the paper: 20)"""
    progress_bar: bool = True
    """show a progress bar"""
    threads: int = 1
    """torch and BLAS threads during the run (the numbers depend on it; 1: as documented)"""
    max_queries: int | None = None
    """answers to ask for over the run, stored ones included (None: no limit)"""
    oracle: str = "noisy"
    """who answers: "noisy" (the programmed expert) or "web" (people on the rating page)"""
    query: str = "rating"
    """what to ask: "rating", "comparison" (two episodes) or "mixed" (either)"""
    raters: list[str] | None = None
    """web: names of several raters (a token and a URL each); None: one rater"""
    host: str = "127.0.0.1"
    """web: the address the page listens on (loopback unless allow_remote)"""
    port: int = 0
    """web: the page's port (0: a free one; the printed URL has the real one)"""
    allow_remote: bool = False
    """web: allow a non-loopback host (anyone reaching it with a token can answer)"""
    timeout: float | None = None
    """web: seconds to wait for each answer before skipping it (None: wait)"""
    video_size: int = 320
    """web: width and height of the videos (pixels)"""
    frame_skip: int = 2
    """web: render every k-th of the 100 control steps (fewer frames render faster)"""


@contextlib.contextmanager
def _pinned_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads and ``n`` BLAS / OpenMP threads
    (numpy's OpenBLAS, torch's MKL, through threadpoolctl when installed); the previous
    counts are restored afterwards.

    Why: the GP reward model's predictions (MKL matrix products in torch) differ in the
    last bits between 1 and 2 threads, and 40 REPS iterations amplify such bits into
    other policies and rating counts; torch's default is one thread per core.
    """
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # pragma: no cover - botorch depends on threadpoolctl
            yield
        else:
            with threadpool_limits(limits=n):
                yield
    finally:
        torch.set_num_threads(before)


def _environment() -> dict[str, Any]:
    """What the demo's numbers depend on besides its config: the library versions,
    torch's thread count, the BLAS libraries loaded (kernel architecture, threads) and
    the variables that choose BLAS kernels."""
    from importlib.metadata import PackageNotFoundError, version

    import torch

    versions: dict[str, str | None] = {}
    for dist in ("numpy", "scipy", "torch", "gpytorch", "botorch", "mujoco"):
        try:
            versions[dist] = version(dist)
        except PackageNotFoundError:  # pragma: no cover - all are dependencies
            versions[dist] = None
    try:
        from threadpoolctl import threadpool_info
    except ImportError:  # pragma: no cover
        blas: list[dict[str, Any]] = []
    else:
        keep = ("internal_api", "version", "architecture", "num_threads")
        blas = [{k: lib.get(k) for k in keep} for lib in threadpool_info()]
    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "versions": versions,
        "torch_threads": torch.get_num_threads(),
        "blas": blas,
        "env": {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "MKL_CBWR")},
    }


# ------------------------------------------------------------------ episodes for the page
def _dmp_targets(omega: Any) -> np.ndarray:
    """The ``(100, 5)`` joint position targets (rad) the DMP of ``omega`` ``(100,)``
    sends to the step env, one per control step (the start pose excluded)."""
    from arl_envs import five_link
    from arl_wrappers._validation import as_vector

    w = as_vector(omega, "omega", length=five_link.make_dmp().n_params)
    pos, _, _ = five_link.make_dmp().rollout(w)
    return np.asarray(pos[0, 1:], dtype=np.float64)


def step_episode(omega: Any, episode_id: str) -> Any:
    """A five-link reach in the step env ``arl/FiveLinkReach-v0`` driven by the DMP of
    ``omega``: an :class:`~arl_wrappers.Episode` with its trajectory (100 steps of 5
    position targets, rad), the step env's outcome (final joint angles, rad), its true
    return, and a :class:`~arl_wrappers.Replay` that an
    :class:`~arl_wrappers.ui.EpisodeRenderer` renders as a video.

    Args:
        omega: ``(100,)`` DMP weights (the episodic env's action).
        episode_id: the episode's id.
    """
    import gymnasium as gym

    import arl_envs  # noqa: F401  (registers the ids)
    from arl_wrappers.episode import Episode, Replay, Trajectory

    env = gym.make(STEP_ENV_ID)
    try:
        obs, _ = env.reset(seed=0)
        traj = Trajectory(observations=[obs])
        info: dict[str, Any] = {}
        for target in _dmp_targets(omega):
            obs, reward, terminated, truncated, info = env.step(target)
            traj.observations.append(obs)
            traj.actions.append(target.tolist())
            traj.rewards.append(float(reward))
            traj.infos.append(info)
            if terminated or truncated:
                break
    finally:
        env.close()
    return Episode(
        outcome=np.asarray(info["outcome"], dtype=np.float64),
        episode_id=episode_id,
        true_return=float(sum(traj.rewards)),
        trajectory=traj,
        replay=Replay(seed=0, actions=traj.actions, env_id=STEP_ENV_ID),
    )


def as_step_episode(episode: Any) -> Any:
    """A REPS episode of the episodic five-link env as one the page can replay.

    REPS's episodes carry ``replay.actions = [omega]`` of the episodic env, which
    renders only a still frame of the final pose; the returned copy (same id, outcome,
    true return and info) replays the DMP's 100 position targets in
    ``arl/FiveLinkReach-v0``, so the video shows the reach, and the renderer's replay
    check compares the replayed final joint angles with the episode's outcome. An
    episode without a replay, or already of the step env, is returned as it is.
    """
    from arl_wrappers.episode import Episode, Replay

    replay = episode.replay
    if replay is None or replay.env_id == STEP_ENV_ID or len(replay.actions) != 1:
        return episode
    targets = _dmp_targets(replay.actions[0])
    return Episode(
        outcome=episode.outcome,
        episode_id=episode.episode_id,
        true_return=episode.true_return,
        replay=Replay(seed=0, actions=[t.tolist() for t in targets], env_id=STEP_ENV_ID),
        info=dict(episode.info),
    )


# ------------------------------------------------------------------ validation
def _check_config(cfg: DemoConfig) -> None:
    """Refuse a bad config before anything is built or written (messages name the field)."""
    from arl_wrappers._validation import check_int
    from arl_wrappers.errors import ConfigurationError

    check_int(cfg.threads, "threads", 1, _MAX_THREADS)
    if cfg.oracle not in _ORACLES:
        raise ConfigurationError(f"oracle: expected one of {_ORACLES}, got {cfg.oracle!r}")
    if cfg.query not in _QUERIES:
        raise ConfigurationError(f"query: expected one of {_QUERIES}, got {cfg.query!r}")
    check_int(cfg.iterations, "iterations")
    check_int(cfg.samples, "samples", 2)
    check_int(cfg.max_queries, "max_queries", optional=True)
    web = cfg.oracle == "web"
    raters = cfg.raters
    if raters is not None:
        if not web:
            raise ConfigurationError("raters: several raters need oracle='web'")
        names = list(raters) if isinstance(raters, list | tuple) else None
        if (
            not names
            or not all(isinstance(r, str) and r.strip() for r in names)
            or len(set(names)) != len(names)
        ):
            raise ConfigurationError(
                f"raters: expected a list of distinct non-empty names, got {raters!r}"
            )
    check_int(cfg.port, "port", 0, 65535)
    if not isinstance(cfg.host, str) or not cfg.host.strip():
        raise ConfigurationError(f"host: expected a host name or address, got {cfg.host!r}")
    if web and not cfg.allow_remote:
        from arl_wrappers.ui._http import is_loopback_host

        if not is_loopback_host(cfg.host):
            raise ConfigurationError(
                f"host: {cfg.host!r} is not a loopback address; the rating page listens on "
                "127.0.0.1 only unless you pass allow_remote=True (--allow-remote)"
            )
    t = cfg.timeout
    if t is not None and (
        isinstance(t, bool) or not isinstance(t, int | float) or not 0 < t < float("inf")
    ):
        raise ConfigurationError(f"timeout: expected seconds > 0 or None, got {t!r}")
    check_int(cfg.video_size, "video_size", 16, _MAX_VIDEO)
    check_int(cfg.frame_skip, "frame_skip", 1, 100)


# ------------------------------------------------------------------ the person's page
class _AnsweredBefore(Oracle, ComparisonOracle):
    """The web oracle, minus questions the store already holds an answer to.

    After a crash the restored agent repeats the interrupted iteration with the same
    episodes; their stored answers are already in the model (``resume=True``), so an
    episode rated or a pair compared before the crash is answered "skipped" here
    instead of being asked again (the learner then moves on to another candidate).
    The oracle hooks are the wrapped oracle's, and so is everything else
    (``__getattr__``).
    """

    def __init__(self, oracle: Any, store: Any) -> None:
        self._oracle = oracle
        self._rated = set(store.episode_ids())
        self._compared = {(c.episode_a, c.episode_b) for c in store.comparisons()}
        #: questions answered from the store instead of being asked again
        self.not_asked = 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self._oracle, name)

    # the hooks are class attributes of the base, out of __getattr__'s reach
    @property
    def name(self) -> str | None:
        return self._oracle.name

    @property
    def store(self) -> Any:
        return self._oracle.store

    @property
    def stores_ratings(self) -> bool:
        return self._oracle.stores_ratings

    @property
    def stores_comparisons(self) -> bool:
        return self._oracle.stores_comparisons

    @property
    def last_rater(self) -> str | None:
        return self._oracle.last_rater

    def attach(self, learner: Any) -> None:
        self._oracle.attach(learner)

    def rate(self, episode: Any, metadata: Any = None) -> float | None:
        if episode.episode_id in self._rated:
            self.not_asked += 1
            return None
        return self._oracle.rate(episode, metadata=metadata)

    def compare(self, episode_a: Any, episode_b: Any, metadata: Any = None) -> float | None:
        a, b = episode_a.episode_id, episode_b.episode_id
        if (a, b) in self._compared or (b, a) in self._compared:
            self.not_asked += 1
            return None
        return self._oracle.compare(episode_a, episode_b, metadata=metadata)


def _web_oracle(cfg: DemoConfig, store: Any, print_fn: Any) -> Any:
    """The rating page: REPS episodes replayed in the step env, one URL per rater."""
    from arl_wrappers.ui import EpisodeRenderer, WebOracle
    from arl_wrappers.ui.server import default_media_dir

    class FiveLinkRenderer(EpisodeRenderer):
        """Renders REPS's five-link episodes through :func:`as_step_episode`."""

        def render(self, episode: Any) -> Any:
            return super().render(as_step_episode(episode))

    media = default_media_dir(store)  # OUT/ratings-media/RUN, where `arl ui` looks
    size = cfg.video_size
    renderer = FiveLinkRenderer(
        media, make_kwargs={"width": size, "height": size}, frame_skip=cfg.frame_skip
    )
    return WebOracle(
        store,
        rating_range=WEB_RATING_RANGE,
        rating_step=1.0,
        renderer=renderer,
        media_dir=media,
        outcome_names=FIVE_LINK_OUTCOME_NAMES,
        raters=cfg.raters,
        timeout=cfg.timeout,
        print_fn=print_fn,
        host=cfg.host,
        port=cfg.port,
        allow_remote=cfg.allow_remote,
        title="Teach the five-link arm to reach the target",
    )


def _stored_iterations(store: Any) -> int:
    """The highest learner iteration a stored answer of the store's run was given in
    (-1: none)."""
    its = [r.metadata.get("iteration") for r in store.records()]
    its += [c.metadata.get("iteration") for c in store.comparisons()]
    return max((i for i in its if isinstance(i, int) and not isinstance(i, bool)), default=-1)


def _resumed_agent(cfg: DemoConfig, path: Path, env: Any, learner: Any) -> Any:
    """The agent saved at ``path`` (``REPS.load``), checked against ``cfg`` and the store."""
    from arl_wrappers.errors import ConfigurationError
    from arl_wrappers.policy_search import REPS

    agent = REPS.load(path, env=env, reward_learner=learner)
    for field, saved, given in (
        ("seed", agent.seed, cfg.seed),
        ("samples", agent.n_samples, cfg.samples),
        ("epsilon", agent.epsilon, cfg.epsilon),
    ):
        if saved != given:
            raise ConfigurationError(
                f"{field}: {str(path)!r} continues a run with {field} {saved!r}, not "
                f"{given!r}; pass the same settings to resume it, or another output folder"
            )
    return agent


def _check_checkpoint(store: Any, iteration: int, path: Path) -> None:
    """Refuse a checkpoint older than the stored answers (they would be of other
    episodes than the ones the agent makes next)."""
    from arl_wrappers.errors import ConfigurationError

    last = _stored_iterations(store)
    if last > iteration:
        state = f"is at iteration {iteration}" if path.exists() else "is missing"
        where = f"{str(path)!r} {state}"
        raise ConfigurationError(
            f"out: run {store.run_id!r} of {str(store.path)!r} holds answers of iteration "
            f"{last}, but {where}; the agent that asked them is needed to resume (or use "
            "another output folder)"
        )


# ------------------------------------------------------------------ the run
def _say(line: str) -> None:
    print(line, flush=True)


def run_demo(cfg: DemoConfig, print_fn: Any = _say) -> dict[str, Any]:
    """Run the demo; returns the summary (also printed by the CLI).

    Args:
        cfg: the settings.
        print_fn: with ``oracle="web"``, called with each line for the person (the
            page's URL per rater, a resumed run's checkpoint, each waiting query).

    Returns:
        The summary: ``final_true_reward`` (of the policy mean, of 1000),
        ``final_sample_true_reward``, ``answers`` (ratings and comparisons of the run,
        stored ones included; ``ratings`` and ``comparisons`` count each kind),
        ``from_store`` (answers reloaded from ``ratings.db`` at start), ``not_asked``
        (questions answered from the store after a crash), ``resumed_at`` (the
        checkpoint's iteration, None when the run started afresh), ``episodes``,
        ``wall_s``, ``store``, ``run_id``, ``plot``, ``urls`` (rater → URL; web only),
        ``config`` and ``environment``.

    Raises:
        ConfigurationError: a bad setting (naming it; before anything is written), or
            (web) ``agent.json`` of another seed / samples / epsilon, or older than the
            stored answers of the run.
    """
    _check_config(cfg)
    web = cfg.oracle == "web"
    if web:  # the page's videos: OSMesa when headless, chosen before mujoco is imported
        from arl_wrappers.ui.replay import ensure_headless_gl

        ensure_headless_gl()
    import arl_envs  # noqa: F401  (registers the ids)
    from arl_envs.five_link import FiveLinkReachEpisodicEnv, true_reward
    from arl_wrappers._atomic import atomic_open
    from arl_wrappers.acquisition import EPD
    from arl_wrappers.learner import ActiveRewardLearner
    from arl_wrappers.oracle import NoisyOracle
    from arl_wrappers.plots import plot_learning_curves
    from arl_wrappers.policy_search import REPS, GaussianPolicy
    from arl_wrappers.reward_model import GPRewardModel
    from arl_wrappers.store import RatingStore

    out = Path(cfg.out)
    env = FiveLinkReachEpisodicEnv()
    if web:  # a busy port or a host that does not resolve: refused before any file
        from arl_wrappers.ui.server import listen

        listen(cfg.host, cfg.port).close()
    out.mkdir(parents=True, exist_ok=True)
    db = out / "ratings.db"
    checkpoint = out / "agent.json"
    # a run of its own: two demos started in one second into one --out once shared one
    fresh = f"demo-seed{cfg.seed}-{int(time.time())}-{uuid.uuid4().hex[:8]}"
    run_id = f"demo-web-seed{cfg.seed}" if web else fresh
    store = RatingStore(db, run_id=run_id, outcome_dim=5)
    page: Any = None
    guard: _AnsweredBefore | None = None
    try:
        oracle: Any
        if web:
            page = _web_oracle(cfg, store, print_fn)
            oracle = guard = _AnsweredBefore(page, store)
        else:
            oracle = NoisyOracle(
                lambda ep: true_reward(ep.outcome),
                cfg.noise_std,
                seed=cfg.seed,
                name="noisy-oracle",
            )
        learner = ActiveRewardLearner(
            GPRewardModel(5, seed=cfg.seed),
            oracle,
            acquisition=EPD(kappa=cfg.kappa, epsilon=cfg.epsilon),
            store=store,
            resume=web,
            query=cfg.query,
            max_queries=cfg.max_queries,
        )
        from_store = learner.total_queries
        resumed_at: int | None = None
        if web and checkpoint.exists():
            agent = _resumed_agent(cfg, checkpoint, env, learner)
            resumed_at = agent.iteration
        else:
            d = env.action_space.shape[0]
            policy = GaussianPolicy(np.zeros(d), np.eye(d), diagonal=True)
            agent = REPS(
                env,
                epsilon=cfg.epsilon,
                n_samples=cfg.samples,
                policy=policy,
                reward_learner=learner,
                seed=cfg.seed,
                m_step="ml",  # the paper's weighted-ML update, explicit: not REPS's default
            )
            if web:  # the same episode ids in a run restarted before its first checkpoint
                agent.episode_prefix = f"seed{cfg.seed}-"
        if web:
            # the agent's iteration, not the learner's (the last stored answer's + 1):
            # the answers' metadata and the pair samples follow the agent, also when it
            # re-runs iterations after the last checkpoint or asked nothing in some
            learner.iteration = agent.iteration
            _check_checkpoint(store, agent.iteration, checkpoint)
            if resumed_at is not None:
                print_fn(
                    f"Resuming run {run_id} at iteration {resumed_at} of {cfg.iterations} "
                    f"({checkpoint}) with {from_store} stored answers"
                )
            elif from_store:
                print_fn(f"Run {run_id} restarts with {from_store} stored answers")
            if agent.iteration < cfg.iterations:
                page.start()  # the URLs (tokens included), before the first query

        def after_iteration(local: dict[str, Any]) -> None:
            rec = local["record"]
            mean = agent.policy.mean[None]
            rec["mean_true_reward"] = float(env.rollout_batch(mean)["rewards"][0])
            if web:
                agent.save(checkpoint)  # atomic: a crash keeps the previous checkpoint

        remaining = cfg.iterations - agent.iteration
        t0 = time.perf_counter()
        with _pinned_threads(cfg.threads):
            if remaining > 0:
                agent.learn(
                    remaining * agent.n_samples,
                    callback=after_iteration,
                    progress_bar=cfg.progress_bar,
                )
            environment = _environment()
        wall = time.perf_counter() - t0
        n_ratings = len(store)
        n_comparisons = store.n_comparisons()
        urls = dict(page.urls) if page is not None else None
    finally:
        if page is not None:
            page.close()
        store.close()
    history = agent.history
    keys = [
        "iteration",
        "episodes",
        "true_reward",
        "mean_true_reward",
        "learned_reward",
        "queries",
        "total_queries",
        "kl",
    ]
    with atomic_open(out / "history.csv", "w", name="out", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=keys, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(history)
    plot_learning_curves(
        {"EPD (samples)": [history]},
        out / "demo.png",
        title=f"five-link reaching, REPS + EPD (kappa={cfg.kappa}), seed {cfg.seed}",
    )
    summary = {
        "final_true_reward": history[-1]["mean_true_reward"] if history else None,
        "final_sample_true_reward": history[-1]["true_reward"] if history else None,
        "ratings": n_ratings,
        "comparisons": n_comparisons,
        "answers": learner.total_queries,
        "from_store": from_store,
        "not_asked": guard.not_asked if guard is not None else 0,
        "resumed_at": resumed_at,
        "episodes": agent.num_episodes,
        "wall_s": wall,
        "store": str(db),
        "run_id": run_id,
        "plot": str(out / "demo.png"),
        "urls": urls,
        "config": asdict(cfg),
        "environment": environment,
    }
    return summary
