"""A magnetic clock from motion: cross-correlation of motion profiles, and the robust clock fit.

The coarse offset (:func:`estimate_clock_xcorr`): motion profiles resampled on a common 100 Hz
grid and cross-correlated (``scipy.signal.correlate``, masked and normalized so gaps and
tracking losses drop out; parabolic peak interpolation). The default profile is the magnet's
position and axis after a rigid pre-alignment; speed and axis rate (frame-invariant) and
velocities are options (:class:`~baselines.calibration.config.ProfileKind`). The fine clock
(:func:`_fit_clock`): offset and drift minimising robust residuals (IRLS) with a Gaussian prior
on the drift; the training fit (``magnetic``) and the online refinement (``online``) both use
it. The clock maps ``t_cam = (t_mag - t0) / (1 + d)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.optimize import least_squares
from scipy.signal import correlate, correlation_lags
from scipy.spatial.transform import Rotation

from fusionlab.geometry import Pose

from .config import ClockSearchConfig, ProfileKind, RobustLoss
from .robust import _irls_weights
from .types import ClockModel

__all__ = ["ClockEstimate", "ClockResidual", "estimate_clock_xcorr"]


@dataclass(frozen=True)
class ClockEstimate:
    """A clock and how it was found."""

    clock: ClockModel
    coarse_offset_s: float  #: the cross-correlation peak (effective offset over the overlap)
    peak_ncc: float  #: height of the normalized cross-correlation peak (1 = identical shapes)
    n_windows: int = 0  #: rigid-alignment windows of the least-squares refinement (0: none)
    residual_pos_m: float = float("nan")  #: robust sigma of the refinement's position residual

    def to_dict(self) -> dict[str, float]:
        return {"offset_s": self.clock.offset_s, "drift": self.clock.drift,
                "coarse_offset_s": self.coarse_offset_s, "peak_ncc": self.peak_ncc,
                "n_windows": self.n_windows, "residual_pos_m": self.residual_pos_m}


@dataclass(eq=False)
class _Track:
    """The magnet's position and axis on the camera clock, in tracking segments [a, b)."""

    t: np.ndarray
    P: np.ndarray
    M: np.ndarray
    segments: list[tuple[int, int]]

    def __post_init__(self) -> None:
        self.segments = [(a, b) for a, b in self.segments if b - a >= 4]
        self._splines = [(CubicSpline(self.t[a:b], self.P[a:b], axis=0),
                          CubicSpline(self.t[a:b], self.M[a:b], axis=0))
                         for a, b in self.segments]
        self.t0 = np.array([self.t[a] for a, _ in self.segments])
        self.t1 = np.array([self.t[b - 1] for _, b in self.segments])

    def segment_of(self, tq: np.ndarray, margin_s: float = 0.0) -> np.ndarray:
        """Index of the segment holding each time (-1: in a gap or within ``margin_s`` of one)."""
        k = np.searchsorted(self.t0, tq, side="right") - 1
        kk = np.clip(k, 0, max(len(self.t0) - 1, 0))
        ok = (k >= 0) & (tq >= self.t0[kk] + margin_s) & (tq <= self.t1[kk] - margin_s)
        return np.where(ok, k, -1)

    def at(self, tq: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Position and unit axis at ``tq`` from segment ``seg`` (clamped into it)."""
        P = np.zeros((len(tq), 3))
        M = np.zeros((len(tq), 3))
        for k in np.unique(seg[seg >= 0]):
            sel = seg == k
            tc = np.clip(tq[sel], self.t0[k], self.t1[k])
            sp, sm = self._splines[k]
            P[sel] = sp(tc)
            M[sel] = sm(tc)
        n = np.linalg.norm(M, axis=1, keepdims=True)
        return P, M / np.where(n > 0, n, 1.0)


def _wahba(P: np.ndarray, M: np.ndarray, p: np.ndarray, m: np.ndarray, w_p: float,
           w_m: float) -> Pose:
    """Rigid T minimising w_p sum|T P - p|^2 + w_m sum|R M - m|^2 (centred Kabsch + axes)."""
    mu_P, mu_p = P.mean(axis=0), p.mean(axis=0)
    a = np.concatenate([p - mu_p, m])
    b = np.concatenate([P - mu_P, M])
    w = np.concatenate([np.full(len(p), w_p), np.full(len(m), w_m)])
    R, _ = Rotation.align_vectors(a, b, weights=w)
    return Pose(mu_p - R.apply(mu_P), R)


def _profile(t: np.ndarray, F: np.ndarray, seg: list[tuple[int, int]], k0: int, n: int,
             sigma_s: float, order: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Features ``F`` on the grid ``(k0 + k) dt``, Gaussian-smoothed (``order`` 1: derivative).

    Each segment is interpolated linearly onto the grid on its own; the mask drops grid points
    within 3 sigma of a segment end (a relocalization jump or a gap never enters a profile).
    """
    g = (k0 + np.arange(n)) * dt
    out = np.zeros((n, F.shape[1]))
    mask = np.zeros(n, dtype=bool)
    sig = sigma_s / dt
    r = int(math.ceil(3.0 * sig))
    for a, b in seg:
        if b - a < 2:
            continue
        lo = max(int(np.searchsorted(g, t[a], side="left")), 0)
        hi = min(int(np.searchsorted(g, t[b - 1], side="right")), n)
        if hi - lo <= 2 * r + 2:
            continue
        gg = g[lo:hi]
        X = np.column_stack([np.interp(gg, t[a:b], F[a:b, c]) for c in range(F.shape[1])])
        X = gaussian_filter1d(X, sig, axis=0, order=order, mode="nearest")
        out[lo:hi] = X / dt**order
        m = np.ones(hi - lo, dtype=bool)
        m[:r] = False
        m[len(m) - r:] = False
        mask[lo:hi] |= m
    return out, mask


def _gap_segments(t: np.ndarray, max_gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [a, b) of samples with no gap longer than ``max_gap_s``."""
    if t.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(t) > max_gap_s) + 1
    bounds = np.concatenate([[0], cuts, [t.size]])
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _masked_ncc(y: np.ndarray, my: np.ndarray, x: np.ndarray, mx: np.ndarray,
                min_overlap: int) -> tuple[np.ndarray, np.ndarray]:
    """Masked normalized cross-correlation ``c(L)`` of ``y[n]`` against ``x[n - L]``.

    Over the overlap of both masks at each lag (Padfield 2012): c = cov(y, x) / (std y std x),
    from six ``scipy.signal.correlate`` products. Returns (lags, c); c = -1 where the overlap is
    shorter than ``min_overlap`` samples.
    """
    fy, fx = my.astype(float), mx.astype(float)

    def corr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return correlate(a, b, mode="full", method="fft")

    lags = correlation_lags(len(y), len(x), mode="full")
    N = np.round(corr(fy, fx))
    Sy, Sx = corr(y * fy, fx), corr(fy, x * fx)
    Syy, Sxx = corr(y * y * fy, fx), corr(fy, x * x * fx)
    Sxy = corr(y * fy, x * fx)
    with np.errstate(divide="ignore", invalid="ignore"):
        Nn = np.maximum(N, 1.0)
        cov = Sxy - Sx * Sy / Nn
        var = np.maximum(Syy - Sy**2 / Nn, 0.0) * np.maximum(Sxx - Sx**2 / Nn, 0.0)
        c = cov / np.sqrt(var)
    c[(N < min_overlap) | ~np.isfinite(c)] = -1.0
    return lags, c


def _xcorr_lag(y: np.ndarray, my: np.ndarray, x: np.ndarray, mx: np.ndarray, max_lag: int,
               min_overlap: int) -> tuple[float, float]:
    """Lag in grid steps (parabola through the peak: sub-sample) of the mean feature NCC."""
    total = np.zeros(0)
    lags = np.zeros(0, dtype=int)
    for f in range(y.shape[1]):
        lags, c = _masked_ncc(y[:, f], my, x[:, f], mx, min_overlap)
        total = c if f == 0 else total + c
    total = total / y.shape[1]
    sel = np.abs(lags) <= max_lag
    if not sel.any() or total[sel].max() <= -1.0 + 1e-9:
        return float("nan"), -1.0
    idx = np.flatnonzero(sel)
    k = idx[int(np.argmax(total[idx]))]
    frac = 0.0
    if 0 < k < len(total) - 1 and sel[k - 1] and sel[k + 1]:
        c_m, c_0, c_p = total[k - 1], total[k], total[k + 1]
        den = c_m - 2.0 * c_0 + c_p  # vertex of the parabola: 0.5 (c_- - c_+) / (c_- - 2c + c_+)
        if den < 0 and min(c_m, c_p) > -1.0:
            frac = float(np.clip(0.5 * (c_m - c_p) / den, -0.5, 0.5))
    return float(lags[k] + frac), float(total[k])


def _coarse_lag(track: _Track, t_mag: np.ndarray, p_mag: np.ndarray, m_mag: np.ndarray,
                cfg: ClockSearchConfig, offset_s: float, n_min: int) -> tuple[float, float]:
    """One cross-correlation pass; the magnetic samples pre-aligned at ``offset_s``."""
    kind = cfg.profile
    if kind is ProfileKind.SPEED:
        p, m = p_mag, m_mag
    else:  # rigid pre-alignment of the magnetic samples onto the track at the current offset
        seg = track.segment_of(t_mag - offset_s)
        ok = seg >= 0
        if ok.sum() < n_min:
            return float("nan"), -1.0
        P, M = track.at(t_mag[ok] - offset_s, seg[ok])
        T = _wahba(p_mag[ok], m_mag[ok], P, M, 1.0 / 1e-3**2, 1.0 / 0.05**2)
        p, m = T.apply(p_mag), T.rotation.apply(m_mag)
    dt = cfg.grid_s
    pad = cfg.max_offset_s + 1.0
    k0 = math.floor((min(track.t[0], t_mag[0]) - pad) / dt)
    n = math.ceil((max(track.t[-1], t_mag[-1]) + pad) / dt) - k0 + 1
    order = 0 if kind is ProfileKind.POSITION else 1
    sig = cfg.smoothing_s if kind is ProfileKind.POSITION else max(cfg.smoothing_s, 0.3)
    # axes weighted like 20 mm of position: both kinds of feature count (NCC normalizes anyway)
    x, mx = _profile(track.t, np.c_[track.P, track.M], track.segments, k0, n, sig, order, dt)
    y, my = _profile(t_mag, np.c_[p, m], _gap_segments(t_mag, cfg.max_gap_s), k0, n, sig,
                     order, dt)
    if kind is ProfileKind.SPEED:
        x = np.c_[np.linalg.norm(x[:, :3], axis=1), np.linalg.norm(x[:, 3:], axis=1)]
        y = np.c_[np.linalg.norm(y[:, :3], axis=1), np.linalg.norm(y[:, 3:], axis=1)]
    min_ov = max(min(int(cfg.min_overlap_s / dt), int(mx.sum()) // 2), 10)
    lag, peak = _xcorr_lag(y, my, x, mx, int(math.ceil(cfg.max_offset_s / dt)), min_ov)
    return lag * dt, peak


def estimate_clock_xcorr(t_cam: np.ndarray, p_cam: np.ndarray, m_cam: np.ndarray,
                         seg_cam: list[tuple[int, int]], t_mag: np.ndarray, p_mag: np.ndarray,
                         m_mag: np.ndarray, config: ClockSearchConfig | None = None,
                         ) -> ClockEstimate:
    """Coarse clock offset of the magnetic stream by cross-correlation of motion profiles.

    ``(t_cam, p_cam, m_cam)``: the magnet's position and axis on the camera clock (ground truth
    or EVO), in tracking segments ``seg_cam``; ``(t_mag, p_mag, m_mag)``: valid magnetic samples
    in another frame. With ``y(tau)`` the magnetic profile and ``x(t)`` the camera one,
    ``y(tau) = x(tau - t0)``: the NCC peak is at lag ``t0`` (the offset averaged over the
    overlap; drift is left to the refinement). Profiles (``config.profile``): positions and axes
    after a rigid pre-alignment (Wahba; redone once at the found lag), their velocities, or the
    frame-invariant speed and axis rate.
    """
    cfg = config or ClockSearchConfig()
    track = _Track(np.asarray(t_cam, float), np.asarray(p_cam, float), np.asarray(m_cam, float),
                   list(seg_cam))
    if not track.segments:
        return ClockEstimate(ClockModel(), float("nan"), -1.0)
    return _coarse(track, t_mag, p_mag, m_mag, cfg)


def _coarse(track: _Track, t_mag: np.ndarray, p_mag: np.ndarray, m_mag: np.ndarray,
            cfg: ClockSearchConfig) -> ClockEstimate:
    offset, peak = 0.0, -1.0
    passes = 1 if cfg.profile is ProfileKind.SPEED else 2
    for _ in range(passes):
        lag, pk = _coarse_lag(track, t_mag, p_mag, m_mag, cfg, offset, 10)
        if not math.isfinite(lag):
            break
        offset, peak = lag, pk
    if peak <= -1.0:
        return ClockEstimate(ClockModel(), float("nan"), -1.0)
    return ClockEstimate(ClockModel(offset, 0.0), offset, peak)


ClockResidual = Callable[[float, float], tuple[np.ndarray, np.ndarray | None]]


def _fit_clock(data_fun: ClockResidual, offset0: float, drift0: float, fit_drift: bool,
               drift_prior: float, loss: RobustLoss, k: float, n_iter: int = 2,
               ) -> tuple[float, float]:
    """(t0, d) minimising sum w_i r_i(t0, d)^2 + (d / drift_prior)^2 by IRLS.

    ``data_fun(t0, d)`` returns the normalized residuals and, optionally, their Jacobian
    ``(n, 2)`` with respect to ``(t0, d)`` (else finite differences). The robust weights ``w``
    come from the previous iterate, so the Gaussian prior on the drift stays quadratic (a robust
    loss on it would let poorly observed drifts run off to 1e-3).
    """
    x = np.array([offset0, drift0 * 1e6]) if fit_drift else np.array([offset0])
    to_x = np.array([1.0, 1e-6])[: len(x)]  # d(t0, d) / d(x): drift is fitted in ppm

    def unpack(x: np.ndarray) -> tuple[float, float]:
        return float(x[0]), (float(x[1]) * 1e-6 if fit_drift else 0.0)

    for _ in range(n_iter):
        r0, J0 = data_fun(*unpack(x))
        sw = np.sqrt(_irls_weights(r0, loss, k))
        cache: dict[str, Any] = {}

        def fun(x: np.ndarray, sw: np.ndarray = sw, cache: dict[str, Any] = cache) -> np.ndarray:
            o, d = unpack(x)
            r, J = data_fun(o, d)
            cache["x"], cache["J"] = x.copy(), J
            r = sw * r
            return np.append(r, d / drift_prior) if fit_drift else r

        def jac(x: np.ndarray, sw: np.ndarray = sw, cache: dict[str, Any] = cache) -> np.ndarray:
            if "x" not in cache or not np.array_equal(cache["x"], x):
                fun(x)
            Jx = sw[:, None] * cache["J"][:, : len(x)] * to_x
            if fit_drift:
                Jx = np.vstack([Jx, [0.0, 1e-6 / drift_prior]])
            return Jx

        use_jac = J0 is not None
        x = least_squares(fun, x, jac=jac if use_jac else "2-point",
                          x_scale=np.array([1e-3, 10.0])[: len(x)],
                          diff_step=None if use_jac else np.array([1e-4, 1e-3])[: len(x)]).x
    return unpack(x)

