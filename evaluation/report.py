"""The report folder of a comparison: ``report.md``, ``results.json``, figures, TUM files.

Layout of ``reports/<name>/``::

    report.md                     dataset, protocol, per-method tables, claims, calibration, figures
    results.json                  every number of the report (no NaN: null), claims included
    *.png                         the figures of :data:`evaluation.plots.FIGURES` (and
                                  of OPTIONAL_FIGURES, when the comparison has their data)
    estimates/<method>/<rec>.tum  each estimate, valid frames only (t x y z qx qy qz qw, W frame)
    estimates/ground-truth/<rec>.tum

so that ``evo_ape tum estimates/ground-truth/s1-cam1.tum estimates/ekf/s1-cam1.tum`` reads them.
The folder is built in a temporary sibling and moved into place (:func:`atomic_directory`): an
interrupted run leaves the previous report, never half of a new one. A ``.fusionlab-report.json``
marker lists the files fusionlab wrote; an existing folder is refreshed only when it is a previous
report and ``force`` is given, and then only those files are replaced (the user's stay).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from fusionlab.io import write_tum
from fusionlab.io.atomic import publish_directory
from fusionlab.types import Trajectory

from .bound import BOUND_METRICS
from .claims import RULES_TEXT, ClaimResult, OffsetSweep, evaluate_claims, scores_from_methods
from .diagnostics import render_sensor_section
from .results import RESULTS_FORMAT, ComparisonResult
from .scoring import json_clean
from .units import UnitTable

__all__ = ["atomic_directory", "write_report", "write_estimates", "render_markdown",
           "GROUND_TRUTH_DIR", "ESTIMATES_DIR", "LEGACY_FORMATS"]

ESTIMATES_DIR = "estimates"
GROUND_TRUTH_DIR = "ground-truth"

_ESTIMATES_README = """\
TUM trajectories (t x y z qx qy qz qw; metres; quaternions scalar-last; camera clock; world
frame W) of every estimate of this comparison, one folder per method, one file per test
recording, and the ground truth in ground-truth/. Estimates hold only the frames the method
marked valid. 5-DoF methods (magnetic-only) carry an arbitrary roll: score them by position and
magnet-axis direction only. Example: evo_ape tum ground-truth/<rec>.tum ekf/<rec>.tum
"""


#: ``results.json`` formats of the reports written before the marker existed, and their kinds.
LEGACY_FORMATS = {RESULTS_FORMAT: "comparison", "fusionlab-sweep": "sweep"}


@contextlib.contextmanager
def atomic_directory(target: str | os.PathLike[str], *, kind: str = "comparison",
                     force: bool = False,
                     protect: Iterable[str | os.PathLike[str]] = ()) -> Iterator[Path]:
    """Yield an empty temporary directory beside ``target``; on success it is published there.

    :func:`fusionlab.io.atomic.publish_directory` with this tool's report formats: a folder that
    does not exist is created (atomically, plain ``mkdir`` permissions); an existing folder is
    refreshed only when it is a previous ``kind`` report (its ``.fusionlab-report.json`` marker,
    or, for the reports written before the marker existed, e.g. the committed ones in
    ``reports/``, a ``results.json`` whose ``format`` is ``fusionlab-comparison`` or
    ``fusionlab-sweep``) and ``force`` is true, and then only fusionlab's files in it are
    replaced; anything else is refused with a :class:`~fusionlab.errors.ConfigError`. On an
    exception the temporary directory is removed and ``target`` is left as it was.
    """
    with publish_directory(target, kind=kind, force=force, legacy_formats=LEGACY_FORMATS,
                           protect=protect) as tmp:
        yield tmp


def write_estimates(result: ComparisonResult, out_dir: Path) -> dict[str, dict[str, str]]:
    """TUM files of every scored estimate and of the ground truth; method -> rec -> rel. path."""
    paths: dict[str, dict[str, str]] = {}
    est_dir = out_dir / ESTIMATES_DIR
    (est_dir / GROUND_TRUTH_DIR).mkdir(parents=True, exist_ok=True)
    (est_dir / "README.txt").write_text(_ESTIMATES_README)
    for name, rec in result.recordings.items():
        assert rec.gt is not None
        write_tum(rec.gt, est_dir / GROUND_TRUTH_DIR / f"{name}.tum")
    for m in result.methods:
        for rec_name, est in m.estimates.items():
            if rec_name not in m.scores or not est.valid.any():
                continue
            traj: Trajectory = est.trajectory.select(est.valid)
            rel = Path(ESTIMATES_DIR) / m.name / f"{rec_name}.tum"
            (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            write_tum(traj, out_dir / rel)
            paths.setdefault(m.name, {})[rec_name] = rel.as_posix()
    return paths


# ----------------------------------------------------------------------------------------------
# markdown
# ----------------------------------------------------------------------------------------------
def _f(x: Any, digits: int = 3) -> str:
    if x is None:
        return "–"
    x = float(x)
    if x != x:  # NaN
        return "–"
    if abs(x) >= 1000:
        return f"{x:.0f}"
    return f"{x:.{digits}g}"


def _mode(m: Mapping[str, Any]) -> str:
    if m.get("group") == "classical-unanchored":
        return "calibrated, no initial pose"
    if m.get("calibrated") is True:
        return "calibrated"
    if m.get("calibrated") is False:
        return "uncalibrated"
    # the deep methods are not calibration-free: what calibration they have is learnt from the
    # training recordings' motion-capture ground truth (their training targets)
    return {"deep": "learned (supervised by motion-capture ground truth)",
            "single-sensor": "single sensor"}.get(
        m.get("group", ""), m.get("group", ""))


def _summary_cells(s: Mapping[str, Any] | None) -> list[str]:
    if not s:
        return ["–", "–", "–"]
    return [_f(s.get("rmse")), _f(s.get("mean")), _f(s.get("p95"))]


def _methods_table(methods: Sequence[Mapping[str, Any]],
                   bound: Mapping[str, Any] | None = None) -> list[str]:
    head = ("| method | mode | status | T RMSE | T mean | T p95 | R RMSE | R mean | R p95 | "
            "D RMSE | D mean | D p95 | roll RMSE | coverage | frames/s | fit (s) | CPU (s) |")
    lines = [head, "|" + "---|" * 17]
    for m in methods:
        p = m.get("pooled")
        if p is None:
            lines.append(f"| {m['name']} | {_mode(m)} | **{m['status']}** |" + " – |" * 14)
            continue
        roll = p.get("roll_deg")
        cov = p.get("coverage")
        lines.append(
            "| " + " | ".join([
                m["name"], _mode(m), m["status"], *_summary_cells(p.get("translation_mm")),
                *_summary_cells(p.get("rotation_deg")), *_summary_cells(p.get("direction_deg")),
                _f(roll.get("rmse")) if roll else "–",
                f"{100 * cov:.1f} %" if cov is not None else "–",
                _f(p.get("frames_per_s"), 4), _f(m.get("fit_time_s")),
                _f(m.get("cpu_time_s"))]) + " |")
    # the bound on all test frames: its RMSE equivalents under the RMSE columns
    rmse_cols = ("", "", "translation_mm", "", "", "rotation_deg", "", "", "direction_deg", "",
                 "", "roll_deg")
    for row in _bound_rows(bound, "all", intervals=False, width=16, cells=rmse_cols):
        lines.append(row)
    return lines


def _problems(methods: Sequence[Mapping[str, Any]]) -> list[str]:
    rows = []
    for m in methods:
        if m["status"] != "ok" or m.get("notes"):
            msg = (m.get("error") or "").replace("|", "\\|")
            notes = "; ".join(m.get("notes") or []).replace("|", "\\|")
            rows.append(f"| {m['name']} | {m['status']} | {msg or '–'} | {notes or '–'} |")
            for r in m.get("recordings", []):
                if r.get("status") == "failed":
                    rows.append(f"| | | {r['recording']}: "
                                f"{str(r.get('error', '')).replace('|', '/')} | |")
    if not rows:
        return []
    return ["", "Methods that did not run cleanly, and notes:", "",
            "| method | status | error | notes |", "|---|---|---|---|", *rows]


def _claims_table(claims: Sequence[ClaimResult]) -> list[str]:
    lines = ["| claim | verdict | checks (numbers) | source and notes |", "|---|---|---|---|"]
    for c in claims:
        checks = "<br>".join(
            f"{'✓' if k.passed else ('✗' if k.passed is False else '?')} {k.what}: {k.numbers}"
            for k in c.checks).replace("|", "/")
        notes = "<br>".join(([c.source] if c.source else []) + list(c.notes)).replace("|", "/")
        lines.append(f"| **{c.id}** {c.claim} | **{c.verdict.value}** | {checks} | "
                     f"{notes or '–'} |")
    return lines


def _extrinsics_table(methods: Sequence[Mapping[str, Any]]) -> list[str]:
    """Deep methods that learn per-camera extrinsics: their largest errors against the truth,
    beside those of the identity they start from."""
    rows = [(m["name"], m["extrinsics_check"]) for m in methods if m.get("extrinsics_check")]
    if not rows:
        return []
    lines = ["Calibration learnt inside the network, supervised by the motion-capture ground "
             "truth of the training recordings (no calibrated value as input; per camera from "
             "`meta.camera`, by back-propagation from the identity):", "",
             "| method | T_BC rot (deg) | T_BC trans (mm) | EVO scale (%) |", "|---|---|---|---|"]
    for name, chk in rows:
        w = chk["worst"]
        lines.append(f"| {name} | {_f(w['T_BC_rot_deg'])} | {_f(w['T_BC_trans_mm'])} | "
                     f"{_f(w['evo_scale_pct'])} |")
    w0 = rows[0][1]["identity_worst"]
    lines += [f"| identity (the untrained start) | {_f(w0['T_BC_rot_deg'])} | "
              f"{_f(w0['T_BC_trans_mm'])} | {_f(w0['evo_scale_pct'])} |", ""]
    return lines


def _calibration_table(methods: Sequence[Mapping[str, Any]]) -> list[str]:
    groups: list[tuple[list[str], Mapping[str, Any]]] = []
    for m in methods:
        chk = m.get("calibration_check")
        if not chk or not (m.get("calibration") or {}).get("calibrated", True) \
                or chk.get("self_calibrated"):
            continue
        key = json.dumps(m.get("calibration"), sort_keys=True)
        for names, g in groups:
            if json.dumps(g["calibration"], sort_keys=True) == key:
                names.append(m["name"])
                break
        else:
            groups.append(([m["name"]], m))
    if not groups:
        return ["No calibrated method exposed a calibration (or the data carry no truth)."]
    lines = ["| methods | T_BC rot (deg) | T_BC trans (mm) | EVO scale (%) | T_WS rot (deg) | "
             "T_WS trans (mm) | lever arm p_BM (mm) | axis m_B (deg) | clock offset (ms) | "
             "clock drift (ppm) | mapped time (ms) |", "|" + "---|" * 11]
    for names, m in groups:
        w = m["calibration_check"]["worst"]
        lines.append("| " + " | ".join([
            ", ".join(names), _f(w.get("T_BC_rot_deg")), _f(w.get("T_BC_trans_mm")),
            _f(w.get("evo_scale_pct")), _f(w.get("T_WS_rot_deg")), _f(w.get("T_WS_trans_mm")),
            _f(w.get("p_BM_mm")), _f(w.get("m_B_deg")), _f(w.get("clock_offset_ms")),
            _f(w.get("clock_drift_ppm")), _f(w.get("clock_map_ms"))]) + " |")
    lines += ["", "Largest absolute error over cameras (hand-eye, scale) and over test recordings "
              "(clocks: the clock each method used on the recording, fitted on its training "
              "part or estimated online). Rotation: angle of R_true^T R_est; translation: "
              "|t_est - t_true|; mapped time: largest error of t0 + (1 + d) t over the frames."]
    return lines


_SELFCAL_COLUMNS = (("T_BC_rot_deg", "T_BC rot (deg)"), ("T_BC_trans_mm", "T_BC trans (mm)"),
                    ("evo_scale_pct", "EVO scale (%)"), ("T_WS_rot_deg", "T_WS rot (deg)"),
                    ("T_WS_trans_mm", "T_WS trans (mm)"), ("p_BM_mm", "lever arm p_BM (mm)"),
                    ("m_B_deg", "axis m_B (deg)"), ("clock_offset_ms", "clock offset (ms)"))


def _selfcal_table(methods: Sequence[Mapping[str, Any]]) -> list[str]:
    """The self-calibrating methods' final calibration errors, rms over the test recordings
    (worst in brackets), beside the design values they started from and their 1-sigma."""
    rows = [(m["name"], m["calibration_check"]) for m in methods
            if (m.get("calibration_check") or {}).get("self_calibrated")]
    if not rows:
        return []
    lines = ["Self-calibrated, no calibration step and no ground truth (ekf-selfcal: on each "
             "test recording with the pose, from the design values; graph-batch-selfcal: the "
             "lab's calibration from the training recordings' streams first, then on each test "
             "recording with the pose; graph-batch-selfcal-registered: the same with each "
             "training recording anchored at its first pose, which registers the array in W, "
             "its one read of the ground truth): final errors, rms over the test recordings "
             "[worst]; the design values' errors (what the uncalibrated mode assumes) and each "
             "method's own final 1-sigma (rms) beside them.",
             "", "| | " + " | ".join(label for _, label in _SELFCAL_COLUMNS) + " |",
             "|" + "---|" * (len(_SELFCAL_COLUMNS) + 1)]

    def cells(rms: Mapping[str, Any], worst: Mapping[str, Any] | None = None) -> str:
        out = []
        for key, _ in _SELFCAL_COLUMNS:
            c = _f(rms.get(key))
            if worst:
                c += f" [{_f(worst.get(key))}]"
            out.append(c)
        return " | ".join(out)

    for name, chk in rows:
        lines.append(f"| {name} | {cells(chk['rms'], chk['worst'])} |")
        if chk.get("final_sigma_rms"):
            lines.append(f"| {name}: own 1-sigma | {cells(chk['final_sigma_rms'])} |")
    chk = rows[0][1]
    if chk.get("design_rms"):
        lines.append(f"| design values (start) | {cells(chk['design_rms'], chk['design_worst'])} |")
    lines += ["", f"Over {chk['n_recordings']} test recordings, each estimated on its own.", ""]
    return lines


def _per_recording_table(d: Mapping[str, Any]) -> list[str]:
    ok = [m for m in d["methods"] if m.get("pooled")]
    if not ok:
        return []
    recs = d["protocol"]["test_recordings"]
    bound = d.get("bound") or {}
    per_bound = bound.get("recordings") if bound.get("status") == "ok" else None
    lines = ["| recording | " + " | ".join(m["name"] for m in ok)
             + (" | bound (CRB) |" if per_bound else " |"),
             "|---|" + "---|" * (len(ok) + bool(per_bound))]
    for rec in recs:
        cells = []
        for m in ok:
            r = next((x for x in m["recordings"] if x["recording"] == rec), None)
            if r is None or r.get("status") != "ok":
                cells.append("failed")
                continue
            t = r["translation_mm"]["rmse"]
            rot = r["rotation_deg"]["rmse"] if r.get("rotation_deg") else None
            cells.append(f"{_f(t)} / {_f(rot)}")
        if per_bound:
            b = (per_bound.get(rec) or {}).get("all") or {}
            cells.append(f"{_f(b.get('translation_mm'))} / {_f(b.get('rotation_deg'))}")
        lines.append(f"| {rec} | " + " | ".join(cells) + " |")
    return lines


def _interval_table(d: Mapping[str, Any]) -> list[str]:
    """Every scored method on the frames all of them mark valid (:mod:`evaluation.units`):
    pooled RMSE with its 95 % bootstrap interval over the test recordings, and its win count
    against each sensor alone (recordings where it is lower, translation)."""
    from .units import paired, pooled_interval

    units = d.get("units", {}).get("common")
    if not units or not units["methods"]:
        return ["(no method has scores)"]
    table = UnitTable.from_dict(units)
    n_common = int(next(iter(table.methods.values())).n.sum())
    lines = [f"{n_common} common frames of {d['protocol']['test_frames']}; a method takes part "
             "in the common set with coverage >= 90 %. *wins vs X*: test recordings on which its "
             "T RMSE is lower than X's, of those both have.", "",
             "| method | T mm | R deg | D deg | roll deg | wins vs evo-only | "
             "wins vs magnetic-only |", "|---|---|---|---|---|---|---|"]

    def iv(name: str, metric: str) -> str:
        x = pooled_interval(table, name, metric)
        return "–" if x is None else x.format()

    def wins(name: str, other: str) -> str:
        if name == other or other not in table.methods:
            return "–"
        pc = paired(table, name, "translation_mm", other)
        return "–" if pc is None else f"{pc.wins_a}/{pc.n_units}"

    for name in table.methods:
        lines.append(f"| {name} | {iv(name, 'translation_mm')} | {iv(name, 'rotation_deg')} | "
                     f"{iv(name, 'direction_deg')} | {iv(name, 'roll_deg')} | "
                     f"{wins(name, 'evo-only')} | {wins(name, 'magnetic-only')} |")
    return lines + _bound_rows(d.get("bound"), "common", intervals=True, width=6)


#: The bound's rows: the whole trajectory's, and one sample's for contrast (both with the
#: calibration known), then the whole trajectory's with the array calibrated on the training
#: part when it was computed (``bound.calibration_trained``).
_BOUND_LABELS = (("fused", "**bound: whole test part, calibration known** (CRB, raw Hall + EVO)"),
                 ("single_sample", "bound: one magnetic sample (5-DoF, magnet centre, "
                                   "calibration known)"))
_TRAINED_LABEL = ("**bound: whole test part, array calibrated on the training part** (CRB, "
                  "coil residual unknown)")
#: the filtering bound's row (``bound.filtering``): a causal method's limit, on its frames
_FILTERING_LABEL = ("**bound: causal (filtering)**, each bounded frame given the measurements "
                    "up to it")


def _bound_variants(bound: Mapping[str, Any], frames: str
                    ) -> list[tuple[str, Mapping[str, Any] | None]]:
    """(label, row) of each bound row on ``frames``: the known calibration's two, and the
    trained calibration's when it was asked for (its row None when it failed)."""
    out = [(label, bound[frames][key]) for key, label in _BOUND_LABELS]
    tr = bound.get("calibration_trained")
    if tr:
        ok = tr.get("status") == "ok" and tr.get(frames)
        out.insert(1, (_TRAINED_LABEL, tr[frames]["fused"] if ok else None))
    fb = bound.get("filtering")
    if fb:
        ok = fb.get("status") == "ok" and fb.get(frames)
        out.insert(2 if tr else 1, (_FILTERING_LABEL, fb[frames]["fused"] if ok else None))
    return out


def _bound_cell(x: Mapping[str, Any] | None, intervals: bool) -> str:
    if not x:
        return "–"
    if intervals:
        return f"{_f(x['value'])} [{_f(x['low'])}, {_f(x['high'])}]"
    return _f(x["value"])


def _bound_rows(bound: Mapping[str, Any] | None, frames: str, *, intervals: bool,
                width: int, cells: Sequence[str] = BOUND_METRICS) -> list[str]:
    """The Cramér-Rao bound as rows of a method table (``width`` cells after the name): the
    whole test part's and one sample's, on ``frames`` ("common" or "all"); one row saying
    why when it is not available."""
    if not bound:
        return []
    if bound.get("status") != "ok" or not bound.get(frames):
        why = str(bound.get("reason") or bound.get("status")).replace("|", "/")
        return [f"| bound (CRB) | {bound.get('status')}: {why} |" + " – |" * (width - 1)]
    out = []
    for label, row in _bound_variants(bound, frames):
        vals = [_bound_cell(row.get(m), intervals) if m and row else "–" for m in cells]
        out.append(f"| {label} | " + " | ".join(vals) + " |" + " – |" * (width - len(cells)))
    return out


def _bound_section(d: Mapping[str, Any]) -> list[str]:
    """What the bound is, its figures on all test frames and on the common frames, the frames
    it does not bound, what it assumes and what it cost."""
    b = d.get("bound")
    if not b:
        return []
    lines = ["## The physical limit: Cramér-Rao bound of the whole test part", ""]
    if b.get("status") != "ok":
        return lines + [f"{b.get('status')}: {b.get('reason')}.", ""]
    recs = b["recordings"]
    n = sum(r["frames"] for r in recs.values())
    unb = {k: sum(r["unbounded_frames"][k] for r in recs.values()) for k in BOUND_METRICS}
    fused_all = b["all"]["fused"]
    lines += [
        "What no method can beat on these data: the marginal covariance of each frame's body "
        "pose under the inverse of the Fisher information of every raw Hall reading (64 per "
        "magnetic sample) and of EVO's relative motion over the whole test part, at the "
        "simulator's true trajectory and lab (`evaluation/bound.py`). Figures: square root of "
        "the mean variance over the frames (an RMSE equivalent), with the 95 % cluster-bootstrap "
        "interval over the test recordings, beside one sample's bound (5-DoF magnet centre and "
        "axis from its 64 readings alone).", "",
        "| frames | | T mm | R deg | D deg | roll deg |", "|---|---|---|---|---|---|"]
    for frames, what in (("all", "all test frames"), ("common", "the common frames")):
        if not b.get(frames):
            continue
        for label, row in _bound_variants(b, frames):
            lines.append(f"| {what} | {label} | " + " | ".join(
                _bound_cell(row.get(m), True) if row else "–" for m in BOUND_METRICS) + " |")
    t_n, d_n = (fused_all[k]["n_frames"] if fused_all.get(k) else 0
                for k in ("translation_mm", "direction_deg"))
    lines += ["", f"- frames bounded: T {t_n}, D {d_n} of {n}" + (
              f"; {unb['roll_deg']} frames inside EVO tracking losses have no finite bound on "
              "roll, rotation and position (no measurement sees the roll about the magnet axis "
              "there, and the lever arm's off-axis part turns with it): they are left out of T, "
              "R and roll" if unb["roll_deg"] else ""),
              f"- options: {', '.join(f'{k} {v}' for k, v in b['options'].items())}; "
              f"computed in {_f(b.get('time_s'), 3)} s ({_f(b.get('cpu_s'), 3)} s of CPU) for "
              f"{len(recs)} test recordings",
              "- assumes: " + "; ".join(b["approximations"])]
    tr = b.get("calibration_trained")
    if tr and tr.get("status") == "ok":
        labs = tr.get("training", {}).get("labs", {})
        lines += [
            "- the array calibrated on the training part: the array calibration (array pose, "
            "each sensor's position, sensitivity vector and offset, lever arm, axis) unknown and "
            "shared by a recording's samples, its prior the Fisher information of the training "
            "part's samples at their true poses ("
            + ", ".join(f"lab {k}: {v['samples']} samples of {len(v['recordings'])} recordings"
                        for k, v in labs.items())
            + ") and the build tolerance, the coil residual unknown per sample in its subspace; "
            f"computed in {_f(tr.get('time_s'), 3)} s ({_f(tr.get('cpu_s'), 3)} s of CPU)"]
    elif tr:
        lines.append(f"- the array calibrated on the training part: {tr.get('status')}: "
                     f"{tr.get('reason')}")
    fb = b.get("filtering")
    if fb and fb.get("status") == "ok":
        fo = fb.get("options", {})
        lines.append(
            "- causal (filtering): the limit of a method that estimates each frame from the "
            "measurements up to its instant (a filter; a smoother's bound uses the whole part), "
            f"at every {fo.get('filtering_stride')}th frame and each part's last, with the "
            + ("array calibrated on the training part" if fo.get("calibration") == "trained"
               else "calibration known")
            + f"; computed in {_f(fb.get('time_s'), 3)} s ({_f(fb.get('cpu_s'), 3)} s of CPU)")
    elif fb:
        lines.append(f"- causal (filtering): {fb.get('status')}: {fb.get('reason')}")
    lines.append("")
    for label, bd in (("the calibration known", b),
                      ("the array calibrated on the training part", tr),
                      ("the causal (filtering) bound, on its frames", fb)):
        if bd and bd.get("status") == "ok" and bd.get("methods"):
            lines += _methods_against_bound(bd["methods"], label)
    return lines


def _methods_against_bound(methods: Mapping[str, Any], label: str) -> list[str]:
    """Each method on the bound's own frames and its ratio to the bound there
    (``bound.methods``: :func:`evaluation.bound.comparison_bound`)."""
    def cell(x: Mapping[str, Any] | None) -> tuple[str, str]:
        if not x:
            return "–", "–"
        r = x["ratio"]
        return (f"{_f(x['value'])} [{_f(x['low'])}, {_f(x['high'])}] (bound {_f(x['bound'])})",
                f"{r['value']:.2f} [{r['low']:.2f}, {r['high']:.2f}]")

    lines = [f"### Each method against the bound, {label}", "",
             "On the bound's own frames (the common frames where the bound is finite: a frame "
             "inside a tracking loss has none on roll, rotation and position): the method's "
             "pooled RMSE with its interval and the bound's RMSE equivalent on exactly those "
             "frames, then their ratio (x bound) with its cluster-bootstrap interval.", "",
             "| method | T mm | x bound | R deg | x bound | D deg | x bound | roll deg | "
             "x bound |", "|---|---|---|---|---|---|---|---|---|"]
    for name, rows in methods.items():
        cells = [c for m in BOUND_METRICS for c in cell(rows.get(m))]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines + [""]


def render_markdown(d: Mapping[str, Any], claims: Sequence[ClaimResult],
                    figures: Sequence[str], *, command: str = "fusionlab compare") -> str:
    """The report text from the results dict (``ComparisonResult.to_dict()``)."""
    from .plots import FIGURES, OPTIONAL_FIGURES

    captions = {**FIGURES, **OPTIONAL_FIGURES}

    ds, pr = d["dataset"], d["protocol"]
    attrs = ds.get("attrs") or {}
    run = d.get("run", {})
    lengths_cm = ", ".join(f"{100 * x:g}" for x in d["options"]["lengths_m"])
    lines = [
        f"# Comparison: {ds['name']} dataset, split `{pr['split']}`", "",
        f"Regenerate with `{command}`. Numbers: pooled over all test frames; T translational "
        "error (mm), R rotational error (deg, 6-DoF methods), D direction error of the magnet "
        "axis in W (deg, every method), roll the twist about the magnet axis (deg). Every "
        "number is in `results.json`.", "",
        "## Dataset and protocol", "",
        f"- dataset **{ds['name']}**, fingerprint `{ds['fingerprint']}`, seed {ds.get('seed')}"
        + (f", preset `{attrs['preset']}`" if "preset" in attrs else "")
        + f": {ds['n_recordings']} recordings, {ds['frames']} camera frames"
        + (f" ({attrs['description']})" if "description" in attrs else ""),
        f"- split `{pr['split']}`: {pr.get('description', '')}",
        f"- {pr['train_frames']} training frames, and besides them a validation part of "
        f"{pr['validation_frames']} frames (given only to methods that ask for it, disjoint "
        f"from the training part); {pr['test_frames']} test frames in "
        f"{len(pr['test_recordings'])} test recordings",
        f"- every method: fitted on the training part; at test time {pr['stripped']}; "
        f"initial pose: {pr['initial_pose']}; alignment: {pr['alignment']}; direction axis: "
        f"{pr['direction_axis']}",
        f"- error against length: lengths {lengths_cm} cm, a sub-trajectory starting every "
        f"{d['options']['length_step']} valid frames",
        f"- run: {run.get('workers')} worker process(es), {_f(run.get('wall_time_s'), 4)} s wall "
        "time (fit, estimate and score; frames/s is per worker core)", "",
        "## Methods on the common frames, with 95 % intervals", "",
        *_interval_table(d), "",
        "## Methods (each on its own valid frames)", "",
        *_methods_table(d["methods"], d.get("bound")),
        *_problems(d["methods"]), "",
        "## Claims", "",
        RULES_TEXT, "",
        *_claims_table(claims), "",
        "## Estimated calibration against the simulator's truth", "",
        *_calibration_table(d["methods"]), "",
        *_selfcal_table(d["methods"]),
        *_extrinsics_table(d["methods"]),
        *_bound_section(d),
        *render_sensor_section(d.get("diagnostics", {})),
        "## Figures", "",
    ]
    for name in figures:
        lines += [f"![{captions.get(name, name)}]({name})", "", f"*{captions.get(name, name)}*",
                  ""]
    per_rec = _per_recording_table(d)
    if per_rec:
        lines += ["## Per recording (T RMSE mm / R RMSE deg)", "", *per_rec, ""]
    lines += ["## Files", "",
              "`results.json` (all numbers), `estimates/<method>/<recording>.tum` and "
              "`estimates/ground-truth/<recording>.tum` (TUM, valid frames only; not committed "
              "to the repository).", ""]
    return "\n".join(lines)


def write_report(result: ComparisonResult, out_dir: str | os.PathLike[str], *,
                 offset_sweep: OffsetSweep | None = None, figures: bool = True,
                 command: str = "fusionlab compare", force: bool = False) -> Path:
    """Write the whole report folder atomically; returns the path of ``report.md``.

    ``offset_sweep`` (the sweep's results, when available) feeds claim C4. ``out_dir`` must not
    exist, or be a previous comparison report and ``force`` be true (see
    :func:`atomic_directory`: only fusionlab's files are replaced, the dataset never); otherwise
    a :class:`~fusionlab.errors.ConfigError`.
    """
    out = Path(out_dir)
    data = result.dataset.get("path")
    with atomic_directory(out, kind="comparison", force=force,
                          protect=[data] if data else []) as tmp:
        tum_paths = write_estimates(result, tmp)
        d = result.to_dict(tum_paths=tum_paths, claims=())  # claims: once, with the sweep
        tables = {k: UnitTable.from_dict(t) for k, t in d["units"].items()}
        claims = evaluate_claims(scores_from_methods(d["methods"]), offset_sweep,
                                 units=tables["common"], tracked=tables)
        d["claims"] = [c.to_dict() for c in claims]
        if offset_sweep is not None:
            d["offset_sweep"] = json_clean(offset_sweep.to_dict())
        text = json.dumps(d, indent=1, allow_nan=False)
        (tmp / "results.json").write_text(text + "\n")
        written: list[str] = []
        if figures:
            from .plots import write_figures

            written = list(write_figures(result, tmp))
        (tmp / "report.md").write_text(render_markdown(d, claims, written, command=command))
    return out / "report.md"
