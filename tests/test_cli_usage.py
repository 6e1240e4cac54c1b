"""Command-line usage errors: one line on stderr, exit code 2, never a traceback.

Runs the real console entry as a subprocess, on whatever typer is installed: typer >= 0.26
vendors click as ``typer._click`` and installs no ``click``; older typer raises ``click``'s own
classes.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest


def run_cli(*args: str, code: str | None = None) -> tuple[int, str, str]:
    cmd = [sys.executable, "-m", "fusionlab_cli", *args] if code is None else [
        sys.executable, "-c", code, *args]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    return p.returncode, p.stdout, p.stderr


def assert_usage_error(args: list[str], command: str | None, *named: str,
                       code: str | None = None) -> str:
    rc, _, err = run_cli(*args, code=code)
    assert "Traceback" not in err, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].strip(), err
    line = lines[0]
    prefix = f"fusionlab {command}: error: " if command else "fusionlab: error: "
    assert line.startswith(prefix), line
    for word in named:
        assert word.lower() in line.lower(), (word, line)
    assert "<" not in line and "object at 0x" not in line, line  # no Python reprs
    assert rc == 2, (rc, err)
    return line


@pytest.mark.parametrize(
    ("args", "command", "named"),
    [
        (["compare", "--workers", "abc"], "compare", ["--workers"]),
        (["simulate", "--seed", "x", "--out", "F.h5"], "simulate", ["--seed"]),
        (["info"], "info", ["path"]),
        (["simulate"], "simulate", ["--out"]),
        (["info", "A.h5", "B.h5"], "info", ["B.h5"]),
        (["methods", "extra"], "methods", ["extra"]),
        (["info", "F.h5", "--nope"], "info", ["--nope"]),
        (["compare", "--frobnicate"], "compare", ["--frobnicate"]),
        (["--frobnicate"], None, ["--frobnicate"]),
        (["no-such-command"], None, ["no-such-command"]),
        (["train", "--epochs", "x"], "train", ["--epochs"]),
        (["train", "--dropout", "lots"], "train", ["--dropout"]),
    ],
    ids=["bad-int-option", "bad-int-option-2", "missing-argument", "missing-option",
         "extra-argument", "extra-argument-2", "unknown-option", "unknown-option-2",
         "unknown-global-option", "unknown-command", "bad-generated-option",
         "bad-generated-option-2"],
)
def test_usage_error_is_one_line_naming_the_command_and_the_offender(
    tmp_path: Path, args: list[str], command: str | None, named: list[str]
) -> None:
    assert_usage_error(args, command, *named)
    assert not (tmp_path / "F.h5").exists()


@pytest.mark.parametrize(
    ("args", "named"),
    [
        (["--dropout", "1.5"], ["dropout must be in [0, 1)"]),
        (["--rotation", "nope"], ["unknown rotation 'nope'", "euler-vector"]),
        (["--variant", "anchored", "--no-body-rotation", "--rotation", "quaternion"],
         ["camera_extrinsics needs"]),
        (["--seed", "-1"], ["--seed must be >= 0"]),
    ],
    ids=["out-of-range", "unknown-enum", "inconsistent-with-the-variant", "negative-seed"],
)
def test_a_bad_train_setting_is_one_line_before_any_work(tmp_path: Path, args: list[str],
                                                         named: list[str]) -> None:
    """Checked by DeepConfig before the data are simulated: the generated options say what the
    config says."""
    assert_usage_error(["train", "--preset", "smoke", "--out", str(tmp_path / "m.pt"), *args],
                       None, *named)
    assert not (tmp_path / "m.pt").exists()


def test_train_help_offers_every_config_field() -> None:
    import os

    from deep.config import DeepConfig
    from fusionlab.options import option_specs

    p = subprocess.run([sys.executable, "-m", "fusionlab_cli", "train", "--help"],
                       capture_output=True, text=True, timeout=120,
                       env={**os.environ, "COLUMNS": "200"})  # no flag wrapped or cut
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    flat = " ".join(p.stdout.split())
    for spec in option_specs(DeepConfig):
        assert f"--{spec.flag}" in flat, spec  # --seed included: the command's own option
    for old in ("--epochs", "--hidden", "--sequence-windows", "--time-budget", "--threads",
                "--no-head-skip", "--no-mag-to-core", "--no-camera-extrinsics", "--base-loss"):
        assert old in flat, old


def test_a_directory_where_a_dataset_is_expected_names_the_path(tmp_path: Path) -> None:
    folder = tmp_path / "a-folder"
    folder.mkdir()
    assert_usage_error(["info", str(folder)], None, str(folder))


def test_a_missing_dataset_names_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-dir" / "missing.h5"
    assert_usage_error(["info", str(missing)], None, str(missing))


def test_a_file_without_read_permission_names_the_path(tmp_path: Path) -> None:
    import os

    if os.geteuid() == 0:
        pytest.skip("root reads a mode-000 file; the directory and missing cases cover this")
    locked = tmp_path / "locked.h5"
    locked.write_bytes(b"\x89HDF\r\n\x1a\n")
    locked.chmod(0)
    try:
        assert_usage_error(["info", str(locked)], None, str(locked))
    finally:
        locked.chmod(0o600)


def test_help_exits_0_with_usage_on_stdout() -> None:
    rc, out, err = run_cli("--help")
    assert rc == 0, err
    assert "Usage" in out and "fusionlab" in out and "simulate" in out
    assert "Traceback" not in err
    rc, out, err = run_cli("info", "--help")
    assert rc == 0, err
    assert "Usage" in out and "info" in out
    assert "Traceback" not in err


def test_no_arguments_prints_the_help_not_an_error() -> None:
    rc, out, err = run_cli()
    assert rc == 0, err
    assert "Usage" in out and "simulate" in out and "compare" in out
    assert "error" not in err.lower() and "Traceback" not in err


@pytest.mark.skipif(importlib.util.find_spec("typer._click") is None,
                    reason="this typer needs the click package itself")
def test_usage_errors_need_no_click_package() -> None:
    """Even where ``click`` is installed beside a typer that vendors it, it is never imported."""
    code = ("import sys; sys.modules['click'] = None; sys.argv[0] = 'fusionlab'; "
            "from fusionlab_cli import main; sys.exit(main(sys.argv[1:]))")
    assert_usage_error(["info"], "info", "path", code=code)
    assert_usage_error(["compare", "--workers", "abc"], "compare", "--workers", code=code)
