"""The loose oracle of ``tools/tight-gap --method graph-batch`` (issue #18's premise, the
figures in reports/tight-gap/): what it gives the graph, how it scores, and its bad input."""

from __future__ import annotations

import importlib.machinery
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from baselines.calibration.types import Calibration
from evaluation.tuning import validation_error
from fusionlab.types import Dataset

TOOL = Path(__file__).resolve().parents[1] / "tools" / "tight-gap"


def _tool():
    loader = importlib.machinery.SourceFileLoader("tight_gap", str(TOOL))
    spec = importlib.util.spec_from_loader("tight_gap", loader)
    mod = importlib.util.module_from_spec(spec)
    loader.exec_module(mod)
    return mod


def test_the_oracle_graph_gets_the_true_calibration_with_the_fitted_noise(smoke: Dataset) -> None:
    tool = _tool()
    train, test = smoke.parts("paper", "train"), smoke.parts("paper", "test")
    shipped = tool._loose("shipped", train, test)
    oracle = tool._loose("truth", train, test)
    truth = Calibration.from_truth(train)
    cal = oracle.calibration
    assert cal.noise == shipped.calibration.noise  # the ground-truth fit's noise levels
    assert np.allclose(cal.T_WS.translation, truth.T_WS.translation, rtol=0, atol=0)
    assert cal.T_BC.keys() == truth.T_BC.keys() and cal.p_BM_m.tolist() == truth.p_BM_m.tolist()
    # every test recording runs on its own true clock, none estimated from its streams
    assert not cal.estimate_unseen_clock
    for rec in test:
        assert cal.clocks[rec.name].offset_s == rec.truth.clock_offset_s
    # shipped's fitted calibration is not the truth (else the oracle would say nothing)
    assert not np.allclose(shipped.calibration.T_WS.translation, truth.T_WS.translation,
                           rtol=0, atol=1e-6)
    # the tool's T and R are the harness's validation error (one pooled RMSE per variant)
    t_mm, r_deg, d_deg = tool._errors(oracle, test[:2])
    assert (t_mm, r_deg) == pytest.approx(validation_error(oracle, test[:2]), rel=1e-12)
    assert 0.0 < d_deg < 10.0


@pytest.mark.parametrize("args, words", [
    (["--method", "graph-batch", "--variants", "shipped,array-truth"],
     "unknown variant(s) array-truth for graph-batch; known: shipped, truth"),
    (["--method", "graph-batch-tight", "--variants", "truth"], "unknown variant(s) truth"),
    (["--method", "graph-batch", "--seed", "7"], "not a development seed"),
])
def test_bad_variants_and_seeds_exit_2_before_any_work(args: list[str], words: str) -> None:
    out = subprocess.run([sys.executable, str(TOOL), *args], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 2, out.stderr
    assert words in out.stderr and "Traceback" not in out.stderr
