"""The self-calibration graph in bulk: ``graph-batch-selfcal``'s factors evaluated for all
factors at once (numpy) and solved by Levenberg-Marquardt on sparse normal equations (scipy's
SuperLU), the calibration eliminated by its Schur complement.

Why not GTSAM's optimizer: GTSAM has no built-in factor for an EVO increment through an unknown
hand-eye and scale, or for a magnetic sample through an unknown array pose, lever arm, axis and
clock offset, and a ``gtsam.CustomFactor`` costs one Python call per factor per linearization and
per error evaluation (about 4 s per Levenberg-Marquardt iteration on a 1000-frame benchmark
recording on this 2-core machine). Here every factor of a kind is one array expression; the
sparse algebra is scipy's. The cost, the retraction and the stopping rule are GTSAM's
(``LevenbergMarquardtParams``: lambda from 1e-5, times or over 10, the robust kernels'
reweighting), and a test holds the solution to GTSAM's on the same graph.

One or many recordings share the calibration (docs/conventions.md, "Self-calibration"): per
camera the hand-eye correction ``C = (R_X, t_X)`` and ``f = s0 / s``, for the lab the array
correction ``A = (W, w)``, the lever arm ``p_BM`` and the axis chart ``u_m``, per recording the
clock offset ``delta``. Error coordinates are the filter's (``baselines/filters/selfcal.py``):
rotations ``R Exp(d)``, everything else additive; poses ``R Exp(dtheta)``, ``p + dp`` (world).
The calibration's order in a recording's 19-vector is the filter's (its ``STATE_SLICES`` from
``T_BC_rot``), and the global vector is per camera ``[theta_X, t_X, f]``, then ``[theta_W, w,
p_BM, u_m]``, then one offset per recording.

Factors (residuals whitened; Jacobians exact to first order, ``Jr^-1`` of the rotation logs
included):

- :class:`Between` (EVO's increments and spans; the bridges across a loss), compared in B0,
  the front-end's frame, where EVO's noise is measured: the poses' increment ``dTe = (Ra^T Rb,
  Ra^T (pb - pa))`` seen from B0, ``X^-1 dTe X`` with ``X = (R_X, t_X)`` (B0 in B), against
  ``(dR0, dp0s)``, ``dp0s = f dp0 + (1 - f)(I - dR0) t_B0C`` for EVO (the bridges' guess
  unscaled); residual ``[Log(dR0^T dR0e), dR0^T (dp0e - dp0s)]``.
- :class:`Magnetic`: ``hp = W^T (p + R (t_D + R_D p_BM - r_p (delta - delta_0)) - w)`` against
  the measured position, and the chart at the measured axis of ``W^T R (R_D m - r_a (delta -
  delta_0))`` normalised (``m`` from ``u_m``), ``delta_0`` the offset the samples were
  attached at.
- :class:`PosePrior` on a pose, and one Gaussian prior over the calibration (full covariance:
  the design priors, or what the lab's streams gave), ``[Log(R0^T R), ...]`` against its mean.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.sparse.linalg import splu

from fusionlab.errors import MethodError
from fusionlab.lie import (
    hat_batch,
    so3_exp_batch,
    so3_log_batch,
    so3_right_jacobian_inv_batch,
    sphere_chart_jacobian_batch,
)

from .config import RobustKernel

__all__ = ["Between", "Magnetic", "PosePrior", "RecordingGraph", "CalValues", "CalPrior",
           "Solution", "solve", "N_LOCAL"]

_I3 = np.eye(3)
#: the calibration of one recording (the filter's order, from ``T_BC_rot``)
N_LOCAL = 19
#: GTSAM's ``LevenbergMarquardtParams`` defaults
_LAMBDA0, _LAMBDA_FACTOR, _LAMBDA_MAX, _ABS_TOL = 1e-5, 10.0, 1e5, 1e-5


# --- the factors' data -----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Between:
    """Increments of B0 (EVO's front-end frame) from frame ``a`` to ``b`` (K,): rotation ``dR``
    (K, 3, 3), translation ``dp`` (K, 3), 1-sigma ``sigma`` (K, 6; rotation then translation),
    robust ``kernel``; compared through the hand-eye (:func:`_between`), and through the scale
    when ``calibrated`` (EVO's increments and spans; a bridge's guess is not EVO's)."""

    a: np.ndarray
    b: np.ndarray
    dR: np.ndarray
    dp: np.ndarray
    sigma: np.ndarray
    kernel: RobustKernel = RobustKernel.NONE
    k: float = 1.345
    calibrated: bool = True

    @classmethod
    def empty(cls, calibrated: bool) -> Between:
        return cls(np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3, 3)), np.zeros((0, 3)),
                   np.ones((0, 6)), calibrated=calibrated)

    def __len__(self) -> int:
        return len(self.a)


@dataclass(frozen=True, eq=False)
class Magnetic:
    """Magnetic samples on frames ``frame`` (K,): measured position ``z_p`` and unit axis
    ``z_m`` (K, 3; array frame of the reference), the compensation ``R_D`` (K, 3, 3), ``t_D``
    (K, 3) from the sample to its frame, the magnet's rates ``rate_p``, ``rate_a`` (K, 3) at the
    sample, the offset ``offset0`` (s) they were attached at; 1-sigma ``sigma`` (5,)."""

    frame: np.ndarray
    z_p: np.ndarray
    z_m: np.ndarray
    R_D: np.ndarray
    t_D: np.ndarray
    rate_p: np.ndarray
    rate_a: np.ndarray
    offset0: float
    sigma: np.ndarray
    kernel: RobustKernel = RobustKernel.NONE
    k: float = 1.345

    def __len__(self) -> int:
        return len(self.frame)


@dataclass(frozen=True, eq=False)
class PosePrior:
    """A prior on the pose of ``frame``: mean ``R`` (3, 3), ``p`` (3,), covariance ``cov`` (6, 6;
    rotation in the body frame, then position)."""

    frame: int
    R: np.ndarray
    p: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True, eq=False)
class RecordingGraph:
    """One recording's factors and its initial poses (``R`` (n, 3, 3), ``p`` (n, 3)); ``camera``
    indexes the lab's cameras, ``t0`` the reference hand-eye's translation of that camera."""

    R: np.ndarray
    p: np.ndarray
    camera: int
    t0: np.ndarray
    evo: Between
    spans: Between
    bridges: Between
    mag: Magnetic
    prior: PosePrior | None = None

    def __len__(self) -> int:
        return len(self.R)


# --- the calibration ------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CalValues:
    """The calibration of a lab: per camera ``R_X`` (C, 3, 3), ``t_X`` (C, 3), ``f`` (C,); the
    array correction ``W``, ``w``; ``p_BM``; the axis chart ``u`` (2,) with its reference axis
    ``m0`` and basis ``B0`` (2, 3); per recording ``offset`` (N,)."""

    R_X: np.ndarray
    t_X: np.ndarray
    f: np.ndarray
    W: np.ndarray
    w: np.ndarray
    p_BM: np.ndarray
    u: np.ndarray
    offset: np.ndarray
    m0: np.ndarray
    B0: np.ndarray

    @property
    def n_cameras(self) -> int:
        return len(self.f)

    @property
    def size(self) -> int:
        return 7 * self.n_cameras + 11 + len(self.offset)

    def axis(self) -> tuple[np.ndarray, np.ndarray]:
        """``m = n / |n|``, ``n = m0 + B0^T u``, and ``d m / d u`` (3, 2)."""
        n = self.m0 + self.B0.T @ self.u
        r = math.sqrt(float(n @ n))
        m = n / r
        return m, (self.B0.T - np.outer(m, m @ self.B0.T)) / r

    def local(self, camera: int, recording: int) -> np.ndarray:
        """Indices of one recording's 19 calibration errors in the global vector."""
        C = self.n_cameras
        return np.r_[7 * camera:7 * camera + 7, 7 * C:7 * C + 11, 7 * C + 11 + recording]

    def rotation_blocks(self) -> list[int]:
        """Start indices of the rotation errors (theta_X per camera, theta_W)."""
        return [7 * c for c in range(self.n_cameras)] + [7 * self.n_cameras]

    def retract(self, d: np.ndarray) -> CalValues:
        C = self.n_cameras
        dc = d[:7 * C].reshape(C, 7)
        o = 7 * C
        return replace(self, R_X=self.R_X @ so3_exp_batch(dc[:, :3]), t_X=self.t_X + dc[:, 3:6],
                       f=self.f + dc[:, 6], W=self.W @ so3_exp_batch(d[None, o:o + 3])[0],
                       w=self.w + d[o + 3:o + 6], p_BM=self.p_BM + d[o + 6:o + 9],
                       u=self.u + d[o + 9:o + 11], offset=self.offset + d[o + 11:])

    def error_from(self, mean: CalValues) -> tuple[np.ndarray, np.ndarray]:
        """The error of these values against ``mean`` in the error coordinates (the global
        vector) and its Jacobian's diagonal blocks: ``Jr^-1`` of each rotation error (the
        rest is the identity)."""
        C = self.n_cameras
        rX = so3_log_batch(np.swapaxes(mean.R_X, 1, 2) @ self.R_X)
        rW = so3_log_batch((mean.W.T @ self.W)[None])
        e = np.concatenate([
            np.column_stack([rX, self.t_X - mean.t_X, self.f - mean.f]).ravel(),
            rW[0], self.w - mean.w, self.p_BM - mean.p_BM, self.u - mean.u,
            self.offset - mean.offset])
        J = so3_right_jacobian_inv_batch(np.concatenate([rX, rW]))
        assert len(e) == 7 * C + 11 + len(self.offset)
        return e, J


@dataclass(frozen=True, eq=False)
class CalPrior:
    """A Gaussian prior on the calibration: ``mean`` and covariance ``cov`` (global order). A
    zero variance holds that error at the current value (not a variable)."""

    mean: CalValues
    cov: np.ndarray
    free: np.ndarray = field(init=False)
    _sqrt_info: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        cov = np.asarray(self.cov, dtype=np.float64)
        if cov.shape != (self.mean.size, self.mean.size):
            raise MethodError(f"calibration prior: covariance {cov.shape}, expected "
                              f"{(self.mean.size,) * 2}")
        free = np.diag(cov) > 0
        Lc = np.linalg.cholesky(cov[np.ix_(free, free)])
        # r = L^-1 e: whitened by the covariance's Cholesky factor
        object.__setattr__(self, "free", free)
        object.__setattr__(self, "_sqrt_info", solve_triangular(Lc, np.eye(int(free.sum())),
                                                                lower=True))


# --- robust kernels (GTSAM's mEstimators) -------------------------------------------------------
def _rho_weight(kernel: RobustKernel, k: float, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per factor of whitened norm ``x``: the cost ``rho`` and the IRLS weight (GTSAM's
    ``mEstimator``: Huber, Cauchy, Tukey; plain ``x^2 / 2``)."""
    if kernel is RobustKernel.NONE:
        return 0.5 * x * x, np.ones_like(x)
    if kernel is RobustKernel.HUBER:
        inside = x <= k
        return (np.where(inside, 0.5 * x * x, k * x - 0.5 * k * k),
                np.where(inside, 1.0, k / np.maximum(x, 1e-300)))
    if kernel is RobustKernel.CAUCHY:
        q = x * x / (k * k)
        return 0.5 * k * k * np.log1p(q), 1.0 / (1.0 + q)
    inside = x <= k  # Tukey
    q = np.where(inside, 1.0 - x * x / (k * k), 0.0)
    return np.where(inside, k * k / 6.0 * (1.0 - q ** 3), k * k / 6.0), q * q


def _robust(kernel: RobustKernel, k: float, e: np.ndarray) -> tuple[float, np.ndarray]:
    """Total cost of whitened residuals ``e`` (K, m) and the sqrt weights (K,)."""
    x = np.sqrt(np.einsum("km,km->k", e, e))
    rho, w = _rho_weight(kernel, k, x)
    return float(rho.sum()), np.sqrt(w)


# --- linearization ------------------------------------------------------------------------------
@dataclass(eq=False)
class _Lin:
    """One factor group's whitened, reweighted residuals and Jacobian blocks: per factor the
    pose blocks (frame index, (K, m, 6)) and the local calibration block (K, m, 19) or None."""

    e: np.ndarray
    poses: list[tuple[np.ndarray, np.ndarray]]
    cal: np.ndarray | None


def _between(g: Between, R: np.ndarray, p: np.ndarray, cal: CalValues, camera: int,
             t0: np.ndarray, jac: bool) -> tuple[float, _Lin | None]:
    """Increments compared in B0 (the front-end's frame: the camera under the reference
    hand-eye, where EVO's noise is measured): the poses' increment ``dTe`` seen from B0,
    ``X^-1 dTe X`` with ``X = (R_X, t_X)``, against the measured one (rescaled when
    ``scaled``: ``dp0s = f dp0 + (1 - f)(I - dR0) t_B0C``). Compared in B, the rotation noise
    times the lever from B0 to the body origin would enter the translation, and the body
    origin, which the streams cannot place (docs/conventions.md), would be pulled to B0."""
    if not len(g):
        return 0.0, None
    Ra, Rb = R[g.a], R[g.b]
    RaT = np.swapaxes(Ra, 1, 2)
    dRe = RaT @ Rb
    dpe = np.einsum("kji,kj->ki", Ra, p[g.b] - p[g.a])
    RX, tX, f = cal.R_X[camera], cal.t_X[camera], float(cal.f[camera])
    if g.calibrated:  # dp0s: the measured translation rescaled about the camera
        lever0 = t0 - np.einsum("kij,j->ki", g.dR, t0)  # (I - dR0) t0
        dp0c = g.dp - lever0
        dp0s = f * g.dp + (1.0 - f) * lever0
    else:
        dp0c, dp0s = g.dp, g.dp
    M = RX.T @ dRe @ RX  # the increment's rotation seen from B0
    Rt = dRe @ tX  # (K, 3)
    dp0e = (dpe + Rt - tX) @ RX  # R_X^T (dpe + dRe t_X - t_X)
    dR0T = np.swapaxes(g.dR, 1, 2)
    E = dR0T @ M
    er = so3_log_batch(E)
    et = np.einsum("kij,kj->ki", dR0T, dp0e - dp0s)
    inv = 1.0 / g.sigma
    e = np.concatenate([er, et], axis=1) * inv
    cost, sw = _robust(g.kernel, g.k, e)
    if not jac:
        return cost, None
    Jr = so3_right_jacobian_inv_batch(er)
    K = len(g)
    dR0TRXT = dR0T @ RX.T
    Ja, Jb = np.zeros((K, 6, 6)), np.zeros((K, 6, 6))
    Ja[:, :3, :3] = -Jr @ RX.T @ np.swapaxes(dRe, 1, 2)
    Ja[:, 3:, :3] = dR0TRXT @ hat_batch(dpe + Rt)
    Ja[:, 3:, 3:] = -dR0TRXT @ RaT
    Jb[:, :3, :3] = Jr @ RX.T
    Jb[:, 3:, :3] = -dR0TRXT @ dRe @ hat_batch(np.broadcast_to(tX, (K, 3)))
    Jb[:, 3:, 3:] = dR0TRXT @ RaT
    scale = (inv * sw[:, None])[:, :, None]
    Jc = np.zeros((K, 6, N_LOCAL))
    Jc[:, :3, 0:3] = Jr @ (_I3 - np.swapaxes(M, 1, 2))
    Jc[:, 3:, 0:3] = dR0T @ hat_batch(dp0e)
    Jc[:, 3:, 3:6] = dR0TRXT @ (dRe - _I3)
    if g.calibrated:
        Jc[:, 3:, 6] = -np.einsum("kij,kj->ki", dR0T, dp0c)
    Jc *= scale
    return cost, _Lin(e * sw[:, None], [(g.a, Ja * scale), (g.b, Jb * scale)], Jc)


def _magnetic(g: Magnetic, R: np.ndarray, p: np.ndarray, cal: CalValues, recording: int,
              jac: bool) -> tuple[float, _Lin | None]:
    if not len(g):
        return 0.0, None
    W, w = cal.W, cal.w
    m, Jm = cal.axis()
    do = float(cal.offset[recording]) - g.offset0
    Rk = R[g.frame]
    lever = g.t_D + g.R_D @ cal.p_BM - g.rate_p * do
    b = g.R_D @ m - g.rate_a * do
    WtR = W.T @ Rk
    hp = np.einsum("ij,kj->ki", W.T, p[g.frame] + np.einsum("kij,kj->ki", Rk, lever) - w)
    a_raw = np.einsum("kij,kj->ki", WtR, b)
    na = np.sqrt(np.einsum("ki,ki->k", a_raw, a_raw))
    a = a_raw / na[:, None]
    c, Jt = sphere_chart_jacobian_batch(g.z_m, a)
    inv = 1.0 / g.sigma
    e = np.concatenate([hp - g.z_p, c], axis=1) * inv
    cost, sw = _robust(g.kernel, g.k, e)
    if not jac:
        return cost, None
    K = len(g)
    J = Jt / na[:, None, None]  # d chart / d a_raw (the chart is scale-free)
    Jx = np.zeros((K, 5, 6))
    Jx[:, :3, :3] = -WtR @ hat_batch(lever)
    Jx[:, :3, 3:] = W.T
    Jx[:, 3:, :3] = -J @ WtR @ hat_batch(b)
    Jc = np.zeros((K, 5, N_LOCAL))
    Jc[:, :3, 7:10] = hat_batch(hp)
    Jc[:, :3, 10:13] = -W.T
    Jc[:, 3:, 7:10] = J @ hat_batch(a_raw)
    WtRD = WtR @ g.R_D
    Jc[:, :3, 13:16] = WtRD
    Jc[:, 3:, 16:18] = J @ WtRD @ Jm
    Jc[:, :3, 18] = -np.einsum("kij,kj->ki", WtR, g.rate_p)
    Jc[:, 3:, 18] = -np.einsum("kij,kj->ki", J @ WtR, g.rate_a)
    scale = (inv[None, :] * sw[:, None])[:, :, None]
    return cost, _Lin(e * sw[:, None], [(g.frame, Jx * scale)], Jc * scale)


def _pose_prior(g: PosePrior | None, R: np.ndarray, p: np.ndarray, jac: bool
                ) -> tuple[float, _Lin | None]:
    if g is None:
        return 0.0, None
    er = so3_log_batch((g.R.T @ R[g.frame])[None])
    e = np.concatenate([er[0], p[g.frame] - g.p])
    Lc = np.linalg.cholesky(g.cov)
    ew = solve_triangular(Lc, e, lower=True)
    cost = 0.5 * float(ew @ ew)
    if not jac:
        return cost, None
    J = np.eye(6)
    J[:3, :3] = so3_right_jacobian_inv_batch(er)[0]
    Jw = solve_triangular(Lc, J, lower=True)
    return cost, _Lin(ew[None], [(np.array([g.frame]), Jw[None])], None)


def _linearize(rg: RecordingGraph, R: np.ndarray, p: np.ndarray, cal: CalValues, r: int,
               jac: bool) -> tuple[float, list[_Lin]]:
    parts = [_between(rg.evo, R, p, cal, rg.camera, rg.t0, jac),
             _between(rg.spans, R, p, cal, rg.camera, rg.t0, jac),
             _between(rg.bridges, R, p, cal, rg.camera, rg.t0, jac),
             _magnetic(rg.mag, R, p, cal, r, jac), _pose_prior(rg.prior, R, p, jac)]
    return sum(c for c, _ in parts), [lin for _, lin in parts if lin is not None]


def _prior_cost(prior: CalPrior, cal: CalValues, jac: bool
                ) -> tuple[float, np.ndarray | None, np.ndarray | None]:
    e, Jr = cal.error_from(prior.mean)
    ew = prior._sqrt_info @ e[prior.free]
    cost = 0.5 * float(ew @ ew)
    if not jac:
        return cost, None, None
    D = np.eye(len(e))
    for j, s in enumerate(cal.rotation_blocks()):
        D[s:s + 3, s:s + 3] = Jr[j]
    Jw = prior._sqrt_info @ D[prior.free][:, prior.free]
    return cost, ew, Jw


# --- normal equations -----------------------------------------------------------------------------
@dataclass(eq=False)
class _Normal:
    """One recording's normal equations: the poses' sparse block ``Hpp``, the pose-calibration
    block ``Hpc`` (6n, 19), the calibration block ``Hcc`` (19, 19) and the gradients."""

    Hpp: sp.csc_matrix
    Hpc: np.ndarray
    Hcc: np.ndarray
    gp: np.ndarray
    gc: np.ndarray


def _normal(n: int, lins: list[_Lin]) -> _Normal:
    """Sum the factors' ``J^T J`` and ``J^T e`` into one recording's blocks (per factor one
    batched product of its stacked Jacobian; the scatter by ``np.bincount``)."""
    rows, cols, vals = [], [], []
    hpc = np.zeros(6 * n * N_LOCAL)
    gp = np.zeros(6 * n)
    Hcc = np.zeros((N_LOCAL, N_LOCAL))
    gc = np.zeros(N_LOCAL)
    i6 = np.arange(6)
    ii, jj = np.meshgrid(i6, i6, indexing="ij")
    for lin in lins:
        blocks = [J for _, J in lin.poses] + ([lin.cal] if lin.cal is not None else [])
        J = np.concatenate(blocks, axis=2) if len(blocks) > 1 else blocks[0]
        Jt = np.swapaxes(J, 1, 2)
        G = Jt @ J  # (K, nb, nb)
        g = np.einsum("kij,kj->ki", Jt, lin.e)
        n_pose = len(lin.poses)
        for a, (fa, _) in enumerate(lin.poses):
            ra = 6 * fa[:, None] + i6  # (K, 6)
            gp += np.bincount(ra.ravel(), weights=g[:, 6 * a:6 * a + 6].ravel(),
                              minlength=6 * n)
            for b, (fb, _) in enumerate(lin.poses):
                rows.append((6 * fa[:, None, None] + ii).ravel())
                cols.append((6 * fb[:, None, None] + jj).ravel())
                vals.append(G[:, 6 * a:6 * a + 6, 6 * b:6 * b + 6].ravel())
            if lin.cal is not None:
                c0 = 6 * n_pose
                idx = (ra[:, :, None] * N_LOCAL + np.arange(N_LOCAL)).ravel()
                hpc += np.bincount(idx, weights=G[:, 6 * a:6 * a + 6, c0:].ravel(),
                                   minlength=6 * n * N_LOCAL)
        if lin.cal is not None:
            c0 = 6 * n_pose
            Hcc += G[:, c0:, c0:].sum(axis=0)
            gc += g[:, c0:].sum(axis=0)
    Hpp = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                        shape=(6 * n, 6 * n))
    return _Normal(Hpp, hpc.reshape(6 * n, N_LOCAL), Hcc, gp, gc)


# --- the solver -----------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Solution:
    """The solution: per recording the poses ``R``, ``p``; the calibration ``cal``; its marginal
    covariance ``cov`` (global order, zeros where held); the final cost and the iterations."""

    R: list[np.ndarray]
    p: list[np.ndarray]
    cal: CalValues
    cov: np.ndarray
    cost: float
    initial_cost: float
    iterations: int


def _retract_poses(R: np.ndarray, p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = d.reshape(-1, 6)
    return R @ so3_exp_batch(d[:, :3]), p + d[:, 3:]


def _step(graphs: list[RecordingGraph], normals: list[_Normal], cal: CalValues,
          prior: CalPrior, prior_lin: tuple[np.ndarray, np.ndarray], lam: float
          ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The damped Gauss-Newton step: poses per recording, the calibration (global), and the
    Schur complement of the calibration (undamped for ``lam = 0``)."""
    n_cal = cal.size
    S = np.zeros((n_cal, n_cal))
    g = np.zeros(n_cal)
    keep = []
    for r, (rg, ne) in enumerate(zip(graphs, normals, strict=True)):
        idx = cal.local(rg.camera, r)
        H = ne.Hpp + lam * sp.identity(ne.Hpp.shape[0], format="csc") if lam else ne.Hpp
        try:
            lu = splu(H.tocsc(), permc_spec="COLAMD")
        except RuntimeError as e:
            raise MethodError(f"self-calibration graph: singular pose block ({e})") from e
        X = lu.solve(np.column_stack([ne.Hpc, ne.gp]))
        S[np.ix_(idx, idx)] += ne.Hcc - ne.Hpc.T @ X[:, :N_LOCAL]
        g[idx] += ne.gc - ne.Hpc.T @ X[:, N_LOCAL]
        keep.append((idx, X))
    f = prior.free
    ew, Jw = prior_lin
    Sf = S[np.ix_(f, f)] + Jw.T @ Jw
    gf = g[f] + Jw.T @ ew
    if lam:
        Sf = Sf + lam * np.eye(len(gf))
    dc = np.zeros(n_cal)
    dc[f] = -cho_solve(cho_factor(Sf), gf)
    dps = [-(X[:, N_LOCAL] + X[:, :N_LOCAL] @ dc[idx]) for idx, X in keep]
    return dps, dc, Sf


def _trust(graphs: list[RecordingGraph], cal: CalValues, prior: CalPrior,
           tau: float | None) -> tuple[float, np.ndarray, np.ndarray]:
    """The clock's trust region: ``((delta_r - delta_0r) / tau)^2 / 2`` per recording, about the
    offset its samples are attached at (the linear clock model holds within about a frame).
    Returns the cost, the whitened residuals and their Jacobian (free columns)."""
    n_free = int(prior.free.sum())
    if tau is None:
        return 0.0, np.zeros(0), np.zeros((0, n_free))
    r = np.array([(float(cal.offset[i]) - g.mag.offset0) / tau for i, g in enumerate(graphs)])
    J = np.zeros((len(graphs), cal.size))
    C = cal.n_cameras
    J[np.arange(len(graphs)), 7 * C + 11 + np.arange(len(graphs))] = 1.0 / tau
    return 0.5 * float(r @ r), r, J[:, prior.free]


def solve(graphs: list[RecordingGraph], cal0: CalValues, prior: CalPrior, *,
          max_iterations: int = 25, relative_tol: float = 1e-4,
          offset_trust_s: float | None = None, verbose: bool = False) -> Solution:
    """Levenberg-Marquardt over the poses of every recording and the shared calibration (GTSAM's
    schedule: lambda from 1e-5, over 10 after a success, times 10 after a failure, up to 1e5;
    stop on a relative decrease below ``relative_tol``, an absolute one below 1e-5, or
    ``max_iterations``). ``offset_trust_s``: a trust region on each clock offset about the
    offset its samples are attached at (:func:`_trust`; the caller attaches them again and
    solves once more); the reported cost and covariance leave it out."""
    Rs = [np.array(rg.R, dtype=np.float64) for rg in graphs]
    ps = [np.array(rg.p, dtype=np.float64) for rg in graphs]
    cal = cal0

    def cost_at(Rs: list[np.ndarray], ps: list[np.ndarray], cal: CalValues) -> float:
        c = sum(_linearize(rg, R, p, cal, r, False)[0]
                for r, (rg, R, p) in enumerate(zip(graphs, Rs, ps, strict=True)))
        return c + _prior_cost(prior, cal, False)[0] + _trust(graphs, cal, prior,
                                                               offset_trust_s)[0]

    def linearize(Rs: list[np.ndarray], ps: list[np.ndarray], cal: CalValues
                  ) -> tuple[float, list[_Normal], tuple[np.ndarray, np.ndarray]]:
        total, normals = 0.0, []
        for r, (rg, R, p) in enumerate(zip(graphs, Rs, ps, strict=True)):
            c, lins = _linearize(rg, R, p, cal, r, True)
            total += c
            normals.append(_normal(len(rg), lins))
        c, ew, Jw = _prior_cost(prior, cal, True)
        assert ew is not None and Jw is not None
        ct, et, Jt = _trust(graphs, cal, prior, offset_trust_s)
        return total + c + ct, normals, (np.concatenate([ew, et]), np.vstack([Jw, Jt]))

    cost, normals, plin = linearize(Rs, ps, cal)
    initial = cost
    lam = _LAMBDA0
    it = 0
    while it < max_iterations:
        it += 1
        accepted = False
        while lam <= _LAMBDA_MAX:
            dps, dc, _ = _step(graphs, normals, cal, prior, plin, lam)
            trial = [_retract_poses(R, p, d) for R, p, d in zip(Rs, ps, dps, strict=True)]
            tR, tp = [t[0] for t in trial], [t[1] for t in trial]
            tcal = cal.retract(dc)
            new = cost_at(tR, tp, tcal)
            if math.isfinite(new) and new <= cost:
                accepted = True
                break
            lam *= _LAMBDA_FACTOR
        if not accepted:
            break
        Rs, ps, cal = tR, tp, tcal
        if verbose:
            print(f"iteration {it}: cost {new:.6g} lambda {lam:.1e}")
        lam = max(lam / _LAMBDA_FACTOR, 0.0)
        decrease = cost - new
        cost, normals, plin = linearize(Rs, ps, cal)
        if decrease < _ABS_TOL or decrease <= relative_tol * (cost + decrease):
            break
    if offset_trust_s is not None:  # the cost and the covariance without the trust region
        cost -= _trust(graphs, cal, prior, offset_trust_s)[0]
        _, ew, Jw = _prior_cost(prior, cal, True)
        assert ew is not None and Jw is not None
        plin = (ew, Jw)
    _, _, Sf = _step(graphs, normals, cal, prior, plin, 0.0)
    cov = np.zeros((cal.size, cal.size))
    f = prior.free
    cov[np.ix_(f, f)] = np.linalg.inv(Sf)
    return Solution(Rs, ps, cal, 0.5 * (cov + cov.T), cost, initial, it)
