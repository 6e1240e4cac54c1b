"""Inference with a trained Endo-VMFuseNet: whole recordings in one pass, or streaming.

Batch: a recording (or several, padded into one batch) goes through the network once from a zero
state; frame ``i`` gets the pose the network outputs there. Streaming (:class:`DeepStream`): push
EVO and magnetic samples one at a time in the order of their raw timestamps (on a tie, the
magnetic sample first, matching the batch rule "last magnetic sample at or before the frame");
every EVO push returns the pose at that frame. Both paths run the same sub-steps of
:class:`~deep.model.EndoVMFuseNetModel` and the same features, so they agree to float rounding
(tested).

A network on the raw readings (:class:`~deep.config.MagInput` ``HALL``) reads the ``hall``
samples in place of the ``mag`` ones (both on the magnetic clock) and ignores the ``mag`` ones;
the others ignore ``hall``.

A frame whose output does not decode (non-finite, degenerate rotation) is reported invalid and
carries the last good pose instead: a valid frame is never NaN. A streamed sample that cannot be
right (wrong length, non-finite, a zero quaternion or axis, a magnetic position beyond 1 m:
:func:`fusionlab.fuser.screen_measurement`) is consumed as an invalid sample, as the batch path
consumes a sample flagged invalid; one whose timestamp is not finite or not after the previous
one of its stream is skipped (an EVO frame then gets the last pose). Neither raises; both are
counted in :attr:`DeepStream.skipped`.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fusionlab.errors import MethodError
from fusionlab.fuser import Measurement, SampleScreen, StreamingFuser
from fusionlab.geometry import Pose
from fusionlab.types import EvoMapChain, Recording

from .config import MagInput
from .data import Chunk, PreparedRecording, SequenceArrays, build_sequence, collate
from .features import (
    AnchorFeatureState,
    EvoFeatureState,
    HallFeatureState,
    MagFeatureState,
    row_to_rotation,
    target_to_rotation,
)
from .model import EndoVMFuseNetModel, StepCell

__all__ = ["predict_sequences", "decode_poses", "predict_recordings", "DeepStream"]


def _whole(seq: SequenceArrays) -> Chunk:
    return Chunk(seq, 0, len(seq), 0, len(seq.mag))


@torch.inference_mode()
def predict_sequences(model: EndoVMFuseNetModel, seqs: Sequence[SequenceArrays], *,
                      batch_size: int = 64) -> list[tuple[np.ndarray, np.ndarray]]:
    """Raw network outputs (translation (N, 3) m, rotation representation (N, d)) per sequence.

    Sequences are padded at the end into batches; padding never reaches a real frame's output
    (every LSTM is causal and frames read only earlier magnetic samples).
    """
    was_training = model.training
    model.eval()
    device = model.target_shift.device
    results: list[tuple[np.ndarray, np.ndarray]] = []
    try:
        for b0 in range(0, len(seqs), batch_size):
            group = list(seqs[b0:b0 + batch_size])
            inp, _ = collate([_whole(s) for s in group], with_targets=False)
            inp.mag_len = None  # end padding is harmless here: the final state is discarded
            out, _ = model(inp.to(device))
            tr = out.translation.double().cpu().numpy()
            rr = out.rotation.double().cpu().numpy()
            for k, s in enumerate(group):
                results.append((tr[k, :len(s)], rr[k, :len(s)]))
    finally:
        model.train(was_training)
    return results


def decode_poses(translation: np.ndarray, rotation_raw: np.ndarray, model: EndoVMFuseNetModel,
                 fallback: Pose | None = None) -> tuple[Pose, np.ndarray]:
    """Poses and a validity mask; undecodable frames carry the last good pose (or fallback)."""
    rot, ok = target_to_rotation(rotation_raw, model.rotation_rep)
    ok &= np.isfinite(translation).all(axis=1)
    pos = np.array(translation, dtype=np.float64)
    if ok.all():
        return Pose(pos, rot), ok
    quat = rot.as_quat()
    if not ok.all():
        last_p = np.zeros(3) if fallback is None else np.asarray(fallback.translation)
        last_q = np.array([0, 0, 0, 1.0]) if fallback is None else fallback.quat_xyzw()
        for i in range(len(pos)):
            if ok[i]:
                last_p, last_q = pos[i], quat[i]
            else:
                pos[i], quat[i] = last_p, last_q
    return Pose(pos, Rotation.from_quat(quat)), ok


def predict_recordings(model: EndoVMFuseNetModel, recordings: Sequence[Recording],
                       initial_poses: Sequence[Pose | None] | None = None, *,
                       batch_size: int = 64) -> list[tuple[Pose, np.ndarray]]:
    """Poses of B in W at every camera frame of each recording, with validity masks."""
    anchors = list(initial_poses) if initial_poses is not None else [None] * len(recordings)
    if len(anchors) != len(recordings):
        raise ValueError("one initial pose per recording")
    seqs = []
    for rec, anchor in zip(recordings, anchors, strict=True):
        if model.anchor_mode.uses_anchor and anchor is None:
            raise MethodError(f"this Endo-VMFuseNet uses the anchor (anchor mode "
                              f"'{model.anchor_mode.value}'): pass initial_pose",
                              recording=rec.name)
        prep = PreparedRecording.from_recording(rec, model.mag_input, model.hall_full_scale_T)
        seqs.append(build_sequence(prep, 0, len(prep), model.rotation_rep, model.anchor_mode,
                                   anchor))
    raw = predict_sequences(model, seqs, batch_size=batch_size)
    return [decode_poses(t, r, model, a) for (t, r), a in zip(raw, anchors, strict=True)]


class DeepStream(StreamingFuser):
    """Causal, sample-by-sample Endo-VMFuseNet (see the module docstring for the push order).

    The network steps through a :class:`~deep.model.StepCell` (LSTM cells with the model's
    weights, the rest in float64 numpy on the CPU); each frame's output is decoded by
    :func:`deep.features.row_to_rotation`, the one-row form of the batch decoding.
    """

    def __init__(self, model: EndoVMFuseNetModel, initial_pose: Pose | None = None,
                 camera: str | None = None) -> None:
        if model.anchor_mode.uses_anchor and initial_pose is None:
            raise MethodError("this Endo-VMFuseNet uses the anchor: pass initial_pose")
        self._model = model.eval()
        self._rep = model.rotation_rep
        #: the camera's learnt extrinsics (camera_extrinsics; unknown: their mean), once; the
        #: anchor feature state maps the base through them
        ext = None
        if model.camera_extrinsics:
            with torch.inference_mode():
                r_bc, t_bc, scale = model.extrinsics(model.camera_index([camera], 1))
            ext = (r_bc[0].double().cpu().numpy(), t_bc[0].double().cpu().numpy(),
                   float(scale[0, 0]))
        self._cell = StepCell(self._model)
        self._evo = EvoFeatureState()
        self._chain = EvoMapChain()  # EVO's new maps chained, as the batch features see them
        #: the magnetic stream the network reads (the other one is ignored) and its features
        self._hall = model.mag_input is MagInput.HALL
        self._mag_stream = "hall" if self._hall else "mag"
        self._mag: MagFeatureState | HallFeatureState = (
            HallFeatureState(model.hall_sensors, model.hall_full_scale_T) if self._hall
            else MagFeatureState())
        self._anchor = None
        if initial_pose is not None and model.anchor_mode.uses_anchor:
            rep = model.rotation_rep if model.anchor_mode.has_base else None
            self._anchor = AnchorFeatureState(initial_pose, rep, ext)
        self._screen = SampleScreen()
        self._last_pose = initial_pose
        self._norm_evo = model.evo_norm.numpy_fn()
        self._norm_mag = model.mag_norm.numpy_fn()
        self._norm_anchor = None if model.anchor_norm is None else model.anchor_norm.numpy_fn()

    @property
    def skipped(self) -> dict[str, int]:
        """Samples consumed as invalid or skipped, counted by reason."""
        return dict(self._screen.skipped)

    def _hall_values(self, m: Measurement) -> np.ndarray:
        """A streamed raw-reading sample as K floats: one of another length (or not numbers) is
        consumed as a sample without usable readings and counted; a NaN or saturated reading
        is masked alone by the features (:func:`deep.features.hall_usable`), not counted."""
        k = self._model.hall_sensors
        try:
            values = np.asarray(m.values, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            values = np.empty(0)
        if values.shape != (k,):
            self._screen.count(f"hall: {values.size} values, not {k}")
            return np.full(k, np.nan)
        return values

    def push(self, m: Measurement) -> Pose | None:
        if m.stream not in (self._mag_stream, "evo"):
            return None  # the other magnetic stream (hall or mag) is not this network's input
        admitted = self._screen.admit(m)
        if admitted is None:
            return self._last_pose if m.stream == "evo" else None
        m = admitted
        if m.stream == self._mag_stream:
            values = self._hall_values(m) if self._hall else np.asarray(m.values)
            self._cell.mag(self._norm_mag(self._mag.step(m.t, values, bool(m.valid))))
            return None
        values = self._chain.step(np.asarray(m.values), bool(m.valid))
        x = self._norm_evo(self._evo.step(m.t, values, bool(m.valid)))
        a = base = None
        if self._anchor is not None and self._norm_anchor is not None:
            a = self._norm_anchor(self._anchor.step(m.t, values, bool(m.valid)))
            base = self._anchor.base
        t, r = self._cell.frame(x, a, base)
        rot = row_to_rotation(r, self._rep) if np.isfinite(t).all() else None
        if rot is not None:
            self._last_pose = Pose(t, rot)
        elif self._last_pose is None:  # as decode_poses: the identity before any good pose
            self._last_pose = Pose.identity()
        return self._last_pose
