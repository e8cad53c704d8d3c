"""Gymnasium wrappers: episodes into outcome records, rewards into μ(o) (docs/integrations.md).

:class:`OutcomeWrapper` (env side, no reward model) and :class:`ActiveRewardWrapper` (the
one line for an in-process env); the SB3 VecEnv wrapper is in :mod:`arl_wrappers.sb3`.
"""

from __future__ import annotations

import copy
import math
import numbers
import os
import pickle
import warnings
import weakref
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, SupportsFloat

import numpy as np

from arl_wrappers._optional import GYM_EXTRAS, optional_imports
from arl_wrappers._validation import check_flag as _flag
from arl_wrappers._validation import is_int

with optional_imports(GYM_EXTRAS, feature="arl_wrappers.wrappers (the Gymnasium wrappers)"):
    import gymnasium as gym

from arl_wrappers.acquisition import PolicyUpdateLike
from arl_wrappers.episode import EPISODE_KEY, Episode, Replay, Trajectory, new_episode_id
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.outcomes import compute_outcome, outcome_dim
from arl_wrappers.policy_search.reps_update import REPSUpdate
from arl_wrappers.step_features import FlatStepFeatures, compute_step

if TYPE_CHECKING:
    from arl_wrappers.learner import ActiveRewardLearner, Query

__all__ = [
    "ENV_REWARD_KEY",
    "EPISODE_KEY",
    "STEP_KEY",
    "ActiveRewardWrapper",
    "OutcomeWrapper",
    "finished_episodes",
]

#: info key of the env's own reward at every step (a float).
ENV_REWARD_KEY = "arl_env_reward"

#: Why a learned-reward env has no ``compute_reward`` (HER's goal relabelling).
HER_REFUSAL = (
    "env: compute_reward would give the goal env's task reward, which the learned "
    "reward replaces; a reward learned from whole episodes cannot be recomputed for "
    "relabelled goals, so HER (HerReplayBuffer) cannot train on it"
)
#: info key of the step features ψ_t at every step (a ``(p,)`` float64 array), when recorded.
STEP_KEY = "arl_step"

#: the keyword arguments ActiveRewardWrapper passes on to the recorder
_RECORDER_KWARGS = frozenset(
    {"info_key", "keep_trajectory", "record_state", "reseed", "step_features"}
)

_SEED_SALT = 0x41524C  # decorrelates the per-episode seeds from the env's own stream
#: episodes abandoned by ``reset()`` (none having ended through the wrapper) before it
#: warns that something outside ends them (Gymnasium's ``check_env`` abandons 4)
_DROPS_BEFORE_WARNING = 10


def _copy_obs(obs: Any, space: Any = None) -> Any:
    """A copy of an observation as it came: a dict stays a dict and a tuple a tuple
    (recursively: nested Dict and Tuple spaces), each leaf ``np.array(leaf, copy=True)``.

    ``space`` is the observation's (sub)space, or None when unknown: a tuple where the
    space is an array space (a Box observation an env hands over as a tuple of
    numbers) is copied into an array, as before Tuple spaces were copied as tuples.
    """
    if isinstance(obs, dict):
        subspaces = getattr(space, "spaces", None)
        if not isinstance(subspaces, dict):
            subspaces = {}
        return {k: _copy_obs(v, subspaces.get(k)) for k, v in obs.items()}
    if isinstance(obs, tuple) and getattr(space, "shape", None) is None:
        subspaces = getattr(space, "spaces", None)
        if not isinstance(subspaces, tuple) or len(subspaces) != len(obs):
            subspaces = (None,) * len(obs)
        return tuple(_copy_obs(v, sub) for v, sub in zip(obs, subspaces, strict=True))
    return np.array(obs, copy=True)


def _make_kwargs(spec: Any) -> dict[str, Any] | None:
    """The ``gym.make`` keywords that make the env of ``spec`` again, or None.

    ``spec.kwargs`` (the registered keywords updated with those given to ``gym.make``)
    without ``render_mode`` (the replay picks its own), plus ``max_episode_steps`` when
    the env's time limit (``spec.max_episode_steps``, set by a ``TimeLimit`` inside) is
    not the registered one (``-1``: none, as ``gym.make`` reads it). None when the
    keywords cannot be pickled: the record travels between processes (subprocess
    vector envs) and must stay picklable.
    """
    kwargs = dict(getattr(spec, "kwargs", None) or {})
    kwargs.pop("render_mode", None)
    limit = getattr(spec, "max_episode_steps", None)
    registered = gym.envs.registry.get(getattr(spec, "id", None))
    if registered is None or registered.max_episode_steps != limit:
        if limit is not None:
            kwargs["max_episode_steps"] = limit
        elif registered is not None:
            kwargs["max_episode_steps"] = -1
    try:
        pickle.dumps(kwargs)
    except Exception:  # a keyword that cannot travel: the kwargs stay unknown
        return None
    return kwargs


def _make_wrappers(spec: Any) -> tuple[Any, ...] | None:
    """The Gymnasium wrappers between ``gym.make``'s env and the recorder
    (``spec.additional_wrappers``, e.g. a ``RescaleAction``), which the replay must apply
    again; None when there are none, or when one cannot be made again (a wrapper
    that does not record its arguments) or cannot be pickled."""
    wrappers = tuple(getattr(spec, "additional_wrappers", None) or ())
    if not wrappers or any(getattr(w, "kwargs", None) is None for w in wrappers):
        return None
    try:
        pickle.dumps(wrappers)
    except Exception:  # a wrapper argument that cannot travel (e.g. a lambda)
        return None
    return wrappers


def _simulator_state(env: gym.Env) -> dict[str, np.ndarray] | None:
    """MuJoCo ``qpos``/``qvel`` of the unwrapped env, or None for other envs."""
    data = getattr(env.unwrapped, "data", None)
    qpos, qvel = getattr(data, "qpos", None), getattr(data, "qvel", None)
    if qpos is None or qvel is None:
        return None
    return {"qpos": np.array(qpos, copy=True), "qvel": np.array(qvel, copy=True)}


class _ResetSeedError(ValueRangeError, gym.error.Error):
    """A bad ``reset(seed=...)``: both the project's ValueRangeError and the
    ``gymnasium.error.Error`` that plain Gymnasium raises for it."""


def _check_reset_seed(seed: Any) -> int | None:
    """``reset``'s ``seed`` as a Python int >= 0, or None.

    Refused as Gymnasium refuses it (a bool, a float, ``"3"``, a NumPy float, a
    negative int), with :class:`_ResetSeedError` naming ``seed``; a NumPy int passes.
    """
    if seed is None:
        return None
    if not is_int(seed):
        raise _ResetSeedError(
            f"seed: expected a python int >= 0 or None (Gymnasium's reset seed), got "
            f"{seed!r} of type {type(seed).__name__}"
        )
    if seed < 0:
        raise _ResetSeedError(
            f"seed: expected a python int >= 0 or None (Gymnasium's reset seed), got {seed!r}"
        )
    return int(seed)


def _check_info_key(info_key: Any) -> str:
    """The info key of the episode records: a non-empty string."""
    if not isinstance(info_key, str) or not info_key:
        raise ConfigurationError(f"info_key: expected a non-empty string, got {info_key!r}")
    return info_key


def _check_policy_update(policy_update: Any) -> None:
    """EPD's policy update: None (episodic REPS) or a callable."""
    if policy_update is not None and not callable(policy_update):
        raise ConfigurationError(
            f"policy_update: expected a callable rewards (B, N) -> weights (B, N) or "
            f"None, got {type(policy_update).__name__}"
        )


def _warn_if_copied_learner(learner: Any, stacklevel: int) -> None:
    """Warn when ``learner`` was built in another process (this one holds a copy).

    The learner records its process id when it is built; an unpickled copy (a
    ``SubprocVecEnv`` or ``AsyncVectorEnv`` worker) keeps it.
    """
    origin = getattr(learner, "_pid", None)
    if isinstance(origin, int) and origin != os.getpid():
        warnings.warn(
            f"learner: this ActiveRewardWrapper runs in process {os.getpid()}, but its "
            f"learner was built in process {origin}: it holds a copy (e.g. in a "
            "SubprocVecEnv or AsyncVectorEnv worker), whose rewards, queries and "
            "refits the trainer never sees. Wrap the sub-envs with OutcomeWrapper "
            "and relabel in the trainer (ActiveRewardCallback, "
            "ActiveRewardVecEnvWrapper)",
            UserWarning,
            stacklevel=stacklevel + 1,
        )


class _SharedArgs(dict):  # type: ignore[type-arg]
    """Recorded constructor arguments that a copy of the env spec shares, not copies.

    Gymnasium deep-copies the spec of the wrapped env whenever an outer wrapper builds
    its own spec; the learner and the outcome function must stay the caller's objects
    (a copied learner would be a stale second learner), so ``deepcopy`` copies only
    this dict. Pickling (other processes) still copies the values.
    """

    def __deepcopy__(self, memo: dict[int, Any]) -> _SharedArgs:
        return _SharedArgs(self)


class _SharedEpisode(Episode):
    """An :class:`~arl_wrappers.Episode` that ``copy.deepcopy`` shares instead of copying.

    The records the wrappers emit are not modified after the episode's last step, and
    SB3's ``DummyVecEnv`` deep-copies every step's infos: copying each record's
    trajectory would cost about 0.2 ms per episode (measured on Reacher-v5, 50 steps),
    a few per cent of PPO's throughput. Pickling (subprocesses) is unaffected.
    """

    def __deepcopy__(self, memo: dict[int, Any]) -> _SharedEpisode:
        return self


class _EpisodeRecorder(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Records each episode and emits its :class:`~arl_wrappers.Episode` at the end.

    The shared machinery of :class:`OutcomeWrapper` and :class:`ActiveRewardWrapper`
    (see :class:`OutcomeWrapper` for the arguments). Both record their constructor
    arguments (by reference, see :meth:`_record_arguments`), so ``env.spec.make()`` /
    ``gym.make(env.spec)`` re-create the wrapped env.
    """

    def _record_arguments(self, **kwargs: Any) -> None:
        """What ``env.spec`` re-creates the wrapper with (the first call wins).

        The values are kept as given, not copied, also in the deep copies of the
        spec that outer wrappers make (:class:`_SharedArgs`).
        """
        if not hasattr(self, "_saved_kwargs"):
            self._saved_kwargs: dict[str, Any] = _SharedArgs(kwargs)

    def __init__(
        self,
        env: gym.Env,
        outcome_fn: Callable[[Trajectory], Any] | None,
        *,
        env_reward: bool = False,
        info_key: str = EPISODE_KEY,
        keep_trajectory: bool = True,
        record_state: bool = True,
        reseed: bool = True,
        step_features: Callable[[Any, Any, Any], Any] | None = None,
    ) -> None:
        if not isinstance(env, gym.Env):
            raise ConfigurationError(f"env: expected a gymnasium.Env, got {type(env).__name__}")
        if outcome_fn is None and step_features is None:
            raise ConfigurationError(
                "outcome_fn: expected a callable outcome_fn(traj) -> (d,) (or step_features "
                "for a per-step reward model), got None"
            )
        if outcome_fn is not None and not callable(outcome_fn):
            raise ConfigurationError(
                f"outcome_fn: expected a callable outcome_fn(traj) -> (d,), got "
                f"{type(outcome_fn).__name__}"
            )
        if step_features is not None and not callable(step_features):
            raise ConfigurationError(
                f"step_features: expected a callable features(obs, action, next_obs) -> (p,), "
                f"got {type(step_features).__name__}"
            )
        _check_info_key(info_key)
        env_reward = _flag(env_reward, "env_reward")
        keep_trajectory = _flag(keep_trajectory, "keep_trajectory")
        record_state = _flag(record_state, "record_state")
        reseed = _flag(reseed, "reseed")
        gym.Wrapper.__init__(self, env)
        inner: Any = env
        autoreset = getattr(gym.wrappers, "Autoreset", None)
        while isinstance(inner, gym.Wrapper):
            if isinstance(inner, _EpisodeRecorder) and inner.info_key == info_key:
                raise ConfigurationError(
                    f"env: already wrapped by an OutcomeWrapper writing info[{info_key!r}]"
                )
            if autoreset is not None and isinstance(inner, autoreset):
                name = type(self).__name__
                raise ConfigurationError(
                    f"env: holds a gymnasium Autoreset wrapper inside the {name}: it "
                    f"resets the env on the step after an episode ends, which the {name} "
                    f"never sees (it records from its own reset()); put it outside: "
                    f"Autoreset({name}(env, ...))"
                )
            inner = inner.env
        self.outcome_fn = outcome_fn
        self.step_features = step_features
        self.step_dim: int | None = getattr(step_features, "dim", None)
        self.env_reward = bool(env_reward)
        self.info_key = info_key
        self.keep_trajectory = bool(keep_trajectory)
        self.record_state = bool(record_state)
        self.reseed = bool(reseed)
        self.outcome_dim: int | None = (
            outcome_dim(outcome_fn, env.observation_space)
            if outcome_fn is not None
            else self.step_dim
        )
        self.n_episodes = 0
        self.n_dropped = 0
        self._warned_drops = False
        self._warned_reward = False
        self._kwargs_of: tuple[Any, dict[str, Any] | None, tuple[Any, ...] | None] | None = None
        self._seed_rng: np.random.Generator | None = None
        self._traj: Trajectory | None = None
        self._replay: Replay | None = None
        self._steps: list[np.ndarray] = []

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset the env (with a recorded seed) and start recording an episode."""
        seed = _check_reset_seed(seed)
        if self._traj is not None and len(self._traj) > 0:
            self.n_dropped += 1
            if self.n_episodes == 0 and self.n_dropped >= _DROPS_BEFORE_WARNING:
                self._warn_dropped()
        if seed is not None:
            self._seed_rng = np.random.default_rng([seed, _SEED_SALT])
            episode_seed: int | None = seed
        elif self.reseed:
            if self._seed_rng is None:
                self._seed_rng = np.random.default_rng()
            episode_seed = int(self._seed_rng.integers(2**31 - 1))
        else:
            episode_seed = None
        obs, info = self.env.reset(seed=episode_seed, options=options)
        spec = self.env.spec
        self._traj = Trajectory(observations=[_copy_obs(obs, self.observation_space)])
        self._steps = []
        self._replay = Replay(
            seed=episode_seed,
            actions=self._traj.actions,
            initial_state=_simulator_state(self.env) if self.record_state else None,
            env_id=spec.id if spec is not None else None,
            reset_options=dict(options) if options else None,
            env_kwargs=self._env_kwargs(spec),
            env_wrappers=self._make_info(spec)[1],
        )
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step the env, record the transition, emit the record at the episode end."""
        if self._traj is None:
            raise gym.error.ResetNeeded("OutcomeWrapper: call reset() before step()")
        obs, reward, terminated, truncated, info = self.env.step(action)
        env_reward = float(reward)
        traj = self._traj
        traj.observations.append(_copy_obs(obs, self.observation_space))
        traj.actions.append(_copy_obs(action, self.action_space))  # a dict stays a dict
        traj.rewards.append(env_reward)
        traj.infos.append(dict(info))  # a copy: later keys (ours, the VecEnv's) stay out
        info[ENV_REWARD_KEY] = env_reward
        if self.step_features is not None:
            # a copy: fn may return (a view of) the env's obs or the caller's action
            # array, which envs/loops reuse in place; ψ must keep this step's values
            psi = compute_step(
                self.step_features, traj.observations[-2], action, obs, self.step_dim
            ).copy()
            if self.step_dim is None:
                self.step_dim = int(psi.shape[0])
            self._steps.append(psi)
            info[STEP_KEY] = psi
        if terminated or truncated:
            info[self.info_key] = self._finish(bool(terminated), bool(truncated))
        return obs, (env_reward if self.env_reward else 0.0), terminated, truncated, info

    # ---------------------------------------------------------------- internals
    def _make_info(self, spec: Any) -> tuple[dict[str, Any] | None, tuple[Any, ...] | None]:
        """(:func:`_make_kwargs`, :func:`_make_wrappers`) of ``spec``, worked out once
        per spec; (None, None) without a spec."""
        if spec is None:
            return None, None
        cached = getattr(self, "_kwargs_of", None)
        if cached is None or cached[0] is not spec:
            cached = self._kwargs_of = (spec, _make_kwargs(spec), _make_wrappers(spec))
        return cached[1], cached[2]

    def _env_kwargs(self, spec: Any) -> dict[str, Any] | None:
        """The ``gym.make`` keywords of ``spec``: a new dict each call; None without a
        spec or when they are not known."""
        kwargs = self._make_info(spec)[0]
        return None if kwargs is None else dict(kwargs)

    def _true_return(self, rewards: list[float]) -> float | None:
        """Σ of the env's rewards, or None (with a RuntimeWarning, once) when it is not
        finite: the env's return is monitoring only, never the reward model's input."""
        ret = float(np.sum(rewards))
        if math.isfinite(ret):
            return ret
        if not getattr(self, "_warned_reward", False):
            self._warned_reward = True
            warnings.warn(
                f"env reward: the env's rewards of an episode sum to {ret} (a non-finite "
                f"env reward); its record is emitted with true_return=None (the env's "
                f"return is monitoring only: it never reaches the reward model). "
                f"{type(self).__name__} warns once",
                RuntimeWarning,
                stacklevel=4,
            )
        return None

    def _warn_dropped(self) -> None:
        """Warn (once) that episodes keep being abandoned before the wrapper sees an end."""
        if getattr(self, "_warned_drops", False):
            return
        self._warned_drops = True
        name = type(self).__name__
        warnings.warn(
            f"env: {self.n_dropped} episodes were abandoned by reset() before their end "
            f"and none has ended through this {name}: it never sees terminated/truncated, "
            "so no episode record is emitted (and no learned reward is given). A wrapper "
            "that ends episodes (TimeLimit, or one that terminates them) probably sits "
            f"outside it: put time limits and other wrappers that end episodes inside the "
            f"{name} ({name}(TimeLimit(env, ...)); gym.make(..., max_episode_steps=...) "
            "puts the TimeLimit inside)",
            UserWarning,
            stacklevel=3,
        )

    def _finish(self, terminated: bool, truncated: bool) -> Episode:
        traj, replay = self._traj, self._replay
        assert traj is not None and replay is not None
        steps = np.stack(self._steps) if self._steps else None
        if self.outcome_fn is not None:
            outcome = compute_outcome(self.outcome_fn, traj, self.outcome_dim)
        else:  # per-step model: the outcome is a summary, the mean step features
            assert steps is not None
            outcome = steps.mean(axis=0)
        if self.outcome_dim is None:
            self.outcome_dim = int(outcome.shape[0])
        self.n_episodes += 1
        self._traj = self._replay = None
        return _SharedEpisode(
            outcome=outcome,
            episode_id=new_episode_id(),
            true_return=self._true_return(traj.rewards),
            trajectory=traj if self.keep_trajectory else None,
            replay=replay,
            info={"length": len(traj), "terminated": terminated, "truncated": truncated},
            steps=steps,
        )


class OutcomeWrapper(_EpisodeRecorder):
    """Records each episode and emits its :class:`~arl_wrappers.Episode` at the end.

    At the last step of an episode (``terminated or truncated``) the step's ``info``
    gets ``info[info_key]``: an :class:`~arl_wrappers.Episode` with

    - ``outcome``: ``outcome_fn(trajectory)``, ``(d,)`` float64;
    - ``episode_id``: ``"<pid>-<counter>-<random hex>"``, unique across subprocesses;
    - ``true_return``: Σ of the env's own rewards (monitoring; never the model's input),
      None when it is not finite (a ``RuntimeWarning`` says so, once per wrapper);
    - ``trajectory``: the :class:`~arl_wrappers.Trajectory` (``keep_trajectory``); the
      observations are copies as they came (a tuple stays a tuple, a dict a dict, also
      nested, each array copied);
    - ``replay``: :class:`~arl_wrappers.Replay` with the reset seed, the actions, the
      MuJoCo state after the reset (``initial_state``), the env id, its ``gym.make``
      keywords (``env_kwargs``, from ``env.spec``), the Gymnasium wrappers inside this
      one (``env_wrappers``) and the reset options;
    - ``info``: ``{"length": T, "terminated": bool, "truncated": bool}``.

    Every step's info also gets ``info["arl_env_reward"]`` (the env's own reward).
    The record is not modified after it is emitted; ``copy.deepcopy`` returns it as
    is (SB3's ``DummyVecEnv`` deep-copies every step's infos).

    Seeding: with ``reseed=True`` every ``reset()`` without a seed passes the env a
    fresh seed drawn from a generator seeded by the last explicit seed (fresh entropy
    if none), so each episode's :class:`~arl_wrappers.Replay` seed reproduces it and
    seeded runs stay deterministic. ``reseed=False`` leaves resets alone (the replay
    seed is then None except after an explicit seed).

    Args:
        env: the env to wrap (Box, Discrete, Dict or Tuple spaces; ``TimeLimit``
            inside, Gymnasium's ``Autoreset`` outside: one inside is refused).
        outcome_fn: ``outcome_fn(traj) -> (d,)`` (see :mod:`arl_wrappers.outcomes`).
        env_reward: pass the env's reward through as the step reward (default False:
            the wrapper's reward is 0.0; trainer-side relabelling supplies μ(o)).
        info_key: the info key of the episode record.
        keep_trajectory: attach the trajectory to the record (False: only the
            outcome and the replay handle travel back from subprocesses).
        record_state: store the MuJoCo state after each reset in the replay handle.
        reseed: draw a replayable seed for each unseeded reset (see above).
        step_features: record per-step features ψ_t for a
            :class:`~arl_wrappers.StepRewardModel`: a callable ``(obs, action,
            next_obs) -> (p,)`` or ``"flat"`` (:class:`~arl_wrappers.step_features.
            FlatStepFeatures` of the env's spaces). Every step's info then gets
            ``info["arl_step"]`` and the record ``steps`` ``(T, p)``; ``outcome_fn`` may
            be None (the outcome is then the mean step features). With neither
            ``outcome_fn`` nor ``step_features``: ``"flat"``.

    The constructor arguments are recorded (the outcome function by reference, not
    copied), so ``env.spec.make()`` re-creates the wrapped env (``check_env`` does).
    Records compare by content, not by id (:class:`~arl_wrappers.Episode`), so the
    infos of two seeded runs are equal also when an episode ends at the first step
    (``check_env``'s determinism check; the arl/*Episodic envs).

    Attributes:
        outcome_dim: d when known before the first episode (from ``outcome_fn`` and
            the observation space), else None until the first episode ends.
        n_episodes: episodes finished so far.
        n_dropped: episodes abandoned by a ``reset()`` before their end (the 10th while
            none has ended through the wrapper warns, once: a wrapper outside it, e.g.
            a ``TimeLimit``, ends the episodes it should see end).

    Example:
        >>> import gymnasium as gym
        >>> from arl_wrappers.outcomes import FinalObservation
        >>> env = OutcomeWrapper(gym.make("CartPole-v1"), FinalObservation(index=[0, 2]))
        >>> _ = env.reset(seed=0)
        >>> done = False
        >>> while not done:
        ...     _, reward, terminated, truncated, info = env.step(0)
        ...     done = terminated or truncated
        >>> episode = info["arl_episode"]
        >>> episode.outcome.shape, reward, episode.true_return, episode.replay.seed
        ((2,), 0.0, 11.0, 0)
    """

    def __init__(
        self,
        env: gym.Env,
        outcome_fn: Callable[[Trajectory], Any] | None = None,
        *,
        env_reward: bool = False,
        info_key: str = EPISODE_KEY,
        keep_trajectory: bool = True,
        record_state: bool = True,
        reseed: bool = True,
        step_features: Callable[[Any, Any, Any], Any] | str | None = None,
    ) -> None:
        # recorded (not copied) arguments: ``env.spec.make()`` re-creates the wrapper
        self._record_arguments(
            outcome_fn=outcome_fn,
            env_reward=env_reward,
            info_key=info_key,
            keep_trajectory=keep_trajectory,
            record_state=record_state,
            reseed=reseed,
            step_features=step_features,
        )
        super().__init__(
            env,
            outcome_fn,
            env_reward=env_reward,
            info_key=info_key,
            keep_trajectory=keep_trajectory,
            record_state=record_state,
            reseed=reseed,
            # neither given: the flat step features, as ActiveRewardWrapper's default
            step_features=_step_features(
                "flat" if outcome_fn is None and step_features is None else step_features, env
            ),
        )


class ActiveRewardWrapper(_EpisodeRecorder):
    """The one line: outcomes, the query loop and the learned reward μ(o) in one env.

    For a single in-process env (or the sub-envs of a Gymnasium ``SyncVectorEnv`` or
    an SB3 ``DummyVecEnv``: they share the learner object, and with it one iteration
    in progress, so ``update_every`` counts the episodes all of them finish). The step
    reward is

    - μ(o_episode), the reward model's posterior mean at the episode's outcome, at the
      episode's last step (terminated or truncated), and
    - 0.0 at every other step

    (a sparse terminal reward; its sum over the episode is μ(o)). With a learner on a
    :class:`~arl_wrappers.StepRewardModel` the reward is dense instead: μ_f(ψ_t), the
    posterior mean of the latent per-step reward at the step's features ψ_t
    (``step_features``, default :class:`~arl_wrappers.step_features.FlatStepFeatures`:
    the flattened observation and action), plus the model's ``episode_offset`` at the
    last step; ``outcome_fn`` is then optional. With
    ``auto_update=True``, every ``update_every`` finished episodes form an iteration:
    ``learner.update(episodes, policy_update)`` runs the query loop (asks the oracle,
    stores ratings, refits) *before* the reward of the episode that completed the
    iteration is computed. ``auto_update=False`` freezes the model from the env's
    point of view: updates are left to a callback (:class:`~arl_wrappers.
    ActiveRewardCallback`) or to :meth:`update`. A learner that changes between two
    seeded runs makes the env non-deterministic, so Gymnasium's and SB3's
    ``check_env`` need a frozen model (``auto_update=False`` and a learner that is not
    updated meanwhile).

    Re-creating: the constructor arguments are recorded in ``env.spec`` by reference,
    so ``env.spec.make()`` (``gym.make(env.spec)``, what ``check_env`` does) wraps a
    fresh inner env around *the same* learner and policy update (the reward μ(o) is
    the learner's: a re-created env must not hold a stale copy of it). The re-created
    env shares the learner's :attr:`pending` episodes. The spec cannot be written to JSON
    (``env.spec.to_json()``): the learner is a live object, not a setting. Likewise
    ``copy.deepcopy(env)`` copies the env but shares the learner, the policy update, the
    outcome function and :attr:`pending`.

    The rewards are computed when the step happens: an off-policy agent's replay
    buffer keeps the ones it stored before a refit. For SAC/TD3/DQN, wrap the env
    with :class:`OutcomeWrapper` and train with :class:`~arl_wrappers.
    ActiveRewardCallback`, which relabels the replay buffer after every refit.

    Do not use it in subprocess vector envs (``SubprocVecEnv``, ``AsyncVectorEnv``):
    each worker would hold its own stale copy of the learner (a wrapper built in
    another process than its learner warns, and so does one built in the trainer and
    handed to the workers, e.g. ``lambda: env``, at its first ``reset()`` there). Wrap
    the sub-envs with :class:`OutcomeWrapper` and relabel on the trainer side instead.

    Evaluation envs (SB3's ``EvalCallback``, a test loop): an eval env built the same
    way would hand its evaluation episodes (e.g. deterministic ones) to the learner's
    iteration in progress, as training samples. Build it with ``auto_update=False``:
    it serves the same learned reward μ(o) but never adds its episodes to
    :attr:`pending` (do not call its :meth:`update`: that runs the training envs'
    pending iteration). To evaluate on the env's own reward, use the bare env or
    ``OutcomeWrapper(env, outcome_fn, env_reward=True)``. SB3's ``evaluate_policy``
    scores the ``Monitor``'s return: μ(o) with ``Monitor(ActiveRewardWrapper(...))``,
    the env's own with the ``Monitor`` inside (``make_vec_env(...,
    wrapper_class=ActiveRewardWrapper)``).

    Other wrappers that end episodes (``TimeLimit`` & co.) belong inside it: one outside
    ends episodes it never sees, so none is recorded (it warns when the 10th episode is
    abandoned by ``reset()`` while none has ended through it).

    Args:
        env: the env to wrap.
        outcome_fn: ``outcome_fn(traj) -> (d,)``; d must equal the model's outcome_dim
            (optional with a StepRewardModel: the outcome is then the mean step features).
        learner: the :class:`~arl_wrappers.ActiveRewardLearner` (required).
        update_every: finished episodes per learner iteration (≥ 1).
        policy_update: the surrogate policy update EPD scores with (rewards
            ``(B, N)`` → weights ``(B, N)``); default episodic REPS,
            :class:`~arl_wrappers.policy_search.REPSUpdate` (ε = 0.5).
        auto_update: run the query loop from inside the env (see above).
        **kwargs: :class:`OutcomeWrapper` keyword arguments (``info_key``,
            ``keep_trajectory``, ``record_state``, ``reseed``, ``step_features`` — a
            callable ``(obs, action, next_obs) -> (p,)`` or ``"flat"``; not ``env_reward``).

    Raises:
        ConfigurationError: (naming the argument) an env that is not a Gymnasium env
            (or holds Gymnasium's ``Autoreset``: it belongs outside), a learner without
            ``update``/``reward``/``model.outcome_dim``, an ``update_every`` that is not
            an int >= 1, a ``policy_update`` that is not callable, a flag that is not a
            bool, an unknown keyword argument.
        ShapeError: ``outcome_fn`` produces outcomes of another length than the
            learner's model expects.

    Attributes:
        pending: the finished episodes of the learner's iteration in progress (one
            list for every ActiveRewardWrapper on the same learner).
        last_queries: the queries of the latest update.

    Example:
        >>> import gymnasium as gym
        >>> import arl_wrappers as arl
        >>> from arl_wrappers.outcomes import EpisodeLength
        >>> oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=0)
        >>> learner = arl.ActiveRewardLearner(arl.GPRewardModel(1), oracle)
        >>> env = ActiveRewardWrapper(gym.make("CartPole-v1"), EpisodeLength(), learner,
        ...                           update_every=2)
        >>> _ = env.reset(seed=0)
        >>> _ = env.action_space.seed(0)
        >>> for _ in range(100):
        ...     _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        ...     if terminated or truncated:
        ...         _ = env.reset()
        >>> learner.iteration >= 1 and learner.total_queries >= 1
        True
    """

    def __init__(
        self,
        env: gym.Env,
        outcome_fn: Callable[[Trajectory], Any] | None = None,
        learner: ActiveRewardLearner | None = None,
        *,
        update_every: int = 10,
        policy_update: PolicyUpdateLike | None = None,
        auto_update: bool = True,
        **kwargs: Any,
    ) -> None:
        unknown = sorted(set(kwargs) - _RECORDER_KWARGS)
        if unknown:
            raise ConfigurationError(
                f"{unknown[0]}: not an ActiveRewardWrapper argument (its keyword "
                f"arguments: update_every, policy_update, auto_update, "
                f"{', '.join(sorted(_RECORDER_KWARGS))}; the reward is always μ(o))"
            )
        model_dim = getattr(getattr(learner, "model", None), "outcome_dim", None)
        per_step = bool(getattr(learner, "per_step", False))
        if (
            not callable(getattr(learner, "update", None))
            or not callable(getattr(learner, "reward", None))
            or isinstance(model_dim, bool)
            or not (isinstance(model_dim, numbers.Integral) or (per_step and model_dim is None))
        ):
            raise ConfigurationError(
                f"learner: expected an ActiveRewardLearner, got {type(learner).__name__}"
            )
        if (
            isinstance(update_every, bool)
            or not isinstance(update_every, numbers.Integral)
            or update_every < 1
        ):
            raise ConfigurationError(f"update_every: expected an int >= 1, got {update_every!r}")
        _check_policy_update(policy_update)
        auto_update = _flag(auto_update, "auto_update")
        _warn_if_copied_learner(learner, stacklevel=2)
        if not per_step and outcome_fn is None:
            raise ConfigurationError(
                "outcome_fn: the learner's GPRewardModel rates outcomes: pass "
                "outcome_fn(traj) -> (d,), or build the learner on a StepRewardModel for a "
                "per-step reward from the observations and actions"
            )
        if not per_step and kwargs.get("step_features") is not None:
            raise ConfigurationError(
                "step_features: only a learner on a StepRewardModel uses step features"
            )
        # recorded by reference: ``env.spec.make()`` wraps a fresh env around this learner
        self._record_arguments(
            outcome_fn=outcome_fn,
            learner=learner,
            update_every=update_every,
            policy_update=policy_update,
            auto_update=auto_update,
            **kwargs,
        )
        if per_step:
            step_fn = _step_features(kwargs.pop("step_features", None) or "flat", env)
            step_dim = getattr(step_fn, "dim", None)
            if model_dim is not None and step_dim is not None and step_dim != model_dim:
                raise ShapeError(
                    f"step_features: produces {step_dim} entries per step, but the learner's "
                    f"StepRewardModel has step_dim={model_dim}"
                )
            kwargs["step_features"] = step_fn
        super().__init__(env, outcome_fn, env_reward=False, **kwargs)
        if per_step and model_dim is not None and self.step_dim is None:
            self.step_dim = int(model_dim)  # the first step's ψ is checked against it
        if not per_step:
            model_dim = int(model_dim)
            if self.outcome_dim is not None and self.outcome_dim != model_dim:
                raise ShapeError(
                    f"outcome_fn: produces outcomes of length {self.outcome_dim}, but the "
                    f"learner's model has outcome_dim={model_dim}"
                )
            self.outcome_dim = model_dim
        self.per_step = per_step
        self.learner = learner
        self.update_every = int(update_every)
        self.policy_update = policy_update if policy_update is not None else REPSUpdate()
        self.auto_update = auto_update
        self.last_queries: list[Query] = []
        try:  # one iteration in progress per learner, however many envs it rewards
            self._pending = _PENDING.setdefault(learner, [])
        except TypeError:  # a learner that cannot be a weak key: this env's own list
            self._pending = []
        # the process this wrapper last checked its learner in: a wrapper that reaches
        # another one (unpickled or forked into a vector env's worker) checks at reset
        self._process = os.getpid()

    def __deepcopy__(self, memo: dict[int, Any]) -> ActiveRewardWrapper:
        """A copy of the wrapper and its inner env around *the same* learner.

        The learner, the policy update, the outcome function and the learner's
        :attr:`pending` episodes are shared, not copied (a copied learner would be a
        stale second learner, as in :class:`_SharedArgs`); the env and the episode in
        progress are copied.
        """
        for shared in (self.learner, self.policy_update, self.outcome_fn, self._pending):
            if shared is not None:
                memo.setdefault(id(shared), shared)
        cls = type(self)
        new = cls.__new__(cls)
        memo[id(self)] = new
        for key, value in self.__dict__.items():
            new.__dict__[key] = copy.deepcopy(value, memo)
        return new

    @property
    def pending(self) -> list[Episode]:
        """The finished episodes of the learner's iteration in progress."""
        return self._pending

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset (see :class:`OutcomeWrapper`); warns once when it runs in another process
        than its learner was built in (a copy unpickled or forked into a worker)."""
        if self._process != os.getpid():
            self._process = os.getpid()
            _warn_if_copied_learner(self.learner, stacklevel=2)
        return super().reset(seed=seed, options=options)

    def compute_reward(self, *args: Any, **kwargs: Any) -> Any:
        """Refused: a goal env's ``compute_reward`` (what SB3's ``HerReplayBuffer``
        relabels goals with) is the task reward, which this env replaces."""
        raise ConfigurationError(HER_REFUSAL)

    def update(self) -> list[Query]:
        """Run the learner's query loop over the pending episodes now; removes them
        (for every ActiveRewardWrapper on this learner) once ``learner.update`` has
        returned. An update that raises (Ctrl-C while the person rates, an oracle's
        error) leaves them pending: the next update hands them to the learner again,
        which continues its interrupted iteration."""
        episodes = list(self._pending)
        if episodes:
            self.last_queries = self.learner.update(episodes, policy_update=self.policy_update)
        del self._pending[: len(episodes)]  # exactly those handed over
        return self.last_queries

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        """Step; at an episode's end the reward is μ(o_episode), else 0.0."""
        obs, _, terminated, truncated, info = super().step(action)
        reward = 0.0
        episode = info.get(self.info_key)
        if isinstance(episode, Episode):
            if self.auto_update:
                self.pending.append(episode)
                if len(self.pending) >= self.update_every:
                    self.update()
            if not self.per_step:
                reward = float(self.learner.reward(episode.outcome[None, :])[0])
        if self.per_step:
            reward = float(self.learner.step_reward(info[STEP_KEY][None, :])[0])
            if isinstance(episode, Episode):
                reward += self.learner.model.episode_offset
        return obs, reward, terminated, truncated, info


#: each learner's finished episodes not yet handed to ``learner.update``, shared by
#: the ActiveRewardWrappers on it (the sub-envs of one in-process vector env)
_PENDING: weakref.WeakKeyDictionary[Any, list[Episode]] = weakref.WeakKeyDictionary()


def _step_features(step_features: Any, env: Any) -> Any:
    """``"flat"`` → the env's default :class:`FlatStepFeatures`; anything else as given."""
    if isinstance(step_features, str):
        if step_features != "flat":
            raise ConfigurationError(
                f"step_features: expected a callable, 'flat' or None, got {step_features!r}"
            )
        return FlatStepFeatures.for_env(env)
    return step_features


def _masked_episodes(infos: dict[str, Any], info_key: str) -> list[tuple[int, Episode]]:
    """``(index, Episode)`` from one level of Gymnasium's vector infos (``_key`` masks)."""
    values, mask = infos.get(info_key), infos.get(f"_{info_key}")
    if values is None:
        return []
    return [
        (i, ep)
        for i, ep in enumerate(values)
        if (mask is None or mask[i]) and isinstance(ep, Episode)
    ]


def finished_episodes(infos: Any, info_key: str = EPISODE_KEY) -> list[tuple[int, Episode]]:
    """``(env index, Episode)`` of every episode that ended in a vector-env step.

    Reads both layouts, ordered by env index: SB3 VecEnvs (a list of per-env info
    dicts) and Gymnasium vector envs (a dict of arrays with ``_key`` masks), in each
    ``autoreset_mode``: ``NEXT_STEP`` and ``DISABLED`` put the last step's info, and so
    the record, at the top level (``infos[info_key]``); ``SAME_STEP`` resets the
    sub-env in the same step and moves the last step's info to
    ``infos["final_info"]`` (mask ``infos["_final_info"]``), the record to
    ``infos["final_info"][info_key]``.
    """
    if isinstance(infos, dict):
        out = _masked_episodes(infos, info_key)
        final, final_mask = infos.get("final_info"), infos.get("_final_info")
        if isinstance(final, dict):
            out += [
                (i, ep)
                for i, ep in _masked_episodes(final, info_key)
                if final_mask is None or final_mask[i]
            ]
            out.sort(key=lambda item: item[0])
        return out
    out = []
    for i, info in enumerate(infos):
        ep = info.get(info_key)
        if isinstance(ep, Episode):
            out.append((i, ep))
    return out
