"""Windowed data for Endo-VMFuseNet: from :class:`~fusionlab.types.Recording` to padded tensors.

A *sequence* is what the network sees from a zero state: frames ``[i0, i1)`` of a recording and
the magnetic samples whose raw timestamps lie in ``[t_cam[i0], t_cam[i1 - 1]]``, exactly as
slicing a recording by time would give them at test time. Features are computed per sequence
(:mod:`deep.features`), so a training window starts as blind as a test recording does.

Training (stateful truncated BPTT): each epoch draws sequences of ``window_frames *
chunks_per_sequence`` frames at random starts (a seeded ``numpy.random.Generator``), about one
pass over the training frames; a batch of sequences is cut into chunks of ``window_frames``
frames; the hidden state is carried (detached) from chunk to chunk and an optimiser step follows
every chunk. Magnetic samples belong to the chunk of the first frame at or after them.
``chunks_per_sequence = 1`` gives independent random windows.

Normalisation statistics come from the training sequences only and are written into the model's
buffers (:func:`fit_normalization`).

The magnetic input is the solver's pose (``mag`` stream) or, for a network on the raw readings
(:class:`~deep.config.MagInput` ``HALL``), the ``hall`` stream, on the same magnetic clock: a
:class:`PreparedRecording` holds whichever its network reads, and :func:`build_sequence` computes
the matching features.
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from fusionlab.errors import MethodError
from fusionlab.geometry import Pose
from fusionlab.types import Recording, chain_evo_maps

from .config import AnchorMode, DeepConfig, HallScale, MagInput, RotationRep
from .features import (
    ANCHOR_LAYOUT,
    ANCHOR_REL_COLUMNS,
    EVO_LAYOUT,
    Column,
    anchor_base,
    anchor_features,
    evo_features,
    hall_features,
    mag_features,
    rotation_to_target,
    target_to_rotation,
)
from .model import EndoVMFuseNetModel, HallNorm, NetInput

__all__ = [
    "PreparedRecording",
    "SequenceArrays",
    "Chunk",
    "build_sequence",
    "split_chunks",
    "collate",
    "sample_sequences",
    "Step",
    "epoch_batches",
    "fit_normalization",
    "hall_sensor_count",
    "init_head_skip",
    "recordings_fingerprint",
    "carve_validation",
]


@dataclass(frozen=True, eq=False)
class PreparedRecording:
    """The raw arrays of one recording (streams on their own clocks, gt if present).

    ``mag_*`` are the magnetic input the network reads (``mag_input``): the solver's pose (M, 6)
    or the raw readings (M, K) with the level at which one is saturated."""

    name: str
    t_cam: np.ndarray
    evo_values: np.ndarray
    evo_valid: np.ndarray
    t_mag: np.ndarray
    mag_values: np.ndarray
    mag_valid: np.ndarray
    gt_pos: np.ndarray | None = None
    gt_rot: Rotation | None = None
    camera: str = ""  #: ``meta.camera`` (per-camera learnt extrinsics)
    mag_input: MagInput = MagInput.POSE
    hall_full_scale_T: float = math.inf  #: ``MagInput.HALL``: readings this large are masked

    @classmethod
    def from_recording(cls, rec: Recording, mag_input: MagInput = MagInput.POSE,
                       hall_full_scale_T: float = math.inf) -> PreparedRecording:
        """The arrays of ``rec`` for a network whose magnetic LSTM reads ``mag_input``."""
        if len(rec.evo) == 0:
            raise MethodError("recording has no camera frames", recording=rec.name, stream="evo")
        if rec.evo.values.shape[1] < 7 or rec.mag.values.shape[1] < 6:
            raise MethodError("evo needs 7 columns (x y z qx qy qz qw), mag 6 (p_S, m_S)",
                              recording=rec.name)
        gt_pos = gt_rot = None
        if rec.gt is not None:
            if not np.array_equal(rec.gt.t, rec.frame_times):
                raise MethodError("ground truth is not given at the camera frames",
                                  recording=rec.name, stream="gt")
            gt_pos, gt_rot = np.asarray(rec.gt.positions_m), rec.gt.rotations
        if mag_input is MagInput.HALL:
            if "hall" not in rec.streams:
                raise MethodError("this network reads the raw Hall readings, and the recording "
                                  "has no 'hall' stream (docs/conventions.md, \"Streams of a "
                                  "recording\")", recording=rec.name, stream="hall")
            hall = rec.streams["hall"]  # on the mag clock (Recording checks the timestamps)
            t_mag, mag_values, mag_valid = hall.t, hall.values, hall.valid
        else:
            t_mag, mag_values, mag_valid = rec.mag.t, rec.mag.values[:, :6], rec.mag.valid
        return cls(rec.name, np.asarray(rec.evo.t), np.asarray(rec.evo.values[:, :7]),
                   np.asarray(rec.evo.valid), np.asarray(t_mag), np.asarray(mag_values),
                   np.asarray(mag_valid), gt_pos, gt_rot, rec.meta.camera, mag_input,
                   float(hall_full_scale_T))

    def __len__(self) -> int:
        return len(self.t_cam)

    @functools.cached_property
    def evo_chained(self) -> np.ndarray:
        """EVO's poses with its new maps chained into the first one's frame
        (:func:`fusionlab.types.chain_evo_maps`; docs/conventions.md, "EVO maps"): what the
        features see. The raw values themselves when EVO kept one map."""
        return chain_evo_maps(self.evo_values, self.evo_valid)

    def gt_pose(self, i: int) -> Pose:
        if self.gt_pos is None or self.gt_rot is None:
            raise MethodError("recording has no ground truth", recording=self.name)
        return Pose(self.gt_pos[i], self.gt_rot[i])

    def continued_by(self, later: PreparedRecording) -> bool:
        """Whether ``later`` is the same recording's next part (same name, both streams start
        after this part's last sample): the two can be joined into one sequence."""
        return (later.name == self.name and len(self) > 0 and len(later) > 0
                and later.t_cam[0] > self.t_cam[-1]
                and (len(later.t_mag) == 0 or len(self.t_mag) == 0
                     or later.t_mag[0] > self.t_mag[-1]))

    def joined(self, later: PreparedRecording) -> PreparedRecording:
        """This part followed by ``later`` (see :meth:`continued_by`)."""
        if not self.continued_by(later):
            raise MethodError("recording parts do not continue each other", recording=later.name)
        gt_pos = gt_rot = None
        if self.gt_pos is not None and later.gt_pos is not None and self.gt_rot is not None \
                and later.gt_rot is not None:
            gt_pos = np.concatenate([self.gt_pos, later.gt_pos])
            gt_rot = Rotation.concatenate([self.gt_rot, later.gt_rot])
        return PreparedRecording(
            self.name, np.concatenate([self.t_cam, later.t_cam]),
            np.concatenate([self.evo_values, later.evo_values]),
            np.concatenate([self.evo_valid, later.evo_valid]),
            np.concatenate([self.t_mag, later.t_mag]),
            np.concatenate([self.mag_values, later.mag_values]),
            np.concatenate([self.mag_valid, later.mag_valid]), gt_pos, gt_rot, self.camera,
            self.mag_input, self.hall_full_scale_T)


@dataclass(frozen=True, eq=False)
class SequenceArrays:
    """Features and targets of one sequence (see the module docstring)."""

    name: str
    evo: np.ndarray  # (N, Fe)
    mag: np.ndarray  # (M, Fm)
    mag_idx: np.ndarray  # (N,) int: #mag samples at or before each frame
    anchor: np.ndarray | None  # (N, Fa)
    target_pos: np.ndarray | None  # (N, 3)
    target_rot: np.ndarray | None  # (N, rep.dim)
    rate_key: float = 0.0  # camera rate, rounded (batching key)
    base: np.ndarray | None = None  # (N, 3 + rep.dim + 12): residual-mode base pose
    #: validation: frames before this one are context (run through, not scored)
    score_from: int = 0
    camera: str = ""  #: the recording's ``meta.camera``

    def __len__(self) -> int:
        return len(self.evo)


def build_sequence(prep: PreparedRecording, i0: int, i1: int, rep: RotationRep,
                   anchor_mode: AnchorMode, anchor_pose: Pose | None = None) -> SequenceArrays:
    """Features (and targets, if gt) of frames ``[i0, i1)`` seen from a zero state.

    In anchor mode the anchor is ``anchor_pose`` or, if None, the gt pose at frame ``i0``.
    """
    t = prep.t_cam[i0:i1]
    j0 = int(np.searchsorted(prep.t_mag, t[0], side="left"))
    j1 = int(np.searchsorted(prep.t_mag, t[-1], side="right"))
    t_mag = prep.t_mag[j0:j1]
    evo_values = prep.evo_chained
    evo = evo_features(t, evo_values[i0:i1], prep.evo_valid[i0:i1])
    if prep.mag_input is MagInput.HALL:
        mag = hall_features(t_mag, prep.mag_values[j0:j1], prep.mag_valid[j0:j1],
                            prep.hall_full_scale_T)
    else:
        mag = mag_features(t_mag, prep.mag_values[j0:j1], prep.mag_valid[j0:j1])
    mag_idx = np.searchsorted(t_mag, t, side="right")
    anchor = base = None
    if anchor_mode.uses_anchor:
        if anchor_pose is None:
            anchor_pose = prep.gt_pose(i0)
        anchor = anchor_features(t, evo_values[i0:i1], prep.evo_valid[i0:i1], anchor_pose)
        if anchor_mode.has_base:
            base = anchor_base(evo_values[i0:i1], prep.evo_valid[i0:i1], anchor_pose, rep)
    tp = tr = None
    if prep.gt_pos is not None and prep.gt_rot is not None:
        tp = prep.gt_pos[i0:i1]
        tr = rotation_to_target(prep.gt_rot[i0:i1], rep)
    rate = round(1.0 / float(np.median(np.diff(t)))) if len(t) > 1 else 0.0
    return SequenceArrays(prep.name, evo, mag, mag_idx, anchor, tp, tr, float(rate), base,
                          camera=prep.camera)


@dataclass(frozen=True, eq=False)
class Chunk:
    """Frames ``[f0, f1)`` of a sequence, its magnetic samples ``[m0, m1)``, local gather index."""

    seq: SequenceArrays
    f0: int
    f1: int
    m0: int
    m1: int

    @property
    def mag_idx(self) -> np.ndarray:
        return self.seq.mag_idx[self.f0:self.f1] - self.m0


def split_chunks(seq: SequenceArrays, window: int) -> list[Chunk]:
    """Cut a sequence into chunks of ``window`` frames (the last may be shorter)."""
    chunks = []
    m0 = 0
    for f0 in range(0, len(seq), window):
        f1 = min(f0 + window, len(seq))
        m1 = int(seq.mag_idx[f1 - 1])
        chunks.append(Chunk(seq, f0, f1, m0, m1))
        m0 = m1
    return chunks


def collate(chunks: Sequence[Chunk | None], *, n_frames: int | None = None,
            with_targets: bool = True) -> tuple[NetInput, dict[str, torch.Tensor]]:
    """Pad chunks (``None``: an empty lane) into one :class:`NetInput` and its targets + mask."""
    real = [c for c in chunks if c is not None]
    if not real:
        raise ValueError("collate needs at least one chunk")
    b = len(chunks)
    n = n_frames or max(c.f1 - c.f0 for c in real)
    L = max(c.m1 - c.m0 for c in real)
    anchor_dim = None if real[0].seq.anchor is None else real[0].seq.anchor.shape[1]
    rot_dim = None if real[0].seq.target_rot is None else real[0].seq.target_rot.shape[1]
    evo = np.zeros((b, n, len(EVO_LAYOUT)), np.float32)
    mag = np.zeros((b, L, real[0].seq.mag.shape[1]), np.float32)
    idx = np.zeros((b, n), np.int64)
    mlen = np.zeros(b, np.int64)
    mask = np.zeros((b, n), bool)
    anchor = None if anchor_dim is None else np.zeros((b, n, anchor_dim), np.float32)
    base_dim = None if real[0].seq.base is None else real[0].seq.base.shape[1]
    base = None if base_dim is None else np.zeros((b, n, base_dim), np.float32)
    tpos = np.zeros((b, n, 3), np.float32)
    trot = None if rot_dim is None else np.zeros((b, n, rot_dim), np.float32)
    for k, c in enumerate(chunks):
        if c is None:
            mlen[k] = L
            continue
        s, k_n, k_m = c.seq, c.f1 - c.f0, c.m1 - c.m0
        evo[k, :k_n] = s.evo[c.f0:c.f1]
        mag[k, :k_m] = s.mag[c.m0:c.m1]
        idx[k, :k_n] = c.mag_idx
        idx[k, k_n:] = k_m
        # only a lane whose state goes on to its next chunk needs its exact sample count
        mlen[k] = k_m if c.f1 < len(s) else L
        mask[k, :k_n] = True
        if anchor is not None and s.anchor is not None:
            anchor[k, :k_n] = s.anchor[c.f0:c.f1]
        if base is not None and s.base is not None:
            base[k, :k_n] = s.base[c.f0:c.f1]
        if with_targets and s.target_pos is not None:
            tpos[k, :k_n] = s.target_pos[c.f0:c.f1]
            if trot is not None and s.target_rot is not None:
                trot[k, :k_n] = s.target_rot[c.f0:c.f1]
    inp = NetInput(torch.from_numpy(evo), torch.from_numpy(mag), torch.from_numpy(idx),
                   torch.from_numpy(mlen), None if anchor is None else torch.from_numpy(anchor),
                   None if base is None else torch.from_numpy(base),
                   tuple(c.seq.camera if c is not None else "" for c in chunks))
    targets = {"mask": torch.from_numpy(mask)}
    if with_targets:
        targets["pos"] = torch.from_numpy(tpos)
        if trot is not None:
            targets["rot"] = torch.from_numpy(trot)
    return inp, targets


def sample_sequences(preps: Sequence[PreparedRecording], config: DeepConfig,
                     rng: np.random.Generator) -> list[SequenceArrays]:
    """One epoch's training sequences: about one pass over the frames, random starts, shuffled."""
    length = config.sequence_frames
    out: list[SequenceArrays] = []
    for prep in preps:
        n = len(prep)
        if n < 2:
            continue
        if n <= length:
            starts = [0]
            seq_len = n
        else:
            k = max(1, int(round(n / length)))
            starts = rng.integers(0, n - length + 1, size=k).tolist()
            seq_len = length
        for s in starts:
            out.append(build_sequence(prep, int(s), int(s) + seq_len, config.rotation,
                                      config.anchor))
    order = rng.permutation(len(out))
    return [out[i] for i in order]


@dataclass(frozen=True, eq=False)
class Step:
    """One optimiser step of a batch: the collated chunks of this process's lanes."""

    inp: NetInput
    targets: dict[str, torch.Tensor]
    #: real frames of the step over the whole batch, every shard's lanes together (the loss's
    #: denominator: the mean over the global batch, whatever the shard)
    frames: int
    #: no lane of this shard is left at this step: ``inp`` is a stand-in (another shard's chunk,
    #: its mask all False) so that the step still runs; the state carried so far is void
    stand_in: bool = False


def epoch_batches(seqs: Sequence[SequenceArrays], config: DeepConfig,
                  rng: np.random.Generator | None = None, *, rank: int = 0,
                  world_size: int = 1) -> Iterator[list[Step]]:
    """Batches of sequences, each as its list of collated chunks (state carried between them).

    Sequences are sorted by camera rate (stably, so their shuffled order survives within a rate)
    before they are cut into batches: the chunks of a batch then hold nearly as many magnetic
    samples, which keeps the magnetic LSTM's masked tail short. ``rng`` shuffles the batches.

    Data-parallel training (``world_size`` processes, this one ``rank``): every process draws
    the same batches (the same ``rng`` seed) and keeps lanes ``rank, rank + world_size, ...`` of
    each (the interleaving of ``torch.utils.data.DistributedSampler``, without its padding: a
    batch of B sequences is B / world_size per process), so that the processes together run
    exactly one process's batch. One process (the default) keeps every lane.
    """
    order = sorted(range(len(seqs)), key=lambda k: seqs[k].rate_key)
    groups = [[seqs[k] for k in order[b0:b0 + config.batch_size]]
              for b0 in range(0, len(order), config.batch_size)]
    if rng is not None:
        groups = [groups[k] for k in rng.permutation(len(groups))]
    for group in groups:
        per_lane = [split_chunks(s, config.window_frames) for s in group]
        n_chunks = max(len(c) for c in per_lane)
        steps = []
        for c in range(n_chunks):
            lane_chunks = [ch[c] if c < len(ch) else None for ch in per_lane]
            frames = sum(ch.f1 - ch.f0 for ch in lane_chunks if ch is not None)
            mine = lane_chunks[rank::world_size]
            if any(ch is not None for ch in mine):
                steps.append(Step(*collate(mine, n_frames=config.window_frames), frames))
                continue
            inp, targets = collate([next(ch for ch in lane_chunks if ch is not None)],
                                   n_frames=config.window_frames)
            targets["mask"] = torch.zeros_like(targets["mask"])
            steps.append(Step(inp, targets, frames, stand_in=True))
        yield steps


# ------------------------------------------------------------------------------------------------
# normalisation statistics
# ------------------------------------------------------------------------------------------------


def _column_stats(x: np.ndarray, layout: tuple[Column, ...]) -> tuple[np.ndarray, np.ndarray]:
    names = [c.name for c in layout]
    shift = np.zeros(len(layout))
    scale = np.ones(len(layout))
    for k, col in enumerate(layout):
        if col.kind == "flag":
            continue
        rows = x[:, names.index(col.gate)] > 0.5 if col.gate is not None else slice(None)
        v = x[rows, k]
        v = v[np.isfinite(v)]
        if len(v) == 0:
            continue
        if col.kind == "logdt":
            shift[k] = float(np.median(v))
        else:
            shift[k] = float(np.mean(v))
            sd = float(np.std(v))
            scale[k] = sd if sd > 1e-9 else 1.0
    return shift, scale


def fit_normalization(model: EndoVMFuseNetModel, preps: Sequence[PreparedRecording],
                      config: DeepConfig) -> None:
    """Input statistics and target scaling from whole training recordings, into the buffers."""
    seqs = [build_sequence(p, 0, len(p), config.rotation, config.anchor) for p in preps]
    evo = np.concatenate([s.evo for s in seqs])
    mag = np.concatenate([s.mag for s in seqs])
    pos = np.concatenate([s.target_pos for s in seqs if s.target_pos is not None])
    model.evo_norm.set_stats(*map(_f32, _column_stats(evo, EVO_LAYOUT)))
    if config.mag_input is MagInput.HALL:
        m_shift, m_scale = _hall_stats(model, mag, config)
    else:
        m_shift, m_scale = _column_stats(mag, model.mag_layout)
    model.mag_norm.set_stats(_f32(m_shift), _f32(m_scale))
    if model.anchor_norm is not None:
        anchor = np.concatenate([s.anchor for s in seqs if s.anchor is not None])
        a_shift, a_scale = _column_stats(anchor, ANCHOR_LAYOUT)
        # positions in the anchor features share the target's scaling (same quantity, W frame)
        p_shift, p_scale = pos.mean(axis=0), np.maximum(pos.std(axis=0), 1e-6)
        a_shift[0:3], a_scale[0:3] = p_shift, p_scale
        a_shift[9:12], a_scale[9:12] = p_shift, p_scale
        model.anchor_norm.set_stats(_f32(a_shift), _f32(a_scale))
    with torch.no_grad():
        model.target_shift.copy_(_f32(pos.mean(axis=0)))
        model.target_scale.copy_(_f32(np.maximum(pos.std(axis=0), 1e-6)))
        if config.body_rotation:  # least squares: normalised magnet axis -> body z axis in W
            xs, zs = [], []
            for s in seqs:
                if s.target_rot is None:
                    continue
                rows = _mag_rows_at_frames(model, s)
                ok = rows[:, 6] > 0.5
                xs.append(np.c_[rows[ok, 3:6], np.ones(int(ok.sum()))])
                zs.append(np.cross(s.target_rot[ok, :3], s.target_rot[ok, 3:6]))
            w = np.linalg.lstsq(np.concatenate(xs).astype(np.float64),
                                np.concatenate(zs).astype(np.float64), rcond=None)[0]
            model.axis_map.copy_(_f32(w[:3].T))
            model.axis_bias.copy_(_f32(w[3]))
        if config.anchor is AnchorMode.RESIDUAL:  # RMS of what the base misses, per axis
            res = np.concatenate([s.target_pos - s.base[:, :3] for s in seqs
                                  if s.base is not None and s.target_pos is not None])
            model.residual_scale.fill_(float(max(np.sqrt(np.mean(res ** 2)), 1e-5)))


def hall_sensor_count(preps: Sequence[PreparedRecording]) -> int:
    """The number of raw readings per magnetic sample of training recordings that read them
    (0 for the solver's pose); a MethodError when the recordings disagree."""
    counts = {p.mag_values.shape[1] for p in preps if p.mag_input is MagInput.HALL}
    if len(counts) > 1:
        raise MethodError(f"the training recordings carry different numbers of Hall readings "
                          f"per sample ({', '.join(map(str, sorted(counts)))}): one network "
                          "reads one array")
    return counts.pop() if counts else 0


@torch.no_grad()
def _hall_stats(model: EndoVMFuseNetModel, mag: np.ndarray,
                config: DeepConfig) -> tuple[np.ndarray, np.ndarray]:
    """The raw-reading layout's statistics from the training features ``mag``: the
    time-interval column as :func:`_column_stats` gives it; the readings (after the signed log
    of :class:`~deep.config.HallScale` ``LOG``, whose reference ``b0``, the median magnitude of
    the usable readings, goes into the norm's buffer) not shifted and divided by one scale
    shared by every sensor, the RMS of the usable readings."""
    k, norm = model.hall_sensors, model.mag_norm
    assert isinstance(norm, HallNorm)
    shift, scale = _column_stats(mag, model.mag_layout)
    ok = mag[:, k:2 * k] > 0.5
    readings = mag[:, :k][ok]
    if config.hall_scale is HallScale.LOG and len(readings):
        ref = float(np.median(np.abs(readings)))
        if ref > 0:
            norm.log_ref.fill_(ref)
            readings = np.sign(readings) * np.log1p(np.abs(readings) / ref)
    rms = float(np.sqrt(np.mean(readings ** 2))) if len(readings) else 0.0
    shift[:k] = 0.0
    scale[:k] = rms if rms > 0 else 1.0
    return shift, scale


@torch.no_grad()
def init_head_skip(model: EndoVMFuseNetModel, preps: Sequence[PreparedRecording],
                   config: DeepConfig, ridge: float = 1e-3, lstm_gain: float = 0.1) -> None:
    """Start the head's linear skip at a least-squares fit on training sequences.

    Sequences are drawn as for an epoch (own seeded generator; the anchor at each sequence's
    start). Without residual mode: the normalised translation and rotation targets on the
    normalised magnetic row each frame reads (zeros before the first sample) and, with an anchor,
    the anchor features; the LSTM part of the head is scaled by ``lstm_gain``. In residual mode:
    only the translation correction, in the anchor's frame (``R_anchor^T (x - x_base)``), on EVO's
    displacement since the anchor (:data:`~deep.features.ANCHOR_REL_COLUMNS`): a linear map that
    absorbs EVO's scale and hand-eye rotation, learnt from data; every other weight stays 0, so
    nothing absolute (which would let the fit memorise recordings) enters. In rotation-residual
    mode: as without residual mode, for the translation rows only (the rotation rows stay 0: the
    anchored EVO rotation); with ``body_rotation`` the skip also reads the axis feature and the
    rotation rows start at the fit of the body-frame correction ``Log(R_base^T R)``.
    Ridge-regularised.
    """
    residual = config.anchor is AnchorMode.RESIDUAL
    rot_residual = config.anchor is AnchorMode.RESIDUAL_ROTATION
    h, n_mag = model.hidden_size, model.n_mag
    xs, ys = [], []
    for s in sample_sequences(preps, config, np.random.default_rng([config.seed, 1])):
        if s.target_pos is None or s.target_rot is None:
            continue
        if residual:
            if s.anchor is None or s.base is None or model.anchor_norm is None:
                continue
            a = model.anchor_norm(_f32(s.anchor)).numpy()
            xs.append(a[:, list(ANCHOR_REL_COLUMNS)])
            d = config.rotation.dim
            r_anchor = s.base[:, 3 + d:12 + d].reshape(-1, 3, 3)
            miss = np.einsum("nji,nj->ni", r_anchor, s.target_pos - s.base[:, :3])
            ys.append(miss / float(model.residual_scale))
            continue
        mag_rows = _mag_rows_at_frames(model, s)
        parts = [mag_rows]
        if model.anchor_norm is not None and s.anchor is not None:
            parts.append(model.anchor_norm(_f32(s.anchor)).numpy())
        pos_n = (s.target_pos - model.target_shift.numpy()) / model.target_scale.numpy()
        body = config.body_rotation and s.base is not None
        if body:  # the skip's columns: magnetic row, anchor, axis feature, base position
            parts.append(model.axis_feature(_f32(mag_rows), _f32(s.base)).numpy())
        if config.base_input and s.base is not None:
            parts.append(model.base_position_feature(_f32(s.base)).numpy())
        xs.append(np.concatenate(parts, axis=1))
        if body:
            base_r, _ = target_to_rotation(s.base[:, 3:9], RotationRep.SIX_D)
            gt_r, _ = target_to_rotation(s.target_rot, RotationRep.SIX_D)
            ys.append(np.concatenate([pos_n, (base_r.inv() * gt_r).as_rotvec()], axis=1))
        else:
            ys.append(pos_n if rot_residual else np.concatenate([pos_n, s.target_rot], axis=1))
    if not xs:
        return
    x = np.concatenate(xs).astype(np.float64)
    y = np.concatenate(ys).astype(np.float64)
    x1 = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    a = x1.T @ x1 + ridge * len(x1) * np.diag(np.r_[np.ones(x.shape[1]), 0.0])
    w = np.linalg.solve(a, x1.T @ y)  # (F + 1, out)
    if residual:
        cols = [h + n_mag + c for c in ANCHOR_REL_COLUMNS]
        model.head.weight[:3, cols] = _f32(w[:-1].T)
        model.head.bias[:3] = _f32(w[-1])
        return
    rows = slice(0, w.shape[1])  # all outputs, or the translation only (rotation-residual)
    model.head.weight[rows, :h] *= lstm_gain
    model.head.weight[rows, h:] = _f32(w[:-1].T)
    model.head.bias[rows] = _f32(w[-1])


def _mag_rows_at_frames(model: EndoVMFuseNetModel, s: SequenceArrays) -> np.ndarray:
    """The normalised magnetic row each frame of ``s`` reads (zeros before the first sample),
    as the network's gather does."""
    mag_x = model.mag_norm(_f32(s.mag)).numpy()
    ext = np.concatenate([np.zeros((1, mag_x.shape[1]), np.float32), mag_x])
    return ext[s.mag_idx]


def _f32(a: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=torch.float32)


# ------------------------------------------------------------------------------------------------
# training sets: fingerprints and validation carving
# ------------------------------------------------------------------------------------------------


def recordings_fingerprint(recs: Sequence[Recording]) -> str:
    """Content hash of a set of recordings (names, streams, gt), independent of their order."""
    digests = []
    for r in recs:
        h = hashlib.sha256(r.name.encode())
        r.hash_arrays(h)
        digests.append(h.hexdigest())
    return hashlib.sha256("".join(sorted(digests)).encode()).hexdigest()[:16]


def carve_validation(recs: Sequence[Recording], fraction: float,
                     min_frames: int = 20) -> tuple[list[Recording], list[Recording]]:
    """Split each recording by time: the last ``fraction`` of its frames for validation."""
    train, val = [], []
    for r in recs:
        n = len(r.frame_times)
        n_val = int(round(n * fraction))
        if n_val < min_frames or n - n_val < min_frames:
            train.append(r)
            continue
        train.append(r.slice_frames(0, n - n_val))
        val.append(r.slice_frames(n - n_val, n))
    if not val:
        raise MethodError(f"recordings too short to carve a validation part ({min_frames}+ "
                          "frames each side): pass validation recordings explicitly")
    return train, val
