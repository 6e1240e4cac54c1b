"""The array calibration: per-sensor position, tilt, gain and offset, the lever arm and axis, and
the nuisance subspace, fitted on training recordings with ground truth.

As a lab calibrates its array with known magnet poses: the training parts' motion-capture poses,
interpolated at each magnetic sample's camera time (the training clocks of
:func:`baselines.calibration.calibrate`), place the magnet (``p_WM = p_WB + R_WB p_BM``,
``m_W = R_WB m_B``), and :func:`fit_array` fits the readings' model
(:mod:`baselines.tight.model`)

    z_tk = v_k . B(s_k; p_WM(t), m_W(t)) + o_k + [U c_t]_k + e_tk

by alternating two steps, each lowering the same sum of squares:

1. **Spatial**: ``scipy.optimize.least_squares`` (trust region, sparse analytic Jacobian, LSMR) of
   the array pose ``T_WS`` (6), every sensor's position in S (3), sensitivity vector in S
   ``v_k = g_k n_k`` (3: gain and tilt) and offset (1), and the lever arm ``p_BM`` (3) and axis
   ``m_B`` (2, tangent), 459 parameters, with the nuisance ``U c_t`` of the last step held
   fixed, and a Gaussian prior on each sensor's deviation from the design at the array's build
   tolerance (:class:`ArrayFitConfig`). Each reading's residual depends on the array pose, its
   sensor's 7 and the magnet's 5 parameters: 18 non-zeros per row. The magnet moment is the
   design's (a common gain would absorb an error in it) and the octupole its closed form.
2. **Nuisance**: the principal components of the residuals over the samples, ``U`` (K, q) and
   ``c_t = U^T r_t``. The actuation coils' residual ``(G_true - G_model) I(t)`` lies in the
   n_coils-dimensional column space of ``G_true - G_model``: its *subspace* is identifiable from
   the training residuals, its size per sample is not (the currents are not in the data), so
   the filters treat it as noise of covariance ``U Sigma_c U^T`` (nearly a projection: its
   coefficients are tens of uT against 1 uT of white noise); a background change common to the
   array joins it. ``q`` counts the eigenvalues of the residual covariance above
   ``ArrayFitConfig.nuisance_threshold`` times their median (the white-noise floor).

Identifiability: a common motion of all sensors is the array pose (the prior on each sensor's
deviation puts it there); the moment is degenerate with a common gain (fixed at the design);
and to a magnet 40-100 mm away a sensor's gain and its distance to the magnet are nearly one
combination (the field falls as ``rho^-3``), which the readings fix and the prior splits.
Without the prior the fit reaches the true array's residual (0.951 uT against 0.951 uT on the
benchmark) with positions 0.9 mm and gains 1.5 % off; with it, 0.36 mm and 0.6 %. Memory: the
fit sees at most ``ArrayFitConfig.max_samples`` samples (every k-th of the training part, as
``baselines.calibration.magnetic`` caps its spatial fit with ``MAX_SPATIAL_FIT_SAMPLES``):
8 000 samples make 512 000 residuals, a 111 MB sparse Jacobian (18 non-zeros per row, 32-bit
indices) and as much again for the field's derivatives; measured with ``tools/peak-memory`` on the
benchmark's training part, ``calibrate`` then this fit peak at 0.95 GiB, ``calibrate`` alone at
0.48 GiB.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import csr_matrix
from scipy.spatial.transform import Rotation

from fusionlab.errors import ConfigError
from fusionlab.lie import hat_batch, so3_exp, tangent_basis
from fusionlab.options import config_from
from fusionlab.sim.magnetics import (
    DEFAULT_MAGNETIC_PARAMS,
    HallArrayParams,
    nominal_sensor_positions,
)
from fusionlab.types import Recording

from ..calibration import CalibrationError
from ..calibration.streams import _GtInterp
from ..calibration.types import Calibration, ClockModel
from .field import RingModel, field_components
from .model import ArrayCalibration, HallModel

__all__ = ["ArrayFitConfig", "fit_array", "fit_clocks", "training_samples",
           "MAX_ARRAY_FIT_SAMPLES", "TrainingSamples"]

#: Default cap on the samples the array fit sees (module docstring).
MAX_ARRAY_FIT_SAMPLES = 8_000

_MM, _UT = 1e-3, 1e-6  # the fit's units: positions in mm, readings and offsets in uT
_NNZ = 18  # non-zeros per reading's row: array pose 6, its sensor 7, lever arm and axis 5
_Z = np.array([0.0, 0.0, 1.0])
_BUILD = HallArrayParams()


@dataclass(frozen=True)
class ArrayFitConfig:
    """Options of :func:`fit_array`.

    ``max_samples``: most samples the fit sees (every k-th). ``rounds``: spatial / nuisance
    alternations. ``nuisance_threshold``: a residual principal component is nuisance when its
    variance exceeds this times the median one (the white-noise floor; the coil residual's
    components are hundreds of times above it); ``max_nuisance``: at most this many.
    ``background``: the lab's uniform background change since the array was zeroed (the
    ambient drift, drawn once per recording: ``fusionlab.sim.magnetics.MagneticParams.
    background_std_T``) is unknown to every recording, training and test alike, so its three
    patterns (the sensors' sensitivity vectors along x, y, z of W: ``v_k . B_bg``) join the
    nuisance basis, with ``background_sd_T`` per coefficient: many times the drift itself, so
    that the update all but projects them out. Treated as noise of its own size (it is a
    constant per recording, not white per sample), the background is a bias on every sample of
    a recording: on development seed 1's test parts it kept ``graph-batch-tight`` 0.33 mm from
    the truth against 0.20 mm with it projected (docs/conventions.md, "Tightly coupled fusion").
    ``max_nfev``: least-squares evaluations per spatial step. ``prior_*``: the array's build
    tolerance, the 1-sigma of each sensor's position (per axis), tilt (per axis: the x and y
    components of its sensitivity vector in S), gain and offset against the design, as its
    maker states them (``fusionlab.sim.magnetics.HallArrayParams``: hand-soldered packages,
    a one-point bench calibration); a Gaussian prior (MAP), which fixes the combinations the
    readings leave flat (a sensor's distance to the magnet against its gain: the field falls as
    ``rho^-3`` over a workspace that spans 40-100 mm)."""

    max_samples: int = MAX_ARRAY_FIT_SAMPLES
    rounds: int = 3
    nuisance_threshold: float = 4.0
    max_nuisance: int = 16
    background: bool = True
    background_sd_T: float = 1.0e-5
    max_nfev: int = 30
    prior_position_m: float = float(max(_BUILD.placement_std_m))
    prior_tilt_rad: float = _BUILD.tilt_std_rad
    prior_gain: float = _BUILD.gain_std
    prior_offset_T: float = _BUILD.offset_std_T

    def __post_init__(self) -> None:
        if self.max_samples < 100 or self.rounds < 1 or self.max_nfev < 1:
            raise ConfigError("ArrayFitConfig: max_samples >= 100, rounds >= 1, max_nfev >= 1")
        if not self.nuisance_threshold > 1 or self.max_nuisance < 0:
            raise ConfigError("ArrayFitConfig: nuisance_threshold > 1, max_nuisance >= 0")
        if not (math.isfinite(self.background_sd_T) and self.background_sd_T > 0):
            raise ConfigError("ArrayFitConfig: background_sd_T must be finite and > 0")

    @classmethod
    def from_any(cls, config: Any) -> ArrayFitConfig:
        return config_from(cls, config, "ArrayFitConfig")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, eq=False)
class TrainingSamples:
    """The training readings with the ground-truth body pose at each (camera clock)."""

    z: np.ndarray  #: (N, K) readings (T)
    R: np.ndarray  #: (N, 3, 3) R_WB
    p: np.ndarray  #: (N, 3) p_WB
    recording: np.ndarray  #: (N,) index of the recording in ``names``
    names: tuple[str, ...]


def training_samples(train: Sequence[Recording], calib: Calibration,
                     max_samples: int | None = None) -> TrainingSamples:
    """Every valid reading of the training recordings inside their ground truth's span, at the
    calibrated clock's camera time, then every k-th so that at most ``max_samples`` remain."""
    zs, Rs, ps, idx, names = [], [], [], [], []
    for r in train:
        hall = r.streams.get("hall")
        if hall is None:
            raise CalibrationError("the array calibration needs the raw Hall readings ('hall')",
                                   recording=r.name, stream="hall")
        if r.gt is None:
            raise CalibrationError("training recording has no ground truth", recording=r.name)
        clock = calib.clocks.get(r.name)
        if clock is None:
            raise CalibrationError("no training clock for this recording", recording=r.name)
        t_cam = clock.mag_to_cam(np.asarray(hall.t))
        gt = _GtInterp(r)
        keep = hall.valid & (t_cam >= gt.t0) & (t_cam <= gt.t1)
        if r.mag is not None and len(r.mag) == len(hall):
            keep &= r.mag.valid  # the samples the 5-DoF calibration used (its clocks)
        if not keep.any():
            continue
        P, rot = gt(t_cam[keep])
        zs.append(np.asarray(hall.values)[keep])
        Rs.append(rot.as_matrix())
        ps.append(P)
        idx.append(np.full(int(keep.sum()), len(names)))
        names.append(r.name)
    if not zs:
        raise CalibrationError("no training reading lies inside its ground truth")
    z, R, p, rec = (np.concatenate(a) for a in (zs, Rs, ps, idx))
    if max_samples is not None and len(z) > max_samples:
        sel = np.arange(0, len(z), math.ceil(len(z) / max_samples))
        z, R, p, rec = z[sel], R[sel], p[sel], rec[sel]
    return TrainingSamples(z, R, p, rec, tuple(names))


class _Spatial:
    """The spatial least-squares problem of one round: residuals (readings, then the build
    tolerance's prior rows) and the sparse analytic Jacobian.

    Parameters ``x``: the array pose's correction ``(theta, t)`` (6: ``R_WS = R0 Exp(theta)``,
    in mm for ``t``), then per sensor its position in S (3, mm), sensitivity vector in S (3) and
    offset (uT), then the lever arm (3, mm) and the axis' tangent coordinates (2)."""

    def __init__(self, s: TrainingSamples, target: np.ndarray, model: RingModel,
                 R0: np.ndarray, m0: np.ndarray, grid: np.ndarray, prior: np.ndarray) -> None:
        self.s, self.target, self.model = s, target, model
        self.R0, self.m0, self.grid = R0, m0, grid
        self.E = tangent_basis(m0).T  # (3, 2): the axis' fixed tangent basis
        n, k = target.shape
        self.n, self.k = n, k
        self.nx = 6 + 7 * k + 5
        cols = np.empty((k, _NNZ), dtype=np.int32)
        cols[:, :6] = np.arange(6)
        cols[:, 6:13] = 6 + 7 * np.arange(k)[:, None] + np.arange(7)
        cols[:, 13:] = 6 + 7 * k + np.arange(5)
        self.indices = np.concatenate([np.tile(cols.ravel(), n),
                                       6 + np.arange(7 * k, dtype=np.int32)])
        rows = n * k * _NNZ  # the readings' non-zeros, then one per prior row
        self.indptr = np.concatenate([np.arange(0, rows, _NNZ, dtype=np.int32),
                                      np.arange(rows, rows + 7 * k + 1, dtype=np.int32)])
        #: the prior's inverse sigmas on (position, vector, offset) deviations, per sensor
        self.w_prior = np.tile(1.0 / prior, k)
        self.x_design = np.concatenate([np.c_[grid / _MM, np.tile(_Z, (k, 1)),
                                              np.zeros(k)].ravel()])
        self._x: np.ndarray | None = None
        self._J: csr_matrix | None = None

    def unpack(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """The array pose (R, t), positions and vectors in S and in W, offsets, lever arm, axis
        and d axis / d delta."""
        k = self.k
        R = self.R0 @ so3_exp(x[:3])
        t = x[3:6] * _MM
        per = x[6:6 + 7 * k].reshape(k, 7)
        s_S, v_S, o = per[:, :3] * _MM, per[:, 3:6], per[:, 6] * _UT
        p_BM = x[6 + 7 * k:9 + 7 * k] * _MM
        nrm = self.m0 + self.E @ x[9 + 7 * k:]
        r = math.sqrt(float(nrm @ nrm))
        m = nrm / r
        Jm = (self.E - np.outer(m, m @ self.E)) / r  # dm / d delta (3, 2)
        return {"R": R, "t": t, "s_S": s_S, "v_S": v_S, "s_W": s_S @ R.T + t,
                "v_W": v_S @ R.T, "o": o, "p_BM": p_BM, "m": m, "Jm": Jm}

    def residual_and_jacobian(self, x: np.ndarray) -> tuple[np.ndarray, csr_matrix]:
        u = self.unpack(x)
        R_ws, R, p = u["R"], self.s.R, self.s.p
        v = u["v_W"]
        p_W = p + R @ u["p_BM"]
        m_W = R @ u["m"]
        dirs = tuple(R @ u["Jm"][:, j] for j in range(2))
        B, dBdp, dBdu = field_components(p_W, m_W, u["s_W"], self.model, dirs)
        h = np.einsum("nkc,kc->nk", B, v) + u["o"]
        dhdp = np.einsum("nkci,kc->nki", dBdp, v)  # d h / d p_WM; d h / d s_W = -dhdp
        gR = dhdp @ R_ws  # (n, k, 3): dhdp R_WS
        bR = B @ R_ws
        data = np.empty((self.n, self.k, _NNZ))
        # R_WS Exp(theta): d s_W / d theta = -R_WS [s_S]x, d v_W / d theta = -R_WS [v_S]x
        data[:, :, 0:3] = (np.einsum("nki,kij->nkj", gR, hat_batch(u["s_S"]))
                           - np.einsum("nki,kij->nkj", bR, hat_batch(u["v_S"]))) / _UT
        data[:, :, 3:6] = -dhdp * (_MM / _UT)
        data[:, :, 6:9] = -gR * (_MM / _UT)
        data[:, :, 9:12] = bR / _UT
        data[:, :, 12] = 1.0
        data[:, :, 13:16] = np.einsum("nki,nij->nkj", dhdp, R) * (_MM / _UT)
        data[:, :, 16:18] = np.einsum("nkcj,kc->nkj", dBdu, v) / _UT
        f = np.concatenate([((h - self.target) / _UT).ravel(),
                            self.w_prior * (x[6:6 + 7 * self.k] - self.x_design)])
        J = csr_matrix((np.concatenate([data.ravel(), self.w_prior]), self.indices,
                        self.indptr), shape=(self.n * self.k + 7 * self.k, self.nx))
        return f, J

    def fun(self, x: np.ndarray) -> np.ndarray:
        f, J = self.residual_and_jacobian(x)
        self._x, self._J = x.copy(), J
        return f

    def jac(self, x: np.ndarray) -> csr_matrix:
        if self._x is None or not np.array_equal(x, self._x):
            self.fun(x)
        assert self._J is not None
        return self._J


def fit_array(train: Sequence[Recording], calib: Calibration,
              config: ArrayFitConfig | Mapping[str, Any] | None = None,
              magnet: RingModel | None = None) -> ArrayCalibration:
    """The array calibration (module docstring) on training recordings that carry ground truth
    and the raw readings, from the 5-DoF calibration ``calib`` (its training clocks, and its
    array pose, lever arm and axis as the start)."""
    cfg = ArrayFitConfig.from_any(config)
    magnet = magnet or RingModel.design()
    samples = training_samples(train, calib, cfg.max_samples)
    grid = nominal_sensor_positions(DEFAULT_MAGNETIC_PARAMS.array)
    k = len(grid)
    if samples.z.shape[1] != k:
        raise CalibrationError(f"the readings have {samples.z.shape[1]} sensors, the design "
                               f"array {k}", stream="hall")
    prior = np.array([cfg.prior_position_m / _MM] * 3 + [cfg.prior_tilt_rad] * 2
                     + [cfg.prior_gain, cfg.prior_offset_T / _UT])
    R0 = calib.T_WS.rotation.as_matrix()
    x = np.concatenate([np.zeros(3), np.asarray(calib.T_WS.translation) / _MM,
                        np.c_[grid / _MM, np.tile(_Z, (k, 1)), np.zeros(k)].ravel(),
                        np.asarray(calib.p_BM_m) / _MM, np.zeros(2)])
    m0 = np.asarray(calib.m_B, dtype=np.float64)
    U = np.zeros((k, 0))
    c = np.zeros((len(samples.z), 0))
    history = []
    for rnd in range(cfg.rounds):
        prob = _Spatial(samples, samples.z - c @ U.T, magnet, R0, m0, grid, prior)
        sol = least_squares(prob.fun, x, jac=prob.jac, method="trf", tr_solver="lsmr",
                            x_scale="jac", max_nfev=cfg.max_nfev)
        u = prob.unpack(sol.x)
        # the next round linearizes the pose and axis around the current estimate
        R0, m0 = u["R"], u["m"]
        x = np.concatenate([np.zeros(3), sol.x[3:-2], np.zeros(2)])
        resid = samples.z - _predict(samples, u["s_W"], u["v_W"], u["o"], u["p_BM"], u["m"],
                                     magnet)
        U, c, lam, q = _nuisance(resid, cfg, u["v_W"] if cfg.background else None)
        history.append({"round": rnd, "nfev": int(sol.nfev), "cost": float(sol.cost),
                        "rms_uT": float(np.sqrt(np.mean(resid ** 2)) / _UT),
                        "n_nuisance": int(U.shape[1]), "n_coil_nuisance": q})
    # centre the nuisance: its mean is part of the offsets
    mean_c = c.mean(axis=0) if len(c) else np.zeros(U.shape[1])
    off = u["o"] + U @ mean_c
    c = c - mean_c
    white = resid - c @ U.T - U @ mean_c
    sigma = 1.4826 * np.median(np.abs(white - np.median(white, axis=0)), axis=0)
    cov = (c.T @ c) / max(len(c) - 1, 1)
    # the background's coefficients: unknown per recording, a near-projection (the config)
    cov[q:, :] = 0.0
    cov[:, q:] = 0.0
    cov[q:, q:] = cfg.background_sd_T ** 2 * np.eye(U.shape[1] - q)
    # for a fuser that estimates each recording's background as one unknown: the components
    # of the residuals with each recording's mean (its background) taken out, none projected
    r0 = resid.copy()
    for i in np.unique(samples.recording):
        sel = samples.recording == i
        r0[sel] -= r0[sel].mean(axis=0)
    Us, cs, lam_s, qs = _nuisance(r0, cfg, None)
    cs = cs - cs.mean(axis=0)
    cov_s = (cs.T @ cs) / max(len(cs) - 1, 1)
    report = {"samples": int(len(samples.z)), "recordings": list(samples.names),
              "shared_background_nuisance": {"n": int(qs),
                                             "eigen_uT2": (lam_s[:qs] / _UT ** 2).tolist()},
              "rounds": history, "nuisance_eigen_uT2": (lam / _UT ** 2).tolist(),
              "white_rms_uT": float(np.sqrt(np.mean(white ** 2)) / _UT),
              "sigma_median_uT": float(np.median(sigma) / _UT),
              "T_WS": {"rotvec": Rotation.from_matrix(u["R"]).as_rotvec().tolist(),
                       "t_m": u["t"].tolist()},
              "config": cfg.to_dict()}
    return ArrayCalibration(u["s_W"], u["v_W"], off, np.maximum(sigma, 1e-9), U, cov,
                            p_BM_m=u["p_BM"], m_B=u["m"], magnet=magnet, calibrated=True,
                            report=report, n_background=U.shape[1] - q,
                            shared_nuisance=Us, shared_nuisance_cov=cov_s)




def fit_clocks(train: Sequence[Recording], calib: Calibration, array: ArrayCalibration, *,
               drift: bool = False, iterations: int = 8, tol_s: float = 1e-6
               ) -> tuple[dict[str, ClockModel], dict[str, Any]]:
    """Each training recording's clock (offset and drift, ``t_mag = offset + (1 + drift)
    t_cam``) re-fitted on its raw readings: Gauss-Newton on the readings' whitened residuals
    (the fitted ``array``'s noise, its nuisance included) at the ground-truth pose of each
    sample's camera time, whose derivative in time is the readings' Jacobian times the body
    velocity (:meth:`_GtInterp.rates`), Huber-weighted per sample at
    ``sqrt(chi2.ppf(0.999, K))``, from ``calib``'s clock.

    Why: the 5-DoF calibration fits the clock on the solver's positions, whose systematic,
    position-dependent error (millimetres) lets the offset go tens of milliseconds off (the
    benchmark, development seed 0, at its test parts' time: 0.4-51 ms, rms 21 ms, the drift
    held at 0), and at the capsule's 10-30 mm/s and 30-90 deg/s that is 0.3-1.5 mm and 1-4 deg
    on every sample of the recording; from the readings 0.01-5.8 ms, rms 2.5 ms. ``drift``:
    fit the drift too (off by default: from a 72 s training part its error reached 2.7e-4, 24 ms
    at the test parts). Returns the clocks and, per recording, the change from ``calib``'s and
    the fit's standard errors."""
    from scipy.stats import chi2

    model = HallModel(array)
    k = array.n_sensors
    Li = model.whitener
    huber = math.sqrt(float(chi2.ppf(0.999, k)))
    clocks: dict[str, ClockModel] = {}
    report: dict[str, Any] = {}
    m = 2 if drift else 1  # the unknowns: offset (and drift)
    for r in train:
        hall, clock = r.streams.get("hall"), calib.clocks.get(r.name)
        if hall is None or r.gt is None or clock is None:
            continue
        keep = np.asarray(hall.valid, bool) & np.all(np.isfinite(hall.values), axis=1)
        if r.mag is not None and len(r.mag) == len(hall):
            keep &= r.mag.valid
        t_mag = np.asarray(hall.t, dtype=np.float64)[keep]
        z = np.asarray(hall.values, dtype=np.float64)[keep]
        gt = _GtInterp(r)
        off, dr = float(clock.offset_s), float(clock.drift)
        cov = np.full((m, m), np.nan)
        for _ in range(iterations):
            t_cam = (t_mag - off) / (1.0 + dr)
            inside = (t_cam > gt.t0 + 0.05) & (t_cam < gt.t1 - 0.05)
            if inside.sum() < 50:
                break
            tc = t_cam[inside]
            P, rot = gt(tc)
            v, w_W = gt.rates(tc)
            R = rot.as_matrix()
            n = len(tc)
            h, H, _ = model.linearize(R, P, np.tile(array.p_BM_m, (n, 1)),
                                      np.tile(array.m_B, (n, 1)))
            w_B = np.einsum("nji,nj->ni", R, w_W)  # the body-frame rate: R^T w_W
            dh = np.einsum("nkj,nj->nk", H[:, :, :3], w_B) + np.einsum("nkj,nj->nk",
                                                                        H[:, :, 3:], v)
            e = (z[inside] - h) @ Li.T
            g = dh @ Li.T
            norm = np.sqrt(np.sum(e * e, axis=1))
            wt = np.minimum(1.0, huber / np.maximum(norm, 1e-300))
            # d t_cam / d (offset, drift)
            a = np.stack([np.full(n, -1.0 / (1.0 + dr)), -tc / (1.0 + dr)], axis=1)[:, :m]
            gg = np.sum(g * g, axis=1) * wt
            ge = np.sum(g * e, axis=1) * wt
            A = np.einsum("n,ni,nj->ij", gg, a, a)
            b = np.einsum("n,ni->i", ge, a)
            try:
                cov = np.linalg.inv(A)
            except np.linalg.LinAlgError:
                break
            d = np.append(cov @ b, 0.0)  # (offset, drift[, 0])
            off, dr = off + float(d[0]), dr + float(d[1])
            if abs(d[0]) < tol_s and abs(d[1]) * max(abs(gt.t1), 1.0) < tol_s:
                break
        if not np.all(np.isfinite(cov)):
            continue
        clocks[r.name] = ClockModel(off, dr)
        report[r.name] = {"offset_change_ms": (off - clock.offset_s) * 1e3,
                          "drift_change": dr - clock.drift,
                          "offset_se_ms": float(math.sqrt(cov[0, 0])) * 1e3,
                          "drift_se": float(math.sqrt(cov[1, 1])) if drift else None}
    return clocks, report


def _predict(s: TrainingSamples, pos: np.ndarray, vec: np.ndarray, off: np.ndarray,
             p_BM: np.ndarray, m: np.ndarray, magnet: RingModel) -> np.ndarray:
    B = field_components(s.p + s.R @ p_BM, s.R @ m, pos, magnet)[0]
    return np.einsum("nkc,kc->nk", B, vec) + off


def _nuisance(resid: np.ndarray, cfg: ArrayFitConfig, vectors: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``U`` (K, q + b), ``c = r U`` (N, q + b), every eigenvalue of the residual covariance
    and ``q``: the residuals' ``q`` principal components above the threshold, then, with the
    sensitivity ``vectors`` (K, 3), the ``b = 3`` orthonormal patterns of a uniform background
    field (the principal components taken from the residuals without them)."""
    k = resid.shape[1]
    B = np.zeros((k, 0)) if vectors is None else np.linalg.qr(np.asarray(vectors))[0]
    r = resid - (resid @ B) @ B.T
    cov = r.T @ r / len(r)
    lam, V = np.linalg.eigh(cov)
    lam, V = lam[::-1], V[:, ::-1]
    floor = float(np.median(lam[:k - B.shape[1]]))  # the projected patterns' zeros left out
    q = int(min(cfg.max_nuisance, np.sum(lam > cfg.nuisance_threshold * floor)))
    U = np.column_stack([V[:, :q], B])
    return U, resid @ U, lam, q
