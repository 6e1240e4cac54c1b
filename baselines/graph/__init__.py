"""GTSAM factor-graph fusion of EVO and 5-DoF magnetic localization (docs/architecture.md,
section 4).

One ``Pose3`` variable ``X(i) = T_WB(i)`` per camera frame. Factors (all built-in C++ factors):

- **EVO**: ``BetweenFactorPose3(X(i-1), X(i), dT_i)`` with ``dT_i = T_VB(i-1)^-1 T_VB(i)`` from
  :func:`baselines.common.prepare`; error ``Log(dT_i^-1 X(i-1)^-1 X(i))``, noise
  ``NoiseModel.evo_rot_rad`` / ``evo_trans_m`` per frame (optionally robust: EVO has outlier
  frames).
- **Bridge** across tracking losses (no usable increment): a weak ``BetweenFactorPose3`` of zero
  motion (or of the last usable increment), sigma ``bridge_speed * dt``, so that no variable is
  ever under-constrained (roll is observed by EVO alone).
- **Magnet position**: ``GPSFactorArm(X(j), p_WM, l_B)``, error ``p_WB + R_WB l_B - p_WM``.
- **Magnet axis**: ``AttitudeFactorPose3(X(j), nRef=m_W, bMeasured=b_B)``, zero when
  ``R_WB b_B = m_W`` (gtsam: ``nRef`` rotated into the body against ``bMeasured``).
- **Prior** on ``X(0)``: tight at ``initial_pose`` (the protocol grants the ground-truth body pose
  at the first test frame), else loose from the first magnetic sample with a free roll.

Time alignment (:mod:`baselines.graph.association`): a magnetic sample at camera time ``t_s``
(via the calibrated clock) is attached to a bracketing frame ``j`` with EVO's motion between
``t_j`` and ``t_s`` compensated in the body frame, as a lever arm ``l_B`` and a body axis ``b_B``;
:class:`MagAssociation` picks ``j`` (the next frame, the nearer one, or both, interpolated).

Robustness (``fusionlab faults``). Every sample is sanity-checked first
(:func:`baselines.common.prepare`, :func:`baselines.common.clean_sample`: non-finite, non-unit,
absurdly far or wrongly sized samples, and bit-identical repeats of the previous sample, are
skipped and counted in ``info['skipped']`` / the stream's ``skipped``). EVO frames pass
:class:`baselines.common.EvoTrack`: an increment beyond the capsule's physical speed (an
unflagged relocalization jump, a one-frame wrong match) is not an EVO factor but a bridge, and a
robust **span** factor of EVO's increment from the last trusted frame ties the frame after a
tracking loss or a wrong match (EVO's noise plus the relocalization error), with no bridge into
it. Magnetic samples pass :class:`baselines.common.MagGuard` (a stuck output against EVO's
motion is dropped; a magnetic clock jump is detected and re-locked online, the samples then
attached to the frames of their corrected times). The stuck samples used before the guard found
the run are taken back: the batch smoother leaves them out with hindsight, iSAM2 removes their
factors at the frame of the detection (``removeFactorIndices``; the poses already output stay).
Magnetic and EVO factors are Huber-robust.
Levenberg-Marquardt starts from a causal complementary estimate (EVO pulled toward the magnetic
samples) instead of EVO dead reckoning, and a consistency check flags frames whose pose the
magnetic samples contradict (invalid, not a confident wrong pose). iSAM2 retries an update that
GTSAM finds indeterminate without that frame's magnetic factors.

Solvers. :class:`GraphBatch` builds the whole graph and runs Levenberg-Marquardt (a smoother).
:class:`GraphISAM2` adds each frame's factors as the frame arrives (a sample is released at the
first frame at or after it) and records the newest pose right after each update: causal, earlier
outputs are never revised. Both build the same graph, but for the smoother's tighter bridge
across tracking losses (:attr:`GraphConfig.smoother_bridge_speed_m_s`) and its hindsight on
stuck magnetic samples; with the same bridge they agree at the last frame.

Speed (this 2-core machine, 3000 frames, ~14 800 factors): batch 0.3-0.5 s per recording (LM
4-6 iterations with fitted noise); iSAM2 0.24 ms per frame on average, 99th percentile 0.8 ms
(CPU time; wall-clock percentiles grow with the machine's load). See :func:`bench_graph`.

Layout (docs/architecture.md, section 2), one trade per module: ``config`` (:class:`GraphConfig`
and its enums), ``association`` (samples attached to frames with motion compensation, whole
arrays or one sample at a time), ``inputs`` (:class:`GraphInputs` from a prepared recording:
EVO's track and spans, the magnetic guard; the per-frame records), ``factors`` (the factors and
their noise models, gtsam pose conversions), ``consistency`` (frames the magnetic samples
contradict), ``fuser`` (what both fusers share), ``batch`` (:class:`GraphBatch`), ``engine``
(the incremental iSAM2 engine), ``isam2`` (:class:`GraphISAM2`), ``stream``
(:class:`GraphISAM2Stream`), ``oracle`` (:func:`oracle_noise`), ``bench`` (:func:`bench_graph`,
:func:`bench_graph_selfcal`), ``selfcal`` (:class:`GraphBatchSelfCal`: the calibration as
variables, the lab's from the training streams first; :func:`fit_lab`), ``calgraph`` (its factors
evaluated in bulk and its Levenberg-Marquardt solver).
"""

from __future__ import annotations

from ..common import recording_measurements
from .association import associate_magnetic
from .batch import GraphBatch
from .bench import bench_graph, bench_graph_selfcal
from .config import GraphConfig, LossBridge, MagAssociation, RobustKernel
from .inputs import GraphInputs, graph_inputs
from .isam2 import GraphISAM2
from .oracle import oracle_noise
from .selfcal import (
    GraphBatchSelfCal,
    GraphBatchSelfCalRegistered,
    GraphSelfCalConfig,
    LabCalibration,
    fit_lab,
)
from .stream import GraphISAM2Stream

__all__ = [
    "RobustKernel",
    "MagAssociation",
    "LossBridge",
    "GraphConfig",
    "GraphInputs",
    "graph_inputs",
    "associate_magnetic",
    "GraphBatch",
    "GraphBatchSelfCal",
    "GraphBatchSelfCalRegistered",
    "GraphSelfCalConfig",
    "LabCalibration",
    "fit_lab",
    "GraphISAM2",
    "GraphISAM2Stream",
    "recording_measurements",
    "oracle_noise",
    "bench_graph",
    "bench_graph_selfcal",
]
