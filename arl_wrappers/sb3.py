"""Stable-Baselines3 adapters: the callback and the VecEnv wrapper (docs/integrations.md).

Import it explicitly or through ``arl_wrappers`` (lazily); ``import arl_wrappers``
never imports SB3.
"""

from __future__ import annotations

import inspect
import numbers
from collections import deque
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from arl_wrappers._optional import optional_imports
from arl_wrappers._validation import check_flag, check_int
from arl_wrappers.acquisition import PolicyUpdateLike
from arl_wrappers.episode import EPISODE_KEY, Episode
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.policy_search.reps_update import REPSUpdate
from arl_wrappers.wrappers import (
    HER_REFUSAL,
    STEP_KEY,
    ActiveRewardWrapper,
    OutcomeWrapper,
    _check_info_key,
    _check_policy_update,
    finished_episodes,
)

with optional_imports("sb3", feature="ActiveRewardCallback"):
    import torch as th
    from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
    from stable_baselines3.common.vec_env import VecEnvWrapper, VecNormalize, unwrap_vec_wrapper
    from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

if TYPE_CHECKING:
    from arl_wrappers.learner import ActiveRewardLearner, Query

__all__ = ["ActiveRewardCallback", "ActiveRewardVecEnvWrapper", "EpisodeEnd"]

_REWARD_MODES = ("sparse", "uniform", "dense")


@dataclass
class EpisodeEnd:
    """Where a finished episode sits in the agent's buffer.

    Attributes:
        episode: the record from ``infos[env]["arl_episode"]``.
        pos: the buffer row of its last transition (``buffer.pos`` during ``_on_step``).
        env: the env index (buffer column).
        step: the callback's count of vector steps before this one (a global row index).
        length: T, the episode's number of steps.
    """

    episode: Episode
    pos: int
    env: int
    step: int
    length: int


def _episode_length(episode: Episode) -> int:
    length = episode.info.get("length")
    if length is None and episode.replay is not None:
        length = len(episode.replay.actions)
    if length is None and episode.trajectory is not None:
        length = len(episode.trajectory)
    return max(1, int(length or 1))


def _light(episode: Episode) -> Episode:
    """The episode without its trajectory (what a stored replay-buffer end keeps)."""
    return Episode(outcome=episode.outcome, episode_id=episode.episode_id)


def _targets(
    ends: list[EpisodeEnd], oldest: int, buffer_size: int, uniform: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rows, columns, episode index and share of μ for every buffer cell to write.

    A cell holding global step ``s`` is still in the buffer iff ``s >= oldest``.
    Sparse: one cell per episode (its end), share 1. Uniform: the episode's cells in
    the buffer, share 1/T each.
    """
    rows, cols, which, share = [], [], [], []
    for j, end in enumerate(ends):
        if end.step < oldest:
            continue
        k = np.arange(min(end.length, end.step - oldest + 1)) if uniform else np.zeros(1, int)
        rows.append((end.pos - k) % buffer_size)
        cols.append(np.full(k.size, end.env))
        which.append(np.full(k.size, j))
        share.append(np.full(k.size, 1.0 / end.length if uniform else 1.0))
    if not rows:
        empty = np.zeros(0, dtype=int)
        return empty, empty, empty, np.zeros(0)
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(which), np.concatenate(share)


def _check_learner(learner: Any, methods: tuple[str, ...]) -> bool:
    """Refuse a learner lacking ``model`` or one of ``methods``; return its ``per_step``.

    A learner on a StepRewardModel (``per_step``) must also have ``step_reward``.
    """
    per_step = bool(getattr(learner, "per_step", False))
    if per_step:
        methods = (*methods, "step_reward")
    missing = [m for m in methods if not callable(getattr(learner, m, None))]
    if missing or not hasattr(learner, "model"):
        what = f" (no {missing[0]}())" if missing else " (no model)"
        raise ConfigurationError(
            f"learner: expected an ActiveRewardLearner, got {type(learner).__name__}{what}"
        )
    return per_step


def _stack_obs(observations: list[Any]) -> Any:
    if isinstance(observations[0], dict):
        return {k: np.stack([o[k] for o in observations]) for k in observations[0]}
    return np.stack([np.asarray(o) for o in observations])


class ActiveRewardCallback(BaseCallback):
    """Trains an SB3 agent on the learned reward μ(o), querying the oracle via EPD & co.

    See the module docstring for what happens when. The agent's env must be wrapped
    with :class:`~arl_wrappers.OutcomeWrapper` (e.g. ``make_vec_env(env_id,
    wrapper_class=OutcomeWrapper, wrapper_kwargs={"outcome_fn": ...})``); the callback
    raises a :class:`~arl_wrappers.errors.ConfigurationError` naming the problem at the
    first episode end without ``info["arl_episode"]``. An
    :class:`~arl_wrappers.ActiveRewardWrapper` env also emits the records; give it
    ``auto_update=False`` so that only the callback runs the learner's iterations (the
    same for an :class:`ActiveRewardVecEnvWrapper` around the training env).

    Args:
        learner: the :class:`~arl_wrappers.ActiveRewardLearner` (trainer process).
        policy_update: surrogate policy update for EPD, rewards ``(B, N)`` → weights
            ``(B, N)`` over the iteration's episodes; default
            :class:`~arl_wrappers.policy_search.REPSUpdate` (ε = 0.5).
        reward: ``"sparse"`` — μ(o) at the episode's last step, 0 elsewhere;
            ``"uniform"`` — μ(o)/T at each of its steps still in the buffer;
            ``"dense"`` — with a :class:`~arl_wrappers.StepRewardModel`: μ_f(ψ_t) at
            every step from the step features in ``info["arl_step"]`` (the env wrapped
            with ``OutcomeWrapper(step_features=...)``), the model's ``episode_offset``
            added at each episode's last step; every stored transition is relabelled
            after each refit. Default: ``"dense"`` for a step model, else ``"sparse"``.
        refit_every: off-policy only: finished episodes per learner iteration (query
            loop + GP refit + relabelling of the whole replay buffer). On-policy
            algorithms run one iteration per rollout.
        bootstrap_truncated: on-policy: re-add SB3's γ·V(terminal_obs) for episodes
            ended by a time limit (SB3's behaviour; False treats truncation as the
            episode's true end, which fits a terminal outcome reward).
        info_key: the info key of the episode records.
        verbose: 1 prints one line per iteration.

    Raises:
        ConfigurationError: at construction, naming the argument: a ``learner`` without
            ``update``/``reward``/``rewards_for``/``model`` (and ``step_reward`` on a
            StepRewardModel), a ``policy_update`` that is neither None nor callable, a
            ``bootstrap_truncated`` that is not True/False, an empty or non-string
            ``info_key``, a ``refit_every`` that is not an int >= 1, a ``verbose`` that
            is not an int >= 0; when ``learn`` starts (naming ``model`` or ``env``): an
            algorithm or buffer it cannot relabel (HER), ``VecNormalize(norm_reward=True)``,
            sub-envs that are ``ActiveRewardWrapper(auto_update=True)``, a VecEnv
            wrapped in ``ActiveRewardVecEnvWrapper(auto_update=True)``, an off-policy
            replay buffer already holding transitions this callback did not record (pass
            the same callback to every ``learn`` of a model), another replay buffer than
            the one this callback relabels (a new model, or one loaded: a new callback).

    Attributes:
        n_episodes: episodes seen so far.
        iteration_queries: the queries of the latest iteration.

    Example:
        >>> import arl_wrappers as arl
        >>> from stable_baselines3 import PPO
        >>> from stable_baselines3.common.env_util import make_vec_env
        >>> from arl_wrappers.outcomes import FinalObservation
        >>> venv = make_vec_env("CartPole-v1", n_envs=2, seed=0,
        ...     wrapper_class=arl.OutcomeWrapper,
        ...     wrapper_kwargs={"outcome_fn": FinalObservation(index=[0, 2])})
        >>> oracle = arl.NoisyOracle(lambda ep: ep.true_return, noise_std=1.0, seed=0)
        >>> learner = arl.ActiveRewardLearner(arl.GPRewardModel(2), oracle)
        >>> model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0)
        >>> _ = model.learn(256, callback=ActiveRewardCallback(learner))  # 2 rollouts
        >>> learner.iteration, learner.total_queries > 0
        (2, True)
    """

    def __init__(
        self,
        learner: ActiveRewardLearner,
        policy_update: PolicyUpdateLike | None = None,
        reward: str | None = None,
        refit_every: int = 10,
        bootstrap_truncated: bool = True,
        info_key: str = EPISODE_KEY,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        per_step = _check_learner(learner, ("update", "reward", "rewards_for"))
        if reward is None:
            reward = "dense" if per_step else "sparse"
        if reward not in _REWARD_MODES:
            raise ConfigurationError(f"reward: expected one of {_REWARD_MODES}, got {reward!r}")
        if (reward == "dense") != per_step:
            raise ConfigurationError(
                "reward: 'dense' needs a learner on a StepRewardModel, and a StepRewardModel "
                f"rewards per step ('dense'); got {reward!r} with "
                f"{type(learner.model).__name__}"
            )
        check_int(refit_every, "refit_every")
        _check_policy_update(policy_update)
        bootstrap_truncated = check_flag(bootstrap_truncated, "bootstrap_truncated")
        _check_info_key(info_key)
        if not isinstance(verbose, numbers.Integral) or verbose < 0:
            raise ConfigurationError(f"verbose: expected an int >= 0, got {verbose!r}")
        self.learner = learner
        self.policy_update = policy_update if policy_update is not None else REPSUpdate()
        self.reward_mode = reward
        self.refit_every = refit_every
        self.bootstrap_truncated = bootstrap_truncated
        self.info_key = info_key
        self.n_episodes = 0
        self.iteration_queries: list[Query] = []
        self._on_policy = True
        self._n_steps = 0  # vector steps seen (= rows written, one per step)
        self._rollout_start = 0
        self._new: list[EpisodeEnd] = []  # ended since the last on_rollout_end
        self._iteration: list[EpisodeEnd] = []  # off-policy: the iteration in progress
        # off-policy: ends still in the replay buffer, in step order (pruned from the left)
        self._stored: deque[EpisodeEnd] = deque()
        self._truncated: list[tuple[int, int, Any]] = []  # on-policy: (pos, env, obs)
        self._psi: np.ndarray | None = None  # dense: (buffer rows, n_envs, p) step features
        self._written = 0  # dense off-policy: self._n_steps at the last reward write
        self._buffer: Any = None  # off-policy: the replay buffer it records (once seen)

    # -------------------------------------------------------------- SB3 hooks
    def _init_callback(self) -> None:
        if self.parent is not None:
            raise ConfigurationError(
                f"callback: ActiveRewardCallback is inside {type(self.parent).__name__}, "
                "which passes it only some steps and no rollout ends, so it would see few "
                "episodes and never update the learner; pass it to learn() directly or in "
                "a CallbackList"
            )
        if isinstance(self.model, OnPolicyAlgorithm):
            self._on_policy = True
            if not isinstance(self.model.rollout_buffer, RolloutBuffer):
                raise ConfigurationError(
                    "model: expected a RolloutBuffer, got "
                    f"{type(self.model.rollout_buffer).__name__}"
                )
            predict = inspect.signature(self.model.policy.predict_values).parameters
            if self.bootstrap_truncated and len(predict) > 1:  # e.g. RecurrentPPO's LSTM
                raise ConfigurationError(
                    f"bootstrap_truncated: {type(self.model.policy).__name__}."
                    "predict_values needs more than the observation (a recurrent policy's "
                    "states), so the callback cannot recompute SB3's bootstrap of truncated "
                    "episodes; pass bootstrap_truncated=False"
                )
        elif isinstance(self.model, OffPolicyAlgorithm):
            self._on_policy = False
            buffer = self.model.replay_buffer
            if isinstance(buffer, HerReplayBuffer) or not isinstance(buffer, ReplayBuffer):
                raise ConfigurationError(
                    "model: ActiveRewardCallback relabels a ReplayBuffer/DictReplayBuffer; "
                    f"got {type(buffer).__name__} (HER recomputes rewards itself)"
                )
            self._check_buffer(buffer)
            self._match_buffer(buffer)
        else:
            raise ConfigurationError(
                f"model: expected an SB3 on- or off-policy algorithm, got {type(self.model)}"
            )
        vec_normalize = self.model.get_vec_normalize_env()
        if vec_normalize is not None and vec_normalize.norm_reward:
            raise ConfigurationError(
                "env: VecNormalize(norm_reward=True) would normalise the learned rewards "
                "with statistics of the env's zero rewards; use norm_reward=False"
            )
        self._refuse_auto_update()
        self._refuse_env_reward()

    def _sub_envs_set(self, wrapper: type, flag: str) -> bool:
        """Whether a sub-env of the training env wrapped in ``wrapper`` has ``flag`` set."""
        env = self.training_env
        wrapped = [i for i, w in enumerate(env.env_is_wrapped(wrapper)) if w]
        return bool(wrapped) and any(env.get_attr(flag, wrapped))

    def _refuse_env_reward(self) -> None:
        """Off-policy sparse/uniform: refuse sub-envs that pass their own reward through
        (``OutcomeWrapper(env_reward=True)``): the callback rewrites only the episodes'
        rows it credits, so the task reward would stay in the others (on-policy, the
        rollout is rebuilt from zeros; dense rewrites every row)."""
        if self._on_policy or self.reward_mode == "dense":
            return
        if self._sub_envs_set(OutcomeWrapper, "env_reward"):
            raise ConfigurationError(
                "env: its sub-envs pass their own reward through (OutcomeWrapper("
                "env_reward=True)); an off-policy buffer would keep that task reward in "
                f"the rows the {self.reward_mode!r} mode does not rewrite; train on "
                "env_reward=False (the default)"
            )

    def _check_buffer(self, buffer: ReplayBuffer) -> None:
        """Refuse a replay buffer this callback cannot relabel whole.

        The callback finds a transition's row (and, dense, its ψ) from the steps it
        saw, counted from an empty buffer; rows written before it (another callback's
        ``learn``, ``load_replay_buffer``) would keep stale rewards, and the dense rows
        would be rewritten from features it never recorded.
        """
        if self._buffer is buffer:  # the same callback again (learn() continued)
            return
        if self._buffer is not None:
            raise ConfigurationError(
                "model: this ActiveRewardCallback already relabels another replay buffer "
                "(another model's, or one replaced by model.load or load_replay_buffer), "
                "whose rows it counts; create a new ActiveRewardCallback(learner) for this "
                "model (the learner and its store carry over)"
            )
        if buffer.full or int(buffer.pos) > 0:
            held = buffer.buffer_size if buffer.full else int(buffer.pos)
            raise ConfigurationError(
                f"model: its replay buffer already holds {held} transitions this "
                "ActiveRewardCallback did not record (a learn() with another callback, "
                "load_replay_buffer), so their rewards could not be "
                "relabelled after a refit; pass the same callback to every learn() of "
                "a model, or start from an empty buffer (model.replay_buffer.reset())"
            )
        self._buffer = buffer

    def _match_buffer(self, buffer: ReplayBuffer) -> None:
        """Forget the steps it counted whose transitions the buffer never stored.

        SB3 returns from ``collect_rollouts`` before storing the transition of a step
        at which a callback stopped training (``StopTrainingOnMaxEpisodes`` & co.): this
        callback has already counted that step and recorded its episode end at
        ``buffer.pos``, the row the next ``learn()`` writes its first transition to. The
        step count is set back to the steps the buffer holds, and the ends recorded
        at the steps never stored are dropped (their episodes are not rated: their
        last transition is not in the buffer); a ``learn()`` that ran to its end
        leaves nothing to forget.
        """
        size = int(buffer.buffer_size)
        pos = int(buffer.pos)
        held = self._n_steps - (self._n_steps - pos) % size if buffer.full else pos
        if held >= self._n_steps:
            return
        self._n_steps = held
        self._written = min(self._written, held)
        self._new = [e for e in self._new if e.step < held]
        while self._stored and self._stored[-1].step >= held:
            self._stored.pop()

    def _refuse_auto_update(self) -> None:
        """Refuse env wrappers that run the learner's iterations themselves.

        Sub-envs wrapped in ``ActiveRewardWrapper(auto_update=True)`` and an
        ``ActiveRewardVecEnvWrapper(auto_update=True)`` around the VecEnv would each
        run every iteration a second time (the same episodes handed to ``update``).
        """
        env = self.training_env
        if self._sub_envs_set(ActiveRewardWrapper, "auto_update"):
            raise ConfigurationError(
                "env: its sub-envs are ActiveRewardWrapper(auto_update=True), which run "
                "the learner's iterations themselves, so every iteration would run twice; "
                "give them auto_update=False (or wrap them with OutcomeWrapper)"
            )
        venv: Any = env
        while isinstance(venv, VecEnvWrapper):
            if isinstance(venv, ActiveRewardVecEnvWrapper) and venv.auto_update:
                raise ConfigurationError(
                    "env: is wrapped in ActiveRewardVecEnvWrapper(auto_update=True), which "
                    "runs the learner's iterations itself, so every iteration would run "
                    "twice; give it auto_update=False (or leave it out: the callback "
                    "writes μ into the agent's buffer)"
                )
            venv = venv.venv

    def _on_rollout_start(self) -> None:
        if self._on_policy:
            self._new, self._truncated = [], []
            self._rollout_start = self._n_steps

    def _on_step(self) -> bool:
        if self.reward_mode == "dense":
            self._record_steps()
        dones = self.locals["dones"]
        if np.any(dones):
            infos = self.locals["infos"]
            buffer = self.model.rollout_buffer if self._on_policy else self.model.replay_buffer
            pos = int(buffer.pos)
            for i in np.flatnonzero(dones):
                info = infos[i]
                episode = info.get(self.info_key)
                if not isinstance(episode, Episode):
                    raise ConfigurationError(
                        f"env: sub-env {i} finished an episode without info[{self.info_key!r}]"
                        ": ActiveRewardCallback needs the training env wrapped with "
                        "arl_wrappers.OutcomeWrapper (every sub-env, inside any wrapper "
                        "that ends episodes, e.g. make_vec_env(..., wrapper_class="
                        "OutcomeWrapper, wrapper_kwargs={'outcome_fn': ...}))"
                    )
                self._new.append(
                    EpisodeEnd(episode, pos, int(i), self._n_steps, _episode_length(episode))
                )
                if (
                    self._on_policy
                    and self.bootstrap_truncated
                    and info.get("terminal_observation") is not None
                    and info.get("TimeLimit.truncated", False)
                ):
                    self._truncated.append((pos, int(i), info["terminal_observation"]))
            self.n_episodes += int(np.count_nonzero(dones))
        self._n_steps += 1
        return True

    def _record_steps(self) -> None:
        """Keep this step's ψ of every env at the buffer row being written."""
        infos = self.locals["infos"]
        buffer = self.model.rollout_buffer if self._on_policy else self.model.replay_buffer
        rows = []
        for i, info in enumerate(infos):
            psi = info.get(STEP_KEY)
            if psi is None:
                raise ConfigurationError(
                    f"env: sub-env {i} gave no info[{STEP_KEY!r}]: reward='dense' needs the "
                    "training env wrapped with arl_wrappers.OutcomeWrapper(step_features=...)"
                    " (e.g. step_features='flat')"
                )
            rows.append(np.asarray(psi, dtype=np.float64))
        step = np.stack(rows)
        shape = (buffer.buffer_size, len(infos), step.shape[1])
        # on-policy, every row is written again each rollout: a new rollout buffer (a
        # loaded model with another n_steps or n_envs) gets a new array
        if self._psi is None or (self._on_policy and self._psi.shape != shape):
            self._psi = np.zeros(shape)
        self._psi[int(buffer.pos)] = step

    def _on_rollout_end(self) -> None:
        if self._on_policy:
            self._relabel_rollout()
        else:
            self._relabel_replay()

    def _on_training_end(self) -> None:
        # a callback that stops learn() early skips the rollout's end: the replay rows
        # stored since then would keep the env's reward until the next learn(), so they
        # get μ now (no update: the learner's iteration waits for the next rollout end)
        if not self._on_policy:
            self._match_buffer(self.model.replay_buffer)  # the step never stored: out
            self._relabel_replay(update=False)

    # ------------------------------------------------------------- on-policy
    def _relabel_rollout(self) -> None:
        buffer: RolloutBuffer = self.model.rollout_buffer
        ends, self._new = self._new, []
        self._update([e.episode for e in ends])
        rewards = np.zeros_like(buffer.rewards, dtype=np.float64)  # (n_steps, n_envs)
        if self.reward_mode == "dense":
            rewards = self._dense_rewards(ends, buffer.buffer_size)
        elif ends:
            mu = self.learner.rewards_for([e.episode for e in ends])
            rows, cols, which, share = _targets(
                ends, self._rollout_start, buffer.buffer_size, self.reward_mode == "uniform"
            )
            np.add.at(rewards, (rows, cols), mu[which] * share)
        if self._truncated:
            rows = np.array([p for p, _, _ in self._truncated])
            cols = np.array([e for _, e, _ in self._truncated])
            np.add.at(rewards, (rows, cols), self.model.gamma * self._values(self._truncated))
        self._truncated = []
        buffer.rewards[:] = rewards.astype(buffer.rewards.dtype)
        buffer.compute_returns_and_advantage(
            last_values=self.locals["values"], dones=self.locals["dones"]
        )

    def _dense_rewards(self, ends: list[EpisodeEnd], rows: int) -> np.ndarray:
        """μ_f(ψ) of every buffer cell ``(rows, n_envs)``, the offset at episode ends."""
        assert self._psi is not None
        psi = self._psi[:rows]
        r = self.learner.step_reward(psi.reshape(-1, psi.shape[-1])).reshape(psi.shape[:2])
        offset = self.learner.model.episode_offset
        for e in ends:
            if e.pos < rows:
                r[e.pos, e.env] += offset
        return r

    def _values(self, truncated: list[tuple[int, int, Any]]) -> np.ndarray:
        """V(terminal_obs) of the truncated episodes, ``(k,)``, as SB3 computes it."""
        policy = self.model.policy
        obs, _ = policy.obs_to_tensor(_stack_obs([o for _, _, o in truncated]))
        with th.no_grad():
            values = policy.predict_values(obs)
        return values.cpu().numpy().reshape(-1).astype(np.float64)

    # ------------------------------------------------------------ off-policy
    def _relabel_replay(self, update: bool = True) -> None:
        """Write μ into the replay rows of the episodes that ended since the last call;
        with ``update``, run the learner's iteration first once ``refit_every`` have."""
        if self.reward_mode == "dense":
            self._relabel_replay_dense(update)
            return
        new, self._new = self._new, []
        if not new:
            return
        self._iteration.extend(new)
        # the stored ends keep only what relabelling needs (not the trajectories)
        self._stored.extend(replace(e, episode=_light(e.episode)) for e in new)
        oldest = self._n_steps - self.model.replay_buffer.buffer_size
        if update and len(self._iteration) >= self.refit_every:
            # cleared only once the update has returned: an interrupted one (Ctrl-C
            # while the person rates) leaves the iteration's episodes for the next
            self._update([e.episode for e in self._iteration])
            self._iteration = []
            self._prune_stored(oldest)
            self._write_replay(list(self._stored), oldest)
        else:
            self._write_replay(new, oldest)

    def _prune_stored(self, oldest: int) -> None:
        """Drop the stored ends whose rows were overwritten (global step < ``oldest``).

        The ends are kept in step order, so those are at the left: the work is the
        number of ends dropped.
        """
        stored = self._stored
        while stored and stored[0].step < oldest:
            stored.popleft()

    def _relabel_replay_dense(self, update: bool = True) -> None:
        """Write μ_f(ψ) into the new replay rows; after a refit, into every stored row.

        Between refits the work is that of the rows written since the last call and the
        episodes that ended on them (constant per env step for SAC/TD3 with
        ``train_freq=1``): an older end's row still holds its own, older step, and a new
        end whose row was overwritten within the same call (``step < oldest``) is
        skipped. A refit relabels every stored row and adds the offset at every stored
        end.
        """
        buffer = self.model.replay_buffer
        new, self._new = self._new, []
        self._iteration.extend(new)
        size = buffer.buffer_size
        oldest = self._n_steps - size
        self._stored.extend(replace(e, episode=_light(e.episode)) for e in new)
        self._prune_stored(oldest)
        refit = update and len(self._iteration) >= self.refit_every
        if refit:  # cleared only once the update has returned (as above)
            self._update([e.episode for e in self._iteration])
            self._iteration = []
            rows = np.arange(min(self._n_steps, size))
        else:  # the rows written since the last call (a ring buffer)
            count = min(self._n_steps - self._written, size)
            rows = (np.arange(self._n_steps - count, self._n_steps)) % size
        self._written = self._n_steps
        if rows.size == 0 or self._psi is None:
            return
        psi = self._psi[rows]
        r = self.learner.step_reward(psi.reshape(-1, psi.shape[-1])).reshape(psi.shape[:2])
        offset = self.learner.model.episode_offset
        if refit:  # rows = 0..filled-1: an end's row is its index
            for e in self._stored:
                if e.pos < rows.size:
                    r[e.pos, e.env] += offset
        else:
            where = {int(row): k for k, row in enumerate(rows)}
            for e in new:
                k = where.get(int(e.pos))
                if k is not None and e.step >= oldest:
                    r[k, e.env] += offset
        buffer.rewards[rows] = r.astype(buffer.rewards.dtype)

    def _write_replay(self, ends: list[EpisodeEnd], oldest: int) -> None:
        buffer = self.model.replay_buffer
        rows, cols, which, share = _targets(
            ends, oldest, buffer.buffer_size, self.reward_mode == "uniform"
        )
        if rows.size == 0:
            return
        outcomes = np.stack([e.episode.outcome for e in ends])
        mu = self.learner.reward(outcomes).cpu().numpy()
        buffer.rewards[rows, cols] = (mu[which] * share).astype(buffer.rewards.dtype)

    # ---------------------------------------------------------------- common
    def _update(self, episodes: list[Episode]) -> None:
        """One learner iteration over ``episodes`` and its log lines."""
        if not episodes:
            return
        self.iteration_queries = self.learner.update(episodes, policy_update=self.policy_update)
        mu = self.learner.rewards_for(episodes)
        returns = [ep.true_return for ep in episodes if ep.true_return is not None]
        log = self.learner.last_log
        self.logger.record("arl/queries", len(self.iteration_queries))
        self.logger.record("arl/total_queries", self.learner.total_queries)
        self.logger.record("arl/episodes", len(episodes))
        self.logger.record("arl/reward", float(np.mean(mu)))
        if returns:
            self.logger.record("arl/true_return", float(np.mean(returns)))
        if log is not None:
            self.logger.record("arl/noise", float(log.hyperparameters["noise"]))
            self.logger.record("arl/outputscale", float(log.hyperparameters["outputscale"]))
        if self.verbose >= 1:
            true = f"{np.mean(returns):.2f}" if returns else "n/a"
            print(
                f"arl: iteration {self.learner.iteration - 1} episodes {len(episodes)} "
                f"queries {len(self.iteration_queries)} (total {self.learner.total_queries}) "
                f"true return {true} mean μ {np.mean(mu):.2f}"
            )


class ActiveRewardVecEnvWrapper(VecEnvWrapper):
    """Trainer-side relabelling of an SB3 VecEnv whose sub-envs carry OutcomeWrapper.

    The reward the agent sees is μ(o_episode) at each episode's last step and 0.0 at
    every other step (with a StepRewardModel learner: μ_f(ψ_t) at every step, from the
    sub-envs' ``info["arl_step"]``); μ comes from the learner in the trainer process (the reward
    model never travels to ``SubprocVecEnv`` workers). Every ``update_every``
    episodes finished across all sub-envs form an iteration: ``learner.update(...)``
    runs before the rewards of that step are computed. With ``auto_update=False`` the
    model is only read (updates left to the caller or a callback: an
    :class:`~arl_wrappers.ActiveRewardCallback` refuses a training env wrapped with
    ``auto_update=True``; an evaluation env needs ``auto_update=False`` too).

    The rewards are computed when the step happens; rewards already stored in an
    agent's buffer are not revisited (that is what
    :class:`~arl_wrappers.ActiveRewardCallback` does). Place it below ``VecNormalize``
    (``VecNormalize(ActiveRewardVecEnvWrapper(venv, ...))``) so that normalisation sees
    μ(o); above it, SB3's off-policy algorithms would store ``VecNormalize``'s original
    rewards, the sub-envs' zeros, so it refuses a ``venv`` that contains one.

    Args:
        venv: the SB3 VecEnv (its sub-envs wrapped with :class:`OutcomeWrapper`).
        learner: the :class:`~arl_wrappers.ActiveRewardLearner`.
        update_every: finished episodes per learner iteration (default: 10).
        policy_update: surrogate policy update for EPD (default
            :class:`~arl_wrappers.policy_search.REPSUpdate`).
        auto_update: run the query loop from inside ``step_wait``.
        info_key: the info key of the episode records.

    Raises:
        ConfigurationError: at construction, naming the argument: a ``learner`` without
            ``update``/``rewards_for``/``model`` (and ``step_reward`` on a
            StepRewardModel), a ``policy_update`` that is neither None nor callable, an
            ``auto_update`` that is not True/False, an empty or non-string ``info_key``,
            an ``update_every`` that is not an int >= 1, a ``venv`` that wraps a
            ``VecNormalize``.

    Attributes:
        pending: ``(env index, Episode)`` of the iteration in progress.
        last_queries: the queries of the latest update.
    """

    def __init__(
        self,
        venv: Any,
        learner: ActiveRewardLearner,
        update_every: int = 10,
        policy_update: PolicyUpdateLike | None = None,
        auto_update: bool = True,
        info_key: str = EPISODE_KEY,
    ) -> None:
        _check_learner(learner, ("update", "rewards_for"))
        check_int(update_every, "update_every")
        _check_policy_update(policy_update)
        auto_update = check_flag(auto_update, "auto_update")
        _check_info_key(info_key)
        if unwrap_vec_wrapper(venv, VecNormalize) is not None:
            raise ConfigurationError(
                "venv: wraps a VecNormalize; put ActiveRewardVecEnvWrapper below it, "
                "VecNormalize(ActiveRewardVecEnvWrapper(venv, ...)): above it, SB3's "
                "off-policy algorithms store VecNormalize's original rewards (the "
                "sub-envs' zeros), not μ"
            )
        super().__init__(venv)
        self.learner = learner
        self.update_every = update_every
        self.policy_update = policy_update if policy_update is not None else REPSUpdate()
        self.auto_update = auto_update
        self.info_key = info_key
        self.pending: list[tuple[int, Episode]] = []
        self.last_queries: list[Query] = []

    def reset(self) -> Any:
        return self.venv.reset()

    def env_method(self, method_name: str, *args: Any, **kwargs: Any) -> list[Any]:
        """The sub-envs' ``method_name``; ``compute_reward`` (HER's) is refused."""
        if method_name == "compute_reward":
            raise ConfigurationError(HER_REFUSAL)
        return self.venv.env_method(method_name, *args, **kwargs)

    def update(self) -> list[Query]:
        """Run the query loop over the pending episodes now; removes them once
        ``learner.update`` has returned. An update that raises (Ctrl-C while the
        person rates, an oracle's error) leaves them pending: the next update hands
        them to the learner again, which continues its interrupted iteration."""
        episodes = [ep for _, ep in self.pending]
        if episodes:
            self.last_queries = self.learner.update(episodes, policy_update=self.policy_update)
        del self.pending[: len(episodes)]  # exactly those handed over
        return self.last_queries

    def step_wait(self) -> Any:
        obs, _, dones, infos = self.venv.step_wait()
        missing = [i for i in np.flatnonzero(dones) if self.info_key not in infos[i]]
        if missing:
            raise ConfigurationError(
                f"venv: sub-env {missing[0]} finished an episode without "
                f"info[{self.info_key!r}]: wrap each sub-env with "
                "arl_wrappers.OutcomeWrapper (inside any TimeLimit-like wrapper "
                "that ends episodes)"
            )
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        finished = finished_episodes(infos, self.info_key)
        if self.auto_update:
            for n, item in enumerate(finished):
                self.pending.append(item)
                if len(self.pending) >= self.update_every:
                    try:
                        self.update()
                    except BaseException:
                        # the step's other finished episodes stay pending too
                        self.pending.extend(finished[n + 1 :])
                        raise
        if getattr(self.learner, "per_step", False):  # dense: μ_f(ψ_t) in every env
            missing = [i for i, info in enumerate(infos) if STEP_KEY not in info]
            if missing:
                raise ConfigurationError(
                    f"venv: sub-env {missing[0]} gave no info[{STEP_KEY!r}]: a "
                    "StepRewardModel learner needs OutcomeWrapper(step_features=...)"
                )
            psi = np.stack([np.asarray(info[STEP_KEY]) for info in infos])
            rewards[:] = self.learner.step_reward(psi)
            for i, _ in finished:
                rewards[i] += self.learner.model.episode_offset
            return obs, rewards, dones, infos
        if finished:
            idx = [i for i, _ in finished]
            mu = self.learner.rewards_for([ep for _, ep in finished])
            rewards[idx] = mu
        return obs, rewards, dones, infos
