"""Figures of a comparison (matplotlib, Agg, PNG): the paper's Figs. 6 and 7 and more.

Every function takes a :class:`~evaluation.harness.ComparisonResult` and a path and writes one PNG.
One colour per method in every figure (:func:`method_styles`): a fixed colour per base method,
its uncalibrated mode the same hue, lighter, dashed (lines) or hatched (bars); ground truth is
black. Only methods with scores appear; the legend says which are missing.

- :func:`plot_trajectories` (Fig. 6): ground truth vs every method on sample test recordings, in
  3-D or a planar view (x-y, x-z). Axes are fixed to the ground truth's extent plus a margin, so
  one wild estimate cannot shrink the others to a dot; estimates beyond it leave the frame.
- :func:`plot_error_vs_length` (Fig. 7): translational and rotational RMSE of anchored
  sub-trajectories against their length, pooled over the test recordings.
- :func:`plot_error_over_time`: per-frame errors on one recording, EVO tracking losses and
  magnetic dropouts shaded.
- :func:`plot_rmse_bars`: RMSE per method, calibrated and uncalibrated modes side by side.
- :func:`plot_selfcal_convergence`: the self-calibrating fusers' calibration errors against the
  simulator's truth over time, one panel per state (written only when such a fuser ran).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fusionlab.registry import UNCALIBRATED_SUFFIX

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .results import ComparisonResult, MethodResult

__all__ = [
    "MethodStyle",
    "method_styles",
    "sample_recordings",
    "plot_trajectories",
    "plot_error_vs_length",
    "plot_error_over_time",
    "plot_rmse_bars",
    "plot_intervals",
    "plot_selfcal_convergence",
    "write_figures",
    "FIGURES",
    "OPTIONAL_FIGURES",
    "GT_COLOR",
]

GT_COLOR = "#000000"
#: Fixed colours of the registry's base methods (colour-blind-friendly Tableau hues).
_BASE_COLORS = {
    "evo-only": "#ff7f0e",
    "magnetic-only": "#2ca02c",
    "ekf": "#1f77b4",
    "ukf": "#9467bd",
    "graph-batch": "#e377c2",
    "graph-isam2": "#8c564b",
    "endo-vmfusenet": "#d62728",
    "endo-vmfusenet-anchored": "#ff9896",
    "ekf-selfcal": "#0b3d91",
    "graph-batch-selfcal": "#7a0177",
    "graph-batch-selfcal-registered": "#c51b8a",
}
_SPARE_COLORS = ("#bcbd22", "#17becf", "#7f7f7f", "#393b79", "#637939", "#8c6d31", "#843c39",
                 "#7b4173", "#3182bd", "#e6550d")
_SINGLE_SENSOR = ("evo-only", "magnetic-only")
#: The figure files :func:`write_figures` writes, and what each shows.
FIGURES: dict[str, str] = {
    "trajectories_3d.png": "ground truth and every method on four test recordings, 3-D",
    "trajectories_xy.png": "the same, x-y plane",
    "trajectories_xz.png": "the same, x-z plane",
    "error_vs_length.png": "translational and rotational RMSE against sub-trajectory length",
    "error_over_time.png": "errors over time on one recording, sensor faults shaded",
    "rmse_by_method.png": "RMSE per method, calibrated and uncalibrated modes side by side",
    "rmse_intervals.png": "RMSE per method on the common frames, with 95 % bootstrap intervals",
}
#: Figures :func:`write_figures` writes only when a comparison has what they show.
OPTIONAL_FIGURES: dict[str, str] = {
    "selfcal_convergence.png": "self-calibrating fusers: each calibration state's error against "
                               "the simulator's truth over the test part (bold: rms over the test "
                               "recordings; thin: each; dashed: the method's own 1-sigma, rms)",
}
_DPI = 110


def _mpl_version() -> tuple[int, int]:
    import matplotlib

    major, minor = matplotlib.__version__.split(".")[:2]
    return int(major), int("".join(ch for ch in minor if ch.isdigit()) or 0)


#: matplotlib >= 3.10 clips 3-D lines to the axes limits on request (``axlim_clip``).
_MPL_3D_CLIP = _mpl_version() >= (3, 10)


@dataclass(frozen=True)
class MethodStyle:
    """How one method is drawn everywhere."""

    color: str
    linestyle: str
    hatch: str
    calibrated_mode: bool
    linewidth: float = 1.4  #: thinner for single sensors and uncalibrated modes
    alpha: float = 0.95

    def line(self) -> dict[str, Any]:
        """Keyword arguments of ``Axes.plot`` for this method."""
        return {"color": self.color, "ls": self.linestyle, "lw": self.linewidth,
                "alpha": self.alpha}


def _lighter(hex_color: str, amount: float = 0.45) -> str:
    rgb = np.array([int(hex_color[i:i + 2], 16) for i in (1, 3, 5)], dtype=float)
    mixed = rgb + (255.0 - rgb) * amount
    return "#" + "".join(f"{int(round(v)):02x}" for v in mixed)


def _base(name: str) -> tuple[str, bool]:
    if name.endswith(UNCALIBRATED_SUFFIX):
        return name[: -len(UNCALIBRATED_SUFFIX)], False
    return name, True


def method_styles(names: Sequence[str]) -> dict[str, MethodStyle]:
    """A style per method: registry base methods have fixed colours, others spare ones in order."""
    spare = iter(_SPARE_COLORS * (1 + len(names) // len(_SPARE_COLORS)))
    base_color: dict[str, str] = dict(_BASE_COLORS)
    out = {}
    for name in names:
        base, cal = _base(name)
        if base not in base_color:
            base_color[base] = next(spare)
        c = base_color[base]
        if not cal:
            out[name] = MethodStyle(_lighter(c), "--", "//", False, 0.9, 0.65)
        elif base in _SINGLE_SENSOR:
            out[name] = MethodStyle(c, "-", "", True, 1.0, 0.85)
        else:
            out[name] = MethodStyle(c, "-", "", True, 1.5, 0.95)
    return out


def _new_figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=_DPI, layout="constrained")


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, format="png", dpi=_DPI)
    return path


def _scored(result: ComparisonResult) -> list[MethodResult]:
    return [m for m in result.methods if m.ok]


def _missing_note(result: ComparisonResult) -> str:
    missing = [f"{m.name} ({m.status.value})" for m in result.methods if not m.ok]
    return "not shown: " + ", ".join(missing) if missing else ""


def sample_recordings(result: ComparisonResult, n: int = 4) -> list[str]:
    """Up to ``n`` test recordings for the trajectory figures, as varied as possible.

    Greedy and deterministic: each pick maximises what is new among trajectory kind (weight 4),
    stomach (2) and camera (1); ties go to the first name.
    """
    names = sorted(result.recordings)
    kinds: set[str] = set()
    stomachs: set[int] = set()
    cameras: set[str] = set()
    chosen: list[str] = []
    while len(chosen) < min(n, len(names)):
        def novelty(name: str) -> int:
            meta = result.recordings[name].meta
            return (4 * (meta.trajectory_kind not in kinds) + 2 * (meta.stomach not in stomachs)
                    + (meta.camera not in cameras))

        best = max((x for x in names if x not in chosen), key=novelty)  # first of the maxima
        meta = result.recordings[best].meta
        kinds.add(meta.trajectory_kind)
        stomachs.add(meta.stomach)
        cameras.add(meta.camera)
        chosen.append(best)
    return sorted(chosen, key=names.index)


def _positions_mm(m: MethodResult, rec: str) -> np.ndarray | None:
    est = m.estimates.get(rec)
    if est is None or rec not in m.scores:
        return None
    p = np.array(est.trajectory.positions_m) * 1e3
    p[~est.valid] = np.nan  # breaks the line where the method vouches for nothing
    return p


def _limits(gt_mm: np.ndarray, axes: Sequence[int]) -> list[tuple[float, float]]:
    lo, hi = gt_mm[:, axes].min(axis=0), gt_mm[:, axes].max(axis=0)
    half = 0.5 * float(np.max(hi - lo)) * 1.3 + 3.0  # same scale on every axis, 30 % + 3 mm margin
    mid = 0.5 * (lo + hi)
    return [(float(c - half), float(c + half)) for c in mid]


def _legend(fig: Figure, result: ComparisonResult, methods: Sequence[MethodResult],
            styles: dict[str, MethodStyle], *, with_gt: bool = True) -> None:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=GT_COLOR, lw=2.2, label="ground truth")] if with_gt else []
    handles += [Line2D([], [], **{**styles[m.name].line(), "lw": 1.8, "alpha": 1.0},
                       label=m.name) for m in methods]
    note = _missing_note(result)
    if note:
        handles.append(Line2D([], [], ls="none", label=note))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 5),
               fontsize=9, frameon=False)


def plot_trajectories(result: ComparisonResult, path: str | Path, *, view: str = "3d",
                      recordings: Sequence[str] | None = None) -> Path:
    """Ground truth and every method on sample recordings; ``view`` is '3d', 'xy' or 'xz'."""
    if view not in ("3d", "xy", "xz"):
        raise ValueError(f"view must be '3d', 'xy' or 'xz', got {view!r}")
    recs = list(recordings) if recordings is not None else sample_recordings(result)
    methods = _scored(result)
    styles = method_styles(result.method_names)
    ncols = 2 if len(recs) > 1 else 1
    nrows = max(1, math.ceil(len(recs) / ncols))
    fig = _new_figure(6.0 * ncols, 5.2 * nrows + 1.0)
    axes_idx = {"3d": (0, 1, 2), "xy": (0, 1), "xz": (0, 2)}[view]
    labels = ("x (mm)", "y (mm)", "z (mm)")
    for k, rec in enumerate(recs):
        r = result.recordings[rec]
        assert r.gt is not None
        gt = np.array(r.gt.positions_m) * 1e3
        lim = _limits(gt, axes_idx)
        title = f"{rec} ({r.meta.trajectory_kind}, {r.gt.path_length_m()[-1] * 1e3:.0f} mm path)"
        clip: dict[str, Any] = {}
        if view == "3d":
            ax = fig.add_subplot(nrows, ncols, k + 1, projection="3d")
            if _MPL_3D_CLIP:
                clip["axlim_clip"] = True  # 3-D lines are not clipped to the axes otherwise
        else:
            ax = fig.add_subplot(nrows, ncols, k + 1)
        for m in methods:
            p = _positions_mm(m, rec)
            if p is None:
                continue
            st = styles[m.name]
            ax.plot(*(p[:, i] for i in axes_idx), **st.line(), **clip)
        ax.plot(*(gt[:, i] for i in axes_idx), color=GT_COLOR, lw=2.2)
        ax.plot(*(gt[:1, i] for i in axes_idx), "o", color=GT_COLOR, ms=5)
        ax.set_title(title, fontsize=10)
        ax.set_xlim(*lim[0])
        ax.set_ylim(*lim[1])
        ax.set_xlabel(labels[axes_idx[0]])
        ax.set_ylabel(labels[axes_idx[1]])
        if view == "3d":
            ax.set_zlim(*lim[2])
            ax.set_zlabel(labels[2])
            ax.set_box_aspect((1, 1, 1))
        else:
            ax.set_aspect("equal", adjustable="box")
            ax.grid(alpha=0.3)
    view_name = {"3d": "3-D", "xy": "x-y", "xz": "x-z"}[view]
    fig.suptitle(f"Ground truth and estimates ({view_name} view; start "
                 "marked o; axes fixed to the ground truth's extent)", fontsize=11)
    _legend(fig, result, methods, styles)
    return _save(fig, path)


def _log_if_wide(ax: Any, values: Sequence[float]) -> None:
    """Log y axis when the values span more than a factor 30 (plain-number tick labels).

    The lower limit is half the 2nd percentile of the positive values, so an exact zero (the
    anchored first frame) cannot stretch the axis over decades of nothing.
    """
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    v = np.array([x for x in values if x is not None and np.isfinite(x) and x > 0])
    if v.size == 0:
        return
    lo = float(np.percentile(v, 2))
    if float(v.max()) / lo <= 30:
        return
    ax.set_yscale("log")
    ax.set_ylim(0.5 * lo, 2.0 * float(v.max()))
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def plot_error_vs_length(result: ComparisonResult, path: str | Path) -> Path:
    """Mean translational / rotational RMSE of anchored sub-trajectories against length."""
    methods = _scored(result)
    styles = method_styles(result.method_names)
    fig = _new_figure(12.0, 5.2)
    ax_t, ax_r = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    t_vals: list[float] = []
    r_vals: list[float] = []
    for m in methods:
        assert m.pooled is not None
        le = m.pooled.lengths
        st = styles[m.name]
        keep = np.array(le.count) > 0
        L = np.array(le.lengths_m)[keep] * 100.0
        t = np.array(le.translation_mm_mean)[keep]
        ax_t.plot(L, t, marker="o", ms=4, **st.line())
        t_vals += list(t)
        if le.rotation_deg_mean is not None:
            r = np.array(le.rotation_deg_mean)[keep]
            ax_r.plot(L, r, marker="o", ms=4, **st.line())
            r_vals += list(r)
    ax_t.set_title("Trajectory length vs translation error")
    ax_t.set_ylabel("translational RMSE (mm)")
    ax_r.set_title("Trajectory length vs rotation error")
    ax_r.set_ylabel("rotational RMSE (deg)")
    five = [m.name for m in methods if m.pooled is not None and m.pooled.dof == 5]
    if five:
        ax_r.text(0.02, 0.98, "5-DoF, no rotation: " + ", ".join(five), transform=ax_r.transAxes,
                  va="top", fontsize=8, color="0.3")
    for ax, vals in ((ax_t, t_vals), (ax_r, r_vals)):
        ax.set_xlabel("sub-trajectory length (cm)")
        ax.grid(alpha=0.3, which="both")
        _log_if_wide(ax, vals)
    fig.suptitle("Error against trajectory length (sub-trajectories anchored at their first "
                 "ground-truth pose, pooled over the test recordings)", fontsize=11)
    _legend(fig, result, methods, styles, with_gt=False)
    return _save(fig, path)


def _spans(mask: np.ndarray, t: np.ndarray, pad_s: float) -> list[tuple[float, float]]:
    """[t_first - pad, t_last + pad] of each run of True in ``mask``."""
    out = []
    if not mask.any():
        return out
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    for a, b in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1, strict=True):
        out.append((float(t[a] - pad_s), float(t[b] + pad_s)))
    return out


def fault_spans(rec: Any) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """(EVO tracking-loss spans, magnetic dropout spans) on the camera clock (s).

    Magnetic timestamps are mapped with the true clock when the recording carries truth (a plot
    may use it), else taken raw. A dropout is a gap longer than 1.5 nominal periods or a run of
    invalid samples.
    """
    evo = rec.evo
    period = 1.0 / evo.rate_hz if evo.rate_hz > 0 else float(np.median(np.diff(evo.t)))
    evo_spans = _spans(~evo.valid, evo.t, 0.5 * period)
    mag = rec.mag
    t_mag = rec.truth.mag_to_cam(mag.t) if rec.truth is not None else np.asarray(mag.t)
    m_period = 1.0 / mag.rate_hz if mag.rate_hz > 0 else float(np.median(np.diff(t_mag)))
    mag_spans = _spans(~mag.valid, t_mag, 0.5 * m_period)
    gaps = np.flatnonzero(np.diff(t_mag) > 1.5 * m_period)
    mag_spans += [(float(t_mag[i]), float(t_mag[i + 1])) for i in gaps]
    return evo_spans, sorted(mag_spans)


def _pick_fault_recording(result: ComparisonResult) -> str:
    """The test recording with the most sensor faults (ties: first by name)."""
    def faults(name: str) -> tuple[float, str]:
        ev, mg = fault_spans(result.recordings[name])
        return (-sum(b - a for a, b in ev + mg), name)

    return min(result.recordings, key=faults)


def plot_error_over_time(result: ComparisonResult, path: str | Path,
                         recording: str | None = None) -> Path:
    """Per-frame translational, rotational and direction errors on one recording."""
    rec_name = recording or _pick_fault_recording(result)
    rec = result.recordings[rec_name]
    methods = [m for m in _scored(result) if rec_name in m.scores]
    styles = method_styles(result.method_names)
    fig = _new_figure(12.0, 9.0)
    axes = [fig.add_subplot(3, 1, i + 1) for i in range(3)]
    evo_spans, mag_spans = fault_spans(rec)
    t0 = float(rec.frame_times[0])
    rows = (("translation_mm", "translational error (mm)"),
            ("rotation_deg", "rotational error (deg)"),
            ("direction_deg", "magnet-axis direction error (deg)"))
    for ax, (attr, label) in zip(axes, rows, strict=True):
        vals: list[float] = []
        for a, b in evo_spans:
            ax.axvspan(a - t0, b - t0, color="#f4a6a6", alpha=0.5, lw=0)
        for a, b in mag_spans:
            ax.axvspan(a - t0, b - t0, color="#9ecae1", alpha=0.5, lw=0)
        for m in methods:
            e = getattr(m.scores[rec_name].errors, attr)
            if e is None:
                continue
            st = styles[m.name]
            ax.plot(m.scores[rec_name].errors.t - t0, e, **st.line())
            vals += list(e[np.isfinite(e)])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        _log_if_wide(ax, vals)
    axes[-1].set_xlabel("time since the first test frame (s)")
    fig.suptitle(f"Errors over time on {rec_name} ({rec.meta.trajectory_kind}): "
                 f"{len(evo_spans)} EVO tracking loss(es) shaded red, {len(mag_spans)} magnetic "
                 "dropout(s) shaded blue", fontsize=11)
    from matplotlib.patches import Patch

    _legend(fig, result, methods, styles, with_gt=False)
    axes[0].legend(handles=[Patch(color="#f4a6a6", label="EVO tracking lost"),
                            Patch(color="#9ecae1", label="magnetic dropout")],
                   loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_rmse_bars(result: ComparisonResult, path: str | Path) -> Path:
    """RMSE per method (T, R, D panels); calibrated and uncalibrated modes side by side."""
    styles = method_styles(result.method_names)
    bases: list[str] = []
    for m in result.methods:
        b, _ = _base(m.name)
        if b not in bases:
            bases.append(b)
    fig = _new_figure(max(10.0, 1.6 * len(bases) + 3.0), 10.0)
    panels = (("translation_mm", "translational RMSE (mm)"), ("rotation_deg",
              "rotational RMSE (deg)"), ("direction_deg", "direction RMSE (deg)"))
    width = 0.38
    for k, (attr, label) in enumerate(panels):
        ax = fig.add_subplot(3, 1, k + 1)
        vals = []
        for i, b in enumerate(bases):
            modes = [n for n in (b, b + UNCALIBRATED_SUFFIX) if n in result.method_names]
            for j, name in enumerate(modes):
                x = i + (j - (len(modes) - 1) / 2) * width
                m = result.method(name)
                st = styles[name]
                summ = getattr(m.pooled, attr) if m.pooled is not None else None
                v = summ.rmse if summ is not None and np.isfinite(summ.rmse) else None
                if v is None:
                    five = m.pooled is not None and m.pooled.dof == 5 and attr == "rotation_deg"
                    why = m.status.value if not m.ok else ("5-DoF" if five else "no valid frame")
                    ax.text(x, 0.02, why, rotation=90, ha="center", va="bottom", fontsize=8,
                            color="0.35", transform=ax.get_xaxis_transform())
                    continue
                ax.bar(x, v, width * 0.95, color=st.color, hatch=st.hatch, edgecolor="0.25",
                       lw=0.6)
                ax.annotate(f"{v:.3g}", (x, v), ha="center", va="bottom", fontsize=8,
                            xytext=(0, 2), textcoords="offset points")
                vals.append(v)
        ax.set_xticks(range(len(bases)), bases)
        ax.set_xlim(-0.6, len(bases) - 0.4)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y", which="both")
        _log_if_wide(ax, vals)
        if ax.get_yscale() == "linear" and vals:
            ax.set_ylim(0, max(vals) * 1.18)
    from matplotlib.patches import Patch

    fig.legend(handles=[Patch(facecolor="0.55", edgecolor="0.25", label="calibrated mode "
                              "(or the method's only mode)"),
                        Patch(facecolor=_lighter("#8c8c8c"), hatch="//", edgecolor="0.25",
                              label="uncalibrated mode (identity extrinsics, raw clocks)")],
               loc="outside lower center", ncol=2, fontsize=9, frameon=False)
    fig.suptitle("Pooled RMSE over all test frames, per method and mode", fontsize=11)
    return _save(fig, path)


def plot_intervals(rows: Sequence[tuple[str, Mapping[str, Mapping[str, Any] | None]]],
                   path: str | Path, title: str) -> Path:
    """Pooled T and R RMSE per method with their 95 % intervals as error bars (log axis).

    ``rows``: (method, {"translation_mm": interval, "rotation_deg": interval}), each interval
    a dict with ``value``, ``low``, ``high`` (:meth:`evaluation.stats.Interval.to_dict`) or
    None (no such metric)."""
    names = [n for n, _ in rows]
    styles = method_styles(names)
    fig = _new_figure(11.0, 0.42 * len(rows) + 1.8)
    for k, (metric, label) in enumerate((("translation_mm", "translation RMSE (mm)"),
                                         ("rotation_deg", "rotation RMSE (deg)"))):
        ax = fig.add_subplot(1, 2, k + 1)
        for i, (name, ivs) in enumerate(rows):
            iv = ivs.get(metric)
            if not iv or iv.get("value") is None:
                continue
            v, lo, hi = iv["value"], iv["low"], iv["high"]
            ax.errorbar([v], [i], xerr=[[v - lo], [hi - v]], fmt="o", capsize=3,
                        color=styles[name].color)
        ax.set_yticks(range(len(rows)), names if k == 0 else [""] * len(rows))
        ax.set_ylim(len(rows) - 0.5, -0.5)
        ax.set_xscale("log")
        ax.set_xlabel(f"{label}, 95 % interval")
        ax.grid(alpha=0.3, axis="x", which="both")
    fig.suptitle(title, fontsize=11)
    return _save(fig, path)


def _interval_rows(result: ComparisonResult
                   ) -> list[tuple[str, dict[str, dict[str, Any] | None]]]:
    from .units import pooled_interval

    table = result.unit_tables()["common"]
    rows = []
    for name in table.methods:
        ivs = {}
        for metric in ("translation_mm", "rotation_deg"):
            iv = pooled_interval(table, name, metric)
            ivs[metric] = None if iv is None else iv.to_dict()
        rows.append((name, ivs))
    return rows


def _selfcal_histories(result: ComparisonResult) -> dict[str, dict[str, tuple[Any, Any]]]:
    """method -> recording -> (history, truth) of every estimate that carries a
    self-calibration (``info["selfcal"]``) of a recording with truth."""
    out: dict[str, dict[str, tuple[Any, Any]]] = {}
    for m in _scored(result):
        for rec, est in m.estimates.items():
            h = est.info.get("selfcal") if isinstance(est.info, Mapping) else None
            truth = result.recordings[rec].truth if rec in result.recordings else None
            if isinstance(h, Mapping) and truth is not None and len(h.get("t", ())):
                out.setdefault(m.name, {})[rec] = (h, truth)
    return out


def _nan_rms(rows: np.ndarray) -> np.ndarray:
    """The rms over rows of each column, ignoring NaN (NaN where a column has none)."""
    ok = np.isfinite(rows)
    n = ok.sum(axis=0)
    total = np.where(ok, rows, 0.0) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, np.sqrt(total.sum(axis=0) / np.maximum(n, 1)), np.nan)


def plot_selfcal_convergence(result: ComparisonResult, path: str | Path) -> Path:
    """Per calibration state (:data:`evaluation.calibration_check.SELFCAL_ERRORS`), each
    self-calibrating method's absolute error against the simulator's truth over the time since
    the start of each test part: thin lines per recording, bold the rms over recordings (on a
    common time grid), dashed the rms of the method's own 1-sigma; a method with a single
    final estimate (a batch smoother) is a marker at the end. The design values' rms error is
    the grey bar at 0."""
    from .calibration_check import SELFCAL_ERRORS, selfcal_errors, selfcal_sigmas

    hist = _selfcal_histories(result)
    styles = method_styles(result.method_names)
    units = {"T_BC_rot_deg": "hand-eye rotation (deg)", "T_BC_trans_mm": "hand-eye lever (mm)",
             "evo_scale_pct": "EVO scale (%)", "T_WS_rot_deg": "array rotation (deg)",
             "T_WS_trans_mm": "array translation (mm)", "p_BM_mm": "magnet lever arm (mm)",
             "m_B_deg": "magnet axis (deg)", "clock_offset_ms": "clock offset (ms)"}
    fig = _new_figure(15.0, 7.5)
    axes = [fig.add_subplot(2, 4, k + 1) for k in range(len(SELFCAL_ERRORS))]
    t_end = max((float(h["t"][-1] - h["t"][0]) for recs in hist.values()
                 for h, _ in recs.values()), default=1.0)
    grid = np.linspace(0.0, max(t_end, 1e-3), 200)
    design: dict[str, list[float]] = {k: [] for k in SELFCAL_ERRORS}
    for name, recs in hist.items():
        st = styles[name]
        curves: dict[str, list[np.ndarray]] = {k: [] for k in SELFCAL_ERRORS}
        sigmas: dict[str, list[np.ndarray]] = {k: [] for k in SELFCAL_ERRORS}
        for h, truth in recs.values():
            t = np.asarray(h["t"], dtype=float) - float(h["t"][0])
            err = selfcal_errors(h, truth)
            sig = selfcal_sigmas(h) if "sigma" in h else {}
            ref = selfcal_errors(h["reference"], truth) if "reference" in h else {}
            for k, ax in zip(SELFCAL_ERRORS, axes, strict=True):
                e = np.abs(err[k])
                if k in ref:
                    design[k].append(float(abs(ref[k][0])))
                if len(t) == 1:
                    ax.plot([t_end], e, marker="o", ls="none", color=st.color, alpha=0.4, ms=3)
                    curves[k].append(np.where(grid >= grid[-1], e[0], np.nan))
                    continue
                ax.plot(t, e, color=st.color, lw=0.5, alpha=0.25)
                curves[k].append(np.interp(grid, t, e, right=np.nan))
                if k in sig:
                    sigmas[k].append(np.interp(grid, t, sig[k], right=np.nan))
        for k, ax in zip(SELFCAL_ERRORS, axes, strict=True):
            c = np.array(curves[k])
            if not len(c):
                continue
            r = _nan_rms(c) if np.isfinite(c).any() else None
            if r is not None and np.isfinite(r).sum() > 1:
                ax.plot(grid, r, color=st.color, lw=2.0, label=name)
            elif r is not None:
                ax.plot([grid[-1]], [np.nanmax(r)], marker="D", ls="none", color=st.color,
                        ms=7, label=f"{name} (final)")
            if sigmas[k]:
                ax.plot(grid, _nan_rms(np.array(sigmas[k])), color=st.color, lw=1.2, ls="--")
    for k, ax in zip(SELFCAL_ERRORS, axes, strict=True):
        if design[k]:
            ax.bar([0.0], [float(np.sqrt(np.mean(np.square(design[k]))))], width=0.03 * t_end,
                   color="0.6", label="design values (rms)")
        ax.set_title(units[k], fontsize=10)
        ax.set_xlabel("time since the start of the test part (s)", fontsize=8)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    from matplotlib.lines import Line2D

    handles.append(Line2D([], [], color="0.3", ls="--"))
    labels.append("the method's own 1-sigma (rms)")
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=9,
               frameon=False)
    fig.suptitle("Self-calibration: |estimate - simulator's truth| over time, "
                 f"{max((len(r) for r in hist.values()), default=0)} test recordings",
                 fontsize=11)
    return _save(fig, path)


def write_figures(result: ComparisonResult, out_dir: str | Path) -> dict[str, Path]:
    """Every figure of :data:`FIGURES` into ``out_dir``, and of :data:`OPTIONAL_FIGURES` those
    the comparison has data for (``selfcal_convergence.png``: a self-calibrating method); a
    figure that needs scores and has none is skipped. Returns file name -> path of those
    written."""
    out = Path(out_dir)
    written: dict[str, Path] = {}
    if not _scored(result):
        return written
    for view in ("3d", "xy", "xz"):
        name = f"trajectories_{view}.png"
        written[name] = plot_trajectories(result, out / name, view=view)
    written["error_vs_length.png"] = plot_error_vs_length(result, out / "error_vs_length.png")
    written["error_over_time.png"] = plot_error_over_time(result, out / "error_over_time.png")
    written["rmse_by_method.png"] = plot_rmse_bars(result, out / "rmse_by_method.png")
    written["rmse_intervals.png"] = plot_intervals(
        _interval_rows(result), out / "rmse_intervals.png",
        "Pooled RMSE on the common frames, 95 % bootstrap intervals over the test recordings")
    if _selfcal_histories(result):
        written["selfcal_convergence.png"] = plot_selfcal_convergence(
            result, out / "selfcal_convergence.png")
    return written
