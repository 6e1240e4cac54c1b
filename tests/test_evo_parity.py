"""`fusionlab evaluate` against evo on real SLAM trajectories and their TUM RGB-D ground truth.

tests/data/evo/ holds three pairs from evo's own test data (README.md there: source, licence,
the decimation rule) and evo's answers (``evo-results.json``, written by
``tools/evo-parity results`` with evo_ape / evo_rpe 1.38.1): APE with no alignment, -a, -as, -s
and --align_origin; RPE over frames, metres and degrees, consecutive and all pairs, pairs from
the estimate or the reference. Each evo command line is run through ``fusionlab evaluate`` with
the same flags, and every statistic evo prints must agree to 1e-9 relative. When evo is
importable, it is also run live on the same files (its Python API, as its command line calls
it) and must agree with the committed answers and with fusionlab.
"""

from __future__ import annotations

import copy
import gzip
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from evaluation.metrics import associate_nearest
from fusionlab_cli import main

DATA = Path(__file__).parent / "data" / "evo"
RESULTS = json.loads((DATA / "evo-results.json").read_text())
RTOL = 1e-9
#: A statistic that is zero but for rounding: the first pair after origin alignment is exact,
#: so its error (APE min) is 1e-16 m or 1e-14 deg in either program, not comparable relatively.
ATOL = {"trans_part": 1e-13, "angle_deg": 1e-11}
STATS = ("rmse", "mean", "median", "std", "min", "max", "sse")
PART = {"trans_part": "translation_m", "angle_deg": "rotation_deg"}


def _runs() -> dict[tuple[str, str, str, tuple[str, ...]], list[dict]]:
    """evo's cases grouped by one fusionlab run: (pair, ref, est, flags); APE cases ride along
    with the default RPE (--delta 1 --delta_unit f) of the same alignment."""
    out: dict[tuple[str, str, str, tuple[str, ...]], list[dict]] = defaultdict(list)
    for case in RESULTS["cases"]:
        flags = tuple(case["flags"])
        if case["tool"] == "ape":
            flags += ("--delta", "1", "--delta_unit", "f")
        out[(case["pair"], case["ref"], case["est"], flags)].append(case)
    return out


RUNS = _runs()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("evo-data")
    for name in {c["ref"] for c in RESULTS["cases"]} | {c["est"] for c in RESULTS["cases"]}:
        (folder / name.removesuffix(".gz")).write_bytes(gzip.decompress(
            (DATA / name).read_bytes()))
    return folder


def rel_diff(ours: float, theirs: float, atol: float) -> float:
    """|ours - theirs| in units of the tolerance's relative part (<= 1 passes)."""
    return abs(ours - theirs) / (RTOL * abs(theirs) + atol) * RTOL


def fusionlab_json(capsys: pytest.CaptureFixture[str], folder: Path, ref: str, est: str,
                   flags: tuple[str, ...]) -> dict:
    capsys.readouterr()
    argv = ["evaluate", "--ref", str(folder / ref.removesuffix(".gz")), "--est",
            str(folder / est.removesuffix(".gz")), *flags, "--json"]
    assert main(argv) == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


def test_the_committed_answers_cover_every_mode_and_pair() -> None:
    assert RESULTS["evo_version"] == "v1.38.1"
    pairs = {c["pair"] for c in RESULTS["cases"]}
    assert len(pairs) == 3
    for pair in pairs:
        ape = {tuple(c["flags"]) for c in RESULTS["cases"] if c["pair"] == pair
               and c["tool"] == "ape"}
        assert ape == {(), ("-a",), ("-as",), ("-s",), ("--align_origin",)}
        rpe = [c["flags"] for c in RESULTS["cases"] if c["pair"] == pair and c["tool"] == "rpe"]
        units = {f[f.index("--delta_unit") + 1] for f in rpe}
        assert {"f", "m", "d"} <= units and any("--all_pairs" in f for f in rpe)


@pytest.mark.parametrize("run", list(RUNS), ids=lambda r: f"{r[0]}:{' '.join(r[3])}")
def test_fusionlab_evaluate_equals_evo(run: tuple[str, str, str, tuple[str, ...]],
                                       files: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pair, ref, est, flags = run
    d = fusionlab_json(capsys, files, ref, est, flags)
    for case in RUNS[run]:
        ours = d[case["tool"]][PART[case["relation"]]]
        for k in STATS:
            assert rel_diff(ours[k], case["stats"][k], ATOL[case["relation"]]) <= RTOL, (
                case["command"], case["relation"], k, ours[k], case["stats"][k])
    mode = d["alignment"]["mode"]
    expected = {(): "none", ("-a",): "se3", ("-as",): "sim3", ("-s",): "scale",
                ("--align_origin",): "origin"}
    alignment_flags = tuple(f for f in flags if f in ("-a", "-as", "-s", "--align_origin"))
    assert mode == expected[alignment_flags]
    if mode == "none":
        assert d["alignment"]["description"] == "no alignment"


# --- evo itself, when it is installed ----------------------------------------------------------


def _evo_stats(folder: Path, case: dict) -> dict[str, float]:
    """evo's statistics of one case through its Python API, as evo_ape / evo_rpe call it."""
    from evo import main_ape, main_rpe
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(folder / case["ref"].removesuffix(".gz")))
    est = file_interface.read_tum_trajectory_file(str(folder / case["est"].removesuffix(".gz")))
    ref, est = sync.associate_trajectories(ref, est, max_diff=0.01)
    f = case["flags"]
    align = "-a" in f or "-as" in f
    kw = {"align": align, "correct_scale": "-as" in f or "-s" in f,
          "align_origin": "--align_origin" in f}
    rel = {"trans_part": metrics.PoseRelation.translation_part,
           "angle_deg": metrics.PoseRelation.rotation_angle_deg}[case["relation"]]
    if case["tool"] == "ape":
        return main_ape.ape(ref, est, rel, **kw).stats
    unit = {"f": metrics.Unit.frames, "m": metrics.Unit.meters,
            "d": metrics.Unit.degrees}[f[f.index("--delta_unit") + 1]]
    delta = float(f[f.index("--delta") + 1])
    return main_rpe.rpe(ref, est, rel, delta=delta, delta_unit=unit,
                        all_pairs="--all_pairs" in f,
                        pairs_from_reference="--pairs_from_reference" in f, **kw).stats


def _fast(case: dict) -> bool:
    """What is run live (the committed answers cover the rest): not evo's all-pairs angle
    search (a Python loop over every pair), and on the long fr2_desk ORB pair not the RPE
    rotation cases (evo takes 1.7 s for each rotation metric there)."""
    if "--all_pairs" in case["flags"] and "d" in case["flags"]:
        return False
    return not (case["pair"] == "fr2_desk-orb" and case["tool"] == "rpe"
                and case["relation"] == "angle_deg")


def test_evo_live_agrees_with_the_committed_answers_and_with_fusionlab(
        files: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("evo")
    import evo

    if evo.__version__ != RESULTS["evo_version"]:
        pytest.skip(f"evo {evo.__version__} installed, the answers are of "
                    f"{RESULTS['evo_version']}")
    checked = 0
    for run, cases in RUNS.items():
        live_cases = [c for c in cases if _fast(c)]
        if not live_cases:
            continue
        d = fusionlab_json(capsys, files, run[1], run[2], run[3])
        for case in live_cases:
            live = _evo_stats(files, copy.deepcopy(case))
            ours = d[case["tool"]][PART[case["relation"]]]
            for k in STATS:
                assert float(live[k]) == pytest.approx(case["stats"][k], rel=1e-12, abs=1e-15)
                assert rel_diff(ours[k], float(live[k]), ATOL[case["relation"]]) <= RTOL
            checked += 1
    assert checked >= 90


def test_associate_nearest_equals_evo_with_duplicates_and_offsets() -> None:
    sync = pytest.importorskip("evo.core.sync")
    rng = np.random.default_rng(7)
    for _ in range(2000):
        n_ref, n_est = rng.integers(1, 25, 2)
        # stamps on a 10 ms grid: many duplicates and exact ties
        ref_t = np.sort(np.round(rng.uniform(0, 0.5, n_ref), 2))
        est_t = np.sort(np.round(rng.uniform(0, 0.5, n_est), 2))
        max_diff = float(rng.choice([0.0, 0.005, 0.01, 0.05]))
        offset = float(rng.choice([0.0, 0.01, -0.02]))
        i_ref, i_est = associate_nearest(ref_t, est_t, max_diff, offset)
        if n_est > n_ref:
            e_ref, e_est = sync.matching_time_indices(ref_t, est_t, max_diff, offset)
        else:
            e_est, e_ref = sync.matching_time_indices(est_t, ref_t, max_diff, -offset)
        assert i_ref.tolist() == list(e_ref) and i_est.tolist() == list(e_est)


def test_gzip_files_are_read_as_their_content(files: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The shipped .gz files evaluated directly give exactly what their decompressed copies
    give (every text reader goes through gzip for a name ending in .gz)."""
    case = next(c for c in RESULTS["cases"] if c["tool"] == "ape" and c["flags"] == ["-as"])
    plain = fusionlab_json(capsys, files, case["ref"], case["est"], ("-as",))
    capsys.readouterr()
    argv = ["evaluate", "--ref", str(DATA / case["ref"]), "--est", str(DATA / case["est"]),
            "-as", "--json"]
    assert case["ref"].endswith(".gz") and main(argv) == 0, capsys.readouterr().err
    packed = json.loads(capsys.readouterr().out)
    assert packed["ape"] == plain["ape"] and packed["alignment"] == plain["alignment"]
