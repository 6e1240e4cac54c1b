"""The claims table's verdict rules on hand-made numbers (evaluation.claims is a pure function)."""

from __future__ import annotations

import pytest

from evaluation.claims import (
    Check,
    MethodScores,
    OffsetSweep,
    Verdict,
    evaluate_claims,
    offset_sweep_c4,
    scores_from_methods,
    verdict_of,
)


def deep(**kw: object) -> MethodScores:
    base = dict(name="endo-vmfusenet", group="deep", calibrated=None, translation_mm=0.8,
                rotation_deg=0.9, direction_deg=0.5, roll_deg=0.7, translation_at_length_mm=0.3,
                rotation_at_length_deg=0.4)
    base.update(kw)
    return MethodScores(**base)  # type: ignore[arg-type]


def standard(**deep_kw: object) -> list[MethodScores]:
    """deep T 0.8 R 0.9 D 0.5 roll 0.7, at 10 cm T 0.3 R 0.4; evo T 2 R 1.5 roll 0.8, at 10 cm
    T 0.35 R 0.5; magnetic T 2.1 D 6.7; ekf (calibrated) T 0.7 R 0.85; ekf-selfcal T 1.0 R 1.2;
    ekf-uncalibrated T 12 R 6."""
    return [
        deep(**deep_kw),
        MethodScores("evo-only", "single-sensor", None, translation_mm=2.0, rotation_deg=1.5,
                     direction_deg=1.2, roll_deg=0.8, translation_at_length_mm=0.35,
                     rotation_at_length_deg=0.5),
        MethodScores("magnetic-only", "single-sensor", None, dof=5, translation_mm=2.1,
                     direction_deg=6.7),
        MethodScores("ekf", "classical", True, translation_mm=0.7, rotation_deg=0.85,
                     direction_deg=0.6, roll_deg=0.6),
        MethodScores("ekf-selfcal", "classical-selfcal", None, translation_mm=1.0,
                     rotation_deg=1.2, direction_deg=0.9, roll_deg=1.0),
        MethodScores("ekf-uncalibrated", "classical", False, translation_mm=12.0,
                     rotation_deg=6.0, direction_deg=5.0, roll_deg=4.0),
    ]


def by_id(scores: list[MethodScores], sweep: OffsetSweep | None = None) -> dict[str, object]:
    return {c.id: c for c in evaluate_claims(scores, sweep)}


def test_verdict_rule() -> None:
    yes, no, none = Check("a", "", True), Check("b", "", False), Check("c", "", None)
    assert verdict_of([yes, yes]) is Verdict.HOLDS
    assert verdict_of([no, no]) is Verdict.DOES_NOT_HOLD
    assert verdict_of([yes, no]) is Verdict.PARTLY
    assert verdict_of([yes, none]) is Verdict.NOT_EVALUATED
    assert verdict_of([]) is Verdict.NOT_EVALUATED


def test_standard_numbers_give_the_hand_derived_verdicts() -> None:
    c = by_id(standard())
    # C1: 0.8 <= 0.95*2, 0.8 <= 0.95*2.1, 0.9 <= 0.95*1.5, 0.5 <= 0.95*6.7, and at 10 cm
    # 0.3 <= 0.95*0.35, 0.4 <= 0.95*0.5: all pass
    assert c["C1"].verdict is Verdict.HOLDS
    # C2: 0.8 < 1 mm and 0.9 < 1 deg, at 10 cm 0.3 mm and 0.4 deg
    assert c["C2"].verdict is Verdict.HOLDS
    # C3: beats the self-calibrating classical fuser (0.8 <= 0.95*1.0, 0.9 <= 0.95*1.2) but
    # does not match calibrated (0.8 > 1.05*0.7 = 0.735, 0.9 > 1.05*0.85 = 0.8925): partly
    assert c["C3"].verdict is Verdict.PARTLY
    assert [k.passed for k in c["C3"].checks] == [True, True, False, False]
    assert "[ekf-selfcal]" in c["C3"].checks[0].numbers
    # the notes: the classical fusers need their calibration step (1.0 > 1.05*0.7); deep and
    # self-calibration both beat no calibration
    assert any("calibration step: T(best self-calibrating classical) matches T(best "
               "calibrated classical) is false" in n for n in c["C3"].notes)
    assert any("uncalibrated classical fusers" in n and "is true" in n for n in c["C3"].notes)
    # C4 without a sweep: the fallback: matches the self-calibrating fuser (0.8 <= 1.05*1.0,
    # 0.9 <= 1.05*1.2), not the calibrated one
    assert c["C4"].verdict is Verdict.PARTLY
    assert [k.passed for k in c["C4"].checks] == [True, True, False, False]
    assert c["C4"].source.startswith("fallback")
    # C5: 6-DoF; D 0.5 <= 0.95*6.7 (direction against direction); roll 0.7 <= 1.05*0.8
    assert c["C5"].verdict is Verdict.HOLDS
    # C6: 0.8 vs 0.7 and 0.9 vs 0.85: deep does not beat calibrated ekf
    assert c["C6"].verdict is Verdict.DOES_NOT_HOLD
    assert "0.8 mm [endo-vmfusenet] vs 0.7 mm [ekf]" in c["C6"].checks[0].numbers


def test_beats_and_matches_margins_at_their_boundaries() -> None:
    # C6 T check: deep beats ekf (0.7) iff T <= 0.95 * 0.7 = 0.665
    assert by_id(standard(translation_mm=0.665))["C6"].checks[0].passed is True
    assert by_id(standard(translation_mm=0.666))["C6"].checks[0].passed is False
    # C3 third check: deep matches ekf (0.7) iff T <= 1.05 * 0.7 = 0.735
    assert by_id(standard(translation_mm=0.735))["C3"].checks[2].passed is True
    assert by_id(standard(translation_mm=0.736))["C3"].checks[2].passed is False
    # C2: strictly below 1
    assert by_id(standard(translation_mm=1.0))["C2"].verdict is Verdict.PARTLY


def test_a_better_deep_fuser_makes_c3_c4_c6_hold() -> None:
    c = by_id(standard(translation_mm=0.5, rotation_deg=0.6))
    assert c["C3"].verdict is Verdict.HOLDS
    assert c["C4"].verdict is Verdict.HOLDS
    assert c["C6"].verdict is Verdict.HOLDS


def test_a_worse_deep_fuser_makes_c1_fail() -> None:
    c = by_id(standard(translation_mm=5.0, rotation_deg=3.0, direction_deg=8.0,
                       translation_at_length_mm=1.0, rotation_at_length_deg=1.0))
    assert c["C1"].verdict is Verdict.DOES_NOT_HOLD
    assert c["C2"].verdict is Verdict.DOES_NOT_HOLD


def test_best_classical_is_the_lowest_per_metric() -> None:
    scores = standard(translation_mm=0.5, rotation_deg=0.6)
    scores.append(MethodScores("graph-batch", "classical", True, translation_mm=0.4,
                               rotation_deg=2.0, direction_deg=1.0, roll_deg=1.0))
    c6 = by_id(scores)["C6"]
    assert "[graph-batch]" in c6.checks[0].numbers  # best T: graph-batch 0.4
    assert "[ekf]" in c6.checks[1].numbers  # best R: ekf 0.85
    assert [k.passed for k in c6.checks] == [False, True]
    assert c6.verdict is Verdict.PARTLY


def test_missing_unavailable_or_low_coverage_methods_are_not_evaluated() -> None:
    no_deep = [s for s in standard() if s.group != "deep"]
    for claim in evaluate_claims(no_deep):
        assert claim.verdict is Verdict.NOT_EVALUATED
    unavailable = standard(status="unavailable", error="no checkpoint",
                           translation_mm=None, rotation_deg=None)
    c = by_id(unavailable)
    assert c["C6"].verdict is Verdict.NOT_EVALUATED
    assert "missing: endo-vmfusenet unavailable" in c["C6"].checks[0].numbers
    low = by_id(standard(coverage=0.5))
    assert low["C2"].verdict is Verdict.NOT_EVALUATED
    assert "coverage 50 %" in low["C2"].checks[0].numbers
    # no self-calibrating classical fuser: C3 not evaluated, C6 still is; without the
    # uncalibrated one C3 is evaluated (it only enters the notes)
    c = by_id([s for s in standard() if s.group != "classical-selfcal"])
    assert c["C3"].verdict is Verdict.NOT_EVALUATED
    assert "no self-calibrating classical fuser" in c["C3"].checks[0].numbers
    assert c["C6"].verdict is Verdict.DOES_NOT_HOLD
    c = by_id([s for s in standard() if s.calibrated is not False])
    assert c["C3"].verdict is Verdict.PARTLY


def test_five_dof_deep_output_fails_c5_and_leaves_rotation_checks_unevaluated() -> None:
    c = by_id(standard(dof=5, rotation_deg=None, roll_deg=None))
    assert c["C5"].checks[0].passed is False
    assert c["C5"].verdict is Verdict.NOT_EVALUATED  # roll(deep) missing


def test_c4_from_an_offset_sweep() -> None:
    sweep = OffsetSweep((0.0, 0.1, 0.2), {"endo-vmfusenet": [1.0, 1.05, 1.15]},
                        {"endo-vmfusenet": [1.0, 1.1, 1.3]})
    c4 = by_id(standard(), sweep)["C4"]
    assert c4.source == "clock-offset sweep"
    # T: 1.15 <= 1.2 * 1.0 passes; R: 1.3 > 1.2 fails
    assert [k.passed for k in c4.checks] == [True, False]
    assert c4.verdict is Verdict.PARTLY
    assert "200 ms" in c4.checks[0].what
    missing = by_id(standard(), OffsetSweep((0.0, 0.2), {}, {}))["C4"]
    assert missing.verdict is Verdict.NOT_EVALUATED
    same = OffsetSweep.from_dict({"offsets_s": [0.0, 0.2],
                                  "translation_mm": {"endo-vmfusenet": [1.0, 1.1]},
                                  "rotation_deg": {"endo-vmfusenet": [1.0, 1.0]}})
    assert by_id(standard(), same)["C4"].verdict is Verdict.HOLDS


def test_c4_sets_deep_against_the_self_calibrating_fusers_of_the_sweep() -> None:
    """With self-calibrating rows in the sweep, deep at the largest offset must also match the
    best of them there (T and R, each after its insensitivity check); without them the claim
    says the classical side without synchronization is missing."""
    sweep = OffsetSweep((0.0, 0.2),
                        {"endo-vmfusenet": [1.0, 1.1], "ekf-selfcal": [0.9, 1.2],
                         "graph-batch-selfcal": [0.8, 1.0], "ekf": [0.5, 9.0]},
                        {"endo-vmfusenet": [1.0, 1.0], "ekf-selfcal": [0.5, 0.6]})
    c4 = by_id(standard(), sweep)["C4"]
    # T: 1.1 <= 1.2 passes; 1.1 vs graph-batch-selfcal's 1.0: 1.1 > 1.05 fails (ekf is not a
    # rival: its clocks are calibrated); R: 1.0 <= 1.2 passes; 1.0 vs ekf-selfcal's 0.6 fails
    assert [k.passed for k in c4.checks] == [True, False, True, False]
    assert "graph-batch-selfcal" in c4.checks[1].numbers and "ekf-selfcal" in c4.checks[3].numbers
    assert c4.verdict is Verdict.PARTLY
    assert not any("holds no self-calibrating" in (n or "") for n in c4.notes)
    close = OffsetSweep((0.0, 0.2), {"endo-vmfusenet": [1.0, 1.04], "ekf-selfcal": [0.9, 1.0]},
                        {"endo-vmfusenet": [1.0, 1.0], "ekf-selfcal": [1.0, 1.0]})
    assert by_id(standard(), close)["C4"].verdict is Verdict.HOLDS
    bare = OffsetSweep((0.0, 0.2), {"endo-vmfusenet": [1.0, 1.1]}, {"endo-vmfusenet": [1.0, 1.0]})
    notes = by_id(standard(), bare)["C4"].notes
    assert any("holds no self-calibrating" in (n or "") for n in notes)


def test_c4_by_an_offset_sweep_is_the_tables_row_at_the_smallest_offset_with_levels() -> None:
    sweep = OffsetSweep((0.1, 0.0, 0.2), {"endo-vmfusenet": [1.05, 1.0, 1.15]},
                        {"endo-vmfusenet": [1.1, 1.0, 1.3]})
    # the numbers at 0 ms are the second set; the others must not be read
    at = [standard(translation_mm=50.0), standard(), standard(translation_mm=60.0)]
    c4 = offset_sweep_c4([{m.name: m for m in s} for s in at], sweep)
    table = by_id(standard(), sweep)["C4"]
    assert (c4.verdict, c4.checks, c4.source) == (table.verdict, table.checks, table.source)
    assert c4.notes[:-1] == table.notes
    assert c4.notes[-1] == ("level at 0 ms, T: deep 0.8 mm [endo-vmfusenet], best calibrated "
                            "classical 0.7 mm [ekf], evo-only 2 mm, magnetic-only 2.1 mm")
    # a method below the coverage rule gives no level
    low = [{m.name: m for m in standard(coverage=0.5)}] * 3
    assert offset_sweep_c4(low, sweep).notes[-1].startswith("level at 0 ms, T: best calibrated")
    with pytest.raises(ValueError, match="2 sets of scores for 3 offsets"):
        offset_sweep_c4(at[:2], sweep)


def test_offset_sweep_round_trips_through_its_dict() -> None:
    sweep = OffsetSweep((0.0, 0.2), {"a": [1.0, None]}, {"a": [2.0, 3.0]})
    assert OffsetSweep.from_dict(sweep.to_dict()) == sweep


def test_scores_from_results_json_entries() -> None:
    methods = [
        {"name": "ekf", "group": "classical", "calibrated": True, "status": "ok",
         "pooled": {"dof": 6, "coverage": 0.99, "translation_mm": {"rmse": 0.7},
                    "rotation_deg": {"rmse": 0.85}, "direction_deg": {"rmse": 0.6},
                    "roll_deg": {"rmse": 0.5}}},
        {"name": "magnetic-only", "group": "single-sensor", "calibrated": None, "status": "ok",
         "pooled": {"dof": 5, "coverage": 0.98, "translation_mm": {"rmse": 2.1},
                    "rotation_deg": None, "direction_deg": {"rmse": 6.7}, "roll_deg": None}},
        {"name": "endo-vmfusenet", "group": "deep", "calibrated": None,
         "status": "unavailable", "error": "no checkpoint", "pooled": None},
    ]
    s = scores_from_methods(methods)
    assert s["ekf"] == MethodScores("ekf", "classical", True, "ok", 6, 0.7, 0.85, 0.6, 0.5,
                                    0.99, None)
    assert s["magnetic-only"].rotation_deg is None and s["magnetic-only"].dof == 5
    assert not s["endo-vmfusenet"].usable
    assert s["endo-vmfusenet"].why_not() == "endo-vmfusenet unavailable"
    assert s["endo-vmfusenet"].error == "no checkpoint"


@pytest.mark.parametrize("claim", ["C1", "C2", "C3", "C4", "C5", "C6"])
def test_every_claim_row_serialises(claim: str) -> None:
    d = by_id(standard())[claim].to_dict()
    assert d["id"] == claim and d["verdict"] in {v.value for v in Verdict}
    assert all(set(k) == {"what", "numbers", "passed"} for k in d["checks"])


def test_a_second_deep_configuration_is_a_note_not_the_verdict() -> None:
    base = standard()
    variant = deep(name="endo-vmfusenet-anchored", translation_mm=0.6, rotation_deg=0.8)
    with_variant = base[:1] + [variant] + base[1:]
    c0, c = by_id(base), by_id(with_variant)
    for cid in ("C1", "C2", "C3", "C4", "C5", "C6"):
        assert c[cid].verdict is c0[cid].verdict  # the first deep method decides
        assert [k.numbers for k in c[cid].checks] == [k.numbers for k in c0[cid].checks]
    # C6 for the variant: 0.6 <= 0.95 * 0.7 and 0.8 <= 0.95 * 0.85: both pass, with numbers
    note = next(n for n in c["C6"].notes if n.startswith("other deep configurations"))
    assert "endo-vmfusenet-anchored 2/2" in note
    assert "✓ 0.6 mm [endo-vmfusenet-anchored] vs 0.7 mm [ekf]" in note
    assert not any(n.startswith("other deep") for n in c0["C6"].notes)
