"""The 5-DoF solver: efficiency against the CRB, batched vs scipy loop, warm starts, quality
flags and recovery, and the calibrated defaults against Son et al. 2016."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusionlab.sim import mag_solver as ms
from fusionlab.sim import magnetics as mg

PARAMS = mg.DEFAULT_MAGNETIC_PARAMS
MOMENT = mg.ring_moment(PARAMS)
SENSORS = mg.nominal_sensor_positions(PARAMS.array)
TIGHT = ms.SolverOptions(xtol_m=1e-10, xtol_rad=1e-9, ftol=1e-14, max_iterations=200)


def _tangent_errors(axes: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 2) axis errors in the tangent plane at the true axis (rad, small angles)."""
    e1, e2 = mg.tangent_basis(truth[None])
    d = axes - truth
    return np.column_stack([d @ e1[0], d @ e2[0]])


def _dipole_trajectory(n: int, seed: int, noise_T: float = 1e-6):
    rng = np.random.default_rng(seed)
    t, p, u = mg.sample_motion(n, 50.0, rng)
    bz = mg.dipole_bz(p, u, MOMENT, SENSORS) + rng.normal(scale=noise_T, size=(n, 64))
    return p, u, bz


# ---------------------------------------------------------------- statistics: CRB


@pytest.mark.parametrize("depth_m", [0.04, 0.06, 0.08])
def test_noise_only_solver_is_unbiased_and_reaches_the_crb(depth_m: float) -> None:
    """Dipole readings + white noise only: the estimator is efficient (std within 1.3x CRB)."""
    rng = np.random.default_rng(int(depth_m * 1000))
    noise, n = 2e-6, 300
    p = np.array([0.012, -0.007, -depth_m])
    u = np.array([0.4, -0.3, 0.8]) / np.linalg.norm([0.4, -0.3, 0.8])
    bz = mg.dipole_bz(p[None], u[None], MOMENT, SENSORS) + rng.normal(scale=noise, size=(n, 64))
    sol = ms.solve_batch(bz, SENSORS, MOMENT, options=ms.SolverOptions(noise_T=noise))
    assert sol.valid.all()
    bound = ms.crb(p, u, SENSORS, MOMENT, noise)
    err = sol.positions_S - p
    pos_std = np.sqrt(np.trace(np.cov(err.T)))
    assert 1 / 1.3 < pos_std / bound.position_std_m < 1.3
    tan = _tangent_errors(sol.axes_S, u)
    ax_std = np.sqrt(np.trace(np.cov(tan.T)))
    assert 1 / 1.3 < ax_std / bound.axis_std_rad < 1.3
    # unbiased: each mean error within 4 standard errors and well below the CRB itself
    sem = err.std(axis=0) / np.sqrt(n)
    assert np.all(np.abs(err.mean(axis=0)) < 4 * sem)
    assert np.linalg.norm(err.mean(axis=0)) < 0.2 * bound.position_std_m
    assert np.all(np.abs(tan.mean(axis=0)) < 4 * tan.std(axis=0) / np.sqrt(n))


def test_crb_matches_the_design_anchors_and_grows_with_depth() -> None:
    """docs/conventions.md, "Design figures": 2 uT, 0.1-0.2 A m^2, pitch 10-20 mm ->
    0.1-0.3 / 0.4-1.0 / 1.3-3 mm."""
    u = np.array([0.5, 0.3, 0.81]) / np.linalg.norm([0.5, 0.3, 0.81])
    depths = np.array([0.04, 0.06, 0.08])
    p = np.column_stack([np.zeros((3, 2)), -depths])
    bound = ms.crb(p, np.tile(u, (3, 1)), SENSORS, MOMENT, 2e-6)
    pos_mm = bound.position_std_m * 1e3
    assert 0.1 <= pos_mm[0] <= 0.3
    assert 0.4 <= pos_mm[1] <= 1.0
    assert 1.3 <= pos_mm[2] <= 3.0
    assert np.all(np.diff(bound.axis_std_rad) > 0)
    single = ms.crb(p[1], u, SENSORS, MOMENT, 2e-6)
    assert isinstance(single.position_std_m, float)
    assert single.position_std_m == pytest.approx(bound.position_std_m[1], rel=1e-12)
    # a free moment (6th unknown) can only lose information
    free = ms.crb(p[1], u, SENSORS, MOMENT, 2e-6, with_moment=True)
    assert free.position_std_m > single.position_std_m
    with pytest.raises(ValueError):
        ms.crb(p[1], u, SENSORS, MOMENT, 0.0)


# ---------------------------------------------------------------- cross-check: scipy loop


def test_batched_solver_equals_scipy_least_squares_loop() -> None:
    p, u, bz = _dipole_trajectory(80, seed=1)
    rng = np.random.default_rng(2)
    init = (
        p + rng.normal(scale=3e-3, size=p.shape),
        mg.retract_axes(u, rng.normal(scale=0.1, size=(len(u), 2))),
    )
    batched = ms.solve_batch(bz, SENSORS, MOMENT, init=init, options=TIGHT)
    loop = ms.solve_scipy_loop(bz, SENSORS, MOMENT, init=init, options=TIGHT)
    assert batched.valid.all() and loop.valid.all()
    np.testing.assert_allclose(batched.positions_S, loop.positions_S, atol=1e-8)
    assert ms.angle_between_deg(batched.axes_S, loop.axes_S).max() < 1e-5
    np.testing.assert_allclose(batched.residual_rms_T, loop.residual_rms_T, rtol=1e-8)


def test_default_warm_started_paths_agree_with_the_loop() -> None:
    """Both in their default, trajectory mode (chains vs sequential warm start)."""
    p, u, bz = _dipole_trajectory(120, seed=3)
    batched = ms.solve_batch(bz, SENSORS, MOMENT)
    loop = ms.solve_scipy_loop(bz, SENSORS, MOMENT)
    assert batched.valid.all() and loop.valid.all()
    # equal to the solver tolerances (2 um, 2e-5 rad), far below the errors (~1 mm)
    assert np.abs(batched.positions_S - loop.positions_S).max() < 2e-5
    assert ms.angle_between_deg(batched.axes_S, loop.axes_S).max() < 0.01
    assert np.linalg.norm(batched.positions_S - p, axis=1).max() < 5e-3


# ---------------------------------------------------------------- warm starts and flags


def test_warm_start_tracks_and_flags_out_of_range_samples() -> None:
    """The magnet sinks from 50 to 170 mm and slides laterally far off the array."""
    rng = np.random.default_rng(4)
    n = 400
    s = np.linspace(0, 1, n)
    depth = 0.05 + 0.12 * np.clip(2 * s, 0, 1)  # 50 -> 170 mm over the first half
    x = np.where(s < 0.5, 0.01, 0.01 + 0.5 * (s - 0.5))  # then 10 -> 260 mm sideways
    depth = np.where(s < 0.5, depth, 0.06)
    p = np.column_stack([x, np.full(n, -0.005), -depth])
    u = mg.retract_axes(np.tile([0.0, 0.0, 1.0], (n, 1)), np.column_stack([0.4 * s, 0.2 * s]))
    bz = mg.dipole_bz(p, u, MOMENT, SENSORS) + rng.normal(scale=1e-6, size=(n, 64))
    sol = ms.solve_batch(bz, SENSORS, MOMENT)
    opts = ms.SolverOptions()
    half = 0.5 * np.ptp(SENSORS[:, 0]) + opts.lateral_margin_m
    inside = (depth < 0.10) & (np.abs(x) < half - 0.02)
    outside = (depth > opts.max_depth_m + 0.02) | (np.abs(x) > half + 0.02)
    assert sol.valid[inside].all()
    assert not sol.valid[outside].any()
    err = np.linalg.norm(sol.positions_S - p, axis=1)
    bound = ms.crb(p[inside], u[inside], SENSORS, MOMENT, 1e-6).position_std_m
    assert np.all(err[inside] < 5 * bound + 1e-4)  # tracked to the noise level all along
    # valid samples never hold NaN, invalid ones always do; the flags are consistent
    assert np.all(np.isfinite(sol.positions_S[sol.valid]))
    assert np.all(np.isfinite(sol.axes_S[sol.valid]))
    assert np.all(np.isnan(sol.positions_S[~sol.valid]))
    np.testing.assert_allclose(np.linalg.norm(sol.axes_S[sol.valid], axis=1), 1.0, atol=1e-12)
    assert np.all(sol.positions_S[sol.valid, 2] < 0)  # never the mirror solution above
    assert sol.iterations.min() >= 1


def test_recovers_after_garbage_samples() -> None:
    p, u, bz = _dipole_trajectory(200, seed=5)
    rng = np.random.default_rng(6)
    bad = np.array([20, 21, 57, 90, 133])
    bz = bz.copy()
    bz[20] = np.nan  # a dropped frame
    bz[21, :10] = np.inf
    bz[57] = rng.normal(scale=5e-4, size=64)  # electrical garbage
    bz[90] = 0.0  # a stuck read-out
    bz[133] = -bz[133, ::-1] * 30  # scrambled
    sol = ms.solve_batch(bz, SENSORS, MOMENT)
    assert not sol.valid[bad].any()
    good = np.setdiff1d(np.arange(200), bad)
    assert sol.valid[good].all()
    err = np.linalg.norm(sol.positions_S - p, axis=1)
    assert err[good].max() < 5e-3
    for i in bad:  # the very next sample is back on track
        if i + 1 not in bad:
            assert sol.valid[i + 1] and err[i + 1] < 5e-3
    assert np.isnan(sol.residual_rms_T[20])


def test_a_failed_warm_start_is_reinitialised_from_the_global_search() -> None:
    p, u, bz = _dipole_trajectory(60, seed=7)
    # starts where LM alone fails: far off the array, or with the axis reversed
    for init in [(np.tile([0.3, 0.3, -0.05], (60, 1)), u), (p, -u)]:
        for solve, n in ((ms.solve_batch, 60), (ms.solve_scipy_loop, 8)):
            sol = solve(bz[:n], SENSORS, MOMENT, init=(init[0][:n], init[1][:n]))
            assert sol.valid.all()
            assert np.linalg.norm(sol.positions_S - p[:n], axis=1).max() < 5e-3
            assert ms.angle_between_deg(sol.axes_S, u[:n]).max() < 5.0
    # a jump along the trajectory (a relocated magnet) is absorbed the same way
    q = p.copy()
    q[30:] += [0.04, 0.03, 0.0]
    bz2 = mg.dipole_bz(q, u, MOMENT, SENSORS)
    sol2 = ms.solve_batch(bz2, SENSORS, MOMENT, options=ms.SolverOptions(chain_length=60))
    assert sol2.valid.all()
    assert np.linalg.norm(sol2.positions_S - q, axis=1).max() < 1e-4


def test_global_init_lands_within_a_grid_cell() -> None:
    p, u, bz = _dipole_trajectory(300, seed=8, noise_T=0.0)
    gp, gu = ms.global_init(bz, SENSORS, MOMENT)
    assert np.linalg.norm(gp - p, axis=1).max() < 0.04  # grid spacing 40 / 27 mm
    assert np.median(ms.angle_between_deg(gu, u)) < 30.0


def test_solver_rejects_bad_arguments() -> None:
    bz = np.zeros((3, 64))
    with pytest.raises(ValueError, match="bz_T"):
        ms.solve_batch(np.zeros((3, 63)), SENSORS, MOMENT)
    with pytest.raises(ValueError, match="moment"):
        ms.solve_batch(bz, SENSORS, -1.0)
    with pytest.raises(ValueError, match="init"):
        ms.solve_batch(bz, SENSORS, MOMENT, init=(np.zeros((2, 3)), np.ones((2, 3))))
    with pytest.raises(ValueError):
        ms.SolverOptions(min_depth_m=0.2, max_depth_m=0.1)
    with pytest.raises(ValueError):
        ms.solve_batch(bz, np.zeros((64, 2)), MOMENT)
    empty = ms.solve_batch(np.zeros((0, 64)), SENSORS, MOMENT)
    assert empty.positions_S.shape == (0, 3) and empty.valid.shape == (0,)


# ---------------------------------------------------------------- calibration


def test_calibrated_defaults_land_near_son_et_al() -> None:
    """Son et al. 2016: 2.1 +/- 0.8 mm, 6.7 +/- 4.3 deg. Our full model (ring, sensor errors,
    coil residual, noise) over a 40-90 mm deep workspace: 2.5 +/- 2.3 mm and 4.6 +/- 4.3 deg
    over 24 arrays; small samples spread with the array drawn, hence the bands."""
    stats = ms.localization_error_stats(n_samples=2000, seed=0, n_arrays=4)
    assert 1.3 <= stats.position_error_mm_mean <= 3.5
    assert 2.5 <= stats.axis_error_deg_mean <= 8.0
    assert stats.valid_fraction > 0.98
    assert np.all(np.diff(stats.position_error_mm_by_depth[stats.count_by_depth > 50]) > 0)
    # well above the noise-only level: the systematic errors carry the error budget
    quiet = dataclasses.replace(
        PARAMS,
        array=dataclasses.replace(
            PARAMS.array,
            gain_std=0.0,
            offset_std_T=0.0,
            placement_std_m=(0.0, 0.0, 0.0),
            tilt_std_rad=0.0,
        ),
        coils=dataclasses.replace(
            PARAMS.coils,
            model=mg.CoilModel.LOOP,
            placement_std_m=0.0,
            tilt_std_rad=0.0,
            turns_gain_std=0.0,
        ),
        background_std_T=0.0,
    )
    noise_only = ms.localization_error_stats(quiet, n_samples=2000, seed=0, n_arrays=4)
    assert noise_only.position_error_mm_mean < 0.5 * stats.position_error_mm_mean
