"""Stable-Baselines3 callback: active reward learning inside ``model.learn``.

:class:`ActiveRewardCallback` gathers the :class:`~arl_wrappers.Episode` records that
:class:`~arl_wrappers.OutcomeWrapper` puts in ``infos[i]["arl_episode"]`` (the env the
agent sees must be wrapped with it, in every sub-env), runs the learner's query loop
once per iteration, and writes the learned reward μ(o) into what the agent trains on.

On-policy (PPO, A2C): an iteration is a rollout. SB3 computes GAE and then calls
``on_rollout_end`` before ``train()`` (pinned in ``tests/test_epd_callback.py``). There
the callback

1. calls ``learner.update(episodes, policy_update=...)`` with the episodes that ended
   in this rollout;
2. rebuilds ``rollout_buffer.rewards``: μ(o) at the row and env where each episode
   ended (recorded in ``_on_step``: ``rollout_buffer.pos`` is the row about to be
   written), 0 elsewhere; with ``reward="uniform"`` μ(o)/T at each of the episode's
   rows inside this buffer instead;
3. re-adds SB3's timeout bootstrap γ·V(terminal_obs) for truncated episodes
   (overwriting the rewards removed it), with the policy's value net as SB3 does;
4. recomputes returns and advantages (``compute_returns_and_advantage(last_values,
   dones)`` with the rollout's own last values and dones).

An episode that started in an earlier rollout ends in this one: with the sparse
terminal reward nothing is lost (its reward sits at its last step, and the earlier
rollout bootstrapped from V); with ``reward="uniform"`` only its rows in the current
buffer get μ(o)/T each (the earlier ones were already trained on with 0). Episodes
still running at the end of a rollout get their reward in the rollout where they end.

Off-policy (SAC, TD3, DQN): ``on_rollout_end`` runs after every ``train_freq`` steps.
The callback writes μ(o) (current model) into ``replay_buffer.rewards`` at the stored
end of each new episode, and every ``refit_every`` finished episodes (an iteration)
runs the query loop and then relabels every stored episode end still in the buffer
(rows not yet overwritten) with the updated μ. ``HerReplayBuffer`` is not supported
(it recomputes rewards through ``env.compute_reward``).

EPD needs to know how the agent's update would re-weight the iteration's episodes;
for SB3 agents the surrogate is episodic REPS over those episodes
(:class:`~arl_wrappers.acquisition.REPSPolicyUpdate`, ε = 0.5 by default) — an
approximation: PPO/SAC do not weight episodes, but both shift probability towards
higher-return episodes within a trust region, which is what REPS models. Pass another
``policy_update`` to change it.

Rewards are written in rating units, unnormalised: ``VecNormalize(norm_reward=True)``
would normalise by statistics of the zero rewards the env emits, so it is refused
(observation normalisation is fine).

Logged to the SB3 logger each iteration: ``arl/queries``, ``arl/total_queries``,
``arl/true_return`` (mean env return of the iteration's episodes), ``arl/reward``
(mean μ over them), ``arl/episodes``, ``arl/noise`` (β), ``arl/outputscale``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from arl_wrappers._optional import optional_imports
from arl_wrappers.acquisition import PolicyUpdate, REPSPolicyUpdate
from arl_wrappers.episode import EPISODE_KEY, Episode
from arl_wrappers.errors import ConfigurationError

with optional_imports("sb3", feature="ActiveRewardCallback"):
    import torch as th
    from stable_baselines3.common.buffers import ReplayBuffer, RolloutBuffer
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

if TYPE_CHECKING:
    from arl_wrappers.learner import ActiveRewardLearner, Query

__all__ = ["ActiveRewardCallback", "EpisodeEnd"]

_REWARD_MODES = ("sparse", "uniform", "dense")
#: info key of the per-step features (written by OutcomeWrapper(step_features=...))
_STEP_KEY = "arl_step"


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
    ``auto_update=False`` so that only the callback runs the learner's iterations.

    Args:
        learner: the :class:`~arl_wrappers.ActiveRewardLearner` (trainer process).
        policy_update: surrogate policy update for EPD, rewards ``(B, N)`` → weights
            ``(B, N)`` over the iteration's episodes; default
            :class:`~arl_wrappers.acquisition.REPSPolicyUpdate` (ε = 0.5).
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
        policy_update: PolicyUpdate | None = None,
        reward: str | None = None,
        refit_every: int = 10,
        bootstrap_truncated: bool = True,
        info_key: str = EPISODE_KEY,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose=verbose)
        if not callable(getattr(learner, "update", None)) or not hasattr(learner, "model"):
            raise ConfigurationError(
                f"learner: expected an ActiveRewardLearner, got {type(learner).__name__}"
            )
        per_step = bool(getattr(learner, "per_step", False))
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
        if not isinstance(refit_every, int) or refit_every < 1:
            raise ConfigurationError(f"refit_every: expected an int >= 1, got {refit_every!r}")
        self.learner = learner
        self.policy_update = policy_update if policy_update is not None else REPSPolicyUpdate()
        self.reward_mode = reward
        self.refit_every = refit_every
        self.bootstrap_truncated = bool(bootstrap_truncated)
        self.info_key = info_key
        self.n_episodes = 0
        self.iteration_queries: list[Query] = []
        self._on_policy = True
        self._n_steps = 0  # vector steps seen (= rows written, one per step)
        self._rollout_start = 0
        self._new: list[EpisodeEnd] = []  # ended since the last on_rollout_end
        self._iteration: list[EpisodeEnd] = []  # off-policy: the iteration in progress
        self._stored: list[EpisodeEnd] = []  # off-policy: ends still in the replay buffer
        self._truncated: list[tuple[int, int, Any]] = []  # on-policy: (pos, env, obs)
        self._psi: np.ndarray | None = None  # dense: (buffer rows, n_envs, p) step features
        self._filled = 0  # dense off-policy: rows of the replay buffer written so far
        self._written = 0  # dense off-policy: self._n_steps at the last reward write

    # -------------------------------------------------------------- SB3 hooks
    def _init_callback(self) -> None:
        if isinstance(self.model, OnPolicyAlgorithm):
            self._on_policy = True
            if not isinstance(self.model.rollout_buffer, RolloutBuffer):
                raise ConfigurationError(
                    "model: expected a RolloutBuffer, got "
                    f"{type(self.model.rollout_buffer).__name__}"
                )
        elif isinstance(self.model, OffPolicyAlgorithm):
            self._on_policy = False
            buffer = self.model.replay_buffer
            if type(buffer).__name__ == "HerReplayBuffer" or not isinstance(buffer, ReplayBuffer):
                raise ConfigurationError(
                    "model: ActiveRewardCallback relabels a ReplayBuffer/DictReplayBuffer; "
                    f"got {type(buffer).__name__} (HER recomputes rewards itself)"
                )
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
            psi = info.get(_STEP_KEY)
            if psi is None:
                raise ConfigurationError(
                    f"env: sub-env {i} gave no info[{_STEP_KEY!r}]: reward='dense' needs the "
                    "training env wrapped with arl_wrappers.OutcomeWrapper(step_features=...)"
                    " (e.g. step_features='flat')"
                )
            rows.append(np.asarray(psi, dtype=np.float64))
        step = np.stack(rows)
        if self._psi is None:
            self._psi = np.zeros((buffer.buffer_size, len(infos), step.shape[1]))
        self._psi[int(buffer.pos)] = step

    def _on_rollout_end(self) -> None:
        if self._on_policy:
            self._relabel_rollout()
        else:
            self._relabel_replay()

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
    def _relabel_replay(self) -> None:
        if self.reward_mode == "dense":
            self._relabel_replay_dense()
            return
        new, self._new = self._new, []
        if not new:
            return
        self._iteration.extend(new)
        # the stored ends keep only what relabelling needs (not the trajectories)
        self._stored.extend(replace(e, episode=_light(e.episode)) for e in new)
        oldest = self._n_steps - self.model.replay_buffer.buffer_size
        if len(self._iteration) >= self.refit_every:
            iteration, self._iteration = self._iteration, []
            self._update([e.episode for e in iteration])
            self._stored = [e for e in self._stored if e.step >= oldest]
            self._write_replay(self._stored, oldest)
        else:
            self._write_replay(new, oldest)

    def _relabel_replay_dense(self) -> None:
        """Write μ_f(ψ) into the new replay rows; after a refit, into every stored row."""
        buffer = self.model.replay_buffer
        new, self._new = self._new, []
        self._iteration.extend(new)
        oldest = self._n_steps - buffer.buffer_size
        self._stored.extend(replace(e, episode=_light(e.episode)) for e in new)
        self._stored = [e for e in self._stored if e.step >= oldest]
        size = buffer.buffer_size
        filled = min(self._n_steps, size)
        if len(self._iteration) >= self.refit_every:
            iteration, self._iteration = self._iteration, []
            self._update([e.episode for e in iteration])
            rows = np.arange(filled)
        else:  # the rows written since the last call (a ring buffer)
            count = min(self._n_steps - self._written, size)
            rows = (np.arange(self._n_steps - count, self._n_steps)) % size
        self._written = self._n_steps
        if rows.size == 0 or self._psi is None:
            return
        psi = self._psi[rows]
        r = self.learner.step_reward(psi.reshape(-1, psi.shape[-1])).reshape(psi.shape[:2])
        where = {int(row): k for k, row in enumerate(rows)}
        offset = self.learner.model.episode_offset
        for e in self._stored:
            k = where.get(int(e.pos))
            if k is not None:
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
