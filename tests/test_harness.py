"""The comparison harness end to end on the smoke preset, with small test methods.

The methods are :mod:`evaluation.testing`'s honest fakes (and one that fails), so these tests do
not depend on the methods being written elsewhere. One parallel run (the default, 2 workers)
writes the report; a serial run must give the same numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.harness import (
    CompareOptions,
    ComparisonResult,
    DeepPolicy,
    MethodEntry,
    MethodStatus,
    compare,
)
from evaluation.plots import FIGURES
from evaluation.report import atomic_directory, write_report
from evaluation.testing import DeadReckoning, Failing, MagneticNominal
from fusionlab.errors import ConfigError
from fusionlab.io import read_tum
from fusionlab.types import Dataset

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def methods() -> list[object]:
    return [
        DeadReckoning(),
        MagneticNominal(),
        Failing(stage="fit"),
        MethodEntry.from_fuser(Failing(stage="estimate", recording="s1-cam1"),
                               name="fails-on-s1-cam1"),
    ]


@pytest.fixture(scope="module")
def run(smoke: Dataset, tmp_path_factory: pytest.TempPathFactory
        ) -> tuple[ComparisonResult, Path]:
    out = tmp_path_factory.mktemp("compare") / "report"
    return compare(smoke, methods(), "paper", out_dir=out), out


@pytest.fixture(scope="module")
def results(run: tuple[ComparisonResult, Path]) -> dict:
    def no_nan(name: str) -> None:
        raise AssertionError(f"results.json holds {name}")

    return json.loads((run[1] / "results.json").read_text(), parse_constant=no_nan)


def test_every_method_is_reported_and_failures_do_not_stop_the_run(
        run: tuple[ComparisonResult, Path], results: dict) -> None:
    result, _ = run
    assert result.workers == 2
    status = {m["name"]: m["status"] for m in results["methods"]}
    assert status == {"test-dead-reckoning": "ok", "test-magnetic-nominal": "ok",
                      "test-failing": "failed", "fails-on-s1-cam1": "partial"}
    failing = next(m for m in results["methods"] if m["name"] == "test-failing")
    assert failing["error"] == "fit: DeliberateFailure: deliberate failure in fit"
    assert "DeliberateFailure" in failing["traceback"] and failing["pooled"] is None
    partial = next(m for m in results["methods"] if m["name"] == "fails-on-s1-cam1")
    bad = [r for r in partial["recordings"] if r["status"] == "failed"]
    assert [r["recording"] for r in bad] == ["s1-cam1"]
    assert "deliberate failure in estimate on s1-cam1" in bad[0]["error"]
    assert partial["pooled"]["coverage"] == pytest.approx(600 / 800)  # 3 of 4 recordings
    report = (run[1] / "report.md").read_text()
    assert "deliberate failure in fit" in report and "| **C6**" in report


def test_report_json_figures_and_tum_files_exist(run: tuple[ComparisonResult, Path],
                                                 results: dict) -> None:
    _, out = run
    for name in FIGURES:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 20_000, name
    text = (out / "report.md").read_text()
    for name in FIGURES:
        assert f"]({name})" in text
    assert results["dataset"]["fingerprint"] == results["dataset"]["fingerprint"]
    assert results["protocol"]["test_frames"] == 800
    assert [c["id"] for c in results["claims"]] == ["C1", "C2", "C3", "C4", "C5", "C6"]
    gt_dir = out / "estimates" / "ground-truth"
    assert sorted(p.stem for p in gt_dir.glob("*.tum")) == results["protocol"]["test_recordings"]
    # no temporary folders left beside the report
    assert [p.name for p in out.parent.iterdir()] == ["report"]


def _errors_from_tum(out: Path, rel: str, rec: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame translation (mm) and rotation (deg) errors computed from the TUM files alone."""
    est = read_tum(out / rel)
    gt = read_tum(out / "estimates" / "ground-truth" / f"{rec}.tum")
    idx = np.searchsorted(gt.t, est.t)
    assert np.array_equal(gt.t[idx], est.t)  # estimate frames are a subset of the gt frames
    trans = 1e3 * np.linalg.norm(est.positions_m - gt.positions_m[idx], axis=1)
    rot = np.degrees((Rotation.from_quat(gt.quats_xyzw[idx]).inv()
                      * Rotation.from_quat(est.quats_xyzw)).magnitude())
    return trans, rot


def test_json_numbers_equal_metrics_recomputed_from_the_tum_files(
        run: tuple[ComparisonResult, Path], results: dict) -> None:
    _, out = run
    for m in results["methods"]:
        if m["pooled"] is None:
            continue
        pooled_t: list[np.ndarray] = []
        pooled_r: list[np.ndarray] = []
        for r in m["recordings"]:
            if r["status"] != "ok":
                continue
            trans, rot = _errors_from_tum(out, r["tum"], r["recording"])
            assert len(trans) == r["n_valid"]
            assert r["translation_mm"]["rmse"] == pytest.approx(
                math.sqrt(np.mean(trans ** 2)), rel=1e-9)
            assert r["translation_mm"]["p95"] == pytest.approx(np.percentile(trans, 95), rel=1e-9)
            pooled_t.append(trans)
            if m["pooled"]["dof"] == 6:
                assert r["rotation_deg"]["rmse"] == pytest.approx(
                    math.sqrt(np.mean(rot ** 2)), rel=1e-9)
                pooled_r.append(rot)
        t_all = np.concatenate(pooled_t)
        assert m["pooled"]["translation_mm"]["rmse"] == pytest.approx(
            math.sqrt(np.mean(t_all ** 2)), rel=1e-9)
        assert m["pooled"]["translation_mm"]["mean"] == pytest.approx(np.mean(t_all), rel=1e-9)
        if pooled_r:
            r_all = np.concatenate(pooled_r)
            assert m["pooled"]["rotation_deg"]["rmse"] == pytest.approx(
                math.sqrt(np.mean(r_all ** 2)), rel=1e-9)


def test_protocol_initial_pose_validation_part_and_calibration(
        run: tuple[ComparisonResult, Path], results: dict, smoke: Dataset) -> None:
    result, _ = run
    dr = result.method("test-dead-reckoning")
    n_val = len(smoke.split("paper").validation)
    for name, score in dr.scores.items():
        # the method starts at the granted initial pose: zero error at the first frame
        assert score.errors.translation_mm[0] == pytest.approx(0.0, abs=1e-9)
        assert score.errors.rotation_deg[0] == pytest.approx(0.0, abs=1e-6)
        # fit(train, validation=...) received the split's validation part
        assert dr.estimates[name].info["n_validation"] == n_val
    mag = next(m for m in results["methods"] if m["name"] == "test-magnetic-nominal")
    assert mag["pooled"]["dof"] == 5 and mag["pooled"]["rotation_deg"] is None
    check = mag["calibration_check"]
    assert set(check["clocks"]) == set(results["protocol"]["test_recordings"])
    # raw clocks: the clock error is minus the true offset of each recording
    for rec, err in check["clocks"].items():
        truth = result.recordings[rec].truth
        assert err["offset_ms"] == pytest.approx(-1e3 * truth.clock_offset_s, abs=1e-9)
    assert "test-magnetic-nominal" in (run[1] / "report.md").read_text().split(
        "Estimated calibration")[1]


def test_serial_run_gives_the_same_numbers(run: tuple[ComparisonResult, Path],
                                           smoke: Dataset) -> None:
    parallel, _ = run
    serial = compare(smoke, methods(), "paper", workers=1)
    assert serial.workers == 1
    a, b = parallel.to_dict(), serial.to_dict()
    for ma, mb in zip(a["methods"], b["methods"], strict=True):
        assert ma["status"] == mb["status"]
        for key in ("fit_time_s", "cpu_time_s", "traceback"):
            ma.pop(key), mb.pop(key)
        for d in (ma, mb):
            if d["pooled"]:
                for k in ("runtime_s", "frames_per_s", "ms_per_frame"):
                    d["pooled"].pop(k)
            for r in d["recordings"]:
                r.pop("runtime_s", None)
        assert ma == mb
    assert a["claims"] == b["claims"]


def test_the_bound_stands_beside_the_methods_on_the_same_frames(
        run: tuple[ComparisonResult, Path], results: dict, smoke: Dataset) -> None:
    from evaluation.bound import comparison_bound
    from evaluation.units import common_masks

    result, out = run
    b = results["bound"]
    assert b["status"] == "ok" and b["preset"] == "smoke"
    ref = comparison_bound(smoke, "paper", result.recordings, common_masks(result))
    for frames in ("all", "common"):
        for key in ("fused", "single_sample"):
            for metric, v in ref[frames][key].items():
                assert b[frames][key][metric]["value"] == pytest.approx(v["value"], rel=1e-12)
    n_common = int(sum(m.sum() for m in common_masks(result).values()))
    assert b["common"]["fused"]["direction_deg"]["n_frames"] == n_common < 800
    text = (out / "report.md").read_text()
    assert "| **bound: whole test part, calibration known** (CRB, raw Hall + EVO) |" in text
    assert "## The physical limit" in text and "| bound (CRB) |" in text  # per recording
    assert "calibration_trained" not in b and "calibrated on the training part" not in text
    off = compare(smoke, [DeadReckoning()], "paper", workers=1,
                  options=CompareOptions(bound=False))
    assert off.bound is not None and off.bound["status"] == "off"


def test_the_bound_with_the_array_calibrated_on_the_training_part(
        smoke: Dataset, tmp_path: Path) -> None:
    """Asked for (``bound_calibration="trained"``): beside the known calibration's bound,
    unchanged, the bound of the tight fusers' protocol, above it, in the report's rows."""
    from evaluation.bound import comparison_bound
    from evaluation.units import common_masks

    result = compare(smoke, [DeadReckoning()], "paper", workers=1,
                     options=CompareOptions(bound_calibration="trained"))
    b = result.bound
    assert b is not None and b["status"] == "ok"
    tr = b["calibration_trained"]
    assert tr["status"] == "ok", tr.get("reason")
    assert tr["options"]["calibration"] == "trained" and "single_sample" not in tr["all"]
    assert tr["training"]["labs"]["0"]["samples"] > 1000
    ref = comparison_bound(smoke, "paper", result.recordings, common_masks(result))
    assert b["all"]["fused"] == ref["all"]["fused"]  # the known calibration's, unchanged
    for metric in ("translation_mm", "direction_deg"):
        assert tr["all"]["fused"][metric]["value"] > ref["all"]["fused"][metric]["value"]
    write_report(result, tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| **bound: whole test part, array calibrated on the training part** (CRB, coil " \
           "residual unknown) |" in text
    assert "- the array calibrated on the training part: the array calibration" in text
    with pytest.raises(ConfigError, match="bound_calibration"):
        CompareOptions(bound_calibration="online")


def test_the_filtering_bound_beside_the_smoothers(smoke: Dataset, tmp_path: Path) -> None:
    """Asked for (``bound_filtering_stride``): the causal bound on every stride-th frame,
    above the smoother's on the same frames, each method set against it on those frames, in
    the report's rows; the known calibration's bound unchanged."""
    from evaluation.bound import comparison_bound
    from evaluation.units import common_masks

    result = compare(smoke, [DeadReckoning()], "paper", workers=1,
                     options=CompareOptions(bound_filtering_stride=50))
    b = result.bound
    fb = b["filtering"]
    assert fb["status"] == "ok", fb.get("reason")
    assert fb["options"]["filtering_stride"] == 50 and "calibration" not in fb["options"]
    ref = comparison_bound(smoke, "paper", result.recordings, common_masks(result))
    assert b["all"]["fused"] == ref["all"]["fused"]
    n_parts = len(result.recordings)
    frames = sum(len(r.gt.t) for r in result.recordings.values())
    n_f = fb["all"]["fused"]["translation_mm"]["n_frames"]
    assert n_parts <= n_f <= frames // 50 + n_parts  # its frames only
    # above the smoother's bound on the same frames (every 50th and each part's last)
    masks = {}
    for name, rec in result.recordings.items():
        m = np.zeros(len(rec.gt.t), bool)
        m[50::50] = True
        m[-1] = True
        masks[name] = m
    on_its_frames = comparison_bound(smoke, "paper", result.recordings, masks)["common"]
    for metric in ("translation_mm", "rotation_deg"):
        assert fb["all"]["fused"][metric]["value"] > on_its_frames["fused"][metric]["value"]
    # each method against it on those frames
    (method, rows), = fb["methods"].items()
    assert rows["translation_mm"]["bound"] > 0 and rows["translation_mm"]["ratio"]["value"] > 0
    write_report(result, tmp_path / "report")
    text = (tmp_path / "report" / "report.md").read_text()
    assert "| **bound: causal (filtering)**, each bounded frame given the measurements up to " \
           "it |" in text
    assert "### Each method against the bound, the causal (filtering) bound, on its frames" \
        in text
    with pytest.raises(ConfigError, match="bound_filtering_stride"):
        CompareOptions(bound_filtering_stride=0)


def test_bad_arguments_raise_config_errors_before_running(smoke: Dataset) -> None:
    with pytest.raises(ConfigError, match="unknown split 'nope'"):
        compare(smoke, [DeadReckoning()], "nope")
    with pytest.raises(ConfigError, match="unknown method 'nope'"):
        compare(smoke, ["nope"])
    with pytest.raises(ConfigError, match="listed twice"):
        compare(smoke, [DeadReckoning(), DeadReckoning()], workers=1)
    with pytest.raises(ConfigError, match="cannot be a method name"):
        compare(smoke, [MethodEntry.from_fuser(DeadReckoning(), name="ground-truth")])
    with pytest.raises(ConfigError, match="workers"):
        compare(smoke, [DeadReckoning()], workers=0)


def test_an_unavailable_registry_method_is_reported(smoke: Dataset, tmp_path: Path) -> None:
    # a registry name whose module may or may not exist yet: either way the run completes and
    # the method has a status; a method whose module is missing is 'unavailable'
    r = compare(smoke, ["endo-vmfusenet", DeadReckoning()], workers=1)
    deep = r.method("endo-vmfusenet")
    assert deep.status in (MethodStatus.UNAVAILABLE, MethodStatus.OK, MethodStatus.FAILED)
    if deep.status is MethodStatus.UNAVAILABLE:
        assert deep.error
    assert r.method("test-dead-reckoning").status is MethodStatus.OK


def test_interrupted_report_leaves_the_previous_one(run: tuple[ComparisonResult, Path],
                                                    tmp_path: Path) -> None:
    result, _ = run
    target = tmp_path / "rep"
    write_report(result, target, figures=False)  # a previous report of this tool
    (target / "report.md").write_text("old")
    with pytest.raises(RuntimeError), atomic_directory(target, kind="comparison",
                                                       force=True) as tmp:
        (tmp / "report.md").write_text("half")
        raise RuntimeError("interrupted")
    assert (target / "report.md").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["rep"]
    write_report(result, target, figures=False, force=True)
    assert (target / "report.md").read_text().startswith("# Comparison")
    assert not list(target.glob("*.png"))


def _fake_deep() -> object:
    """An Endo-VMFuseNet whose weights come from :func:`deep.provider.obtain` like the real
    one's, but that records how it got them (loaded or trained) instead of training, and
    estimates by dead reckoning."""
    from deep.config import DeepConfig
    from deep.fuser import EndoVMFuseNet

    class FakeDeep(EndoVMFuseNet):
        name = "fake-deep"

        def __init__(self) -> None:
            super().__init__(DeepConfig(hidden_size=4))
            self.how = ""
            self.inner = DeadReckoning()

        def load(self, path):  # type: ignore[no-untyped-def]
            self.how = "load"
            self.inner.fit([])
            self._fitted = True
            return self

        def fit_split(self, train, validation, *,  # type: ignore[no-untyped-def]
                      dataset_fingerprint=None, **kwargs):
            self.how = f"fit_split {len(validation)} {dataset_fingerprint}"
            self.inner.fit(train)
            self._fitted = True
            return self

        def save(self, path):  # type: ignore[no-untyped-def]
            return path

        def learnt_extrinsics(self):  # type: ignore[no-untyped-def]
            return {}

        def _estimate(self, recording, initial_pose):  # type: ignore[no-untyped-def]
            est = self.inner._estimate(recording, initial_pose)
            est.info["how"] = self.how
            return est

    return FakeDeep()


def test_deep_policy_auto_checkpoint_or_retrain(smoke: Dataset, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    import deep.provider
    from deep.provider import CheckpointMatch
    from fusionlab.paths import CACHE_ENV

    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    entry = MethodEntry.from_fuser(_fake_deep(), group="deep")  # type: ignore[arg-type]
    none_fits = (None, [CheckpointMatch(Path("b.pt"), False, "", "trained on other data")])
    monkeypatch.setattr(deep.provider, "find_checkpoint", lambda train, **kw: none_fits)
    n_val = len(smoke.split("paper").validation)
    trained = {f"fit_split {n_val} {smoke.fingerprint()}"}
    # the default (AUTO): no checkpoint fits, so it trains now, says why, and caches it
    m = compare(smoke, [entry], workers=1).method("fake-deep")
    assert m.status is MethodStatus.OK
    assert {e.info["how"] for e in m.estimates.values()} == trained
    assert "b.pt: trained on other data" in m.notes[0]
    assert m.notes[1] == "trained now on the split's training part"
    assert m.notes[-1].startswith("cached as ") and m.notes[-1].endswith(" for the next run")
    assert m.notes[2].startswith("trained in ")
    # CHECKPOINT: the user opted out of training: unavailable, saying how to get it
    m = compare(smoke, [entry], workers=1,
                options=CompareOptions(deep=DeepPolicy.CHECKPOINT)).method("fake-deep")
    assert m.status is MethodStatus.UNAVAILABLE and "--deep checkpoint" in (m.error or "")
    assert "b.pt: trained on other data" in (m.error or "")
    assert f"dataset {smoke.fingerprint()}" in (m.error or "") and m.fit_time_s is None
    found = Path("endo-vmfusenet-benchmark.pt")
    fits = (found, [CheckpointMatch(found, True, "tolerance", "same generator")])
    monkeypatch.setattr(deep.provider, "find_checkpoint", lambda train, **kw: fits)
    for policy in (DeepPolicy.AUTO, DeepPolicy.CHECKPOINT):
        m = compare(smoke, [entry], workers=1,
                    options=CompareOptions(deep=policy)).method("fake-deep")
        assert m.status is MethodStatus.OK
        assert m.notes == ("uses the checkpoint endo-vmfusenet-benchmark.pt (same generator)",)
        assert {e.info["how"] for e in m.estimates.values()} == {"load"}
    m = compare(smoke, [entry], workers=1,
                options=CompareOptions(deep=DeepPolicy.RETRAIN)).method("fake-deep")
    assert {e.info["how"] for e in m.estimates.values()} == trained
    assert not any(n.startswith("cached as") for n in m.notes)  # RETRAIN does not cache


class NeverValid(DeadReckoning):
    """Vouches for no frame at all."""

    name = "never-valid"

    def _estimate(self, recording, initial_pose):  # type: ignore[no-untyped-def]
        est = super()._estimate(recording, initial_pose)
        return type(est)(self.name, est.recording, est.trajectory,
                         np.zeros(len(est.trajectory), dtype=bool), 0.0, 6)


def test_a_method_that_marks_every_frame_invalid_is_scored_with_zero_coverage(
        smoke: Dataset, tmp_path: Path) -> None:
    r = compare(smoke, [NeverValid(), DeadReckoning()], workers=1, out_dir=tmp_path / "r")
    m = r.method("never-valid")
    assert m.status is MethodStatus.OK and m.pooled is not None
    assert m.pooled.coverage == 0.0 and m.pooled.translation_mm.n == 0
    d = json.loads((tmp_path / "r" / "results.json").read_text())
    assert d["methods"][0]["pooled"]["translation_mm"]["rmse"] is None
    assert not (tmp_path / "r" / "estimates" / "never-valid").exists()  # nothing to export
