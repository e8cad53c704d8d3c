"""Step-based env + DMP -> episodic one-step env (one ``step`` = one whole rollout).

The action of :class:`EpisodicDMPEnv` is the DMP parameter vector ``omega``; one
``step(omega)`` runs a complete episode of a step-based Gymnasium env whose action is
joint position targets. This module imports gymnasium.

Rationale and details: docs/policy_search.md §4.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsFloat

import numpy as np

from arl_wrappers._optional import GYM_EXTRAS, optional_imports

with optional_imports(GYM_EXTRAS, feature="arl_wrappers.policy_search.episodic"):
    import gymnasium as gym
    from gymnasium import spaces

from arl_wrappers._validation import as_matrix, as_vector, check_flag, check_positive
from arl_wrappers.episode import Trajectory
from arl_wrappers.errors import ConfigurationError
from arl_wrappers.policy_search.dmp import DMP

__all__ = ["EpisodicDMPEnv"]

ContextFn = Callable[[Any, dict[str, Any]], Any]


class EpisodicDMPEnv(gym.Env[np.ndarray, np.ndarray]):
    """One-step episodic env: action = DMP parameters ``omega``, step = one full rollout.

    Args:
        step_env: the step-based env; its action space must be a ``Box`` of shape
            ``(dmp.n_dims,)`` (joint position targets, rad). Owned by this env
            (:meth:`close` closes it).
        dmp: the :class:`~arl_wrappers.policy_search.dmp.DMP` generating the targets;
            ``dmp.y0`` should be the inner env's start pose.
        outcome_key: key of the outcome vector in the inner env's final info.
        action_bound: the action space is ``Box(-action_bound, action_bound,
            (dmp.n_params,))`` float64. Informational for agents that need a bounded
            space: ``step`` accepts any finite ``omega`` and does not clip it.
        context_fn: ``context_fn(reset_obs, reset_info) -> (k,)`` context; ``None``
            (default) for tasks without context (constant observation ``[0.0]``).
        context_space: observation space when ``context_fn`` is given; default an
            unbounded float64 ``Box`` of the context's shape (found by one inner reset).
        record_trajectory: put the inner :class:`~arl_wrappers.episode.Trajectory`
            (observations, actions, rewards, infos) in ``info["trajectory"]``.

    Attributes:
        step_env: the inner env. dmp: the DMP. n_params: ``dmp.n_params``.

    Example:
        >>> env = EpisodicDMPEnv(my_position_env, DMP(n_dims=5, n_basis=20))  # doctest: +SKIP
        >>> obs, info = env.reset(seed=0)                                      # doctest: +SKIP
        >>> obs, r, terminated, truncated, info = env.step(np.zeros(100))      # doctest: +SKIP
        >>> info["outcome"], info["return"]                                    # doctest: +SKIP
    """

    def __init__(
        self,
        step_env: gym.Env,
        dmp: DMP,
        *,
        outcome_key: str = "outcome",
        action_bound: float = 10.0,
        context_fn: ContextFn | None = None,
        context_space: spaces.Box | None = None,
        record_trajectory: bool = False,
    ) -> None:
        if not isinstance(step_env, gym.Env):
            raise ConfigurationError(
                f"step_env: expected a gymnasium.Env, got {type(step_env).__name__}"
            )
        if not isinstance(dmp, DMP):
            raise ConfigurationError(f"dmp: expected a DMP, got {type(dmp).__name__}")
        act = step_env.action_space
        if not isinstance(act, spaces.Box) or act.shape != (dmp.n_dims,):
            raise ConfigurationError(
                f"step_env: expected an action space Box of shape ({dmp.n_dims},) "
                f"(one position target per DMP dimension), got {act}"
            )
        if not isinstance(outcome_key, str) or not outcome_key:
            raise ConfigurationError(
                f"outcome_key: expected a non-empty string, got {outcome_key!r}"
            )
        if context_fn is not None and not callable(context_fn):
            raise ConfigurationError(
                f"context_fn: expected a callable or None, got {type(context_fn).__name__}"
            )
        if context_space is not None and not isinstance(context_space, spaces.Box):
            raise ConfigurationError(
                f"context_space: expected a gymnasium.spaces.Box, got "
                f"{type(context_space).__name__}"
            )
        bound = check_positive(action_bound, "action_bound")

        self.step_env = step_env
        self.dmp = dmp
        self.outcome_key = outcome_key
        self.record_trajectory = check_flag(record_trajectory, "record_trajectory")
        self._context_fn = context_fn
        self.action_space = spaces.Box(-bound, bound, shape=(dmp.n_params,), dtype=np.float64)
        if context_fn is None:
            self.observation_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)
        elif context_space is not None:
            self.observation_space = context_space
        else:
            obs, info = step_env.reset()
            shape = np.shape(np.asarray(context_fn(obs, info), dtype=np.float64))
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float64)
        self.render_mode = step_env.render_mode
        self.metadata = {
            "render_modes": list(step_env.metadata.get("render_modes", [])),
            "render_fps": step_env.metadata.get("render_fps", 30),
        }
        self._fresh = False  # inner env was just reset by reset() and not yet stepped
        self._inner_seed: int | None = None
        self._inner_reset: tuple[Any, dict[str, Any]] | None = None

    # ------------------------------------------------------------------ properties
    @property
    def n_params(self) -> int:
        """Length of the parameter vector ``omega`` (``dmp.n_params``)."""
        return self.dmp.n_params

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Seed this env and reset the inner env (seed drawn from ``np_random``).

        Args:
            seed: seeds ``np_random``, from which every inner reset seed is drawn.
            options: passed to the inner env's ``reset``.

        Returns:
            ``(context, info)``: context ``observation_space``-shaped (``[0.0]`` without
            ``context_fn``); info ``{"inner_seed": int}``.
        """
        super().reset(seed=seed)
        self._reset_inner(options)
        self._fresh = True
        return self._context(), {"inner_seed": self._inner_seed}

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Run one full rollout of the DMP with parameters ``action``.

        Args:
            action: ``(n_params,)`` DMP parameters ``omega`` (finite; not clipped).

        Returns:
            ``(context, reward, terminated=True, truncated=False, info)``: ``reward`` is
            the summed inner reward (float); info holds ``"outcome"`` (float64 array),
            ``"return"``, ``"n_steps"``, ``"inner_seed"``, the final inner info's other
            keys and, with ``record_trajectory``, ``"trajectory"``.

        Raises:
            ShapeError: ``action`` is not a vector of ``n_params`` entries.
            ValueRangeError: ``action`` has NaN/inf entries.
            ConfigurationError: the inner episode did not provide ``outcome_key``.
        """
        omega = as_vector(action, "action", length=self.n_params)
        reward, info = self._run(omega)
        return self._context(), reward, True, False, info

    def render(self) -> Any:
        """Render the inner env (after a step: the final state of the last rollout)."""
        return self.step_env.render()

    def close(self) -> None:
        """Close the inner env."""
        self.step_env.close()

    # ------------------------------------------------------------------ batch API
    def rollout_batch(self, omegas: Any) -> dict[str, Any]:
        """Roll out a batch of parameter vectors (the generic path: one ``step`` each).

        Args:
            omegas: ``(B, n_params)`` parameter vectors (a single ``(n_params,)`` vector
                is read as B = 1).

        Returns:
            ``{"outcomes": (B, d) float64, "rewards": (B,) float64 (summed inner
            rewards), "infos": list of B step infos}``.

        Raises:
            ShapeError / ValueRangeError: ``omegas`` of the wrong shape or not finite.
        """
        w = as_matrix(omegas, "omegas", dim=self.n_params)
        rewards = np.empty(w.shape[0])
        infos = []
        for i, omega in enumerate(w):
            r, info = self._run(omega)
            rewards[i] = r
            infos.append(info)
        outcomes = np.stack([info["outcome"] for info in infos])
        return {"outcomes": outcomes, "rewards": rewards, "infos": infos}

    # ------------------------------------------------------------------ internals
    def _reset_inner(self, options: dict[str, Any] | None = None) -> None:
        self._inner_seed = int(self.np_random.integers(2**31 - 1))
        self._inner_reset = self.step_env.reset(seed=self._inner_seed, options=options)

    def _context(self) -> np.ndarray:
        if self._context_fn is None or self._inner_reset is None:
            return np.zeros(self.observation_space.shape, dtype=np.float64)
        obs, info = self._inner_reset
        return np.asarray(self._context_fn(obs, info), dtype=np.float64)

    def _targets(self, omega: np.ndarray) -> np.ndarray:
        """``(n_steps, n_dims)`` inner actions: DMP positions at ``t_1 .. t_n``."""
        pos, _, _ = self.dmp.rollout(omega[None, :])
        return pos[0, 1:]

    def _run(self, omega: np.ndarray) -> tuple[float, dict[str, Any]]:
        """Generic rollout through the inner env's ``step``; ``omega`` is validated."""
        if not self._fresh:
            self._reset_inner()
        self._fresh = False
        assert self._inner_reset is not None
        obs0, reset_info = self._inner_reset
        traj = Trajectory(observations=[obs0]) if self.record_trajectory else None
        total = 0.0
        info: dict[str, Any] = reset_info
        n = 0
        done = False
        for a in self._targets(omega):
            obs, r, terminated, truncated, info = self.step_env.step(a)
            total += float(r)
            n += 1
            if traj is not None:
                traj.observations.append(obs)
                traj.actions.append(a)
                traj.rewards.append(float(r))
                traj.infos.append(info)
            if terminated or truncated:
                done = True
                break
        if self.outcome_key not in info:
            how = "ended" if done else f"did not end within dmp.n_steps = {self.dmp.n_steps} steps"
            raise ConfigurationError(
                f"step_env: the episode {how} and its last info has no {self.outcome_key!r} "
                f"(keys: {sorted(info)})"
            )
        out = dict(info)
        out["outcome"] = np.array(info[self.outcome_key], dtype=np.float64, copy=True).reshape(-1)
        out["return"] = total
        out["n_steps"] = n
        out["inner_seed"] = self._inner_seed
        if traj is not None:
            out["trajectory"] = traj
        return total, out
