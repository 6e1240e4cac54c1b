"""The factors (all built-in gtsam C++ factors) and their noise models, shared by the batch and
incremental solvers: EVO between-factors, the bridge across tracking losses, the span from the
last trusted frame, the magnetic position and axis factors, the prior; and the conversions
between gtsam's poses and the project's.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from fusionlab.errors import MethodError
from fusionlab.geometry import Pose, axis_to_rotation

from ..calibration.types import Calibration
from .association import _MagFactor
from .config import GraphConfig, LossBridge, RobustKernel
from .inputs import _Frame


def _pose3(rotvec: np.ndarray, trans: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3.Expmap(np.asarray(rotvec, dtype=np.float64)),
                       np.asarray(trans, dtype=np.float64))


def _pose3_from(p: Pose) -> gtsam.Pose3:
    return gtsam.Pose3(gtsam.Rot3(p.rotation.as_matrix()), np.asarray(p.translation, float))


def _robust(kernel: RobustKernel, k: float, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
    if kernel is RobustKernel.NONE:
        return base
    m = {RobustKernel.HUBER: gtsam.noiseModel.mEstimator.Huber,
         RobustKernel.CAUCHY: gtsam.noiseModel.mEstimator.Cauchy,
         RobustKernel.TUKEY: gtsam.noiseModel.mEstimator.Tukey}[kernel]
    return gtsam.noiseModel.Robust.Create(m.Create(k), base)


def _diag6(s_rot: float, s_trans: float) -> gtsam.noiseModel.Diagonal:
    """Pose3 tangent order is (rotation, translation)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.array([s_rot] * 3 + [s_trans] * 3))


class _Factors:
    """Noise models and factor construction, shared by the batch and incremental solvers."""

    def __init__(self, config: GraphConfig, calib: Calibration) -> None:
        c, nm = config, calib.noise
        self.config = config
        self.calib = calib
        self._evo_sig = c.evo_sigmas(nm)
        self.evo = self.evo_noise(_diag6(*self._evo_sig))
        self.sig_pos = nm.mag_pos_m * c.mag_pos_sigma_scale
        self.sig_axis = nm.mag_axis_rad * c.mag_axis_sigma_scale
        self._mag: dict[float, tuple[gtsam.noiseModel.Base, gtsam.noiseModel.Base]] = {}
        self._bridge: dict[float, gtsam.noiseModel.Base] = {}

    def evo_noise(self, base: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        """An EVO increment's noise model: ``base``, robust when ``robust_evo``."""
        c = self.config
        return _robust(c.robust, c.robust_k, base) if c.robust_evo else base

    def span(self, fr: _Frame) -> gtsam.BetweenFactorPose3 | None:
        """EVO's increment from the last trusted frame, X(a) -> X(b), across a tracking loss
        or a wrong match: EVO's noise over the frames spanned (plus the relocalization error
        across a loss), Huber-robust (a wrong relocalization)."""
        if fr.span is None:
            return None
        a, rv, tr, _ = fr.span
        model = self.span_model(fr.span, max(fr.i - a, 1))
        return gtsam.BetweenFactorPose3(X(a), X(fr.i), _pose3(rv, tr), model)

    def span_model(self, span: tuple[int, np.ndarray, np.ndarray, bool], k: int
                   ) -> gtsam.noiseModel.Base:
        """Noise of a span over k frames (EVO's per-frame noise times sqrt(k), plus the
        relocalization error across a loss), Huber-robust."""
        s_rot, s_tr = self.span_sigmas(span, k)
        return _robust(self.span_kernel, self.config.robust_k, _diag6(s_rot, s_tr))

    @property
    def span_kernel(self) -> RobustKernel:
        """A span's robust kernel: the configured one, Huber when none is (a wrong
        relocalization)."""
        c = self.config
        return RobustKernel.HUBER if c.robust is RobustKernel.NONE else c.robust

    def span_sigmas(self, span: tuple[int, np.ndarray, np.ndarray, bool], k: int
                    ) -> tuple[float, float]:
        """1-sigma (rotation, translation) of a span over k frames (:meth:`span_model`)."""
        c = self.config
        lost = span[3]
        return (math.hypot(self._evo_sig[0] * math.sqrt(k), c.reloc_rot_sigma_rad * lost),
                math.hypot(self._evo_sig[1] * math.sqrt(k), c.reloc_trans_sigma_m * lost))

    @property
    def evo_sigmas(self) -> tuple[float, float]:
        """1-sigma (rotation, translation) of one EVO increment."""
        return self._evo_sig

    def bridge_sigmas(self, dt: float) -> tuple[float, float]:
        """1-sigma (rotation, translation) of a bridge over ``dt`` s: a random walk."""
        c = self.config
        return c.bridge_rate_rad_s * dt, c.bridge_speed_m_s * dt

    def _mag_models(self, w: float) -> tuple[gtsam.noiseModel.Base, gtsam.noiseModel.Base]:
        if w not in self._mag:
            c = self.config
            f = 1.0 / math.sqrt(w)  # a weight-w share of one sample's information: sigma/sqrt(w)
            self._mag[w] = (
                _robust(c.robust, c.robust_k,
                        gtsam.noiseModel.Isotropic.Sigma(3, self.sig_pos * f)),
                _robust(c.robust, c.robust_k,
                        gtsam.noiseModel.Isotropic.Sigma(2, self.sig_axis * f)))
        return self._mag[w]

    def odometry(self, fr: _Frame, last: _Frame | None, bridge: gtsam.Pose3 | None = None
                 ) -> tuple[gtsam.BetweenFactorPose3, gtsam.Pose3]:
        """The factor between X(i-1) and X(i), and the increment that predicts X(i).
        ``bridge``: the motion a bridge factor assumes (default: the config's)."""
        i = fr.i
        if fr.inc_valid:
            dT = _pose3(fr.rotvec, fr.trans)
            return gtsam.BetweenFactorPose3(X(i - 1), X(i), dT, self.evo), dT
        c = self.config
        key = round(fr.dt, 9)
        if key not in self._bridge:  # sigma = rate * dt: a random walk across the loss
            self._bridge[key] = _diag6(*self.bridge_sigmas(fr.dt))
        if bridge is not None:
            dT = bridge
        elif c.bridge is LossBridge.LAST_INCREMENT and last is not None:
            dT = _pose3(last.rotvec, last.trans)
        else:
            dT = gtsam.Pose3()
        return gtsam.BetweenFactorPose3(X(i - 1), X(i), dT, self._bridge[key]), dT

    def add_magnetic(self, graph: gtsam.NonlinearFactorGraph, f: _MagFactor) -> None:
        pos_model, axis_model = self._mag_models(f.weight)
        key = X(f.frame)
        if self.config.use_mag_position:  # e = p_WB + R_WB l_B - p_WM
            graph.add(gtsam.GPSFactorArm(key, f.p_W, f.lever_B, pos_model))
        if self.config.use_mag_axis:  # zero when R_WB b_B = m_W
            graph.add(gtsam.AttitudeFactorPose3(key, gtsam.Unit3(f.m_W), axis_model,
                                                gtsam.Unit3(f.axis_B)))

    def prior(self, initial_pose: Pose | None, first: _MagFactor | None
              ) -> tuple[gtsam.PriorFactorPose3, gtsam.Pose3]:
        """Prior on X(0): tight at ``initial_pose``, else loose from the first magnetic factor."""
        c = self.config
        if initial_pose is not None:
            if not initial_pose.single:
                raise MethodError("initial_pose must be a single pose")
            pose = _pose3_from(initial_pose)
            return (gtsam.PriorFactorPose3(X(0), pose, _diag6(c.prior_rot_rad, c.prior_trans_m)),
                    pose)
        if first is None:
            raise MethodError("no initial pose and no magnetic sample to start from")
        calib = self.calib
        # R0 m_B = m_W with zero roll: R0 = A(m_W) A(m_B)^-1, A(a) the minimal z -> a rotation
        A_B = axis_to_rotation(calib.m_B)[0]
        R0 = axis_to_rotation(first.m_W)[0] * A_B.inv()
        p0 = first.p_W - R0.apply(calib.p_BM_m)
        U = A_B.as_matrix()  # a body-frame basis whose third column is m_B (the roll axis)
        cov = np.zeros((6, 6))
        cov[:3, :3] = U @ np.diag([c.free_prior_tilt_rad ** 2, c.free_prior_tilt_rad ** 2,
                                   c.free_prior_roll_rad ** 2]) @ U.T
        cov[3:, 3:] = np.eye(3) * c.free_prior_trans_m ** 2
        pose = gtsam.Pose3(gtsam.Rot3(R0.as_matrix()), p0)
        return gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Gaussian.Covariance(cov)), pose


def _poses_from_values(values: gtsam.Values, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(R (n, 3, 3), p (n, 3)) of X(0..n-1) from a Values holding exactly those poses."""
    a = gtsam.utilities.extractPose3(values)  # rows: R row-major (9), t (3), in key order
    if a.shape[0] != n:
        raise MethodError(f"graph solution holds {a.shape[0]} poses, expected {n}")
    return a[:, :9].reshape(n, 3, 3), a[:, 9:12]
