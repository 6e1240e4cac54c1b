"""The two filter cores: what differs between the EKF and the UKF.

Both work on the error state ``dx = [dtheta_B, dp_W]`` at the nominal pose of a
:class:`FilterState` and take the magnetic measurement model from
:class:`baselines.measurement.MagModel`: the EKF core its residual and Jacobian (filterpy's
linear predict and Joseph update), the UKF core its value on sigma points (filterpy's unscented
transform, with the manifold mean and residual below). After each step the error mean is
injected into the nominal (:func:`_inject`). baselines/filters/__init__.py describes the filter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusionlab.lie import hat, rotate_batch, so3_exp, so3_exp_batch, so3_log, so3_log_batch

from .._filterpy_adapter import GaussianStep, TangentUKF, kf_predict, kf_update
from ..measurement import MagModel, MagSample
from .config import FilterConfig
from .motion import Motion

__all__ = ["FilterState"]

_I6 = np.eye(6)


@dataclass(frozen=True, slots=True, eq=False)
class FilterState:
    """Nominal pose ``T_WB = (R, p)``, error covariance ``P`` (order ``[dtheta_B, dp_W]``, then
    whatever a core appends) and the gating memory (consecutive rejected innovations); ``cal``
    is the nominal of the states a core appends: a self-calibrating core's calibration
    (:mod:`baselines.filters.selfcal`), ``ekf-tight``'s EVO drift (:mod:`baselines.tight.filter`);
    None for the plain filters."""

    R: np.ndarray
    p: np.ndarray
    P: np.ndarray
    n_rejected: int = 0
    rejected: tuple[np.ndarray, ...] = ()
    cal: Any = None


# --- the two cores ----------------------------------------------------------------------------
class _Core:
    """What differs between EKF and UKF: the covariance prediction and the update proposal."""

    def __init__(self, cfg: FilterConfig) -> None:
        self.cfg = cfg
        self.model = MagModel(cfg.mag_dof)

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        raise NotImplementedError

    def propose(self, fs: FilterState, samples: Sequence[MagSample], r: np.ndarray
                ) -> GaussianStep:
        """The joint update of ``fs`` by ``samples`` (stacked, diagonal noise ``r``), not
        applied; ``nis`` is the joint ``y^T S^-1 y``."""
        raise NotImplementedError

    def inject(self, fs: FilterState, dx: np.ndarray, P: np.ndarray) -> FilterState:
        """The posterior ``(dx, P)`` of an update injected into the nominal (:func:`_inject`)."""
        return _inject(fs, dx, P)

    def body_motion(self, fs: FilterState, dR: np.ndarray, dp: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """The body motion an EVO increment of the front-end means at ``fs`` (the plain cores:
        the increment itself; a self-calibrating core maps it through its hand-eye and scale)."""
        return dR, dp


class _EkfCore(_Core):
    """Error-state EKF: analytic Jacobians, filterpy's linear predict and Joseph update."""

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        R = fs.R
        F = _I6.copy()
        F[:3, :3] = m.dR.T  # dtheta' = dR^T dtheta
        F[3:, :3] = hat(R @ m.dp) @ R  # dp' = dp - R [dp]x dtheta = dp - [R dp]x R dtheta
        F[3:, :3] *= -1.0
        P = kf_predict(fs.P, F, np.diag(m.q))
        return FilterState(R @ m.dR, fs.p + R @ m.dp, P, fs.n_rejected, fs.rejected)

    def propose(self, fs: FilterState, samples: Sequence[MagSample], r: np.ndarray
                ) -> GaussianStep:
        y, H = self.model.linearize(fs.R, fs.p, samples)
        return kf_update(fs.P, y, H, r)


def _x_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    """Weighted mean on SO(3) x R^3 in the chart at the nominal: rotations by two Gauss-Newton
    steps of the Frechet mean ``mu <- mu Exp(sum_i W_i Log(Exp(mu)^T Exp(th_i)))``."""
    out = np.empty(sigmas.shape[1])
    out[3:] = Wm @ sigmas[:, 3:]
    th = sigmas[:, :3]
    mu = Wm @ th
    n = (len(th) - 1) // 2
    if not np.any(th[0]) and not np.any(th[1:n + 1] + th[n + 1:]):
        # pairs Exp(u), Exp(-u) of equal weight around the identity: by symmetry the Frechet
        # mean is the identity (each pair's Log terms cancel at mu = 0)
        out[:3] = 0.0
        return out
    Rs = so3_exp_batch(th)
    for _ in range(2):
        E = so3_exp(mu)
        d = Wm @ so3_log_batch(np.einsum("ji,kjl->kil", E, Rs))
        mu = so3_log(E @ so3_exp(d))
    out[:3] = mu
    return out


def _residual_x(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` on SO(3) x R^3 (both in the chart at the nominal): ``Log(Exp(b)^T Exp(a))``
    for the rotation, difference for the position; broadcasts over rows of a."""
    a2 = np.atleast_2d(a)
    b = np.asarray(b)
    out = np.empty_like(a2)
    out[:, 3:] = a2[:, 3:] - b[..., 3:]
    b_th = b[..., :3].reshape(-1, 3)[0]
    if not np.any(b_th):  # the chart origin: Log(Exp(a)) = a
        out[:, :3] = a2[:, :3]
    else:
        out[:, :3] = so3_log_batch(np.einsum("ji,kjl->kil", so3_exp(b_th),
                                             so3_exp_batch(a2[:, :3])))
    return out if a.ndim == 2 else out[0]


def _z_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    """Measurement mean: position and axis-chart coordinates are Euclidean (the chart is fixed
    at the measured axis), so the weighted average."""
    return Wm @ sigmas


def _residual_z(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Measurement residual in the same fixed chart: a difference."""
    return a - b


class _UkfCore(_Core):
    """Manifold-aware UKF: sigma points on the tangent space at the nominal, through filterpy."""

    def __init__(self, cfg: FilterConfig) -> None:
        super().__init__(cfg)
        self.ukf = TangentUKF(6, alpha=cfg.ukf_alpha, beta=cfg.ukf_beta, kappa=cfg.ukf_kappa,
                              x_mean_fn=_x_mean, residual_x=_residual_x,
                              z_mean_fn=_z_mean, residual_z=_residual_z)

    def predict(self, fs: FilterState, m: Motion) -> FilterState:
        R, dR, dp = fs.R, m.dR, m.dp
        Rdp = R @ dp

        def fx(sig: np.ndarray) -> np.ndarray:
            # sigma pose (R Exp(th), p + dpos) moved by (dR, dp), in the chart at (R dR, p + R dp):
            # th' = dR^T th,  dpos' = dpos + R Exp(th) dp - R dp
            out = np.empty_like(sig)
            out[:, :3] = sig[:, :3] @ dR
            out[:, 3:] = sig[:, 3:] + rotate_batch(sig[:, :3], dp) @ R.T - Rdp
            return out

        xm, P = self.ukf.predict(fs.P, fx, np.diag(m.q))
        pred = FilterState(R @ dR, fs.p + Rdp, P, fs.n_rejected, fs.rejected)
        return _inject(pred, xm, P)

    def propose(self, fs: FilterState, samples: Sequence[MagSample], r: np.ndarray
                ) -> GaussianStep:
        hx, z = self.model.unscented(fs.R, fs.p, samples)
        return self.ukf.update(fs.P, z, np.diag(r), hx)


#: Below this rotation correction (rad) the reset Jacobian differs from I by < 5e-4: skipped.
_RESET_JACOBIAN_MIN_RAD = 1e-3


def _inject(fs: FilterState, dx: np.ndarray, P: np.ndarray) -> FilterState:
    """Reset: ``R <- R Exp(dth)``, ``p <- p + dp``, ``P <- G P G^T`` with
    ``G = blockdiag(I - [dth/2]x, I)`` (for |dth| >= 1e-3 rad; the identity on any states a
    core appends after the pose, whose nominal the core moves itself); P symmetrized."""
    dth = dx[:3]
    t2 = float(dth @ dth)
    R = fs.R
    if t2 > 0.0:
        R = R @ so3_exp(dth)
        if t2 >= _RESET_JACOBIAN_MIN_RAD ** 2:
            G = _I6.copy() if len(P) == 6 else np.eye(len(P))
            G[:3, :3] -= 0.5 * hat(dth)
            P = G @ P @ G.T
    return FilterState(R, fs.p + dx[3:6], 0.5 * (P + P.T), fs.n_rejected, fs.rejected, fs.cal)
