"""The Endo-VMFuseNet network (Turan et al., section III-C): two multi-rate LSTMs and a core LSTM.

::

    mag samples (50 Hz, magnetic clock) -> FeatureNorm -> LSTM_mag (H) --+  take the output of the
                                                                          |  last mag sample at or
    EVO frames (25/30 Hz, camera clock) -> FeatureNorm -> LSTM_evo (H) --+  before each frame's raw
                                                                          |  timestamp
                                     [anchor features, anchor mode only] -+
                                                                          v
                                        dropout -> LSTM_core (H) -> dropout -> Linear -> 6-DoF

The magnetic LSTM runs over every magnetic sample at its native rate on its own clock; the
frequency adjustment is a *gather* inside the network: frame ``i`` reads the magnetic LSTM's
output after sample ``g_i - 1`` where ``g_i = #{j : t_mag_j <= t_cam_i}`` (raw timestamps, clocks
unsynchronised). ``g_i = 0`` reads the carried output of an earlier chunk (zero at the start).
Nothing is resampled beforehand; 25 and 30 Hz cameras differ only in how many magnetic samples
fall between frames. Every LSTM is causal and the gather only looks back, so no output depends on
a later sample (tested).

The state (:class:`NetState`) carries across chunks for stateful truncated BPTT; the same two
sub-steps (:meth:`EndoVMFuseNetModel.run_mag`, :meth:`EndoVMFuseNetModel.run_frames`) serve batch
training and batch inference. Streaming steps the same weights one sample at a time through
:class:`StepCell` (``torch.lstm_cell``, the geometry in float64 numpy), tested equal to batch.
Input normalisation statistics and target scaling are buffers, saved in the state dict.

The magnetic LSTM reads the solver's 5-DoF sample or, with :class:`~deep.config.MagInput`
``HALL``, the array's raw readings in its place (:func:`deep.features.hall_layout`, normalised
by :class:`HallNorm`); the rest of the network is the same, so the two inputs are compared with
everything else equal.

Beyond the paper (options of :class:`~deep.config.DeepConfig`): in the residual anchor modes the
output is built on a *base pose*, EVO composed onto the initial pose; with ``camera_extrinsics``
the base first goes through a hand-eye transform and EVO scale that the network holds per
training camera as parameters (:meth:`EndoVMFuseNetModel.calibrate_base`), learnt with the
other weights; ``body_rotation`` corrects the base rotation in the body frame from the measured
magnet axis, ``base_input`` feeds the base position to the core LSTM and the head skip.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from .config import AnchorMode, DeepConfig, MagInput, RotationRep
from .features import ANCHOR_LAYOUT, EVO_LAYOUT, MAG_LAYOUT, Column, hall_layout

__all__ = ["FeatureNorm", "HallNorm", "NetInput", "NetState", "NetOutput", "EndoVMFuseNetModel",
           "StepCell"]


class FeatureNorm(nn.Module):
    """Normalises input columns with saved statistics and zero-fills ungated values.

    ``y = (x - shift) / scale`` where the column's gate flag is set, ``0`` elsewhere (and for any
    non-finite ``x``): an invalid sample reaches the LSTM as exact zeros plus its flags.
    """

    shift: Tensor
    scale: Tensor
    gate_index: Tensor

    def __init__(self, layout: tuple[Column, ...]) -> None:
        super().__init__()
        names = [c.name for c in layout]
        n = len(layout)
        # gate_index points at the gating flag column, or at n: an appended column of ones
        gate = [names.index(c.gate) if c.gate is not None else n for c in layout]
        self.register_buffer("shift", torch.zeros(n))
        self.register_buffer("scale", torch.ones(n))
        self.register_buffer("gate_index", torch.tensor(gate, dtype=torch.long), persistent=False)
        self.layout = layout

    def forward(self, x: Tensor) -> Tensor:
        ones = torch.ones_like(x[..., :1])
        gate = torch.cat([x, ones], dim=-1).index_select(-1, self.gate_index) > 0.5
        y = (x - self.shift) / self.scale
        return torch.where(gate & torch.isfinite(y), y, torch.zeros_like(y))

    @torch.no_grad()
    def set_stats(self, shift: Tensor, scale: Tensor) -> None:
        self.shift.copy_(shift)
        self.scale.copy_(scale)

    def numpy_fn(self) -> Callable[[np.ndarray], np.ndarray]:
        """The same map on one numpy row (streaming: no torch overhead per sample)."""
        shift = self.shift.detach().cpu().numpy().astype(np.float64)
        scale = self.scale.detach().cpu().numpy().astype(np.float64)
        gate = self.gate_index.cpu().numpy()

        ext = np.ones(len(shift) + 1)  # the row, then the column of ones "always" reads

        def apply(row: np.ndarray) -> np.ndarray:
            ext[:-1] = row
            y = (row - shift) / scale
            return np.where((ext[gate] > 0.5) & np.isfinite(y), y, 0.0)

        return apply


class HallNorm(FeatureNorm):
    """:class:`FeatureNorm` of the raw-reading layout (:func:`deep.features.hall_layout`), whose
    first ``n_readings`` columns are the readings: with ``log_ref`` > 0 each reading first
    becomes its signed log-magnitude ``sign(b) log(1 + |b| / log_ref)``
    (:class:`deep.config.HallScale` ``LOG``), then every column is normalised as
    :class:`FeatureNorm` does (the readings by one shared scale,
    :func:`deep.data.fit_normalization`). ``log_ref`` is a buffer, fitted on the training part
    with the other statistics."""

    log_ref: Tensor

    def __init__(self, layout: tuple[Column, ...], n_readings: int) -> None:
        super().__init__(layout)
        self.n_readings = int(n_readings)
        self.register_buffer("log_ref", torch.zeros(1))

    def compress(self, x: Tensor) -> Tensor:
        """The readings' columns through the signed log (``log_ref`` > 0), the rest as they are."""
        ref = float(self.log_ref[0])
        if ref <= 0:
            return x
        k = self.n_readings
        b = x[..., :k]
        return torch.cat([torch.sign(b) * torch.log1p(b.abs() / ref), x[..., k:]], dim=-1)

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(self.compress(x))

    def numpy_fn(self) -> Callable[[np.ndarray], np.ndarray]:
        base = super().numpy_fn()
        ref, k = float(self.log_ref[0]), self.n_readings
        if ref <= 0:
            return base

        def apply(row: np.ndarray) -> np.ndarray:
            y = np.array(row, dtype=np.float64)
            y[:k] = np.sign(y[:k]) * np.log1p(np.abs(y[:k]) / ref)
            return base(y)

        return apply


@dataclass
class NetInput:
    """One batch of (chunks of) sequences. B lanes, N frames, L magnetic samples.

    ``mag_idx[b, i]`` in ``[0, mag_len[b]]``: frame i reads the magnetic output after sample
    ``mag_idx - 1`` of this chunk, 0 reads the carried output. ``mag_len[b]`` is the number of
    real samples of lane b *where its state is carried on* (L for a lane whose state is discarded
    after this chunk); None means no lane's state is carried, so end padding is harmless.
    ``anchor`` is (B, N, len(ANCHOR_LAYOUT)) in anchor mode.
    """

    evo: Tensor  # (B, N, len(EVO_LAYOUT)) float32
    mag: Tensor  # (B, L, Fm) float32: the model's magnetic layout (pose or raw readings)
    mag_idx: Tensor  # (B, N) int64
    mag_len: Tensor | None = None  # (B,) int64
    anchor: Tensor | None = None
    base: Tensor | None = None  # (B, N, 3 + rep.dim + 12): residual-mode base pose
    #: each lane's ``meta.camera`` ("" or None: unknown), for per-camera learnt extrinsics
    cameras: tuple[str, ...] | None = None

    def to(self, device: torch.device | str) -> NetInput:
        def mv(x: Tensor | None) -> Tensor | None:
            return None if x is None else x.to(device, non_blocking=True)

        return NetInput(mv(self.evo), mv(self.mag), mv(self.mag_idx), mv(self.mag_len),
                        mv(self.anchor), mv(self.base), self.cameras)


class NetState(NamedTuple):
    """Recurrent state of the three LSTMs (B, H), the carried last magnetic output (B, H) and
    the carried last normalised magnetic input row (B, Fm, read by the head skip)."""

    mag_h: Tensor
    mag_c: Tensor
    mag_last: Tensor
    mag_last_x: Tensor
    evo_h: Tensor
    evo_c: Tensor
    core_h: Tensor
    core_c: Tensor

    def detach(self) -> NetState:
        return NetState(*(x.detach() for x in self))

    def select(self, lanes: Tensor) -> NetState:
        return NetState(*(x.index_select(0, lanes) for x in self))


def _lstm(lstm: nn.LSTM, x: Tensor, h: Tensor, c: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """An LSTM of L layers over (B, T, F) from state (B, L*H), its layers' states side by side
    (layer 0 first): (outputs of the top layer, h, c).

    A single step goes through ``torch.lstm_cell`` with the module's weights, layer by layer
    (the same equations, ~10x less overhead than ``nn.LSTM`` on one step at batch 1; the
    dropout between layers as ``nn.LSTM`` applies it in training): the magnetic LSTM's masked
    tail in training, a one-frame chunk of the core LSTM.
    """
    layers, hs = lstm.num_layers, lstm.hidden_size
    if x.shape[1] == 1:
        inp, h_out, c_out = x[:, 0], [], []
        for k in range(layers):
            if k and lstm.training and lstm.dropout > 0:
                inp = nn.functional.dropout(inp, lstm.dropout, training=True)
            h1, c1 = torch.lstm_cell(inp, (h[:, k * hs:(k + 1) * hs], c[:, k * hs:(k + 1) * hs]),
                                     getattr(lstm, f"weight_ih_l{k}"),
                                     getattr(lstm, f"weight_hh_l{k}"),
                                     getattr(lstm, f"bias_ih_l{k}"), getattr(lstm, f"bias_hh_l{k}"))
            h_out.append(h1)
            c_out.append(c1)
            inp = h1
        if layers == 1:
            return inp.unsqueeze(1), h_out[0], c_out[0]
        return inp.unsqueeze(1), torch.cat(h_out, dim=1), torch.cat(c_out, dim=1)
    b = x.shape[0]
    h0 = h.view(b, layers, hs).transpose(0, 1).contiguous()
    c0 = c.view(b, layers, hs).transpose(0, 1).contiguous()
    out, (h1, c1) = lstm(x, (h0, c0))
    return (out, h1.transpose(0, 1).reshape(b, layers * hs),
            c1.transpose(0, 1).reshape(b, layers * hs))


def _base_matrix(base: Tensor) -> Tensor:
    """The base rotation matrix (..., 3, 3) from a residual-mode base row in 6-D (columns 3:9;
    orthonormal by construction)."""
    b1, b2 = base[..., 3:6], base[..., 6:9]
    return torch.stack([b1, b2, torch.linalg.cross(b1, b2)], dim=-1)


def _rot6d(r: Tensor) -> Tensor:
    """The 6-D rows ``[R[:,0], R[:,1]]`` (..., 6) of rotation matrices (..., 3, 3): the inverse
    of :func:`_base_matrix`."""
    return torch.cat([r[..., :, 0], r[..., :, 1]], dim=-1)


def _so3_exp(v: Tensor) -> Tensor:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3): ``I + a K + b K^2`` with ``a = sin t / t =
    sinc(t / pi)`` and ``b = (1 - cos t) / t^2 = sinc(t / 2 pi)^2 / 2``, both exact through
    zero (``torch.sinc``; finite gradients there too). The skew matrix K is one product with a
    constant (3, 9) map: few tensor ops (:meth:`StepCell._outputs` is its one-frame numpy form)."""
    th = torch.sqrt((v * v).sum(-1) + 1e-18)[..., None, None] * (1.0 / math.pi)
    a = torch.sinc(th)
    b = 0.5 * torch.sinc(0.5 * th) ** 2
    k = (v @ _HAT.to(v.dtype)).unflatten(-1, (3, 3))
    return torch.eye(3, dtype=v.dtype, device=v.device) + a * k + b * (k @ k)


def _mv(m: Tensor, v: Tensor) -> Tensor:
    """Matrix (..., 3, 3) times vector (..., 3) (``einsum`` costs several times more on small
    batches)."""
    return (m @ v.unsqueeze(-1)).squeeze(-1)


#: ``v @ _HAT`` is the skew matrix of v = (x, y, z), row-major:
#: ``[[0, -z, y], [z, 0, -x], [-y, x, 0]]`` (rows of _HAT: where x, y, z enter, with their sign)
_HAT = torch.tensor([[0, 0, 0, 0, 0, -1, 0, 1, 0],
                     [0, 0, 1, 0, 0, 0, -1, 0, 0],
                     [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=torch.float32)


class NetOutput(NamedTuple):
    """Head output: translation of B in W (m) and the rotation representation, per frame."""

    translation: Tensor  # (B, N, 3)
    rotation: Tensor  # (B, N, rep.dim)
    #: with ``camera_extrinsics``: the base pose after the learnt extrinsics (B, N, 21), for the
    #: auxiliary base loss (``DeepConfig.base_loss``)
    base: Tensor | None = None


class EndoVMFuseNetModel(nn.Module):
    """Multi-rate LSTM fusion network; see the module docstring."""

    target_shift: Tensor
    target_scale: Tensor

    def __init__(self, config: DeepConfig, cameras: Sequence[str] = (),
                 hall_sensors: int = 0) -> None:
        """``cameras``: the training cameras (``camera_extrinsics``); ``hall_sensors``: the
        number of raw readings per magnetic sample (``mag_input`` ``hall``: the training
        data's, saved in the checkpoint beside the cameras)."""
        super().__init__()
        self.hidden_size = h = config.hidden_size
        self.rotation_rep: RotationRep = config.rotation
        self.anchor_mode: AnchorMode = config.anchor
        n_anchor = len(ANCHOR_LAYOUT) if config.anchor.uses_anchor else 0
        self.evo_norm = FeatureNorm(EVO_LAYOUT)
        #: what the magnetic LSTM reads, and (raw readings) how many and when one is saturated
        self.mag_input: MagInput = config.mag_input
        self.hall_full_scale_T = float(config.hall_full_scale_T)
        self.hall_sensors = int(hall_sensors) if self.mag_input is MagInput.HALL else 0
        if self.mag_input is MagInput.HALL:
            if self.hall_sensors < 1:
                raise ValueError("a network on the raw Hall readings needs their number "
                                 f"(hall_sensors >= 1, got {hall_sensors})")
            self.mag_layout = hall_layout(self.hall_sensors)
            self.mag_norm: FeatureNorm = HallNorm(self.mag_layout, self.hall_sensors)
        else:
            self.mag_layout = MAG_LAYOUT
            self.mag_norm = FeatureNorm(MAG_LAYOUT)
        self.n_mag = n_mag = len(self.mag_layout)
        self.anchor_norm = FeatureNorm(ANCHOR_LAYOUT) if n_anchor else None
        self.mag_lstm = nn.LSTM(n_mag, h, batch_first=True)
        self.evo_lstm = nn.LSTM(len(EVO_LAYOUT), h, batch_first=True)
        self.mag_to_core = bool(config.mag_to_core)
        n_core_mag = n_mag if self.mag_to_core else 0
        self.body_rotation = bool(config.body_rotation)
        self.base_input = bool(config.base_input)
        # extras read by the core LSTM and the head skip: the axis feature, the base position
        n_extra = (3 if self.body_rotation else 0) + (3 if self.base_input else 0)
        self.core_layers = int(config.core_layers)
        self.core_lstm = nn.LSTM(2 * h + n_anchor + n_core_mag + n_extra, h, batch_first=True,
                                 num_layers=self.core_layers,
                                 dropout=config.dropout if self.core_layers > 1 else 0.0)
        self.drop_in = nn.Dropout(config.dropout)
        self.drop_out = nn.Dropout(config.dropout)
        self.head_skip = bool(config.head_skip)
        n_skip = (n_mag + n_anchor + n_extra) if self.head_skip else 0
        self.head = nn.Linear(h + n_skip, 3 + (3 if self.body_rotation else config.rotation.dim))
        self.residual = config.anchor.has_base
        self.residual_translation = config.anchor is AnchorMode.RESIDUAL
        if self.residual:  # the untrained network outputs the base pose (rotation) exactly
            rows = slice(None) if self.residual_translation else slice(3, None)
            with torch.no_grad():
                self.head.weight[rows].zero_()
                self.head.bias[rows].zero_()
        # translation is regressed normalised: x = shift + scale * head[:3]
        self.register_buffer("target_shift", torch.zeros(3))
        self.register_buffer("target_scale", torch.ones(3))
        # residual mode: the correction's unit (m), set from the training residuals
        self.register_buffer("residual_scale", torch.ones(1))
        # body_rotation: the map of the normalised magnet axis (mag row columns 3:6) onto the
        # body axis in W, fitted on the training frames (only then in the state dict, so that
        # checkpoints of other configurations load unchanged)
        if self.body_rotation:
            self.register_buffer("axis_map", torch.zeros(3, 3))
            self.register_buffer("axis_bias", torch.zeros(3))
        # camera_extrinsics: per training camera, T_BC's rotation vector (rad) and lever arm
        # (cm, so that Adam's steps suit millimetre levers) and the log EVO scale, from identity
        self.camera_extrinsics = bool(config.camera_extrinsics)
        self.cameras: tuple[str, ...] = tuple(cameras) if self.camera_extrinsics else ()
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"camera names repeat: {self.cameras}")
        if self.camera_extrinsics:
            self.cam_rotvec = nn.Parameter(torch.zeros(len(self.cameras), 3))
            self.cam_lever_cm = nn.Parameter(torch.zeros(len(self.cameras), 3))
            self.cam_log_scale = nn.Parameter(torch.zeros(len(self.cameras), 1))

    # --- per-camera extrinsics (camera_extrinsics) ----------------------------------------------
    def camera_index(self, cameras: Sequence[str | None] | None, batch: int) -> Tensor:
        """Row of each lane's camera in the extrinsics table; ``len(self.cameras)`` (the mean
        of the learnt rows) for a camera the network was not trained on, or none given."""
        n = len(self.cameras)
        names = list(cameras) if cameras is not None else [None] * batch
        if len(names) != batch:
            raise ValueError(f"{len(names)} camera names for {batch} lanes")
        lookup = {c: k for k, c in enumerate(self.cameras)}
        return torch.tensor([lookup.get(c, n) if c else n for c in names],
                            device=self.target_shift.device)

    def extrinsics(self, index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(R_BC (B, 3, 3), t_BC (B, 3) m, s (B, 1))`` of the table rows ``index``."""
        table = torch.cat([self.cam_rotvec, self.cam_lever_cm, self.cam_log_scale], dim=1)
        mean = table.mean(0, keepdim=True) if len(table) else table.new_zeros(1, 7)
        rows = torch.cat([table, mean])[index]
        return _so3_exp(rows[:, 0:3]), 0.01 * rows[:, 3:6], torch.exp(rows[:, 6:7])

    def calibrate_base(self, base: Tensor, extrinsics: tuple[Tensor, Tensor, Tensor]) -> Tensor:
        """The base pose with EVO's motion since the anchor mapped through each lane's learnt
        extrinsics (:meth:`extrinsics`): ``T_WB = T_W B0 T_BC T_C0Ct(t / s) T_CB``, i.e.
        ``R_B0Bt = R_BC R_rel R_BC^T`` and ``t_B0Bt = R_BC t_rel / s + (I - R_B0Bt) t_BC``.
        ``base`` (B, [N,] 21) as :func:`deep.features.anchor_base` gives it (6-D); identity
        extrinsics return it."""
        r_bc, t_bc, scale = extrinsics
        lead = base.shape[:-1]
        shape = (lead[0],) + (1,) * (len(lead) - 1)
        r_bc, t_bc, scale = (r_bc.view(*shape, 3, 3), t_bc.view(*shape, 3),
                             scale.view(*shape, 1))
        r0 = base[..., 9:18].reshape(*lead, 3, 3)
        p0 = base[..., 18:21]
        r_rel = r0.transpose(-1, -2) @ _base_matrix(base)
        t_rel = _mv(r0.transpose(-1, -2), base[..., :3] - p0)
        r_b = r_bc @ r_rel @ r_bc.transpose(-1, -2)
        t_b = _mv(r_bc, t_rel / scale) + t_bc - _mv(r_b, t_bc)
        r = r0 @ r_b
        p = p0 + _mv(r0, t_b)
        return torch.cat([p, _rot6d(r), base[..., 9:]], dim=-1)

    # --- state ----------------------------------------------------------------------------------
    def initial_state(self, batch: int, device: torch.device | str | None = None) -> NetState:
        dev = device if device is not None else self.target_shift.device
        z = torch.zeros(batch, self.hidden_size, device=dev)
        zx = torch.zeros(batch, self.n_mag, device=dev)
        zc = z if self.core_layers == 1 else torch.zeros(batch, self.core_layers * self.hidden_size,
                                                         device=dev)
        return NetState(z, z, z, zx, z, z, zc, zc)

    # --- sub-steps ------------------------------------------------------------------------------
    def run_mag(self, mag: Tensor, mag_len: Tensor | None, state: NetState, *,
                normalized: bool = False) -> tuple[Tensor, Tensor, NetState]:
        """Magnetic LSTM over L samples.

        Returns the outputs with the carried one prepended (B, 1+L, H), the normalised inputs
        with the carried row prepended (B, 1+L, Fm), and the state with the magnetic parts
        advanced. With ``mag_len``, the state after a chunk is the state after each lane's own
        last sample; a lane with no sample keeps its state. ``normalized``: ``mag`` already went
        through :attr:`mag_norm` (streaming normalises in numpy).
        """
        b, L = mag.shape[0], mag.shape[1]
        carry = state.mag_last.unsqueeze(1)
        carry_x = state.mag_last_x.unsqueeze(1)
        if L == 0:
            return carry, carry_x, state
        x = mag if normalized else self.mag_norm(mag)
        h, c = state.mag_h, state.mag_c
        if mag_len is None:
            out, h, c = _lstm(self.mag_lstm, x, h, c)
            last, last_x = out[:, -1], x[:, -1]
        else:
            # fused LSTM over the samples every lane has, then a masked step-by-step tail: the
            # state of each lane is its state after its own last sample (packed sequences would
            # do the same but run ~30x slower on CPU)
            mag_len = mag_len.to(x.device)
            l_min = int(mag_len.min())
            outs = []
            if l_min > 0:
                o, h, c = _lstm(self.mag_lstm, x[:, :l_min], h, c)
                outs.append(o)
            for k in range(l_min, L):
                o, h2, c2 = _lstm(self.mag_lstm, x[:, k:k + 1], h, c)
                live = (mag_len > k).view(b, 1)
                h, c = torch.where(live, h2, h), torch.where(live, c2, c)
                outs.append(o)
            out = torch.cat(outs, dim=1) if len(outs) > 1 else outs[0]
            lanes = torch.arange(b, device=x.device)
            pos = (mag_len - 1).clamp(min=0)
            empty = (mag_len == 0).unsqueeze(1)
            last = torch.where(empty, state.mag_last, out[lanes, pos])
            last_x = torch.where(empty, state.mag_last_x, x[lanes, pos])
        new = state._replace(mag_h=h, mag_c=c, mag_last=last, mag_last_x=last_x)
        return torch.cat([carry, out], dim=1), torch.cat([carry_x, x], dim=1), new

    def run_frames(self, evo: Tensor, mag_at_frames: Tensor, mag_x_at_frames: Tensor,
                   anchor: Tensor | None, state: NetState, base: Tensor | None = None, *,
                   normalized: bool = False) -> tuple[NetOutput, NetState]:
        """EVO LSTM and core LSTM over N frames given the magnetic output (and normalised input
        row, for the head skip) read at each frame; returns the state with those parts advanced.
        In residual mode the output is ``base`` plus the head's correction. ``normalized``: ``evo``
        and ``anchor`` already went through their :class:`FeatureNorm` (streaming)."""
        x = evo if normalized else self.evo_norm(evo)
        e_out, eh, ec = _lstm(self.evo_lstm, x, state.evo_h, state.evo_c)
        a = anchor if normalized or anchor is None or self.anchor_norm is None \
            else self.anchor_norm(anchor)
        base_m = _base_matrix(base) if self.body_rotation and base is not None else None
        core_in, skip = self._core_and_skip_inputs(e_out, mag_at_frames, mag_x_at_frames, a, base,
                                                   base_m)
        z = self.drop_in(core_in)
        c_out, ch, cc = _lstm(self.core_lstm, z, state.core_h, state.core_c)
        y = self.head(torch.cat([self.drop_out(c_out), *skip], dim=-1) if skip else
                      self.drop_out(c_out))
        new = state._replace(evo_h=eh, evo_c=ec, core_h=ch, core_c=cc)
        return self._outputs(y, base, base_m), new

    def _core_and_skip_inputs(self, evo_out: Tensor, mag_out: Tensor, mag_x: Tensor,
                              anchor: Tensor | None, base: Tensor | None,
                              base_m: Tensor | None = None) -> tuple[Tensor, list[Tensor]]:
        """The core LSTM's input (EVO and magnetic LSTM outputs, then the options' extras) and
        the head skip's extra inputs, for :meth:`run_frames` (:meth:`StepCell._extras` is their
        one-frame form). ``anchor`` is already normalised; ``base_m``: the base's rotation
        matrix, if built."""
        if self.anchor_norm is not None and anchor is None:
            raise ValueError("anchor-mode network called without anchor features")
        a = anchor if self.anchor_norm is not None else None
        ax = self.axis_feature(mag_x, base, base_m) if self.body_rotation else None
        bp = self.base_position_feature(base) if self.base_input else None
        extras = [t for t in (a, ax, bp) if t is not None]
        core = [evo_out, mag_out, *([mag_x] if self.mag_to_core else []), *extras]
        skip = [mag_x, *extras] if self.head_skip else []
        return torch.cat(core, dim=-1), skip

    def _outputs(self, y: Tensor, base: Tensor | None, base_m: Tensor | None = None
                 ) -> NetOutput:
        """Head output ``y`` (..., 3 + d) to translation and rotation (residual modes: on
        ``base``; ``base_m`` its rotation matrix, if already built)."""
        if self.residual:
            if base is None:
                raise ValueError("residual-mode network called without its base pose")
            d = self.rotation_rep.dim
            if self.body_rotation:  # R = R_base Exp(delta), back to 6-D
                rot = _rot6d((_base_matrix(base) if base_m is None else base_m)
                             @ _so3_exp(y[..., 3:6]))
            else:
                rot = base[..., 3:3 + d] + y[..., 3:]
            calibrated = base if self.camera_extrinsics else None
            if not self.residual_translation:
                return NetOutput(self.target_shift + self.target_scale * y[..., :3], rot,
                                 calibrated)
            r_anchor = base[..., 3 + d:12 + d].reshape(*base.shape[:-1], 3, 3)
            # translation correction in the anchor's body frame: x = x_base + R_anchor dx
            dx = _mv(r_anchor, self.residual_scale * y[..., :3])
            return NetOutput(base[..., :3] + dx, rot, calibrated)
        trans = self.target_shift + self.target_scale * y[..., :3]
        return NetOutput(trans, y[..., 3:])

    def base_position_feature(self, base: Tensor | None) -> Tensor:
        """The base position normalised as the translation target (``base_input``)."""
        if base is None:
            raise ValueError("base_input network called without its base pose")
        return (base[..., :3] - self.target_shift) / self.target_scale

    def axis_feature(self, mag_x: Tensor, base: Tensor | None,
                     base_m: Tensor | None = None) -> Tensor:
        """``R_base^T (A m + c)`` for each frame's normalised magnetic row (zero where the row is
        not a valid sample): the measured axis in the anchored EVO body frame."""
        if base is None:
            raise ValueError("body_rotation network called without its base pose")
        axis_w = mag_x[..., 3:6] @ self.axis_map.T + self.axis_bias
        r = _base_matrix(base) if base_m is None else base_m
        out = _mv(r.transpose(-1, -2), axis_w)
        return out * (mag_x[..., 6:7] > 0.5).to(out.dtype)

    # --- whole forward --------------------------------------------------------------------------
    def forward(self, inp: NetInput, state: NetState | None = None) -> tuple[NetOutput, NetState]:
        b, n = inp.evo.shape[0], inp.evo.shape[1]
        if state is None:
            state = self.initial_state(b, inp.evo.device)
        ext, ext_x, state = self.run_mag(inp.mag, inp.mag_len, state)
        idx = inp.mag_idx.unsqueeze(-1)
        mag_at_frames = torch.gather(ext, 1, idx.expand(b, n, ext.shape[-1]))
        mag_x_at_frames = torch.gather(ext_x, 1, idx.expand(b, n, ext_x.shape[-1]))
        base = inp.base
        if self.camera_extrinsics and base is not None:
            base = self.calibrate_base(base, self.extrinsics(self.camera_index(inp.cameras, b)))
        return self.run_frames(inp.evo, mag_at_frames, mag_x_at_frames, inp.anchor, state, base)


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v.tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class StepCell:
    """A trained network one sample at a time: the streaming path (:class:`deep.infer.DeepStream`).

    :meth:`mag` consumes one normalised magnetic sample, :meth:`frame` one camera frame and
    returns its translation and rotation representation; together they compute what
    :meth:`EndoVMFuseNetModel.forward` computes for the same samples in eval mode (a test checks
    stream against batch for every configuration). The three LSTMs step through
    ``torch.lstm_cell`` with the model's own weights, their inputs written in place into
    preallocated float32 buffers that numpy and torch share; what carries no learnt weight of an
    LSTM, the head's linear map and the geometry around it (the base matrix, the axis feature,
    ``R_base Exp(delta)``), runs in float64 numpy on the frame's rows: on one frame each tensor
    call costs more than its arithmetic. The weights are detached (no autograd graph is built,
    so no ``inference_mode`` context is needed per sample) and on the CPU; buffers and the head
    are read when the cell is made. Eval mode only (dropout is the identity here).
    """

    def __init__(self, model: EndoVMFuseNetModel) -> None:
        if model.training:
            raise RuntimeError("the step cell is the inference path: call model.eval() first")
        self.hidden_size = h = model.hidden_size
        self.rotation_rep = model.rotation_rep
        self._residual, self._residual_translation = model.residual, model.residual_translation
        self._body_rotation, self._base_input = model.body_rotation, model.base_input
        self._mag_to_core, self._head_skip = model.mag_to_core, model.head_skip
        self._uses_anchor = model.anchor_norm is not None

        def cell(lstm: nn.LSTM, k: int = 0) -> tuple[Tensor, ...]:
            return tuple(getattr(lstm, f"{w}_l{k}").detach().cpu()
                         for w in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"))

        def f64(t: Tensor) -> np.ndarray:
            return t.detach().cpu().double().numpy()

        self._w_mag, self._w_evo = cell(model.mag_lstm), cell(model.evo_lstm)
        #: the core LSTM's weights per layer (its state: the layers' states side by side)
        self._w_core = [cell(model.core_lstm, k) for k in range(model.core_layers)]
        head_w = f64(model.head.weight)
        self._head_core, self._head_skip_w = (np.ascontiguousarray(head_w[:, :h]),
                                              np.ascontiguousarray(head_w[:, h:]))
        self._head_b = f64(model.head.bias)
        self._t_shift, self._t_scale = f64(model.target_shift), f64(model.target_scale)
        self._res_scale = float(model.residual_scale[0])
        if self._body_rotation:
            self._axis_map, self._axis_bias = f64(model.axis_map), f64(model.axis_bias)
        # float32 inputs, written in place (torch reads them through the shared memory)
        n_mag = model.n_mag
        self._mag_in = np.zeros((1, n_mag), np.float32)
        self._evo_in = np.zeros((1, len(EVO_LAYOUT)), np.float32)
        self._core_in = np.zeros((1, model.core_lstm.input_size), np.float32)
        self._mag_in_t, self._evo_in_t, self._core_in_t = (
            torch.from_numpy(self._mag_in), torch.from_numpy(self._evo_in),
            torch.from_numpy(self._core_in))
        zero = torch.zeros(1, h)
        #: LSTM states (1, H); the magnetic output read by frames is ``mag_h``
        self.mag_h, self.mag_c, self.evo_h, self.evo_c = (zero,) * 4
        self.core_h = self.core_c = torch.zeros(1, h * model.core_layers)
        #: the last normalised magnetic row (float64; zeros before the first sample)
        self.mag_x = np.zeros(n_mag)

    def mag(self, x: np.ndarray) -> None:
        """One normalised magnetic sample (Fm,) (:meth:`FeatureNorm.numpy_fn`)."""
        self._mag_in[0] = x
        self.mag_h, self.mag_c = torch.lstm_cell(self._mag_in_t, (self.mag_h, self.mag_c),
                                                 *self._w_mag)
        self.mag_x = np.array(x, dtype=np.float64)

    def frame(self, x: np.ndarray, anchor: np.ndarray | None = None,
              base: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """One camera frame: its normalised EVO row (Fe,), the normalised anchor row in anchor
        mode and, in the residual modes, the base row (already through the camera's learnt
        extrinsics, as :class:`deep.features.AnchorFeatureState` gives it). Returns the
        translation (3,) and the rotation representation (rep.dim,), float64."""
        h = self.hidden_size
        self._evo_in[0] = x
        eh, ec = torch.lstm_cell(self._evo_in_t, (self.evo_h, self.evo_c), *self._w_evo)
        extras = self._extras(anchor, base)
        r_base = extras.pop() if self._body_rotation else None
        core = self._core_in[0]
        core[:h] = eh.numpy()[0]
        core[h:2 * h] = self.mag_h.numpy()[0]
        k = 2 * h
        for part in ([self.mag_x] if self._mag_to_core else []) + extras:
            core[k:k + len(part)] = part
            k += len(part)
        inp, hs_, cs_ = self._core_in_t, [], []
        for k, w in enumerate(self._w_core):
            sl = slice(k * h, (k + 1) * h)
            inp, ck = torch.lstm_cell(inp, (self.core_h[:, sl], self.core_c[:, sl]), *w)
            hs_.append(inp)
            cs_.append(ck)
        ch, cc = (hs_[0], cs_[0]) if len(hs_) == 1 else (torch.cat(hs_, 1), torch.cat(cs_, 1))
        self.evo_h, self.evo_c, self.core_h, self.core_c = eh, ec, ch, cc
        y = self._head_core @ inp.numpy()[0] + self._head_b
        if self._head_skip:
            y = y + self._head_skip_w @ np.concatenate([self.mag_x, *extras])
        return self._outputs(y, base, r_base)

    def _extras(self, anchor: np.ndarray | None, base: np.ndarray | None) -> list[np.ndarray]:
        """What the core LSTM and the head skip read beyond the LSTM outputs (as
        :meth:`EndoVMFuseNetModel._core_and_skip_inputs`), with the base rotation matrix
        appended last when ``body_rotation`` builds it."""
        out = []
        if self._uses_anchor:
            if anchor is None:
                raise ValueError("anchor-mode network called without anchor features")
            out.append(anchor)
        if (self._body_rotation or self._base_input or self._residual) and base is None:
            raise ValueError("residual-mode network called without its base pose")
        r_base = None
        if self._body_rotation:
            assert base is not None
            r_base = np.empty((3, 3))  # columns b1, b2, b1 x b2 (np.cross costs more)
            r_base[:, 0], r_base[:, 1] = base[3:6], base[6:9]
            (x1, y1, z1), (x2, y2, z2) = base[3:6].tolist(), base[6:9].tolist()
            r_base[:, 2] = (y1 * z2 - z1 * y2, z1 * x2 - x1 * z2, x1 * y2 - y1 * x2)
            axis_w = self._axis_map @ self.mag_x[3:6] + self._axis_bias
            out.append((axis_w @ r_base) * float(self.mag_x[6] > 0.5))  # R_base^T axis_w
        if self._base_input:
            assert base is not None
            out.append((base[:3] - self._t_shift) / self._t_scale)
        if r_base is not None:
            out.append(r_base)
        return out

    def _outputs(self, y: np.ndarray, base: np.ndarray | None,
                 r_base: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`EndoVMFuseNetModel._outputs` of one head row."""
        if not self._residual:
            return self._t_shift + self._t_scale * y[:3], y[3:]
        assert base is not None
        d = self.rotation_rep.dim
        if r_base is not None:  # R = R_base Exp(delta) (Rodrigues), back to 6-D
            delta = y[3:6]
            th = math.sqrt(float(delta @ delta))
            k = _skew(delta)
            # sin(t) / t and (1 - cos t) / t^2 = sinc(t / 2)^2 / 2: exact through zero
            a = math.sin(th) / th if th > 0 else 1.0
            half = math.sin(0.5 * th) / (0.5 * th) if th > 0 else 1.0
            r = r_base @ (np.eye(3) + a * k + (0.5 * half * half) * (k @ k))
            rot = np.concatenate([r[:, 0], r[:, 1]])
        else:
            rot = base[3:3 + d] + y[3:]
        if not self._residual_translation:
            return self._t_shift + self._t_scale * y[:3], rot
        r_anchor = base[3 + d:12 + d].reshape(3, 3)
        # translation correction in the anchor's body frame: x = x_base + R_anchor dx
        return base[:3] + r_anchor @ (self._res_scale * y[:3]), rot
