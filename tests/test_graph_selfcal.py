"""Tests of ``graph-batch-selfcal`` (baselines.graph.selfcal, baselines.graph.calgraph).

Independent paths cross-checked: the bulk factors' analytic Jacobians against central
differences of their residuals under the solver's retraction; the bulk Levenberg-Marquardt
solver against GTSAM's on the same graph (the same residuals written factor by factor as
``gtsam.CustomFactor``s with numerical Jacobians); the lab's calibration from the smoke
training streams against the simulator's truth (what the streams determine: the magnet in the
camera frame, the scale; not the body frame's gauge); the lab's prior for a recording and for
what it did not see; the lab prior lowering the test error; the bench rows. Seeded.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from baselines.filters import EKFSelfCal
from baselines.filters.selfcal import CalState
from baselines.graph import calgraph as CG
from baselines.graph import selfcal as G
from baselines.graph.config import RobustKernel
from fusionlab import lie
from fusionlab.registry import group_of, make_method
from fusionlab.types import Dataset


# --- the factors' Jacobians -------------------------------------------------------------------
def _random_problem(rng: np.random.Generator) -> tuple:
    m0 = np.array([0.02, -0.03, 1.0]) / np.linalg.norm([0.02, -0.03, 1.0])
    n = 4
    R = lie.so3_exp_batch(rng.normal(size=(n, 3)))
    p = rng.normal(size=(n, 3)) * 0.05
    cal = CG.CalValues(lie.so3_exp_batch(rng.normal(size=(1, 3)) * 0.05),
                       rng.normal(size=(1, 3)) * 1e-3, np.array([1.04]),
                       lie.so3_exp(rng.normal(size=3) * 0.03), rng.normal(size=3) * 3e-3,
                       np.array([5e-4, -2e-4, -0.012]), rng.normal(size=2) * 0.03,
                       np.array([0.01]), m0, lie.tangent_basis(m0))
    t0 = np.array([1e-3, -2e-3, 5e-4])
    K = 3
    sig6 = rng.uniform(0.5, 2.0, size=(K, 6))
    evo = CG.Between(np.array([0, 1, 0]), np.array([1, 2, 3]),
                     lie.so3_exp_batch(rng.normal(size=(K, 3)) * 0.2),
                     rng.normal(size=(K, 3)) * 2e-3, sig6)
    bridge = dataclasses.replace(evo, calibrated=False)
    mag = CG.Magnetic(np.array([1, 2, 3]), rng.normal(size=(K, 3)) * 0.05,
                      lie.so3_exp_batch(rng.normal(size=(K, 3)) * 0.1) @ np.array([0, 0, 1.0]),
                      lie.so3_exp_batch(rng.normal(size=(K, 3)) * 0.05),
                      rng.normal(size=(K, 3)) * 1e-3, rng.normal(size=(K, 3)) * 0.02,
                      rng.normal(size=(K, 3)) * 0.3, -0.02, rng.uniform(0.5, 2.0, size=5))
    A = rng.normal(size=(6, 6))
    prior = CG.PosePrior(0, lie.so3_exp(rng.normal(size=3) * 0.1) @ R[0], p[0] + 1e-3,
                         A @ A.T + np.eye(6))
    return R, p, cal, t0, evo, bridge, mag, prior


def _lin(kind: str, g: object, R: np.ndarray, p: np.ndarray, cal: CG.CalValues,
         t0: np.ndarray) -> CG._Lin:
    if kind in ("evo", "bridge"):
        return CG._between(g, R, p, cal, 0, t0, True)[1]
    if kind == "mag":
        return CG._magnetic(g, R, p, cal, 0, True)[1]
    return CG._pose_prior(g, R, p, True)[1]


def test_bulk_factor_jacobians_match_numerical() -> None:
    """Every factor kind's whitened Jacobian, per pose and per calibration error, against
    central differences of its whitened residual under the solver's retraction (poses ``R
    Exp(d)``, ``p + d``; the calibration's :meth:`CalValues.retract`); and the calibration
    prior's."""
    rng = np.random.default_rng(3)
    R, p, cal, t0, evo, bridge, mag, prior = _random_problem(rng)
    eps = 1e-7
    for kind, g in (("evo", evo), ("bridge", bridge), ("mag", mag), ("prior", prior)):
        lin = _lin(kind, g, R, p, cal, t0)
        for frames, J in lin.poses:
            for k, f in enumerate(frames.tolist()):
                for c in range(6):
                    d = np.zeros(6)
                    d[c] = eps
                    num = []
                    for s in (1.0, -1.0):
                        R2, p2 = R.copy(), p.copy()
                        R2[f] = R[f] @ lie.so3_exp(s * d[:3])
                        p2[f] = p[f] + s * d[3:]
                        num.append(_lin(kind, g, R2, p2, cal, t0).e[k])
                    np.testing.assert_allclose(J[k, :, c], (num[0] - num[1]) / (2 * eps),
                                               atol=2e-6, err_msg=f"{kind} pose {c}")
        if lin.cal is not None:
            for c in range(CG.N_LOCAL):
                d = np.zeros(CG.N_LOCAL)
                d[c] = eps
                num = (_lin(kind, g, R, p, cal.retract(d), t0).e
                       - _lin(kind, g, R, p, cal.retract(-d), t0).e) / (2 * eps)
                np.testing.assert_allclose(lin.cal[:, :, c], num, atol=2e-6,
                                           err_msg=f"{kind} calibration {c}")
    mean = cal.retract(rng.normal(size=cal.size) * 0.02)
    A = rng.normal(size=(cal.size, cal.size))
    cp = CG.CalPrior(mean, A @ A.T + np.eye(cal.size))
    _, ew, Jw = CG._prior_cost(cp, cal, True)
    for c in range(cal.size):
        d = np.zeros(cal.size)
        d[c] = eps
        num = (CG._prior_cost(cp, cal.retract(d), True)[1]
               - CG._prior_cost(cp, cal.retract(-d), True)[1]) / (2 * eps)
        np.testing.assert_allclose(Jw[:, c], num, atol=2e-6)


# --- the bulk solver against GTSAM's ----------------------------------------------------------
def _numerical_factor(gtsam, model, keys: list[int], kinds: list[str], fn):
    """A ``gtsam.CustomFactor`` of the residual ``fn(values...)`` with central-difference
    Jacobians under GTSAM's retraction (Pose3.retract; vectors additive)."""

    def value(v, key, kind):
        return v.atPose3(key) if kind == "pose" else np.asarray(v.atVector(key), float)

    def error(this, v, H):
        xs = [value(v, k, kind) for k, kind in zip(keys, kinds, strict=True)]
        e = fn(*xs)
        if H is not None:
            for j, (x, kind) in enumerate(zip(xs, kinds, strict=True)):
                dim = 6 if kind == "pose" else len(x)
                cols = []
                for c in range(dim):
                    d = np.zeros(dim)
                    d[c] = 1e-7
                    up, dn = list(xs), list(xs)
                    up[j] = x.retract(d) if kind == "pose" else x + d
                    dn[j] = x.retract(-d) if kind == "pose" else x - d
                    cols.append((fn(*up) - fn(*dn)) / 2e-7)
                H[j] = np.column_stack(cols)
        return e

    return gtsam.CustomFactor(model, keys, error)


def _gtsam_solution(rg: CG.RecordingGraph, cal0: CG.CalValues, prior: CG.CalPrior):
    """The same graph solved by GTSAM's Levenberg-Marquardt, factor by factor."""
    gtsam = pytest.importorskip("gtsam")
    from gtsam.symbol_shorthand import X

    C, F, A, L, U, O = (gtsam.symbol(ch, 0) for ch in "cfaluo")
    m0, B0 = cal0.m0, cal0.B0
    graph, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for i in range(len(rg)):
        v.insert(X(i), gtsam.Pose3(gtsam.Rot3(rg.R[i]), rg.p[i]))
    v.insert(C, gtsam.Pose3(gtsam.Rot3(cal0.R_X[0]), cal0.t_X[0]))
    v.insert(F, np.array([cal0.f[0]]))
    v.insert(A, gtsam.Pose3(gtsam.Rot3(cal0.W), cal0.w))
    v.insert(L, cal0.p_BM.copy())
    v.insert(U, cal0.u.copy())
    v.insert(O, cal0.offset.copy())

    def robust(kernel, k, sig):
        base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sig, float))
        if kernel is RobustKernel.NONE:
            return base
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)

    def between(g, j):
        dRm, dpm = g.dR[j], g.dp[j]
        t0 = rg.t0

        def fn(Ta, Tb, Cp, *f):
            Ra, Rb = Ta.rotation().matrix(), Tb.rotation().matrix()
            RX, tX = Cp.rotation().matrix(), Cp.translation()
            dRe = Ra.T @ Rb
            dpe = Ra.T @ (Tb.translation() - Ta.translation())
            dR0e = RX.T @ dRe @ RX  # the increment seen from B0
            dp0e = RX.T @ (dpe + dRe @ tX - tX)
            if g.calibrated:
                s = float(f[0][0])
                dps = s * dpm + (1 - s) * (np.eye(3) - dRm) @ t0
            else:
                dps = dpm
            return np.concatenate([lie.so3_log(dRm.T @ dR0e), dRm.T @ (dp0e - dps)])

        keys = [X(int(g.a[j])), X(int(g.b[j])), C] + ([F] if g.calibrated else [])
        kinds = ["pose", "pose", "pose"] + (["vec"] if g.calibrated else [])
        return _numerical_factor(gtsam, robust(g.kernel, g.k, g.sigma[j]), keys, kinds, fn)

    for grp in (rg.evo, rg.spans, rg.bridges):
        for j in range(len(grp)):
            graph.add(between(grp, j))
    mg = rg.mag

    def magnetic(j):
        def fn(T, Ap, pbm, u, o):
            R, p = T.rotation().matrix(), T.translation()
            W, w = Ap.rotation().matrix(), Ap.translation()
            n = m0 + B0.T @ u
            m = n / np.linalg.norm(n)
            do = float(o[0]) - mg.offset0
            lever = mg.t_D[j] + mg.R_D[j] @ pbm - mg.rate_p[j] * do
            b = mg.R_D[j] @ m - mg.rate_a[j] * do
            hp = W.T @ (p + R @ lever - w)
            a = W.T @ R @ b
            c0, c1, _ = lie.sphere_chart_jacobian(mg.z_m[j], a / np.linalg.norm(a))
            return np.concatenate([hp - mg.z_p[j], [c0, c1]])

        return _numerical_factor(gtsam, robust(mg.kernel, mg.k, mg.sigma),
                                 [X(int(mg.frame[j])), A, L, U, O],
                                 ["pose", "pose", "vec", "vec", "vec"], fn)

    for j in range(len(mg)):
        graph.add(magnetic(j))
    pp = rg.prior
    Lc = np.linalg.cholesky(pp.cov)
    graph.add(_numerical_factor(
        gtsam, gtsam.noiseModel.Unit.Create(6), [X(pp.frame)], ["pose"],
        lambda T: np.linalg.solve(Lc, np.concatenate([
            lie.so3_log(pp.R.T @ T.rotation().matrix()), T.translation() - pp.p]))))

    def cal_error(Cp, f, Ap, pbm, u, o):
        vals = dataclasses.replace(cal0, R_X=Cp.rotation().matrix()[None],
                                   t_X=Cp.translation()[None], f=f.copy(),
                                   W=Ap.rotation().matrix(), w=Ap.translation(), p_BM=pbm,
                                   u=u, offset=o.copy())
        e, _ = vals.error_from(prior.mean)
        return prior._sqrt_info @ e[prior.free]

    graph.add(_numerical_factor(gtsam, gtsam.noiseModel.Unit.Create(int(prior.free.sum())),
                                [C, F, A, L, U, O], ["pose", "vec", "pose", "vec", "vec", "vec"],
                                cal_error))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    res = gtsam.LevenbergMarquardtOptimizer(graph, v, params).optimize()
    Rg = np.array([res.atPose3(X(i)).rotation().matrix() for i in range(len(rg))])
    pg = np.array([res.atPose3(X(i)).translation() for i in range(len(rg))])
    Cr, Ar = res.atPose3(C), res.atPose3(A)
    cal = dataclasses.replace(cal0, R_X=Cr.rotation().matrix()[None],
                              t_X=Cr.translation()[None], f=np.asarray(res.atVector(F)),
                              W=Ar.rotation().matrix(), w=Ar.translation(),
                              p_BM=np.asarray(res.atVector(L)), u=np.asarray(res.atVector(U)),
                              offset=np.asarray(res.atVector(O)))
    return Rg, pg, cal, float(graph.error(res))


def test_bulk_solver_equals_gtsam_on_the_same_graph(smoke: Dataset) -> None:
    """A smoke test recording's graph (120 frames, anchored, design priors, Huber kernels):
    the bulk solver's poses and calibration equal GTSAM Levenberg-Marquardt's on the same
    residuals, factor by factor (the cost to 1e-6 relative, poses to 1e-7 m and 1e-6 rad, the
    calibration's errors to 1e-5: its weakly determined directions, the hand-eye rotation and
    the clock offset on 120 frames, are the last to settle; measured 1.5e-6 rad, 9e-7 s)."""
    rec = smoke.parts("paper", "test")[0].slice_frames(0, 120)
    g = G.GraphBatchSelfCal({"lab": False}).fit(smoke.parts("paper", "train"))
    start = G._Start.from_run(g._filter.run(rec.stripped(), rec.gt.poses[0]))
    rg, _ = g._graph(rec.stripped(), start, start.cal.offset, rec.gt.poses[0])
    ref = start.reference
    prior = G._design_prior(ref, g.config.filter, 1, 1)
    cal0 = G._values([start.cal], [start.cal.offset], ref)
    sol = CG.solve([rg], cal0, prior, max_iterations=100, relative_tol=1e-12)
    Rg, pg, cal, cost = _gtsam_solution(rg, cal0, prior)
    assert sol.cost == pytest.approx(cost, rel=1e-6)
    np.testing.assert_allclose(sol.p[0], pg, atol=1e-7)
    dr = (Rotation.from_matrix(sol.R[0]).inv() * Rotation.from_matrix(Rg)).magnitude()
    assert dr.max() < 1e-6
    e, _ = sol.cal.error_from(cal)
    print("largest calibration difference", np.abs(e).max())
    assert np.abs(e).max() < 1e-5, e


# --- the lab from the training streams -----------------------------------------------------------
@pytest.fixture(scope="module")
def smoke_lab(smoke: Dataset) -> G.GraphBatchSelfCal:
    return G.GraphBatchSelfCal().fit(smoke.parts("paper", "train"))


def test_the_lab_from_the_streams_finds_what_they_determine(smoke: Dataset,
                                                            smoke_lab) -> None:
    """From the smoke training streams alone (no ground truth: :func:`fit_lab` strips them,
    no anchor): the magnet's place and axis in each camera's frame and each camera's EVO
    scale end closer to the simulator's truth than the design values put them, with a 1-sigma
    below half the design prior's, and every recording gets a clock offset; the array pose is
    held at the design (no variable: W is a gauge without an anchor). Smoke's training parts
    are 14 s per recording, two per camera; measured: the magnet in the camera frame 0.55 and
    0.87 mm (design 0.76, 2.32), its axis 1.8 and 1.5 deg (design 5.1, 6.0), the scale -1.3 and
    +0.2 % (design +4.2, +6.4)."""
    lab = smoke_lab.lab
    assert lab is not None and set(lab.recordings) == {r.name for r in smoke.parts("paper",
                                                                                  "train")}
    v, ref = lab.values, smoke_lab.reference
    m, _ = v.axis()
    sig = np.sqrt(np.diag(lab.cov))
    C = v.n_cameras
    assert np.all(sig[7 * C:7 * C + 6] == 0.0)  # the array pose: held
    prior_sig = np.sqrt(smoke_lab.config.filter.prior_variances())
    rows = []
    for c, cam in enumerate(lab.cameras):
        tr = next(r.truth for r in smoke.recordings.values() if r.meta.camera == cam)
        T0 = ref.hand_eye(cam)
        R_BC = v.R_X[c] @ T0.rotation.as_matrix()
        t_BC = v.R_X[c] @ np.asarray(T0.translation) + v.t_X[c]
        Rt, tt = tr.T_BC.rotation.as_matrix(), np.asarray(tr.T_BC.translation)

        def in_camera(R, t, p_BM, m_B):
            return R.T @ (p_BM - t), R.T @ m_B

        p_est, m_est = in_camera(R_BC, t_BC, v.p_BM, m)
        p_true, m_true = in_camera(Rt, tt, tr.p_BM_m, tr.m_B)
        p_des, m_des = in_camera(T0.rotation.as_matrix(), np.asarray(T0.translation),
                                 ref.p_BM_m, ref.m_B)
        e_p, d_p = np.linalg.norm(p_est - p_true), np.linalg.norm(p_des - p_true)
        e_m = math.degrees(lie.angle_between(m_est, m_true))
        d_m = math.degrees(lie.angle_between(m_des, m_true))
        scale = ref.scale(cam) / v.f[c]
        print(f"{cam}: magnet in C {1e3 * e_p:.2f} mm (design {1e3 * d_p:.2f}), axis in C "
              f"{e_m:.2f} deg (design {d_m:.2f}), scale {100 * (scale / tr.evo_scale - 1):+.2f} "
              f"% (design {100 * (1 / tr.evo_scale - 1):+.2f})")
        rows.append((e_p < d_p, e_m < 0.5 * d_m,
                     abs(scale / tr.evo_scale - 1) < 0.5 * abs(1 / tr.evo_scale - 1),
                     sig[7 * c + 6] < 0.5 * prior_sig[6]))
    assert all(all(r) for r in rows), rows
    offsets = sig[7 * C + 11:]
    assert len(offsets) == len(lab.recordings) and np.all(offsets < prior_sig[18])


def test_the_lab_prior_of_a_recording(smoke_lab) -> None:
    """A recording the training part held gets the lab's camera, lever arm, axis and clock
    offset (the offset's variance widened by the drift over the time between), the design prior
    for the array pose; an unseen recording of an unseen camera gets the design priors for
    those."""
    lab, cfg = smoke_lab.lab, smoke_lab.config.filter
    ref = smoke_lab.reference
    var = cfg.prior_variances()
    name = lab.recordings[0]
    cam = lab.cameras[0]
    r = 0
    later = float(lab.t_mid[r]) + 50.0
    ps = lab.prior_for(name, cam, later, ref, cfg)
    C = lab.values.n_cameras
    j = 7 * C + 11 + r
    assert ps.cov[18, 18] == pytest.approx(lab.cov[j, j] + (G.DRIFT_RMS * 50.0) ** 2)
    assert ps.state.offset == lab.values.offset[r]
    np.testing.assert_array_equal(np.diag(ps.cov)[7:13], var[7:13])
    np.testing.assert_allclose(ps.cov[0:7, 0:7], lab.cov[0:7, 0:7])
    np.testing.assert_allclose(ps.cov[13:18, 13:18], lab.cov[7 * C + 6:7 * C + 11,
                                                             7 * C + 6:7 * C + 11])
    assert np.all(ps.cov[7:13, :7] == 0) and np.all(ps.cov[7:13, 13:] == 0)
    other = lab.prior_for("unseen", "another-camera", later, ref, cfg)
    np.testing.assert_array_equal(np.diag(other.cov)[0:13], var[0:13])
    assert other.cov[18, 18] == var[18] and other.state.offset == 0.0
    np.testing.assert_array_equal(other.state.R_X, np.eye(3))
    np.testing.assert_allclose(other.state.p_BM, lab.values.p_BM)


def test_the_lab_prior_lowers_the_test_error(smoke: Dataset, smoke_lab) -> None:
    """On the smoke test parts the graph started from the lab's calibration is lower in
    translation than the same graph from the design values on each recording alone, and than
    the causal ``ekf-selfcal`` it starts from, and it carries its calibration (one final
    estimate, its marginal 1-sigma within the prior's). Measured: T 0.86 mm (lab), 1.10
    (alone), 1.22 (ekf-selfcal); with other multipliers (2 / 3 / 7 and 2 / 4 / 7 / walk 0.01)
    the graph alone was not better than the filter it starts from, so the test does not order
    those two."""
    alone = G.GraphBatchSelfCal({"lab": False}).fit(smoke.parts("paper", "train"))
    ekf = EKFSelfCal(noise=alone.noise)
    err = {"lab": [], "alone": [], "ekf": []}
    for rec in smoke.parts("paper", "test"):
        for k, m in (("lab", smoke_lab), ("alone", alone), ("ekf", ekf)):
            est = m.estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
            err[k].append(np.linalg.norm(est.trajectory.positions_m - rec.gt.positions_m,
                                         axis=1))
            if k != "ekf":
                h = est.info["selfcal"]
                assert len(h["t"]) == 1 and h["sigma"].shape == (1, 19)
                assert np.all(h["sigma"][0] <= h["prior_sigma"] * 1.001)
                assert ("causal" in h) == (k == "alone")
                assert est.info["lab_prior"] == (k == "lab")
    rms = {k: 1e3 * float(np.sqrt(np.mean(np.concatenate(v) ** 2))) for k, v in err.items()}
    print(", ".join(f"{k} T {v:.2f} mm" for k, v in rms.items()))
    assert rms["lab"] < min(rms["alone"], rms["ekf"])
    assert make_method("graph-batch-selfcal").name == "graph-batch-selfcal"
    assert group_of("graph-batch-selfcal") == "classical-selfcal"


@pytest.fixture(scope="module")
def smoke_registered(smoke: Dataset) -> G.GraphBatchSelfCal:
    return make_method("graph-batch-selfcal-registered").fit(smoke.parts("paper", "train"))


def test_anchored_training_recordings_register_the_array(smoke: Dataset, smoke_lab,
                                                         smoke_registered) -> None:
    """``graph-batch-selfcal-registered``: its lab's training recordings anchored at their first
    poses (and nothing else of their ground truth), the array pose becomes a variable of the
    lab: it ends closer to the simulator's true ``T_WS`` than the design puts it, with a 1-sigma
    below the design prior's, and every test recording's prior carries it; on the smoke test
    parts the graph is then lower in translation than ``graph-batch-selfcal``. Not a member of
    the claims' self-calibrating group."""
    lab, ref = smoke_registered.lab, smoke_registered.reference
    assert lab is not None and lab.array_fitted and not smoke_lab.lab.array_fitted
    v, C = lab.values, lab.values.n_cameras
    S0 = ref.T_WS
    R_est = v.W @ S0.rotation.as_matrix()
    t_est = v.W @ np.asarray(S0.translation) + v.w
    truth = next(iter(smoke.recordings.values())).truth
    Rt, tt = truth.T_WS.rotation.as_matrix(), np.asarray(truth.T_WS.translation)
    e_rot = math.degrees(Rotation.from_matrix(R_est.T @ Rt).magnitude())
    d_rot = math.degrees(Rotation.from_matrix(S0.rotation.as_matrix().T @ Rt).magnitude())
    e_t = 1e3 * np.linalg.norm(t_est - tt)
    d_t = 1e3 * np.linalg.norm(np.asarray(S0.translation) - tt)
    print(f"array: {e_rot:.2f} deg, {e_t:.2f} mm (design {d_rot:.2f} deg, {d_t:.2f} mm)")
    assert e_rot < d_rot and e_t < 0.5 * d_t
    sig = np.sqrt(np.diag(lab.cov))[7 * C:7 * C + 6]
    prior_sig = np.sqrt(smoke_registered.config.filter.prior_variances())[7:13]
    assert np.all(sig > 0) and np.all(sig < prior_sig)
    ps = lab.prior_for(lab.recordings[0], lab.cameras[0], float(lab.t_mid[0]), ref,
                       smoke_registered.config.filter)
    np.testing.assert_allclose(ps.cov[7:13, 7:13], lab.cov[7 * C:7 * C + 6, 7 * C:7 * C + 6])
    np.testing.assert_array_equal(ps.state.W, v.W)
    np.testing.assert_array_equal(ps.state.w, v.w)
    err = {"registered": [], "selfcal": []}
    for rec in smoke.parts("paper", "test"):
        for k, m in (("registered", smoke_registered), ("selfcal", smoke_lab)):
            est = m.estimate(rec.stripped(), initial_pose=rec.gt.poses[0])
            err[k].append(np.linalg.norm(est.trajectory.positions_m - rec.gt.positions_m,
                                         axis=1))
    rms = {k: 1e3 * float(np.sqrt(np.mean(np.concatenate(e) ** 2))) for k, e in err.items()}
    print(", ".join(f"{k} T {v_:.2f} mm" for k, v_ in rms.items()))
    assert rms["registered"] < rms["selfcal"]
    assert group_of("graph-batch-selfcal-registered") == "classical-registered"
    from fusionlab.errors import ConfigError

    with pytest.raises(ConfigError, match="lab=True"):
        G.GraphSelfCalConfig(lab=False, lab_anchors=True)


def test_a_lab_needs_training_streams() -> None:
    from fusionlab.errors import MethodError

    with pytest.raises(MethodError, match="no training recordings"):
        G.fit_lab([], G.GraphBatchSelfCal())
    assert not G.GraphBatchSelfCal()._fitted  # the lab needs a fit
    assert isinstance(CalState.reference(np.zeros(3), np.array([0.0, 0.0, 1.0])), CalState)


# --- the bench -----------------------------------------------------------------------------------
def test_bench_times_the_self_calibrating_graph_against_graph_batch() -> None:
    """``fusionlab bench``'s graph rows: ``graph-batch-selfcal`` in frames/s on the bench
    recording's last 40 % (its lab fitted on the first 60 %), its reference the plain
    ``graph-batch``'s frames/s on the same frames of the same run."""
    pytest.importorskip("gtsam")
    from evaluation.bench.graph import bench_rows

    rows = {r.figure.split(" on ")[0]: r for r in bench_rows(quick=True)}
    sc = rows["graph-batch-selfcal"]
    fit = rows["graph-batch-selfcal lab fit"]
    assert sc.unit == fit.unit == "frames/s" and sc.value > 0 and fit.value > 0
    assert sc.reference == "graph-batch, this run"
    assert sc.ratio == pytest.approx(sc.reference_value / sc.value)
    assert sc.figure == "graph-batch-selfcal on 240 frames (lab given)"
    assert fit.figure == "graph-batch-selfcal lab fit on 360 frames"
