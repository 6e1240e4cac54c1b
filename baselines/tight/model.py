"""The raw-reading measurement model: the 64 Hall readings given the body pose.

Sensor ``k`` (position ``s_k`` in W, sensitivity vector ``v_k = g_k n_k`` in W: gain times unit
sensitive axis, offset ``o_k``) reads of the magnet at ``p_WM`` with unit axis ``m_W``

    z_k = v_k . B(s_k; p_WM, m_W) + o_k + [U c]_k + e_k,

``B`` the ring's field (:mod:`baselines.tight.field`: dipole plus axial octupole), ``U c`` the
*nuisance*: a field pattern of known shape and unknown size per sample (the residual of the
actuation coils' subtraction, ``(G_true - G_model) I(t)``, whose currents ``I`` are not in the
data, and the lab's background change), ``e_k`` white noise of rms ``sigma_k``. The array
calibration (:class:`ArrayCalibration`) holds ``s``, ``v``, ``o`` in W, i.e. the array pose
``T_WS`` composed with each sensor's position, tilt and gain in S (:meth:`ArrayCalibration.
from_array` builds it from those; :attr:`ArrayCalibration.T_WS` recovers the pose as the rigid
fit of the sensors to the design grid), the nuisance basis ``U`` (K, q) and the covariance of
``c``, and the lever arm ``p_BM`` and axis ``m_B`` the readings were fitted with.

The magnet follows the body: ``p_WM = p + R l``, ``m_W = R b``, with ``T_WB = (R, p)`` and the
sample's effective lever arm ``l`` and axis ``b`` (``p_BM`` and ``m_B``, moved by the motion
compensation of ``baselines.measurement.compensate``). With the filters' error state ``dx =
[dtheta_B, dp_W]`` (``R Exp(dtheta)``, ``p + dp``, as :class:`baselines.measurement.MagModel`)

    dh/d dtheta = G_p (-R [l]x) + G_u (-R [b]x),    dh/d dp = G_p,

``G_p = dh/dp_WM`` (K, 3) and ``G_u`` the derivative along the axis (the kernels' directions are
the columns of ``-R [b]x``, so ``G_u (-R [b]x)`` comes out of them whole). Noise:
``R_z = diag(sigma^2) + U Sigma_c U^T``; a sample's information on the state
(:meth:`HallModel.information`) leaves out its dropped sensors and adds its compensation's
extra variance.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from fusionlab.design import DESIGN_P_BM_M
from fusionlab.geometry import Pose, align_kabsch
from fusionlab.lie import hat_batch
from fusionlab.sim.magnetics import DEFAULT_MAGNETIC_PARAMS, nominal_sensor_positions

from .field import RingModel, field_along

__all__ = ["ArrayCalibration", "HallModel", "NOMINAL_HALL_SIGMA_T"]

#: The uncalibrated mode's noise per reading (T): the weight the uncalibrated 5-DoF filter gives
#: a sample (its nominal 2 mm times 3, 6 mm) in readings, at the 0.3-0.35 mm per uT of a
#: 60-70 mm deep sample's Cramer-Rao bound (docs/conventions.md, "Design figures"). The
#: uncalibrated error is the array pose's (3-4 mm, common to every sample): on the benchmark's
#: training frames 800-1799 (the uncalibrated mode fits nothing there) the translation RMSE falls
#: monotonically as this grows, 6.29 / 6.13 / 5.95 / 5.69 / 4.53 mm at 5 / 10 / 20 / 40 / 160 uT,
#: toward EVO alone from the anchor; 20 uT is the uncalibrated ``ekf``'s weight (5.88 mm there).
NOMINAL_HALL_SIGMA_T = 20.0e-6

_Z = np.array([0.0, 0.0, 1.0])
_D3 = np.arange(3)


@dataclass(frozen=True, eq=False)
class ArrayCalibration:
    """The array and magnet as the raw-reading model needs them (module docstring)."""

    positions_W: np.ndarray  #: (K, 3) sensor positions in W (m)
    vectors_W: np.ndarray  #: (K, 3) sensitivity vectors g_k n_k in W
    offsets_T: np.ndarray  #: (K,) offsets (T)
    sigma_T: np.ndarray  #: (K,) white noise per reading (T)
    nuisance: np.ndarray  #: (K, q) orthonormal nuisance basis U
    nuisance_cov: np.ndarray  #: (q, q) covariance of the nuisance coefficients (T^2)
    p_BM_m: np.ndarray = field(default_factory=lambda: DESIGN_P_BM_M.copy())
    m_B: np.ndarray = field(default_factory=lambda: _Z.copy())
    magnet: RingModel = field(default_factory=RingModel.design)
    calibrated: bool = True
    report: Mapping[str, Any] = field(default_factory=dict)
    #: the last ``n_background`` nuisance columns are a uniform background's patterns, their
    #: variance a near-projection (unknown per recording), not the field's size: the bad-sensor
    #: screen leaves them out of a reading's standard deviation (:attr:`HallModel.sd`)
    n_background: int = 0
    #: the nuisance (K, q_s) and its coefficients' covariance for a fuser that estimates the
    #: recording's background as one unknown (:meth:`without_background`): the residuals'
    #: principal components with each training recording's mean taken out and none of the
    #: background's patterns projected (the coil residual's near-uniform share stays in it);
    #: None: the columns above less the background's
    shared_nuisance: np.ndarray | None = None
    shared_nuisance_cov: np.ndarray | None = None

    def __post_init__(self) -> None:
        k = len(self.positions_W)
        for name, shape in (("positions_W", (k, 3)), ("vectors_W", (k, 3)),
                            ("offsets_T", (k,)), ("sigma_T", (k,))):
            a = np.array(getattr(self, name), dtype=np.float64)
            if a.shape != shape or not np.isfinite(a).all():
                raise ValueError(f"ArrayCalibration.{name} must be finite {shape}, got {a.shape}")
            object.__setattr__(self, name, a)
        U = np.array(self.nuisance, dtype=np.float64).reshape(k, -1)
        C = np.array(self.nuisance_cov, dtype=np.float64).reshape(U.shape[1], U.shape[1])
        object.__setattr__(self, "nuisance", U)
        object.__setattr__(self, "nuisance_cov", 0.5 * (C + C.T))
        if not 0 <= self.n_background <= U.shape[1]:
            raise ValueError(f"ArrayCalibration.n_background must be in [0, {U.shape[1]}], got "
                             f"{self.n_background}")
        if self.shared_nuisance is not None:
            Us = np.array(self.shared_nuisance, dtype=np.float64).reshape(k, -1)
            Cs = np.array(self.shared_nuisance_cov, dtype=np.float64).reshape(Us.shape[1],
                                                                               Us.shape[1])
            object.__setattr__(self, "shared_nuisance", Us)
            object.__setattr__(self, "shared_nuisance_cov", 0.5 * (Cs + Cs.T))
        if not np.all(self.sigma_T > 0):
            raise ValueError("ArrayCalibration.sigma_T must be > 0")
        m = np.array(self.m_B, dtype=np.float64)
        object.__setattr__(self, "m_B", m / np.linalg.norm(m))
        object.__setattr__(self, "p_BM_m", np.array(self.p_BM_m, dtype=np.float64).reshape(3))

    @property
    def n_sensors(self) -> int:
        return len(self.positions_W)

    @classmethod
    def from_array(cls, T_WS: Pose, positions_S: np.ndarray, axes_S: np.ndarray,
                   gains: np.ndarray, offsets_T: np.ndarray, sigma_T: float | np.ndarray,
                   **kw: Any) -> ArrayCalibration:
        """From the array pose and each sensor's position, unit axis, gain and offset in S."""
        R = T_WS.rotation.as_matrix()
        t = np.asarray(T_WS.translation, dtype=np.float64)
        pos = np.asarray(positions_S, dtype=np.float64) @ R.T + t
        vec = (np.asarray(gains, dtype=np.float64)[:, None]
               * np.asarray(axes_S, dtype=np.float64)) @ R.T
        k = len(pos)
        kw.setdefault("nuisance", np.zeros((k, 0)))
        kw.setdefault("nuisance_cov", np.zeros((0, 0)))
        return cls(pos, vec, np.asarray(offsets_T, dtype=np.float64),
                   np.broadcast_to(np.asarray(sigma_T, dtype=np.float64), (k,)).copy(), **kw)

    @classmethod
    def nominal(cls, T_WS: Pose | None = None, p_BM_m: np.ndarray | None = None,
                m_B: np.ndarray | None = None, sigma_T: float = NOMINAL_HALL_SIGMA_T
                ) -> ArrayCalibration:
        """The design array (the uncalibrated mode): the grid at ``T_WS`` (identity), axes
        along z_S, unit gains, zero offsets, no nuisance, ``sigma_T`` per reading."""
        grid = nominal_sensor_positions(DEFAULT_MAGNETIC_PARAMS.array)
        k = len(grid)
        return cls.from_array(Pose.identity() if T_WS is None else T_WS, grid,
                              np.tile(_Z, (k, 1)), np.ones(k), np.zeros(k), sigma_T,
                              calibrated=False,
                              p_BM_m=DESIGN_P_BM_M.copy() if p_BM_m is None else p_BM_m,
                              m_B=_Z.copy() if m_B is None else m_B)

    def with_(self, **changes: Any) -> ArrayCalibration:
        return replace(self, **changes)

    def with_background(self, sd_T: float) -> ArrayCalibration:
        """This array with the three patterns of a uniform background field (``v_k . B_bg``:
        the sensitivity vectors' columns) added to its nuisance, ``sd_T`` per coefficient and
        uncorrelated with the rest (what :func:`baselines.tight.fit.fit_array` adds to the
        fitted nuisance with ``ArrayFitConfig.background``)."""
        U = self.nuisance
        B = np.linalg.qr(self.vectors_W - U @ (U.T @ self.vectors_W))[0]
        q = U.shape[1]
        C = np.zeros((q + 3, q + 3))
        C[:q, :q] = self.nuisance_cov
        C[q:, q:] = sd_T * sd_T * np.eye(3)
        return replace(self, nuisance=np.column_stack([U, B]), nuisance_cov=C,
                       n_background=self.n_background + 3)

    def without_background(self) -> ArrayCalibration:
        """This array for a fuser that estimates the background itself: its
        :attr:`shared_nuisance` as the nuisance, or, without one, its nuisance less the
        background's columns (:attr:`n_background`)."""
        if self.shared_nuisance is not None:
            return replace(self, nuisance=self.shared_nuisance,
                           nuisance_cov=self.shared_nuisance_cov, n_background=0,
                           shared_nuisance=None, shared_nuisance_cov=None)
        q = self.nuisance.shape[1] - self.n_background
        return replace(self, nuisance=self.nuisance[:, :q], nuisance_cov=self.nuisance_cov[:q, :q],
                       n_background=0)

    # --- the array in S -------------------------------------------------------------------
    @property
    def T_WS(self) -> Pose:
        """The array pose: the rigid transform of the design grid that best fits the sensors
        (Kabsch); what the sensors' errors in S are measured against."""
        grid = nominal_sensor_positions(DEFAULT_MAGNETIC_PARAMS.array)
        return align_kabsch(grid, self.positions_W)

    def in_array_frame(self, T_WS: Pose | None = None) -> dict[str, np.ndarray]:
        """Positions, unit axes and gains of the sensors in S (``T_WS``: :attr:`T_WS`)."""
        T = self.T_WS if T_WS is None else T_WS
        R = T.rotation.as_matrix()
        pos = (self.positions_W - np.asarray(T.translation)) @ R
        vec = self.vectors_W @ R
        g = np.linalg.norm(vec, axis=1)
        return {"positions_S": pos, "axes_S": vec / g[:, None], "gains": g}

    # --- noise ------------------------------------------------------------------------------
    def noise_cov(self, scale: float = 1.0, background: bool = True) -> np.ndarray:
        """``R_z = scale^2 (diag(sigma^2) + U Sigma_c U^T)`` (K, K); ``background=False``:
        without the background's columns (:attr:`n_background`)."""
        q = self.nuisance.shape[1] - (0 if background else self.n_background)
        U, C = self.nuisance[:, :q], self.nuisance_cov[:q, :q]
        return scale * scale * (np.diag(self.sigma_T ** 2) + U @ C @ U.T)

    def to_dict(self) -> dict[str, Any]:
        return {"positions_W": self.positions_W.tolist(), "vectors_W": self.vectors_W.tolist(),
                "offsets_T": self.offsets_T.tolist(), "sigma_T": self.sigma_T.tolist(),
                "nuisance": self.nuisance.tolist(), "nuisance_cov": self.nuisance_cov.tolist(),
                "n_background": self.n_background,
                "shared_nuisance": (None if self.shared_nuisance is None
                                    else self.shared_nuisance.tolist()),
                "shared_nuisance_cov": (None if self.shared_nuisance_cov is None
                                        else self.shared_nuisance_cov.tolist()),
                "p_BM_m": self.p_BM_m.tolist(), "m_B": self.m_B.tolist(),
                "magnet": {"moment_Am2": self.magnet.moment_Am2,
                           "kappa_m2": self.magnet.kappa_m2},
                "calibrated": self.calibrated}


class HallModel:
    """h(x) of the 64 readings and its Jacobian w.r.t. the body error state (module docstring),
    vectorised over samples, and a sample's information on the state (per sample: which
    sensors are used, and the extra uncertainty of a motion-compensated sample)."""

    def __init__(self, array: ArrayCalibration, noise_scale: float = 1.0) -> None:
        self.array = array
        self.noise_scale = float(noise_scale)
        self.sensors = np.ascontiguousarray(array.positions_W)
        self.vectors = np.ascontiguousarray(array.vectors_W)
        self.offsets = array.offsets_T
        self.R_z = array.noise_cov(noise_scale)
        #: ``L^-1`` with ``L L^T = R_z`` (Cholesky): ``L^-1 r`` is a sample's whitened residual
        self.whitener = np.linalg.inv(np.linalg.cholesky(self.R_z))
        Li = self.whitener
        self.precision = Li.T @ Li  #: ``R_z^-1``
        #: per-reading standard deviation (T) the bad-sensor screen judges a reading by: the
        #: background's near-projection left out (a reading's departure from its prediction at
        #: the field's physical size)
        self.sd = np.sqrt(np.diag(array.noise_cov(noise_scale, background=False)))

    def predict(self, R: np.ndarray, p: np.ndarray, levers: np.ndarray, axes: np.ndarray
                ) -> np.ndarray:
        """(n, K) the readings of n samples; ``R`` (3, 3) or (n, 3, 3), ``p`` (3,) or (n, 3),
        ``levers`` and ``axes`` (n, 3) in the body frame."""
        p_W, m_W = self._magnet(R, p, levers, axes)
        h, _ = field_along(p_W, m_W, self.sensors, self.vectors, self.array.magnet)
        return h + self.offsets

    def linearize(self, R: np.ndarray, p: np.ndarray, levers: np.ndarray, axes: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(h (n, K), H (n, K, 6), G (n, K, 6))``: the readings, their Jacobian w.r.t.
        ``[dtheta_B, dp_W]``, and w.r.t. the magnet's position in W and its axis turned by
        ``dtheta_j`` (along ``R (e_j x b)``, j = 1..3; ``sum_j d_j d_j^T`` is the projector onto
        the axis' tangent plane, so ``va G_u G_u^T`` is an isotropic axis variance ``va``)."""
        Rn = np.broadcast_to(R, (len(levers), 3, 3))
        p_W, m_W = self._magnet(Rn, p, levers, axes)
        # the directions -R [b]x e_j = R (e_j x b): the axis turned by dtheta_j
        eb = hat_batch(np.asarray(axes))  # row j: e_j x b (the hat is antisymmetric)
        dirs = eb @ Rn.transpose(0, 2, 1)  # (n, j, 3): R (e_j x b)
        h, der = field_along(p_W, m_W, self.sensors, self.vectors, self.array.magnet,
                             (dirs[:, 0], dirs[:, 1], dirs[:, 2]))
        h += self.offsets
        Gp = der[:, :3].transpose(0, 2, 1)  # (n, K, 3)
        Gu = der[:, 3:].transpose(0, 2, 1)  # (n, K, 3) along R (e_j x b)
        n, k = h.shape
        H = np.empty((n, k, 6))
        Rl = np.einsum("nij,nj->ni", Rn, levers)
        # dp_WM/d dtheta = -R [l]x = -[R l]x R
        H[:, :, :3] = Gu - (Gp @ hat_batch(Rl)) @ Rn
        H[:, :, 3:] = Gp
        return h, H, np.concatenate([Gp, Gu], axis=2)

    @staticmethod
    def _magnet(R: np.ndarray, p: np.ndarray, levers: np.ndarray, axes: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        R = np.asarray(R, dtype=np.float64)
        if R.ndim == 2:
            p_W = np.asarray(p, dtype=np.float64) + np.asarray(levers) @ R.T
            m_W = np.asarray(axes) @ R.T
        else:
            p_W = np.asarray(p, dtype=np.float64) + np.einsum("nij,nj->ni", R, levers)
            m_W = np.einsum("nij,nj->ni", R, axes)
        m_W = m_W / np.sqrt(np.sum(m_W * m_W, axis=1, keepdims=True))
        return p_W, m_W

    def information(self, y: np.ndarray, H: np.ndarray, G: np.ndarray | None,
                    dropped: np.ndarray | None, vp: float = 0.0, va: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray, float]:
        """``(H^T W H, H^T W y, y^T W y)`` of one sample, ``W`` the inverse of its readings'
        noise: ``R_z`` without the ``dropped`` sensors (boolean mask, None: none; their rows
        of ``y`` and ``H`` must be 0) plus the extra pose variance of its compensation,
        ``G diag(vp I3, va I3) G^T`` (``G`` from :meth:`linearize`; ``vp = va = 0``: none).
        :meth:`information_batch` is the same for samples without dropped sensors.

        Without materialising ``W`` per sample: the dropped sensors leave the precision's
        Schur complement ``Lam - Lam[:, D] Lam_DD^-1 Lam[D, :]`` (``Lam = R_z^-1``, precomputed),
        the extra variance a Woodbury correction of rank 6; every product is 64 x 7 or smaller,
        so nothing here starts BLAS threads."""
        if dropped is None or not dropped.any():
            A, b, c = self.information_batch(y[None], H[None], None if G is None else G[None],
                                             np.array([vp]), np.array([va]))
            return A[0], b[0], float(c[0])
        X = np.column_stack([y, H])  # (K, 7)
        lam = self.precision
        D = np.flatnonzero(dropped)
        LD = lam[:, D]
        M = lam @ X
        M -= LD @ np.linalg.solve(lam[np.ix_(D, D)], M[D])  # the Schur complement
        M[D] = 0.0
        info = X.T @ M
        if G is not None and (vp > 0.0 or va > 0.0):
            # (R + G V G^T)^-1 = W - W G (V^-1 + G^T W G)^-1 G^T W
            G = np.where(dropped[:, None], 0.0, G)
            WG = lam @ G
            WG -= LD @ np.linalg.solve(lam[np.ix_(D, D)], WG[D])
            WG[D] = 0.0
            info = info - self._woodbury((X.T @ WG)[None], (G.T @ WG)[None], np.array([vp]),
                                         np.array([va]))[0]
        return info[1:, 1:], info[1:, 0], float(info[0, 0])

    def information_batch(self, y: np.ndarray, H: np.ndarray, G: np.ndarray | None,
                          vp: np.ndarray, va: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`information` of n samples with every sensor used, stacked: ``y`` (n, K),
        ``H`` (n, K, m: the pose's 6 columns, and those of any state a fuser adds) and ``G``
        (n, K, 6), ``vp`` and ``va`` (n,); ``(A (n, m, m), b (n, m), c (n,))`` in a few
        stacked products (a frame's samples cost about what one does)."""
        extra = (vp > 0.0) | (va > 0.0)
        if G is None or not extra.any():
            X = np.concatenate([y[:, :, None], H], axis=2)  # (n, K, 1 + m)
            info = X.transpose(0, 2, 1) @ (self.precision @ X)
        else:
            if not extra.all():  # a zero variance is no correction
                G = np.where(extra[:, None, None], G, 0.0)
            # one product gives X^T W X, X^T W G and G^T W G
            m = 1 + H.shape[2]
            XG = np.concatenate([y[:, :, None], H, G], axis=2)  # (n, K, m + 6)
            Q = XG.transpose(0, 2, 1) @ (self.precision @ XG)
            info = Q[:, :m, :m] - self._woodbury(Q[:, :m, m:], Q[:, m:, m:], vp, va)
        return info[:, 1:, 1:], info[:, 1:, 0], info[:, 0, 0]

    @staticmethod
    def _woodbury(T: np.ndarray, GWG: np.ndarray, vp: np.ndarray, va: np.ndarray) -> np.ndarray:
        """``T (V^-1 + G^T W G)^-1 T^T`` (n, m, m), ``T = X^T W G`` (n, m, 6), ``V = diag(vp
        I3, va I3)``: what the extra pose variance takes off ``X^T W X`` (``(R + G V G^T)^-1 =
        W - W G (V^-1 + G^T W G)^-1 G^T W``)."""
        S = GWG.copy()
        S[:, _D3, _D3] += (1.0 / np.maximum(vp, 1e-300))[:, None]
        S[:, _D3 + 3, _D3 + 3] += (1.0 / np.maximum(va, 1e-300))[:, None]
        return T @ np.linalg.solve(S, T.transpose(0, 2, 1))
