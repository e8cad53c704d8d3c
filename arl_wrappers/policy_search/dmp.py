"""Discrete Dynamic Movement Primitives (Ijspeert et al., Neural Computation 2013), batched.

One transformation system per joint, all sharing one phase; ``forcing="sustained"``
(default: the weights are attractor offsets in rad and set the final pose) or
``"phase"`` (classic: the movement ends at ``g``).

Rationale and details: docs/policy_search.md §3; equations in docs/algorithms.md §10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from arl_wrappers._validation import as_matrix, as_vector, check_positive, is_int
from arl_wrappers.errors import ConfigurationError, ShapeError, ValueRangeError

__all__ = ["DMP", "DMPTrajectory"]

_FORCINGS = ("sustained", "phase")


@dataclass(frozen=True, eq=False)
class DMPTrajectory:
    """One rollout of a :class:`DMP`.

    Attributes:
        times: ``(n_steps+1,)`` sample times in s, ``0 .. duration``.
        positions: ``(n_steps+1, n_dims)`` joint positions (rad).
        velocities: ``(n_steps+1, n_dims)`` joint velocities (rad/s).
        accelerations: ``(n_steps+1, n_dims)`` joint accelerations (rad/s^2).
    """

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray


def _positive_int(value: Any, name: str) -> int:
    if not is_int(value):
        raise ConfigurationError(f"{name}: expected an int, got {type(value).__name__}")
    if value < 1:
        raise ValueRangeError(f"{name}: expected an int >= 1, got {value}")
    return int(value)


@dataclass(frozen=True, eq=False)
class DMP:
    """A discrete DMP over ``n_dims`` joints with ``n_basis`` basis functions each.

    Args:
        n_dims: number of joints (DoF).
        n_basis: basis functions per joint (K).
        duration: movement duration T in s; also the temporal scaling ``tau``.
        dt: output sample period in s; ``duration / dt`` must be an integer.
        y0: ``(n_dims,)`` start positions (rad); default zeros. The start is at rest.
        goal: ``(n_dims,)`` goal positions g (rad); default zeros.
        alpha_y: spring-damper gain (default 25).
        beta_y: default ``alpha_y / 4`` (critically damped).
        alpha_x: phase decay, ``x(t) = exp(-alpha_x t / T)``; default ``ln(100)``, so
            ``x(T) = 0.01``.
        forcing: ``"sustained"`` (default: weights are attractor offsets in rad and move
            the final pose) or ``"phase"`` (classic: converges to ``g``); see the module
            docstring.
        learn_goal: append ``n_dims`` goal offsets (rad) to the parameter vector.
        overlap: value in (0, 1) a basis function takes at its neighbour's centre.
        n_substeps: Euler sub-steps per output step ``dt``.

    Example:
        >>> dmp = DMP(n_dims=5, n_basis=20)
        >>> pos, vel, acc = dmp.rollout(np.zeros((3, dmp.n_params)))
        >>> pos.shape
        (3, 101, 5)
    """

    n_dims: int
    n_basis: int
    duration: float = 1.0
    dt: float = 0.01
    y0: Any = None
    goal: Any = None
    alpha_y: float = 25.0
    beta_y: float | None = None
    alpha_x: float | None = None
    forcing: Literal["sustained", "phase"] = "sustained"
    learn_goal: bool = False
    overlap: float = 0.5
    n_substeps: int = 1

    def __post_init__(self) -> None:
        def put(name: str, value: Any) -> None:
            object.__setattr__(self, name, value)

        put("n_dims", _positive_int(self.n_dims, "n_dims"))
        put("n_basis", _positive_int(self.n_basis, "n_basis"))
        put("n_substeps", _positive_int(self.n_substeps, "n_substeps"))
        put("duration", check_positive(self.duration, "duration"))
        put("dt", check_positive(self.dt, "dt"))
        put("alpha_y", check_positive(self.alpha_y, "alpha_y"))
        beta = self.alpha_y / 4.0 if self.beta_y is None else self.beta_y
        put("beta_y", check_positive(beta, "beta_y"))
        ax = math.log(100.0) if self.alpha_x is None else self.alpha_x
        put("alpha_x", check_positive(ax, "alpha_x"))
        if self.forcing not in _FORCINGS:
            raise ConfigurationError(f"forcing: expected one of {_FORCINGS}, got {self.forcing!r}")
        if not isinstance(self.learn_goal, bool | np.bool_):
            raise ConfigurationError(
                f"learn_goal: expected a bool, got {type(self.learn_goal).__name__}"
            )
        put("learn_goal", bool(self.learn_goal))
        ov = check_positive(self.overlap, "overlap")
        if not ov < 1.0:
            raise ValueRangeError(f"overlap: expected a number in (0, 1), got {ov}")
        put("overlap", ov)
        y0 = np.zeros(self.n_dims) if self.y0 is None else self.y0
        goal = np.zeros(self.n_dims) if self.goal is None else self.goal
        put("y0", as_vector(y0, "y0", length=self.n_dims).copy())
        put("goal", as_vector(goal, "goal", length=self.n_dims).copy())
        self.y0.setflags(write=False)
        self.goal.setflags(write=False)

        ratio = self.duration / self.dt
        n_steps = round(ratio)
        if n_steps < 1 or abs(ratio - n_steps) > 1e-9 * max(1.0, ratio):
            raise ConfigurationError(
                f"dt: duration / dt must be a positive integer, got {self.duration} / {self.dt}"
            )
        put("_n_steps", int(n_steps))
        h = self.dt / self.n_substeps
        # Spectral radius of the homogeneous semi-implicit Euler map on (y, z).
        a, b, tau = self.alpha_y, self.beta_y, self.duration
        step = np.array([[1.0, 0.0], [-h * a * b / tau, 1.0 - h * a / tau]])
        step[0] = step[0] + (h / tau) * step[1]
        if np.max(np.abs(np.linalg.eigvals(step))) >= 1.0:
            raise ConfigurationError(
                f"dt: Euler step dt / n_substeps = {h} s is unstable for alpha_y = {a}, "
                f"beta_y = {b}, duration = {tau}; use a smaller dt or more n_substeps"
            )

        k = self.n_basis
        t_c = np.linspace(0.0, self.duration, k) if k > 1 else np.array([0.5 * self.duration])
        centres = np.exp(-self.alpha_x * t_c / self.duration)
        if k > 1:
            widths = -math.log(self.overlap) / np.diff(centres) ** 2
            widths = np.append(widths, widths[-1])
        else:
            widths = np.ones(1)
        centres.setflags(write=False)
        widths.setflags(write=False)
        put("_centres", centres)
        put("_widths", widths)
        # Normalised basis (times x for the classic form) at every internal Euler step
        # plus the final time: (n_steps * n_substeps + 1, K).
        n_int = self._n_steps * self.n_substeps
        x_int = np.exp(-self.alpha_x * np.arange(n_int + 1) * h / self.duration)
        phi = self.basis(x_int)
        if self.forcing == "phase":
            phi = phi * x_int[:, None]
        else:
            phi = phi * (self.alpha_y * self.beta_y)
        put("_phi_int", phi)
        # Responses of the (linear) Euler recursion to unit inputs, each (n_steps+1, K+2):
        # column 0: y0 = 1; column 1: goal = 1; column 2+i: forcing = phi_int[:, i].
        n_cols = self.n_basis + 2
        y_unit = np.zeros(n_cols)
        y_unit[0] = 1.0
        g_unit = np.zeros(n_cols)
        g_unit[1] = 1.0
        f_unit = np.concatenate([np.zeros((n_int + 1, 2)), phi], axis=1)
        resp = np.stack(self._euler(y_unit, g_unit, f_unit))  # (3, n_out, K+2)
        fixed = resp[:, :, 0, None] * self.y0 + resp[:, :, 1, None] * self.goal  # (3, n_out, D)
        for name, arr in (
            ("_resp_fixed", fixed),
            ("_resp_goal", np.ascontiguousarray(resp[:, :, 1])),
            ("_resp_basis", np.ascontiguousarray(resp[:, :, 2:])),
        ):
            arr.setflags(write=False)
            put(name, arr)

    # ----------------------------------------------------------------- properties
    @property
    def n_params(self) -> int:
        """Length of the parameter vector: ``n_dims * n_basis`` (+ ``n_dims`` with learn_goal)."""
        return self.n_dims * self.n_basis + (self.n_dims if self.learn_goal else 0)

    @property
    def n_steps(self) -> int:
        """Number of output steps, ``duration / dt``; rollouts have ``n_steps + 1`` samples."""
        return self._n_steps

    @property
    def tau(self) -> float:
        """Temporal scaling tau in s (equal to ``duration``)."""
        return self.duration

    @property
    def times(self) -> np.ndarray:
        """``(n_steps+1,)`` sample times in s."""
        return np.arange(self._n_steps + 1) * self.dt

    @property
    def phase(self) -> np.ndarray:
        """``(n_steps+1,)`` phase ``x`` at the sample times (1 at t = 0, ``exp(-alpha_x)`` at T)."""
        return np.exp(-self.alpha_x * self.times / self.duration)

    @property
    def centres(self) -> np.ndarray:
        """``(n_basis,)`` basis centres ``c_i`` in phase space (read-only)."""
        return self._centres

    @property
    def widths(self) -> np.ndarray:
        """``(n_basis,)`` basis widths ``h_i`` (read-only)."""
        return self._widths

    # ------------------------------------------------------------------- methods
    def basis(self, x: Any = None, normalized: bool = True) -> np.ndarray:
        """Basis matrix at phase values ``x``.

        Args:
            x: ``(n,)`` phase values; default :attr:`phase` (the ``n_steps+1`` sample times).
            normalized: return ``psi_i(x) / sum_j psi_j(x)`` (default) or raw ``psi_i(x)``.

        Returns:
            ``(n, n_basis)`` array; rows of the normalised matrix sum to 1.
        """
        xs = self.phase if x is None else as_vector(x, "x")
        psi = np.exp(-self._widths[None, :] * (xs[:, None] - self._centres[None, :]) ** 2)
        if not normalized:
            return psi
        total = psi.sum(axis=1, keepdims=True)
        if np.any(total <= 0.0):
            raise ValueRangeError("x: phase values too far outside the basis centres (all psi = 0)")
        return psi / total

    def rollout(self, weights: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integrate the DMP for a batch of parameter vectors.

        Computes exactly the semi-implicit Euler iterates of docs/policy_search.md §3, by
        superposition: the recursion is linear in ``y0``, the goal and the forcing, so its
        response to each basis function is integrated once at construction and a rollout
        is one small matrix product per output (no loop over rollouts or time steps;
        the cost does not grow with ``n_substeps``).

        Args:
            weights: ``(B, n_params)`` or ``(n_params,)`` (read as B = 1); numpy array,
                sequence or torch tensor. Layout: joint-major basis weights, then the goal
                offsets when ``learn_goal`` (see docs/policy_search.md §3).

        Returns:
            ``(positions, velocities, accelerations)``, each a float64 numpy array of
            shape ``(B, n_steps+1, n_dims)`` in rad, rad/s, rad/s^2.
        """
        w_basis, goal, scale = self._split(weights)
        # (3, 1, n_out, K) @ (1, B, K, D) -> (3, B, n_out, D): all three outputs at once.
        out = np.matmul(self._resp_basis[:, None], w_basis.transpose(0, 2, 1)[None])
        if scale is not None:
            out *= scale[None, :, None, :]
        out += self._resp_fixed[:, None]
        if self.learn_goal:
            offsets = goal - self.goal[None, :]
            out += self._resp_goal[:, None, :, None] * offsets[None, :, None, :]
        return out[0], out[1], out[2]

    def _split(self, weights: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Validate ``weights``; return basis weights (B, D, K), goals (B, D), forcing scale."""
        w = as_matrix(weights, "weights", dim=self.n_params)
        n_b, d, k = w.shape[0], self.n_dims, self.n_basis
        w_basis = w[:, : d * k].reshape(n_b, d, k)
        goal = np.repeat(self.goal[None, :], n_b, axis=0)
        if self.learn_goal:
            goal = goal + w[:, d * k :]
        scale = goal - self.y0[None, :] if self.forcing == "phase" else None
        return w_basis, goal, scale

    def _euler(
        self, y_init: np.ndarray, goal: np.ndarray, forces: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Semi-implicit Euler, vectorised over M independent 1-D systems.

        Args:
            y_init: ``(M,)`` start positions (the start is at rest).
            goal: ``(M,)`` goals.
            forces: ``(n_steps * n_substeps + 1, M)`` forcing at every internal step and at T.

        Returns:
            positions, velocities, accelerations at the sample times, each ``(n_steps+1, M)``.
        """
        tau, h, s = self.duration, self.dt / self.n_substeps, self.n_substeps
        a, ab = self.alpha_y, self.alpha_y * self.beta_y
        n_out = self._n_steps + 1
        pos = np.empty((n_out, y_init.shape[0]))
        vel = np.empty_like(pos)
        acc = np.empty_like(pos)
        y = y_init.astype(np.float64, copy=True)
        z = np.zeros_like(y)
        pos[0], vel[0] = y, 0.0
        for i in range(self._n_steps * s):
            zd = (ab * (goal - y) - a * z + forces[i]) / tau
            if i % s == 0:
                acc[i // s] = zd / tau
            z = z + h * zd
            y = y + h * z / tau
            if (i + 1) % s == 0:
                pos[(i + 1) // s] = y
                vel[(i + 1) // s] = z / tau
        acc[-1] = (ab * (goal - y) - a * z + forces[-1]) / tau**2
        return pos, vel, acc

    def _rollout_euler(self, weights: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Same result as :meth:`rollout`, by stepping the batch through time (reference)."""
        w_basis, goal, scale = self._split(weights)
        n_b, d = goal.shape
        forces = np.einsum("tk,bdk->tbd", self._phi_int, w_basis)
        if scale is not None:
            forces *= scale[None, :, :]
        y_init = np.repeat(self.y0[None, :], n_b, axis=0).ravel()
        res = self._euler(y_init, goal.ravel(), forces.reshape(forces.shape[0], n_b * d))
        out = [np.ascontiguousarray(r.reshape(-1, n_b, d).transpose(1, 0, 2)) for r in res]
        return out[0], out[1], out[2]

    def trajectory_of(self, weights: Any) -> DMPTrajectory:
        """Roll out a single parameter vector.

        Args:
            weights: ``(n_params,)`` parameter vector.

        Returns:
            A :class:`DMPTrajectory` with ``times (n_steps+1,)`` and ``(n_steps+1, n_dims)``
            positions, velocities and accelerations.
        """
        w = as_vector(weights, "weights")
        if w.shape[0] != self.n_params:
            raise ShapeError(f"weights: expected shape ({self.n_params},), got {tuple(w.shape)}")
        pos, vel, acc = self.rollout(w[None, :])
        return DMPTrajectory(self.times, pos[0], vel[0], acc[0])
