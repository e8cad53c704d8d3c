"""Tests of arl_wrappers.policy_search.dmp: batched DMP rollouts against plain references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from arl_wrappers.errors import ARLError, ConfigurationError, ShapeError, ValueRangeError
from arl_wrappers.policy_search.dmp import DMP, DMPTrajectory


def reference_rollout(dmp: DMP, weights: np.ndarray) -> tuple[list, list, list]:
    """Loop-based DMP written from the documented equations, Python scalars only.

    Loops per rollout, per time step, per joint, per basis function. Returns nested
    lists pos[b][k][j], vel[b][k][j], acc[b][k][j].
    """
    d, k_basis, s = dmp.n_dims, dmp.n_basis, dmp.n_substeps
    tau = dmp.duration
    n_steps = round(dmp.duration / dmp.dt)
    h = dmp.dt / s
    # Basis centres equally spaced in time; widths from the overlap heuristic.
    centres = []
    for i in range(k_basis):
        t_i = i * dmp.duration / (k_basis - 1) if k_basis > 1 else 0.5 * dmp.duration
        centres.append(math.exp(-dmp.alpha_x * t_i / tau))
    widths = []
    for i in range(k_basis):
        if k_basis == 1:
            widths.append(1.0)
        elif i < k_basis - 1:
            widths.append(-math.log(dmp.overlap) / (centres[i + 1] - centres[i]) ** 2)
        else:
            widths.append(widths[-1])

    def forcing(x: float, w_row: list[float], j: int, goal_j: float) -> float:
        psis = [math.exp(-widths[i] * (x - centres[i]) ** 2) for i in range(k_basis)]
        total = sum(psis)
        value = 0.0
        for i in range(k_basis):
            value += psis[i] / total * w_row[j * k_basis + i]
        if dmp.forcing == "phase":
            return x * (goal_j - float(dmp.y0[j])) * value
        return dmp.alpha_y * dmp.beta_y * value

    all_pos, all_vel, all_acc = [], [], []
    for b in range(weights.shape[0]):
        w_row = [float(v) for v in weights[b]]
        goals = []
        for j in range(d):
            g = float(dmp.goal[j])
            if dmp.learn_goal:
                g += w_row[d * k_basis + j]
            goals.append(g)
        ys = [float(v) for v in dmp.y0]
        zs = [0.0] * d
        pos, vel, acc = [list(ys)], [[0.0] * d], []
        for i in range(n_steps * s):
            x = math.exp(-dmp.alpha_x * i * h / tau)
            acc_row = []
            for j in range(d):
                f = forcing(x, w_row, j, goals[j])
                zd = (dmp.alpha_y * (dmp.beta_y * (goals[j] - ys[j]) - zs[j]) + f) / tau
                acc_row.append(zd / tau)
                zs[j] = zs[j] + h * zd
                ys[j] = ys[j] + h * zs[j] / tau
            if i % s == 0:
                acc.append(acc_row)
            if (i + 1) % s == 0:
                pos.append(list(ys))
                vel.append([z / tau for z in zs])
        x_end = math.exp(-dmp.alpha_x * n_steps * s * h / tau)
        last = []
        for j in range(d):
            f = forcing(x_end, w_row, j, goals[j])
            zd = (dmp.alpha_y * (dmp.beta_y * (goals[j] - ys[j]) - zs[j]) + f) / tau
            last.append(zd / tau)
        acc.append(last)
        all_pos.append(pos)
        all_vel.append(vel)
        all_acc.append(acc)
    return all_pos, all_vel, all_acc


@pytest.mark.parametrize(
    ("n_batch", "n_dims", "n_basis", "forcing", "learn_goal", "n_substeps"),
    [
        (1, 1, 1, "sustained", False, 1),
        (3, 2, 5, "sustained", False, 1),
        (4, 3, 7, "sustained", True, 2),
        (1, 1, 4, "phase", False, 1),
        (3, 2, 6, "phase", False, 3),
        (2, 3, 5, "phase", True, 1),
    ],
)
def test_batched_matches_loop_reference(n_batch, n_dims, n_basis, forcing, learn_goal, n_substeps):
    rng = np.random.default_rng(n_batch * 100 + n_dims * 10 + n_basis)
    dmp = DMP(
        n_dims=n_dims,
        n_basis=n_basis,
        duration=0.6,
        dt=0.01,
        y0=rng.uniform(-1, 1, n_dims),
        goal=rng.uniform(-1, 1, n_dims),
        forcing=forcing,
        learn_goal=learn_goal,
        n_substeps=n_substeps,
    )
    scale = 1.0 if forcing == "sustained" else 50.0
    weights = rng.normal(0.0, scale, (n_batch, dmp.n_params))
    pos, vel, acc = dmp.rollout(weights)
    ref_pos, ref_vel, ref_acc = reference_rollout(dmp, weights)
    assert pos.shape == vel.shape == acc.shape == (n_batch, dmp.n_steps + 1, n_dims)
    np.testing.assert_allclose(pos, np.array(ref_pos), rtol=0, atol=1e-10)
    np.testing.assert_allclose(vel, np.array(ref_vel), rtol=0, atol=1e-10)
    np.testing.assert_allclose(acc, np.array(ref_acc), rtol=0, atol=1e-10)
    # The time-stepping path (used to build the superposition responses) agrees too.
    for got, want in zip(dmp._rollout_euler(weights), (pos, vel, acc), strict=True):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)


def test_default_constants_and_phase_convention():
    dmp = DMP(n_dims=5, n_basis=20)
    assert dmp.forcing == "sustained"
    assert dmp.beta_y == pytest.approx(25.0 / 4.0)
    assert dmp.alpha_x == pytest.approx(math.log(100.0))
    assert dmp.n_steps == 100
    assert dmp.n_params == 100
    assert dmp.tau == dmp.duration == 1.0
    np.testing.assert_allclose(dmp.times[[0, -1]], [0.0, 1.0])
    np.testing.assert_allclose(dmp.phase[[0, -1]], [1.0, 0.01])
    # Centres equally spaced in time: first at t = 0 (x = 1), last at t = T (x = x(T)).
    np.testing.assert_allclose(dmp.centres, np.exp(-dmp.alpha_x * np.linspace(0, 1, 20)))
    raw = dmp.basis(dmp.centres, normalized=False)
    np.testing.assert_allclose(np.diag(raw), 1.0)
    np.testing.assert_allclose(np.diag(raw, k=-1), dmp.overlap)  # raw[i+1, i] = psi_i(c_{i+1})
    assert DMP(2, 3, learn_goal=True).n_params == 8


def test_basis_matrix_shape_and_normalisation():
    dmp = DMP(n_dims=2, n_basis=8, duration=0.5, dt=0.005)
    phi = dmp.basis()
    assert phi.shape == (dmp.n_steps + 1, 8)
    np.testing.assert_allclose(phi.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(phi >= 0)
    assert dmp.basis(np.array([1.0, 0.5, 0.1])).shape == (3, 8)


def _critically_damped(dmp: DMP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed form of tau^2 y'' = a b (g - y) - a tau y' from rest at y0, b = a / 4."""
    t = dmp.times[:, None]
    omega = dmp.alpha_y / (2.0 * dmp.tau)
    e0 = dmp.y0 - dmp.goal
    decay = np.exp(-omega * t)
    pos = dmp.goal + e0 * (1.0 + omega * t) * decay
    vel = -e0 * omega**2 * t * decay
    acc = e0 * omega**2 * (omega * t - 1.0) * decay
    return pos, vel, acc


@pytest.mark.parametrize("forcing", ["sustained", "phase"])
def test_zero_weights_give_critically_damped_spring(forcing):
    y0, goal = np.array([0.0, 1.0, -2.0]), np.array([1.0, 1.0, 0.5])
    amplitude = np.abs(y0 - goal).max()
    errors = {}
    for n_substeps in (1, 10):
        dmp = DMP(3, 5, y0=y0, goal=goal, forcing=forcing, n_substeps=n_substeps)
        pos, vel, acc = dmp.rollout(np.zeros(dmp.n_params))
        ref_pos, ref_vel, ref_acc = _critically_damped(dmp)
        errors[n_substeps] = np.abs(pos[0] - ref_pos).max()
        # Semi-implicit Euler is first order: error ~ 4 * h * amplitude for h = dt / n_substeps.
        h = dmp.dt / n_substeps
        assert errors[n_substeps] < 5.0 * h * amplitude
        assert np.abs(vel[0] - ref_vel).max() < 100.0 * h * amplitude
        assert np.abs(acc[0] - ref_acc).max() < 5000.0 * h * amplitude
        np.testing.assert_allclose(acc[0, 0], ref_acc[0], atol=1e-12)  # exact at t = 0
    assert 8.0 < errors[1] / errors[10] < 12.0  # first-order convergence


@pytest.mark.parametrize("forcing", ["sustained", "phase"])
def test_matches_continuous_ode_with_forcing(forcing):
    """With fine sub-steps the Euler rollout approaches the continuous-time ODE (solve_ivp)."""
    rng = np.random.default_rng(3)
    dmp = DMP(2, 6, y0=[0.2, -0.4], goal=[1.0, 0.3], forcing=forcing, n_substeps=200)
    w = rng.normal(0.0, 1.0 if forcing == "sustained" else 80.0, dmp.n_params)
    w_mat = w.reshape(2, 6)

    def rhs(t: float, state: np.ndarray) -> np.ndarray:
        y, z = state[:2], state[2:]
        x = math.exp(-dmp.alpha_x * t / dmp.tau)
        f = w_mat @ dmp.basis(np.array([x]))[0]
        f = x * (dmp.goal - dmp.y0) * f if forcing == "phase" else dmp.alpha_y * dmp.beta_y * f
        zd = (dmp.alpha_y * (dmp.beta_y * (dmp.goal - y) - z) + f) / dmp.tau
        return np.concatenate([z / dmp.tau, zd])

    sol = solve_ivp(
        rhs, (0.0, dmp.duration), np.r_[dmp.y0, 0.0, 0.0], t_eval=dmp.times, rtol=1e-10, atol=1e-12
    )
    traj = dmp.trajectory_of(w)
    scale = max(1.0, np.abs(sol.y[:2]).max())
    # h = 5e-5 s; the first-order error is a few h * (rate) * amplitude.
    np.testing.assert_allclose(traj.positions, sol.y[:2].T, atol=2e-3 * scale)
    np.testing.assert_allclose(traj.velocities, sol.y[2:].T / dmp.tau, atol=5e-2 * scale)


def test_weights_move_final_pose_only_in_sustained_form():
    """Under N(0, sigma^2 I) exploration, final angles spread (sustained) or stay at g (phase)."""
    rng = np.random.default_rng(0)
    n_samples = 500
    goal = np.full(5, 1.0)
    sustained = DMP(n_dims=5, n_basis=20, y0=np.zeros(5), goal=goal)
    sigma = 1.0  # rad: sustained weights are offsets of the attractor
    final = sustained.rollout(rng.normal(0.0, sigma, (n_samples, sustained.n_params)))[0][:, -1]
    spread = final.std(axis=0)
    assert np.all(spread > 0.3), spread  # measured 0.36-0.38 rad per joint
    assert np.all(spread < sigma)
    np.testing.assert_allclose(final.mean(axis=0), goal, atol=0.1)

    classic = DMP(n_dims=5, n_basis=20, y0=np.zeros(5), goal=goal, forcing="phase")
    sigma_phase = 100.0  # dimensionless weights; large enough to bend the path a lot
    pos = classic.rollout(rng.normal(0.0, sigma_phase, (n_samples, classic.n_params)))[0]
    assert np.abs(pos - goal).max() > 0.5  # the path itself does move
    assert np.abs(pos[:, -1] - goal).max() < 0.03  # but the final pose stays at g
    assert np.all(pos[:, -1].std(axis=0) < 0.01)


def test_classic_form_converges_to_goal_as_phase_decays():
    rng = np.random.default_rng(1)
    goal = np.array([0.5, -1.0])
    errors = []
    for x_end in (1e-2, 1e-3, 1e-4):
        dmp = DMP(2, 10, y0=[-0.5, 0.5], goal=goal, forcing="phase", alpha_x=-math.log(x_end))
        w = rng.normal(0.0, 100.0, (200, dmp.n_params))
        errors.append(np.abs(dmp.rollout(w)[0][:, -1] - goal).max())
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 2e-3


def test_goal_offsets_and_constant_weights_are_in_radians():
    # learn_goal with the classic form: the final pose follows the goal parameters.
    dmp = DMP(3, 4, y0=np.zeros(3), goal=np.ones(3), forcing="phase", learn_goal=True)
    rng = np.random.default_rng(2)
    w = np.concatenate([rng.normal(0, 20.0, (50, 12)), rng.normal(0, 0.5, (50, 3))], axis=1)
    final = dmp.rollout(w)[0][:, -1]
    np.testing.assert_allclose(final, 1.0 + w[:, 12:], atol=0.02)
    # Sustained form: constant weights c on every basis shift the attractor to g + c.
    dmp = DMP(2, 5, goal=[0.3, -0.2], n_substeps=10)
    c = np.array([0.7, -1.2])
    final = dmp.trajectory_of(np.repeat(c, 5)).positions[-1]
    np.testing.assert_allclose(final, dmp.goal + c, atol=1e-3)


def test_one_dimensional_and_torch_input():
    dmp = DMP(n_dims=3, n_basis=4, duration=0.5, dt=0.01)
    w = np.random.default_rng(4).normal(size=dmp.n_params)
    pos, vel, acc = dmp.rollout(w)
    assert pos.shape == vel.shape == acc.shape == (1, 51, 3)
    assert pos.dtype == np.float64
    traj = dmp.trajectory_of(w)
    assert isinstance(traj, DMPTrajectory)
    assert traj.times.shape == (51,)
    assert traj.positions.shape == traj.velocities.shape == traj.accelerations.shape == (51, 3)
    np.testing.assert_array_equal(traj.positions, pos[0])
    pos_t = dmp.rollout(torch.as_tensor(w[None, :], dtype=torch.float32))[0]
    np.testing.assert_allclose(pos_t, pos, atol=1e-5)
    np.testing.assert_allclose(dmp.rollout([list(w)])[0], pos)
    np.testing.assert_array_equal(pos[0, 0], dmp.y0)


def test_bad_weights_raise_errors_naming_the_argument():
    dmp = DMP(n_dims=2, n_basis=3)
    with pytest.raises(ShapeError, match="weights"):
        dmp.rollout(np.zeros((4, 5)))
    with pytest.raises(ShapeError, match="weights"):
        dmp.rollout(np.zeros(7))
    with pytest.raises(ShapeError, match="weights"):
        dmp.rollout(np.zeros((2, 2, 3)))
    bad = np.zeros((2, 6))
    bad[1, 3] = np.nan
    with pytest.raises(ValueRangeError, match="weights"):
        dmp.rollout(bad)
    with pytest.raises(ShapeError, match="weights"):
        dmp.trajectory_of(np.zeros((2, 6)))
    with pytest.raises(ValueRangeError, match="weights"):
        dmp.rollout([["a"] * 6])
    with pytest.raises(ValueRangeError, match="x"):
        dmp.basis([np.inf])


@pytest.mark.parametrize(
    ("kwargs", "error", "name"),
    [
        ({"n_basis": 0}, ValueRangeError, "n_basis"),
        ({"n_dims": 2.0}, ConfigurationError, "n_dims"),
        ({"forcing": "decayed"}, ConfigurationError, "forcing"),
        ({"dt": 0.03}, ConfigurationError, "dt"),  # 1 / 0.03 is not an integer
        ({"dt": 0.25, "duration": 1.0}, ConfigurationError, "dt"),  # unstable Euler step
        ({"duration": -1.0}, ValueRangeError, "duration"),
        ({"y0": [0.0, 1.0, 2.0]}, ShapeError, "y0"),
        ({"goal": [0.0, np.nan]}, ValueRangeError, "goal"),
        ({"overlap": 1.0}, ValueRangeError, "overlap"),
        ({"alpha_y": 0.0}, ValueRangeError, "alpha_y"),
        ({"n_substeps": 0}, ValueRangeError, "n_substeps"),
        ({"learn_goal": "yes"}, ConfigurationError, "learn_goal"),
    ],
)
def test_bad_configuration_raises(kwargs, error, name):
    config = {"n_dims": 2, "n_basis": 3} | kwargs
    with pytest.raises(error, match=name) as info:
        DMP(**config)
    assert isinstance(info.value, ARLError)


def test_substeps_fix_an_unstable_step():
    with pytest.raises(ConfigurationError):
        DMP(2, 3, dt=0.25)
    dmp = DMP(2, 3, dt=0.25, n_substeps=50, y0=[0.0, 0.0], goal=[1.0, -1.0])
    pos = dmp.rollout(np.zeros(6))[0]
    assert pos.shape == (1, 5, 2)
    np.testing.assert_allclose(pos[0, -1], dmp.goal, atol=1e-3)


def test_config_is_frozen():
    dmp = DMP(2, 3)
    with pytest.raises(AttributeError):
        dmp.n_basis = 5  # type: ignore[misc]
    with pytest.raises(ValueError):
        dmp.goal[0] = 1.0
