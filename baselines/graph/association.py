"""Magnetic samples attached to frames, with EVO's motion compensated in the body frame.

A magnetic sample at camera time ``t_s`` (via the calibrated clock) lies between frames ``k-1``
and ``k`` (``beta = (t_s - t_{k-1}) / (t_k - t_{k-1})``). It is attached to a frame ``j`` with
the EVO motion between ``t_j`` and ``t_s`` compensated *in the body frame*:
``T_WB(t_s) = X(j) D`` with ``D = dT_k^beta`` (j = k-1) or ``D = dT_k^-1 dT_k^beta`` (j = k),
interpolated on SO(3) x R^3, so ``p_WM = X(j) (D p_BM)``: a lever arm ``l_B = t_D + R_D p_BM``
and a body axis ``b_B = R_D m_B``. The compensation is exact up to EVO noise and needs no
velocity state. :class:`~baselines.graph.config.MagAssociation` picks ``j``: the next frame
(causal, default), the nearer frame, or both with the information split as ``(1 - beta, beta)``
(interpolation).

Two forms of the same equations: :func:`associate_magnetic` over whole arrays (the graph's
inputs, :func:`baselines.graph.inputs.graph_inputs`) and :class:`_StreamAssociation`, one sample
at a time on gtsam's C++ types, for :class:`baselines.graph.stream.GraphISAM2Stream`.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from .config import MagAssociation


@dataclass(frozen=True, eq=False)
class _MagFactor:
    """One magnetic factor pair on X(frame) (its fields: those of
    :class:`baselines.graph.inputs.GraphInputs`)."""

    frame: int
    p_W: np.ndarray
    m_W: np.ndarray
    lever_B: np.ndarray
    axis_B: np.ndarray
    weight: float
    t: float = math.nan  #: camera time of the sample (for a take-back)


def _compensation(beta: np.ndarray, to_next: np.ndarray, rotvec: np.ndarray, trans: np.ndarray,
                  p_BM: np.ndarray, m_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lever arms and body axes of samples at fraction ``beta`` of increments (rotvec, trans).

    ``P = (Exp(beta w), beta t)`` is the pose at the sample relative to frame k-1; relative to
    frame k it is ``D = dT^-1 P = (Exp(-(1 - beta) w), -(1 - beta) R^T t)``. Returns
    ``l_B = t_D + R_D p_BM`` and ``b_B = R_D m_B``, each (K, 3).
    """
    beta = np.asarray(beta, dtype=np.float64)
    if beta.size == 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    c = np.where(to_next, beta - 1.0, beta)  # rotation fraction: beta (to k-1) or beta - 1 (to k)
    R_D = Rotation.from_rotvec(c[:, None] * rotvec)
    R_inc_T = Rotation.from_rotvec(-rotvec)
    t_prev = beta[:, None] * trans
    t_next = (beta - 1.0)[:, None] * R_inc_T.apply(trans)
    t_D = np.where(to_next[:, None], t_next, t_prev)
    return t_D + R_D.apply(p_BM), R_D.apply(m_B)


def associate_magnetic(t_frames: np.ndarray, inc_rotvec: np.ndarray, inc_trans_m: np.ndarray,
                       t_samples: np.ndarray, p_BM: np.ndarray, m_B: np.ndarray,
                       association: MagAssociation, max_lead_s: float) -> dict[str, np.ndarray]:
    """Attach magnetic samples (camera-clock times) to frames, with EVO motion compensation.

    Returns arrays ``sample`` (index into ``t_samples``), ``frame``, ``release``, ``lever_B``,
    ``axis_B``, ``weight`` in release order. See the module docstring for the equations.
    """
    t_frames = np.asarray(t_frames, dtype=np.float64)
    t_s = np.asarray(t_samples, dtype=np.float64)
    n = len(t_frames)
    k = np.searchsorted(t_frames, t_s, side="left")  # first frame with t_k >= t_s
    lead = (k == 0) & (t_frames[0] - t_s <= max_lead_s) if n else np.zeros(len(t_s), bool)
    inside = (k > 0) & (k < n)
    idx_lead = np.flatnonzero(lead)
    idx_in = np.flatnonzero(inside)
    kk = k[idx_in]
    beta = (t_s[idx_in] - t_frames[kk - 1]) / (t_frames[kk] - t_frames[kk - 1])
    rv, tr = inc_rotvec[kk], inc_trans_m[kk]
    parts: list[tuple[np.ndarray, ...]] = []
    # (sample, frame, release, to_next, beta, weight, rotvec, trans)
    if association is MagAssociation.NEXT_FRAME:
        parts.append((idx_in, kk, kk, np.ones(len(kk), bool), beta, np.ones(len(kk)), rv, tr))
    elif association is MagAssociation.NEAREST:
        nxt = beta >= 0.5
        parts.append((idx_in, np.where(nxt, kk, kk - 1), kk, nxt, beta, np.ones(len(kk)), rv, tr))
    else:  # INTERPOLATE: both bracketing frames, information (1 - beta) and beta
        prev_ok = beta < 1.0
        parts.append((idx_in[prev_ok], kk[prev_ok] - 1, kk[prev_ok],
                      np.zeros(int(prev_ok.sum()), bool), beta[prev_ok], 1.0 - beta[prev_ok],
                      rv[prev_ok], tr[prev_ok]))
        next_ok = beta > 0.0
        parts.append((idx_in[next_ok], kk[next_ok], kk[next_ok], np.ones(int(next_ok.sum()), bool),
                      beta[next_ok], beta[next_ok], rv[next_ok], tr[next_ok]))
    z = np.zeros((len(idx_lead), 3))
    parts.append((idx_lead, np.zeros(len(idx_lead), int), np.zeros(len(idx_lead), int),
                  np.ones(len(idx_lead), bool), np.ones(len(idx_lead)), np.ones(len(idx_lead)),
                  z, z))
    cat = [np.concatenate([p[i] for p in parts]) for i in range(8)]
    sample, frame, release, to_next, b, weight, rvs, trs = cat
    lever, axis = _compensation(b, to_next.astype(bool), rvs.reshape(-1, 3), trs.reshape(-1, 3),
                                p_BM, m_B)
    order = np.lexsort((frame, sample))  # by sample time, then frame (interpolation pairs)
    return {"sample": sample[order].astype(int), "frame": frame[order].astype(int),
            "release": release[order].astype(int), "lever_B": lever[order],
            "axis_B": axis[order], "weight": weight[order]}


class _StreamAssociation:
    """:func:`associate_magnetic` one sample at a time, as the frames arrive (a stream).

    :meth:`frame` records each frame's camera time and increment; :meth:`attach` attaches a
    sample to its own bracket of frames (t_{k-1}, t_k], which for a late sample (its camera
    time before the newest frame's predecessor) is an old one.
    """

    def __init__(self, p_BM: np.ndarray, m_B: np.ndarray, association: MagAssociation,
                 max_lead_s: float) -> None:
        self._p_BM = p_BM
        self._m_B = m_B
        self._association = association
        self._max_lead_s = max_lead_s
        self._times: list[float] = []  # every frame's camera time (for late samples)
        self._incs: list[tuple[np.ndarray, np.ndarray]] = []  # every frame's increment

    def frame(self, t_i: float, rv: np.ndarray, tr: np.ndarray) -> None:
        """The next frame: its camera time and its increment (rotation vector, translation)."""
        self._times.append(t_i)
        self._incs.append((rv, tr))

    def attach(self, t_s: float, p_W: np.ndarray, m_W: np.ndarray) -> list[_MagFactor]:
        """The factors of one sample (camera time ``t_s``) on the frames so far."""
        out: list[_MagFactor] = []
        assoc = self._association
        k = bisect.bisect_left(self._times, t_s)  # first frame with t_k >= t_s
        if k == 0:  # before the first frame: attach uncompensated, or drop
            if self._times[0] - t_s <= self._max_lead_s:
                out.append(self._factor(0, 1.0, True, np.zeros(3), np.zeros(3), p_W, m_W, 1.0,
                                        t_s))
            return out
        t_a, t_b = self._times[k - 1], self._times[k]
        beta = (t_s - t_a) / (t_b - t_a)
        w, t = self._incs[k]
        if assoc is MagAssociation.NEXT_FRAME:
            out.append(self._factor(k, beta, True, w, t, p_W, m_W, 1.0, t_s))
        elif assoc is MagAssociation.NEAREST:
            nxt = beta >= 0.5
            out.append(self._factor(k if nxt else k - 1, beta, nxt, w, t, p_W, m_W, 1.0, t_s))
        else:  # INTERPOLATE: (1 - beta) on X(k-1), beta on X(k); ordered prev, next
            if beta < 1.0:
                out.append(self._factor(k - 1, beta, False, w, t, p_W, m_W, 1.0 - beta, t_s))
            out.append(self._factor(k, beta, True, w, t, p_W, m_W, beta, t_s))
        return out

    def _factor(self, frame: int, beta: float, to_next: bool, rv: np.ndarray, tr: np.ndarray,
                p_W: np.ndarray, m_W: np.ndarray, weight: float, t_s: float) -> _MagFactor:
        """One sample's factor; the same equations as :func:`_compensation`, with gtsam."""
        if to_next:  # D = (Exp(-(1 - beta) w), -(1 - beta) R^T t)
            R_D = gtsam.Rot3.Expmap((beta - 1.0) * rv)
            t_D = (beta - 1.0) * gtsam.Rot3.Expmap(-rv).rotate(tr)
        else:  # D = (Exp(beta w), beta t)
            R_D = gtsam.Rot3.Expmap(beta * rv)
            t_D = beta * tr
        return _MagFactor(frame, p_W, m_W, t_D + R_D.rotate(self._p_BM), R_D.rotate(self._m_B),
                          weight, t_s)
