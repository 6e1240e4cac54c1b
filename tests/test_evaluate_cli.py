"""``fusionlab evaluate`` on hand-made TUM files: hand-computed numbers; no match -> exit 2."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from fusionlab_cli import main

# Ground truth: four poses 1 m apart along x, identity rotations.
GT = """# t x y z qx qy qz qw
0.0 0 0 0 0 0 0 1
1.0 1 0 0 0 0 0 1
2.0 2 0 0 0 0 0 1
3.0 3 0 0 0 0 0 1
"""
S1 = math.sin(math.radians(1.0))  # quaternion of a 2 deg rotation: (axis sin 1deg, cos 1deg)
C1 = math.cos(math.radians(1.0))
# Estimate: stamps off by 2, 1, 0, 4 ms, plus one pose (t = 10) that matches nothing.
# Frame 0: 3 mm off in x. Frame 1: 4 mm off in y, rotated 2 deg about x (tilts z_B by 2 deg).
# Frame 3: rotated 2 deg about z (z_B unchanged).
EST = f"""0.002 0.003 0 0 0 0 0 1
1.001 1 0.004 0 {S1!r} 0 0 {C1!r}
2.0 2 0 0 0 0 0 1
3.004 3 0 0 0 0 {S1!r} {C1!r}
10.0 9 9 9 0 0 0 1
"""
# Hand-computed:
#   translation errors 3, 4, 0, 0 mm: rmse sqrt(25/4) = 2.5, mean 1.75, median 1.5, max 4,
#   std sqrt(((1.25)^2 + (2.25)^2 + 2 (1.75)^2) / 4) = sqrt(12.75 / 4) = 1.785357
#   rotation errors 0, 2, 0, 2 deg: rmse sqrt(8/4) = 1.414214, mean 1
#   direction errors of z_B 0, 2, 0, 0 deg: rmse sqrt(4/4) = 1, mean 0.5


@pytest.fixture()
def files(tmp_path: Path) -> tuple[Path, Path]:
    est, gt = tmp_path / "est.tum", tmp_path / "gt.tum"
    est.write_text(EST)
    gt.write_text(GT)
    return est, gt


def run_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    assert main(["evaluate", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_hand_computed_metrics(files: tuple[Path, Path],
                               capsys: pytest.CaptureFixture[str]) -> None:
    d = run_json(capsys, str(files[0]), str(files[1]))
    assert (d["n_estimate"], d["n_ground_truth"], d["n_matched"]) == (5, 4, 4)
    t, r, a = (d["metrics"][k] for k in ("translation_mm", "rotation_deg", "direction_deg"))
    assert t["rmse"] == pytest.approx(2.5, abs=1e-9)
    assert t["mean"] == pytest.approx(1.75, abs=1e-9)
    assert t["median"] == pytest.approx(1.5, abs=1e-9)
    assert t["max"] == pytest.approx(4.0, abs=1e-9)
    assert t["std"] == pytest.approx(1.785357, abs=1e-6)
    assert r["rmse"] == pytest.approx(math.sqrt(2.0), abs=1e-9)
    assert r["mean"] == pytest.approx(1.0, abs=1e-9)
    assert a["rmse"] == pytest.approx(1.0, abs=1e-9)
    assert a["mean"] == pytest.approx(0.5, abs=1e-9)


def test_max_diff_narrows_the_association(files: tuple[Path, Path],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    # within 1.5 ms only t = 1.001 and 2.0 pair up: translation errors 4, 0 -> rmse sqrt(8)
    d = run_json(capsys, str(files[0]), str(files[1]), "--max-diff", "0.0015")
    assert d["n_matched"] == 2
    assert d["metrics"]["translation_mm"]["rmse"] == pytest.approx(math.sqrt(8.0), abs=1e-9)


def test_error_against_length_by_hand(tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    # estimate moves 1.1 m per 1 m of ground truth. Anchored at i, the error at k is 0.1 (k - i) m.
    # L = 1 m: 3 segments (i, i+1), errors 0, 100 mm -> rmse sqrt(100^2 / 2) = 70.7107 mm.
    # L = 2 m: 2 segments (i..i+2), errors 0, 100, 200 mm -> rmse sqrt(50000 / 3) = 129.0994 mm.
    est = tmp_path / "scaled.tum"
    est.write_text("".join(f"{k}.0 {1.1 * k!r} 0 0 0 0 0 1\n" for k in range(4)))
    gt = tmp_path / "gt.tum"
    gt.write_text(GT)
    d = run_json(capsys, str(est), str(gt), "--lengths", "1,2")
    le = d["errors_vs_length"]
    assert le["count"] == [3, 2]
    assert le["translation_mm_mean"][0] == pytest.approx(70.7107, abs=1e-4)
    assert le["translation_mm_mean"][1] == pytest.approx(129.0994, abs=1e-4)
    assert le["rotation_deg_mean"] == [0.0, 0.0]
    assert main(["evaluate", str(est), str(gt), "--lengths", "1,2"]) == 0
    text = capsys.readouterr().out
    assert "matched 4 of 4" in text and "translation (mm)" in text


def run_cli(*args: str) -> tuple[int, str, str]:
    p = subprocess.run([sys.executable, "-m", "fusionlab_cli", *args], capture_output=True,
                       text=True, timeout=120)
    return p.returncode, p.stdout, p.stderr


def test_no_match_is_one_line_and_exit_2(tmp_path: Path) -> None:
    est, gt = tmp_path / "late.tum", tmp_path / "gt.tum"
    est.write_text("100.0 0 0 0 0 0 0 1\n101.0 1 0 0 0 0 0 1\n")
    gt.write_text(GT)
    code, out, err = run_cli("evaluate", str(est), str(gt))
    assert code == 2 and out == ""
    assert err.strip().count("\n") == 0 and "Traceback" not in err
    assert "no estimate timestamp is within 0.01 s" in err and str(est) in err
    code, _, err = run_cli("evaluate", str(est), str(gt), "--lengths", "a,b")
    assert code == 2 and "--lengths" in err and err.strip().count("\n") == 0
    code, _, err = run_cli("evaluate", str(tmp_path / "missing.tum"), str(gt))
    assert code == 2 and "missing.tum" in err and "Traceback" not in err
