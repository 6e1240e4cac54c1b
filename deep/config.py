"""Configuration of Endo-VMFuseNet: the network, its inputs and its training.

Defaults follow the paper (Turan et al., section III-C and IV): three LSTMs of 200 hidden units,
a 6-DoF output of translation and Euler (rotation) vector in W, the loss
``||x_hat - x||_2 + beta ||q_hat - q||_2``, Adam (beta1 0.9, beta2 0.999, eps 1e-8, initial
learning rate 1e-3), back-propagation through time on windows, up to 200 epochs, dropout and
early stopping. Where the paper is silent (window length, batch, dropout rate, how state crosses
windows) the value is ours and the field says so.

Options beyond the paper are enums (:class:`RotationRep`, :class:`AnchorMode`), never bare strings
threaded through calls; a config is a frozen dataclass that round-trips through a plain dict
(which is how it is stored in a checkpoint loaded with ``weights_only=True``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from enum import Enum
from typing import Any

from fusionlab.errors import ConfigError
from fusionlab.options import option, parse_enum

__all__ = ["RotationRep", "AnchorMode", "MagInput", "HallScale", "DeepConfig", "ANCHORED_CONFIG",
           "HALL_CONFIG", "ADAM_BETAS", "ADAM_EPS", "resolve_device"]

#: Adam's moment decay rates and epsilon, as the paper sets them (Kingma & Ba defaults).
ADAM_BETAS: tuple[float, float] = (0.9, 0.999)
ADAM_EPS: float = 1e-8


class RotationRep(Enum):
    """How the head regresses orientation (R_WB).

    ``EULER_VECTOR`` is the paper's (axis * angle, 3 numbers); it jumps where the angle crosses pi,
    which is the representational singularity the paper names as future work. ``QUATERNION``
    (4, loss invariant to sign) and ``SIX_D`` (first two columns of R, Zhou et al. 2019) are
    continuous alternatives.
    """

    EULER_VECTOR = "euler-vector"
    QUATERNION = "quaternion"
    SIX_D = "6d"

    @property
    def dim(self) -> int:
        return {"euler-vector": 3, "quaternion": 4, "6d": 6}[self.value]


class AnchorMode(Enum):
    """Whether the network uses ``initial_pose`` (the gt pose at the first frame it sees).

    ``NONE`` is the paper: raw streams only, so roll about the capsule axis (invisible to the 5-DoF
    magnetic stream) and everything EVO says in its own origin V can only be placed in W through
    what training taught. ``INPUT`` feeds the core LSTM, at every frame, the anchor pose and the
    anchor composed with EVO's motion since the first tracked frame (``T_anchor T_C0Ct``): inputs
    that take no calibrated value, from which the network learns the hand-eye correction
    (supervised, as all it learns, by the training recordings' motion-capture ground truth).
    ``RESIDUAL`` feeds the same inputs and makes the head's output a correction added to that
    composed pose (in the output representation; held through tracking losses): the untrained
    network is EVO anchored with identity calibration, and training learns what to change.
    ``RESIDUAL_ROTATION`` is ``INPUT`` for the translation (regressed in W, where the measured
    magnetic position is nearly linear in it) and ``RESIDUAL`` for the rotation (the anchored EVO
    rotation plus a correction, where EVO is the only sensor of roll). Measured on the benchmark
    (25 epochs, head skip, magnetic row into the core, 1000-frame sequences): it keeps
    ``INPUT``'s translation and brings the rotation down to that of anchored EVO.
    """

    NONE = "none"
    INPUT = "input"
    RESIDUAL = "residual"
    RESIDUAL_ROTATION = "residual-rotation"

    @property
    def uses_anchor(self) -> bool:
        return self is not AnchorMode.NONE

    @property
    def has_base(self) -> bool:
        """Whether the output is built on the anchored EVO pose (a residual mode)."""
        return self in (AnchorMode.RESIDUAL, AnchorMode.RESIDUAL_ROTATION)


class MagInput(Enum):
    """What the magnetic LSTM reads.

    ``POSE`` is the paper's: the 5-DoF solver's output (``mag`` stream: the magnet's position and
    unit axis in S). ``HALL`` is the array's raw readings in its place (``hall`` stream: one B_z
    per sensor after coil subtraction, on the same magnetic clock; docs/conventions.md,
    "Streams of a recording"), so the network learns the localization itself: the paper's claim
    that it is agnostic to sensor type and dimensionality, put to the test. The number of
    readings is the training data's (:attr:`deep.model.EndoVMFuseNetModel.hall_sensors`).
    """

    POSE = "pose"
    HALL = "hall"


class HallScale(Enum):
    """How the raw readings are normalised (``MagInput.HALL``; fitted on the training part).

    ``LINEAR``: every reading divided by one scale shared by all sensors, the RMS of the usable
    training readings (zero stays zero field, and the pattern across the array, which encodes
    where the magnet is, keeps its shape). ``LOG``: first the signed log-magnitude
    ``sign(b) log(1 + |b| / b0)`` with ``b0`` the median magnitude of the usable training
    readings, then one shared scale as for ``LINEAR``: the dipole field falls as the cube of
    the distance, so the readings of a magnet 40 mm and 100 mm below the array differ by a
    factor of about 15, which the log brings to an offset.
    """

    LINEAR = "linear"
    LOG = "log"


@dataclass(frozen=True)
class DeepConfig:
    """Everything that defines an Endo-VMFuseNet model and how it is trained.

    Every field is declared with :func:`fusionlab.options.option`: its one-line help (and option
    name) make it an option of ``fusionlab train`` (``fusionlab_cli/train.py`` builds them from
    the fields), so a new field needs a default, a plain type and that line, nothing else.
    """

    # --- network (paper) ------------------------------------------------------------------------
    #: hidden units of each of the three LSTMs (paper: 200)
    hidden_size: int = option(200, "hidden units of each LSTM (paper: 200)", flag="hidden")
    #: ours: the depth of the core LSTM (the paper draws one layer per LSTM); each extra layer
    #: reads the one below, with the dropout rate between them (``torch.nn.LSTM``'s stacking)
    core_layers: int = option(1, "layers of the core LSTM (paper: 1)")
    #: paper: Euler vector
    rotation: RotationRep = option(RotationRep.EULER_VECTOR,
                                   "euler-vector (paper), quaternion or 6d")
    #: paper: no anchor (raw streams only)
    anchor: AnchorMode = option(AnchorMode.NONE, "none (paper), input, residual or "
                                "residual-rotation (use initial_pose)")
    #: on the core LSTM's input and output (paper: "dropout", rate unstated)
    dropout: float = option(0.1, "dropout rate on the core LSTM's input and output (default: 0.1)")
    #: ours, not in the paper: the head also reads the frame's (normalised) magnetic sample and,
    #: in anchor mode, the anchor features, through a linear skip (position is nearly linear in
    #: them: p_WB ~ R_WS p_S + t_WS - |p_BM| R_WS m_S); its weights start at the least-squares
    #: fit of the targets on the skip inputs over the training frames. Measured on the benchmark:
    #: no gain (test 4.03 mm with and without; it early-stopped at epoch 4 with it)
    head_skip: bool = option(False, "linear skip of the inputs into the head")
    #: ours, not in the paper: the core LSTM also reads the frame's normalised magnetic sample
    #: (the row the magnetic LSTM last consumed) beside the two LSTM outputs, so it can form
    #: linear combinations of the measured position with the anchor features directly instead of
    #: through the magnetic LSTM's squashed state
    mag_to_core: bool = option(False, "the core LSTM also reads the magnetic sample")
    #: ours, anchor mode ``residual-rotation`` with the 6-D representation only: the rotation is
    #: the anchored EVO rotation times a body-frame correction, ``R = R_base Exp(delta)`` (the
    #: head regresses ``delta``, 3 numbers), and the core LSTM (and the head skip) read the
    #: measured magnet axis rotated into the base's body frame, ``R_base^T (A m + c)``, with
    #: ``A, c`` a least-squares map of the normalised magnetic axis onto the body axis fitted on
    #: the training frames (buffers): a misaligned axis is then linear in an input, and the
    #: correction that aligns it linear in ``delta``
    body_rotation: bool = option(False, "rotation: anchored EVO times a body-frame correction "
                                 "that reads the measured axis (anchor residual-rotation, "
                                 "rotation 6d)")
    #: ours, residual anchor modes with the 6-D representation only: a hand-eye transform
    #: ``T_BC`` (rotation vector, lever arm) and an EVO scale per camera (``meta.camera`` of the
    #: training recordings) are parameters of the network, learnt by back-propagation from
    #: identity with everything else; the base pose is the anchor composed with EVO's motion
    #: mapped through them, ``T_W B0 T_BC T_C0Ct(t / s) T_CB``. No calibrated value is an input:
    #: what the classical methods estimate per camera from the training recordings' ground truth
    #: the network learns, supervised by the same motion-capture ground truth; a camera it was
    #: not trained on gets the mean of the learnt ones
    camera_extrinsics: bool = option(False, "learn a hand-eye transform and EVO scale per camera "
                                            "(residual anchor modes)")
    #: ours, anchor mode ``residual-rotation``: the base position (anchored EVO, through the
    #: learnt extrinsics if any; normalised as the target) also enters the core LSTM and the
    #: head skip, so the translation, regressed in W, can read calibrated EVO directly (and the
    #: extrinsics' lever arm and scale learn through it)
    base_input: bool = option(False, "the base position (anchored EVO) enters the core LSTM and "
                                     "head skip (anchor residual-rotation)")
    #: ours, with ``camera_extrinsics``: weight of an auxiliary loss, the paper's pose loss of the
    #: calibrated base pose itself (anchored EVO through the learnt extrinsics) against the
    #: target. Only the extrinsics shape the base, so this trains them on what they are for, not
    #: only through the head's correction (0: off)
    base_loss: float = option(0.0, "weight of the auxiliary loss on the calibrated base pose "
                                   "(camera extrinsics)")
    #: what the magnetic LSTM reads: the solver's pose (paper) or the raw Hall readings
    mag_input: MagInput = option(MagInput.POSE, "magnetic input: pose (the 5-DoF solver's "
                                                "output, paper) or hall (the raw B_z readings)")
    #: ``MagInput.HALL`` only: the normalisation of the readings (:class:`HallScale`). Chosen
    #: on the validation part of the benchmark (development seed 0), the paper's configuration
    #: otherwise, 60 epochs each, best epoch kept: linear 4.406 mm / 10.03 deg (epoch 14),
    #: log 4.412 mm / 10.01 deg (epoch 14). A tie; the lower validation loss and translation
    #: (the criterion fixed before the runs) and the simpler map decide for linear
    hall_scale: HallScale = option(HallScale.LINEAR, "hall input: normalisation of the readings, "
                                                     "linear (one shared scale) or log (signed "
                                                     "log-magnitude)")
    #: ``MagInput.HALL`` only: a reading whose magnitude reaches this is saturated (the sensor
    #: at its rail, or garbage) and masked as a missing one; the default is the range of a
    #: common Hall sensor, far above what the benchmark's magnet gives (at most 0.33 mT)
    hall_full_scale_T: float = option(0.02, "hall input: readings of this magnitude (T) or more "
                                            "are saturated and masked (default: 0.02)",
                                      flag="hall-full-scale")
    # --- windows and back-propagation through time (ours) ---------------------------------------
    #: camera frames per back-propagation window
    window_frames: int = option(100, "camera frames per back-propagation window (default: 100)")
    #: consecutive windows per training sequence with the hidden state carried across them
    #: (stateful truncated BPTT); 1 gives independent random windows from a zero state
    chunks_per_sequence: int = option(5, "100-frame windows per training sequence (state carried "
                                         "across them)", flag="sequence-windows")
    #: sequences per batch
    batch_size: int = option(32, "sequences per batch (default: 32)")
    # --- optimisation (paper where stated) ------------------------------------------------------
    #: paper: up to 200 epochs
    max_epochs: int = option(200, "maximum epochs (default: 200)", flag="epochs")
    #: paper: initial learning rate 0.001
    lr: float = option(1e-3, "initial learning rate (paper: 0.001)")
    #: epochs without validation improvement before the rate is halved (by lr_factor)
    lr_patience: int = option(6, "epochs without validation improvement before the learning rate "
                                 "is reduced (default: 6)")
    lr_factor: float = option(0.5, "factor of each learning-rate reduction (default: 0.5)")
    lr_min: float = option(2e-5, "the learning rate is not reduced below this (default: 2e-05)")
    #: early stopping: epochs without validation improvement (paper: used)
    patience: int = option(20, "early stopping: epochs without validation improvement "
                               "(default: 20)")
    #: stop after the epoch that exhausts this many seconds of training (None: no limit)
    time_budget_s: float | None = option(None, "stop after this many seconds of training",
                                         flag="time-budget")
    #: keep the weights of the best validation epoch (early stopping); False keeps the last
    keep_best: bool = option(True, "keep the weights of the best validation epoch, else the last "
                                   "(default: keep the best)")
    #: gradient-norm clip (ours; LSTMs)
    grad_clip: float = option(1.0, "gradient-norm clip (default: 1.0)")
    #: L2 penalty on the weights, added to the gradient as in ``torch.optim.Adam`` (ours; 0: off)
    weight_decay: float = option(0.0, "L2 penalty on the weights (default: 0, off)")
    #: loss weight of orientation; None applies the paper's rule: the ratio of the expected
    #: (validation, mean per frame) position error to orientation error, re-estimated every
    #: epoch and stored at its end-of-training value
    beta: float | None = option(None, "loss weight of orientation (default: the paper's rule, "
                                      "re-estimated every epoch)")
    #: exponential smoothing of the per-epoch beta estimate
    beta_smoothing: float = option(0.5, "exponential smoothing of the per-epoch beta estimate "
                                        "(default: 0.5)")
    #: carved from the end of each training recording if no validation
    val_fraction: float = option(0.1, "fraction of each training recording that validates when "
                                      "no validation part is given (default: 0.1)")
    #: validation frames are scored after the network has run (from a zero state, anchored at
    #: the context's first frame) through the end of the training part of the same recording
    #: that precedes them, context and validation part together one training sequence long: the
    #: frames are judged as far from the zero state and the anchor as training reaches. False
    #: scores each validation part from its own first frame (on smoke, 40 frames: the anchored
    #: network's best epoch was then always epoch 0, since 1.5 s from the anchor EVO alone is
    #: hard to beat)
    val_context: bool = option(True, "score validation after the training part it continues "
                                     "(default: on)")
    # --- reproducibility / execution ------------------------------------------------------------
    seed: int = option(0, "seed of training (initial weights, batches, dropout)")
    #: torch threads while training; None: min(2, CPUs) when the cores are idle (1-minute load
    #: average below half the CPU count), else 1. Measured on the 2-core machine: idle, 2 threads
    #: train 1.6x faster than 1 (2.7 vs 4.3 s/epoch); with other work on the cores (the
    #: harness's two workers, tests, a second training) 2 threads were 3-7x *slower*.
    num_threads: int | None = option(None, "torch CPU threads (default: 2 on idle cores, else 1)",
                                     flag="threads")

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation", parse_enum(RotationRep, self.rotation, "rotation"))
        object.__setattr__(self, "anchor", parse_enum(AnchorMode, self.anchor, "anchor mode"))
        object.__setattr__(self, "mag_input", parse_enum(MagInput, self.mag_input,
                                                         "magnetic input"))
        object.__setattr__(self, "hall_scale", parse_enum(HallScale, self.hall_scale,
                                                          "Hall scale"))
        checks = [
            (self.hidden_size >= 1, "hidden_size must be >= 1"),
            (1 <= self.core_layers <= 4, "core_layers must be 1 to 4"),
            (0.0 <= self.dropout < 1.0, "dropout must be in [0, 1)"),
            (self.window_frames >= 2, "window_frames must be >= 2"),
            (self.chunks_per_sequence >= 1, "chunks_per_sequence must be >= 1"),
            (self.batch_size >= 1, "batch_size must be >= 1"),
            (self.max_epochs >= 1, "max_epochs must be >= 1"),
            (self.lr > 0, "lr must be > 0"),
            (self.weight_decay >= 0, "weight_decay must be >= 0"),
            (self.patience >= 1, "patience must be >= 1"),
            (self.time_budget_s is None or self.time_budget_s > 0, "time_budget_s must be > 0"),
            (self.beta is None or self.beta > 0, "beta must be > 0 (or None for the paper's rule)"),
            (0.0 <= self.beta_smoothing < 1.0, "beta_smoothing must be in [0, 1)"),
            (0.0 < self.val_fraction < 0.5, "val_fraction must be in (0, 0.5)"),
            (not self.body_rotation or (self.anchor is AnchorMode.RESIDUAL_ROTATION
                                        and self.rotation is RotationRep.SIX_D),
             "body_rotation needs anchor mode 'residual-rotation' and rotation '6d'"),
            (self.base_loss >= 0, "base_loss must be >= 0"),
            (self.hall_full_scale_T > 0, "hall_full_scale_T must be > 0"),
            (not self.body_rotation or self.mag_input is MagInput.POSE,
             "body_rotation reads the solver's magnet axis: it needs mag_input 'pose'"),
            (self.base_loss == 0 or self.camera_extrinsics, "base_loss needs camera_extrinsics"),
            (not self.base_input or self.anchor is AnchorMode.RESIDUAL_ROTATION,
             "base_input needs anchor mode 'residual-rotation'"),
            (not self.camera_extrinsics or (self.anchor.has_base
                                            and self.rotation is RotationRep.SIX_D),
             "camera_extrinsics needs a residual anchor mode and rotation '6d'"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ConfigError(msg)

    @property
    def sequence_frames(self) -> int:
        """Frames of one training sequence (windows carried through one hidden state)."""
        return self.window_frames * self.chunks_per_sequence

    def threads(self) -> int:
        if self.num_threads:
            return self.num_threads
        cpus = os.cpu_count() or 1
        try:
            idle = os.getloadavg()[0] < 0.5 * cpus
        except OSError:  # no load average on this platform
            idle = False
        return max(1, min(2, cpus)) if idle else 1

    def with_(self, **changes: Any) -> DeepConfig:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["rotation"] = self.rotation.value
        d["anchor"] = self.anchor.value
        d["mag_input"] = self.mag_input.value
        d["hall_scale"] = self.hall_scale.value
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DeepConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(f"unknown Endo-VMFuseNet option(s): {', '.join(unknown)}")
        return cls(**dict(d))

    @classmethod
    def coerce(cls, config: DeepConfig | Mapping[str, Any] | None) -> DeepConfig:
        """A config from what a caller (or the registry) passes: a config, a dict or None."""
        if config is None:
            return cls()
        if isinstance(config, DeepConfig):
            return config
        if isinstance(config, Mapping):
            return cls.from_dict(config)
        raise ConfigError(f"Endo-VMFuseNet config must be a DeepConfig or a dict, got "
                          f"{type(config).__name__}")


#: Beyond the paper: the best configuration measured here, registered as
#: ``endo-vmfusenet-anchored``. It uses ``initial_pose`` (granted to every method by the harness),
#: regresses translation in W with a least-squares-initialised linear skip of the magnetic sample
#: and the anchor features into the head, feeds the magnetic sample to the core LSTM too, builds
#: the rotation on the anchored EVO rotation (corrected in the body frame, reading the measured
#: axis in that frame), maps EVO through a hand-eye transform and scale it learns per camera and
#: reads that calibrated base position as an input, and trains on 1000-frame sequences (the
#: length of a benchmark test range). See ``deep/fuser.py`` for the measured ablations.
#: The paper's network given what every method gets: the initial pose. Nothing of the paper's
#: network changes (two multi-rate LSTMs and a core LSTM of 200, Euler vector, Euclidean loss,
#: 500-frame sequences); after VINet, the motion is composed from the start pose: EVO's motion
#: composed onto the anchor is the core LSTM's extra input and the output is a correction to it
#: (``AnchorMode.RESIDUAL``). Chosen over ``AnchorMode.INPUT`` on the validation part of
#: development seed 0 (docs/conventions.md, "Deep methods").
PAPER_CONFIG = DeepConfig(anchor=AnchorMode.RESIDUAL)
#: The paper's network as it reads literally, without the initial pose (a sensitivity variant).
UNANCHORED_CONFIG = DeepConfig()
#: The anchored network, its structure and training hyperparameters chosen by hand (sessions 2-3,
#: on the validation parts). ``fusionlab tune``'s best trial (hidden 256, lr 3.25e-4, dropout 0.23,
#: weight decay 8e-8, beta 0.03; ``reports/tuning/``) was adopted in session 9 and returned in
#: session 10: under the tuning rule (docs/conventions.md, "Tuned configurations") it is not
#: confirmed on the development data the search did not choose on (``tools/confirm-adopted``,
#: ``reports/tuning/confirm-anchored.json``: worse on benchmark seed 1, p 0.26 over 40 recordings)
ANCHORED_CONFIG = DeepConfig(anchor=AnchorMode.RESIDUAL_ROTATION, rotation=RotationRep.SIX_D,
                             head_skip=True, mag_to_core=True, body_rotation=True,
                             camera_extrinsics=True, base_input=True, chunks_per_sequence=10)
#: The paper's configuration (:data:`PAPER_CONFIG`, anchored as ``endo-vmfusenet`` is) with the
#: raw Hall readings in place of the solver's pose in its magnetic branch, and nothing else
#: changed: pose input against raw input (docs/conventions.md, "Deep methods").
HALL_CONFIG = PAPER_CONFIG.with_(mag_input=MagInput.HALL)


def resolve_device(device: str = "auto") -> str:
    """'auto' -> 'cuda' when available else 'cpu'; 'cuda' without a GPU is a ConfigError."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        return "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError("device 'cuda' requested but no CUDA device is available")
        return device
    raise ConfigError(f"unknown device '{device}' (auto, cpu or cuda)")
