"""EVO's drift in the tight graph: each EVO increment's factor also carries the translation bias
of its block of frames, a random walk in the image travel
(:class:`~baselines.calibration.evo_steps.EvoDrift`).

Increment ``k`` (frame ``a = k - 1`` to ``b = k``, measured ``(R_m, t_m)`` in the body frame of
``a``) with the bias ``beta`` of its block and its image travel ``l``:

    e_r = Log(R_b^T R_a R_m)          e_t = t_m - R_a^T (p_b - p_a) - l beta

(a visual odometry's error model, the simulator's among them: ``t_m = t_rel + l beta +
noise``), whitened by the increment's own sigmas. Only the translation drifts here: EVO's
rotation bias (1-3 deg per metre of travel on the benchmark's cameras, 2e-3 deg a frame) is a
few per cent of its per-frame noise, too little for the training residuals to fit, and modelled
with its fit it made the rotation worse (docs/conventions.md, "The tight graph's EVO noise").
Jacobians in gtsam's ``Pose3`` tangent (``T Exp([omega, v])``, the translation's perturbation
``R v``):

    d e_r / d omega_a = Jr^-1(e) R_m^T        d e_r / d omega_b = -Jr^-1(e) Q^T
    d e_t / d omega_a = -[q]_x                 d e_t / d v_a = I
    d e_t / d v_b = -R_a^T R_b                 d e_t / d beta = -l I

(``Q = R_b^T R_a R_m``, ``q = R_a^T (p_b - p_a)``), with ``Jr^-1(e) = I + [e]_x / 2`` (``|e|``
is EVO's noise, 1e-4 rad: the next term is 1e-9).
As the magnetic factors (:class:`baselines.tight.graph._Batch`), every factor is evaluated at
once at a new set of values, and each callback looks its own up. The bias is one 3-vector per
``block`` frames (constant inside a block: its walk over a block is a few per cent of its
spread), a prior on the first block and a random walk between blocks.
"""

from __future__ import annotations

import math
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, X

from ..calibration.evo_steps import EvoDrift, image_travel

__all__ = ["DriftFactors", "drift_factors"]


def _skew(v: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 3, 3) cross-product matrices."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], -2)


def _log_so3(Q: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices -> (n, 3) rotation vectors (angles below pi)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(Q).as_rotvec()


class DriftFactors:
    """The EVO factors with drift of one graph: their data, and every factor's whitened error
    and Jacobians at the last values seen."""

    def __init__(self, frames: np.ndarray, blocks: np.ndarray, R_m: np.ndarray,
                 t_m: np.ndarray, travel: np.ndarray, sigma_r: np.ndarray,
                 sigma_t: np.ndarray) -> None:
        self.frames = frames  # (N,) frame b of each increment (a = b - 1)
        self.blocks = blocks  # (N,) its bias block
        self.R_m, self.t_m, self.l = R_m, t_m, travel
        self.w = 1.0 / np.concatenate([np.repeat(sigma_r[:, None], 3, 1),
                                       np.repeat(sigma_t[:, None], 3, 1)], axis=1)  # (N, 6)
        self.key: np.ndarray | None = None  # (N, 6) both poses' translations, as evaluated
        self.e: np.ndarray | None = None
        self.J: np.ndarray | None = None  # (N, 6, 15): [X(a), X(b), B(block)]
        self.evaluations = 0
        self.seconds = 0.0

    def at(self, j: int, pa: gtsam.Pose3, pb: gtsam.Pose3, values: gtsam.Values,
           jacobian: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Factor ``j``'s whitened error (and Jacobian) at poses ``pa``, ``pb``, evaluating
        every factor at ``values`` first when the cache was computed elsewhere."""
        ta, tb = pa.translation(), pb.translation()
        # keyed on both poses' translations, bit for bit, as the magnetic factors are (a
        # Levenberg-Marquardt step that moves the bias alone is not one a dense solve makes)
        k = None if self.key is None else self.key[j]
        if (k is None or ta[0] != k[0] or ta[1] != k[1] or ta[2] != k[2] or tb[0] != k[3]
                or tb[1] != k[4] or tb[2] != k[5]):
            self._evaluate(values)
        assert self.e is not None and self.J is not None
        return self.e[j], (self.J[j] if jacobian else None)

    def _evaluate(self, values: gtsam.Values) -> None:
        """Every factor's error and Jacobian at ``values`` (the Jacobian even for an error
        alone: Levenberg-Marquardt linearizes where it accepted the error)."""
        t0 = time.perf_counter()
        poses = gtsam.utilities.extractPose3(values)
        biases = gtsam.utilities.extractVectors(values, "b").reshape(-1, 3)
        fb = self.frames
        Ra = poses[fb - 1, :9].reshape(-1, 3, 3)
        Rb = poses[fb, :9].reshape(-1, 3, 3)
        pa, pb = poses[fb - 1, 9:12], poses[fb, 9:12]
        beta = biases[self.blocks]
        Q = np.swapaxes(Rb, 1, 2) @ Ra @ self.R_m
        er = _log_so3(Q)
        q = np.einsum("nji,nj->ni", Ra, pb - pa)
        et = self.t_m - q - self.l[:, None] * beta
        r = np.concatenate([er, et], axis=1)
        self.e = r * self.w
        Jinv = np.eye(3)[None] + 0.5 * _skew(er)
        J = np.zeros((len(fb), 6, 15))
        J[:, :3, 0:3] = Jinv @ np.swapaxes(self.R_m, 1, 2)
        J[:, :3, 6:9] = -Jinv @ np.swapaxes(Q, 1, 2)
        J[:, 3:, 0:3] = -_skew(q)
        J[:, 3:, 3:6] = np.eye(3)[None]
        J[:, 3:, 9:12] = -np.swapaxes(Ra, 1, 2) @ Rb
        J[:, 3:, 12:15] = -self.l[:, None, None] * np.eye(3)[None]
        self.J = J * self.w[:, :, None]
        self.key = np.concatenate([pa, pb], axis=1)
        self.evaluations += 1
        self.seconds += time.perf_counter() - t0


def drift_factors(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, inp: object,
                  increments: np.ndarray, sigma_r: np.ndarray, sigma_t: np.ndarray,
                  drift: EvoDrift, camera: str, block: int,
                  noise: gtsam.noiseModel.Base | None = None,
                  start: gtsam.Values | None = None) -> DriftFactors:
    """Add to ``graph`` (and its bias variables to ``values``: zero, or where ``start`` has
    them) the EVO factors with drift of the frames ``increments`` (EVO's own increment into
    each, from ``inp``'s ``inc_rotvec`` / ``inc_trans_m``; sigmas per frame), a bias per
    ``block`` frames, its prior and walk of ``camera``'s ``drift``. ``noise``: the factors'
    unit noise (robust or not)."""
    from scipy.spatial.transform import Rotation

    fb = np.asarray(increments, dtype=np.int64)
    n = len(inp.t)  # type: ignore[attr-defined]
    nblocks = max(1, -(-n // block))
    rv = np.asarray(inp.inc_rotvec)[fb]  # type: ignore[attr-defined]
    tr = np.asarray(inp.inc_trans_m)[fb]  # type: ignore[attr-defined]
    travel = image_travel(rv, tr, drift.depth_m)
    blocks = fb // block
    df = DriftFactors(fb, blocks, Rotation.from_rotvec(rv).as_matrix(), tr, travel,
                      np.asarray(sigma_r)[fb], np.asarray(sigma_t)[fb])
    for j in range(nblocks):
        values.insert(B(j), start.atVector(B(j)) if start is not None and start.exists(B(j))
                      else np.zeros(3))
    w = drift.of(camera)
    graph.add(gtsam.PriorFactorVector(B(0), np.zeros(3),
                                      gtsam.noiseModel.Isotropic.Sigma(3, w.prior)))
    # the walk from block j - 1 to j over block j's travel (at least a still camera's)
    per_block = np.bincount(blocks, weights=travel, minlength=nblocks)
    for j in range(1, nblocks):
        L = math.sqrt(max(float(per_block[j]), 1e-6))
        graph.add(gtsam.BetweenFactorVector(B(j - 1), B(j), np.zeros(3),
                                            gtsam.noiseModel.Isotropic.Sigma(3, L * w.walk)))
    unit = noise if noise is not None else gtsam.noiseModel.Unit.Create(6)
    for j, (f, bl) in enumerate(zip(fb.tolist(), blocks.tolist(), strict=True)):
        graph.add(_factor(unit, df, j, f, bl))
    return df


def _factor(noise: gtsam.noiseModel.Base, df: DriftFactors, j: int, frame: int, block: int
            ) -> gtsam.CustomFactor:
    ka, kb, kc = X(frame - 1), X(frame), B(block)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list[np.ndarray] | None
              ) -> np.ndarray:
        e, J = df.at(j, v.atPose3(ka), v.atPose3(kb), v, H is not None)
        if H is not None:
            assert J is not None
            H[0], H[1], H[2] = J[:, 0:6], J[:, 6:12], J[:, 12:15]
        return e

    return gtsam.CustomFactor(noise, [ka, kb, kc], error)
