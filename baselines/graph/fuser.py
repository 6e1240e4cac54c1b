"""What the two graph fusers share: configuration, calibration (fitted, nominal or injected), the
graph's inputs for a recording, the output trajectory and the info they report."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.errors import MethodError
from fusionlab.types import Recording, Trajectory

from ..calibration.types import Calibration
from ..common import CalibratedFuser, Prepared, prepare
from .config import GraphConfig
from .inputs import GraphInputs, graph_inputs


def _trajectory(t: np.ndarray, R: np.ndarray, p: np.ndarray, name: str, rec: str) -> Trajectory:
    return Trajectory(t, p, Rotation.from_matrix(R).as_quat(), name=name, recording=rec)


class _GraphFuser(CalibratedFuser):
    """Shared parts: configuration, calibration (fitted, nominal or injected), preparation."""

    #: a smoother may drop, with hindsight, the stuck samples used before a detection
    _hindsight = False

    def __init__(self, config: GraphConfig | Mapping[str, Any] | None = None, *,
                 calibrated: bool = True, calibration: Calibration | None = None) -> None:
        super().__init__(GraphConfig.from_any(config), calibrated=calibrated,
                         calibration=calibration)

    def inputs(self, recording: Recording) -> GraphInputs:
        """The graph's inputs for a recording under this fuser's calibration and config."""
        return self._inputs(recording)[0]

    def _inputs(self, recording: Recording) -> tuple[GraphInputs, Prepared]:
        if self.calibration is None:
            raise MethodError(f"method '{self.name}' has no calibration: call fit() first",
                              recording=recording.name)
        if len(recording.evo) == 0:
            raise MethodError("recording has no camera frames", recording=recording.name)
        prep = prepare(recording, self.calibration)
        inp = graph_inputs(prep, self.config, hindsight=self._hindsight)
        skipped = int((recording.evo.valid & ~prep.evo.frame_valid).sum()
                      + (recording.mag.valid & ~prep.mag.valid).sum())
        return dataclasses.replace(inp, n_skipped=skipped), prep

    def _info(self, inp: GraphInputs, prep: Prepared) -> dict[str, Any]:
        return {
            "skipped": inp.n_skipped, "n_jumps": inp.n_jumps,
            "n_span_factors": sum(x is not None for x in inp.spans),
            **(inp.guard or {}),
            "calibrated": prep.calibration.calibrated,
            "clock_offset_s": prep.clock.offset_s, "clock_drift": prep.clock.drift,
            "n_frames": len(inp), "n_evo_factors": int(inp.inc_valid[1:].sum()),
            "n_bridge_factors": int((~inp.inc_valid[1:]).sum()),
            "n_mag_factors": len(inp.mag_frame), "n_mag_dropped": inp.n_dropped,
            "config": self.config.to_dict(),
        }
