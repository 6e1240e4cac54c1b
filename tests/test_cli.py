"""The command line: simulate, info, errors as one line with exit code 2, nothing half-written."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from fusionlab.io import load_dataset, save_dataset, write_tum
from fusionlab.types import Trajectory
from fusionlab_cli import main


def run_cli(*args: str) -> tuple[int, str, str]:
    p = subprocess.run([sys.executable, "-m", "fusionlab_cli", *args], capture_output=True,
                       text=True, timeout=300)
    return p.returncode, p.stdout, p.stderr


@pytest.fixture(scope="module")
def smoke_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "smoke.h5"
    assert main(["simulate", "--preset", "smoke", "--out", str(out), "--quiet"]) == 0
    return out


def test_simulate_writes_a_loadable_dataset_and_info_summarizes_it(
    smoke_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ds = load_dataset(smoke_file)
    assert len(ds) == 4
    assert main(["info", str(smoke_file)]) == 0
    out = capsys.readouterr().out
    assert "4 recordings" in out and "2400 camera frames" in out
    assert "split paper: train 1440, validation 160, test 800 frames" in out


def test_bad_input_is_one_line_and_exit_code_2(tmp_path: Path, smoke_file: Path) -> None:
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5 at all")
    code, out, err = run_cli("info", str(bad))
    assert code == 2
    assert err.strip().count("\n") == 0 and "Traceback" not in err
    assert str(bad) in err
    code, _, err = run_cli("info", str(tmp_path / "missing.h5"))
    assert code == 2 and "Traceback" not in err and "missing.h5" in err
    code, _, err = run_cli("simulate", "--preset", "nope", "--out", str(tmp_path / "x.h5"),
                           "--quiet")
    assert code == 2 and "unknown preset 'nope'" in err
    assert not (tmp_path / "x.h5").exists()


def test_nan_in_a_valid_sample_names_file_recording_stream_and_index(
    tmp_path: Path, smoke_file: Path
) -> None:
    path = tmp_path / "nan.h5"
    save_dataset(load_dataset(smoke_file), path)
    with h5py.File(path, "r+") as f:
        values = f["recordings/s1-cam3/streams/mag/values"]
        v = values[...]
        v[17, 2] = np.nan
        values[...] = v
    code, _, err = run_cli("info", str(path))
    assert code == 2
    assert "recording 's1-cam3'" in err and "stream 'mag'" in err and "index 17" in err
    assert str(path) in err


def test_simulate_along_an_imported_trajectory(tmp_path: Path) -> None:
    t = np.arange(0, 12.0, 0.01)
    pos = np.c_[0.02 * np.sin(0.5 * t), 0.01 * np.cos(0.3 * t), 0.005 * np.sin(0.2 * t)]
    ang = np.c_[0.2 * np.sin(0.4 * t), 0.1 * np.cos(0.3 * t), 0.3 * t]
    from scipy.spatial.transform import Rotation

    q = Rotation.from_rotvec(ang).as_quat()
    tum = tmp_path / "gt.tum"
    write_tum(Trajectory(t, pos, q), tum)
    out = tmp_path / "imported.h5"
    assert main(["simulate", "--trajectory", str(tum), "--out", str(out), "--quiet"]) == 0
    ds = load_dataset(out)
    (rec,) = ds.recordings.values()
    assert rec.meta.trajectory_kind == "imported"
    assert len(rec.evo) == int(11.99 * 25)
    # the shape of the imported motion is kept (it is only moved below the array)
    span = np.ptp(rec.gt.positions_m, axis=0)
    np.testing.assert_allclose(span, np.ptp(pos[: len(rec.evo) * 4], axis=0), rtol=0.05)
    # a trajectory that does not fit under the array is refused with a clear error
    big = tmp_path / "big.tum"
    write_tum(Trajectory(t, 50 * pos, q), big)
    code, _, err = run_cli("simulate", "--trajectory", str(big), "--out",
                           str(tmp_path / "big.h5"), "--quiet")
    assert code == 2 and "big.tum" in err and "Traceback" not in err
    assert not (tmp_path / "big.h5").exists()


def test_train_variant_and_overrides_reach_the_checkpoint(tmp_path: Path,
                                                          smoke_file: Path) -> None:
    from deep.checkpoint import load_checkpoint
    from deep.config import ANCHORED_CONFIG, AnchorMode

    out = tmp_path / "a.pt"
    assert main(["train", "--dataset", str(smoke_file), "--variant", "anchored", "--epochs", "1",
                 "--hidden", "6", "--no-mag-to-core", "--base-loss", "0.5", "--threads", "1",
                 "--out", str(out)]) == 0
    ck = load_checkpoint(out)
    assert ck.config.anchor is AnchorMode.RESIDUAL_ROTATION and ck.config.hidden_size == 6
    assert ck.config.mag_to_core is False  # the override
    assert ck.config.base_loss == 0.5 and ck.config.camera_extrinsics  # override; the variant's
    # the learnt extrinsics' rows are the training recordings' cameras, saved with the weights
    assert ck.model.cameras and len(ck.model.cameras) == ck.model.cam_rotvec.shape[0]
    assert ck.config.head_skip is ANCHORED_CONFIG.head_skip  # the variant's setting
    assert ck.config.chunks_per_sequence == ANCHORED_CONFIG.chunks_per_sequence
    assert "--variant anchored" in ck.info["command"] and "--no-mag-to-core" in ck.info["command"]
    assert "--base-loss 0.5" in ck.info["command"]
    # the training curve lands beside the checkpoint (a real PNG), unless --no-plot
    png = out.with_suffix(".png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out2 = tmp_path / "c.pt"
    assert main(["train", "--dataset", str(smoke_file), "--epochs", "1", "--hidden", "4",
                 "--threads", "1", "--no-plot", "--out", str(out2)]) == 0
    assert out2.is_file() and not out2.with_suffix(".png").exists()
    code, _, err = run_cli("train", "--dataset", str(smoke_file), "--variant", "nope",
                           "--out", str(tmp_path / "b.pt"))
    assert code == 2 and "unknown --variant 'nope'" in err and "Traceback" not in err
    assert not (tmp_path / "b.pt").exists()


def test_the_compare_summary_keeps_a_long_method_name_apart_from_its_status() -> None:
    """The summary table's method column widens for a name longer than its 28 characters
    (``graph-batch-selfcal-registered`` ran into its status, 'registeredok', before)."""
    from fusionlab_cli.compare import name_width

    names = ["ekf", "graph-batch-selfcal-registered"]
    w = name_width(names)
    assert f"{names[1]:<{w}}{'ok':<13}".split() == [names[1], "ok"]
    assert name_width(["ekf", "graph-batch"]) == 28  # the usual table is unchanged
