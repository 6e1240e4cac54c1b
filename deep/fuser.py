"""``endo-vmfusenet``: the paper's network behind the common :class:`~fusionlab.fuser.Fuser` API.

How the harness fits it, :meth:`EndoVMFuseNet.fit_with` (the one way every method is fitted),
is :func:`deep.provider.obtain`, the one provider of a deep method's weights: a shipped
checkpoint under ``deep/checkpoints`` (or one cached by ``fusionlab compare`` under
:func:`fusionlab.paths.checkpoint_cache_dir`) trained on these recordings with a compatible
config (:func:`deep.provider.match_checkpoint`), else training now and caching, as the
context's :class:`~fusionlab.fuser.DeepPolicy` allows. The registered configurations are
:mod:`deep.variants`. Plain ``fit(train)`` (the Fuser API, without a context) loads a fitting
checkpoint the same way when ``checkpoint='auto'``, else trains on the training recordings
only: the last ``config.val_fraction`` of each is carved off for early stopping
(:meth:`EndoVMFuseNet.fit_split` takes an explicit validation part).

``estimate(recording, initial_pose=...)`` runs the network once over the recording; with anchor
``none`` (``endo-vmfusenet-unanchored``) ``initial_pose`` is ignored, in the anchor modes
(``endo-vmfusenet``: ``input``; ``endo-vmfusenet-anchored``: ``residual-rotation``) it is
required. ``stream(initial_pose=...)`` gives the causal, sample-by-sample form
(:class:`deep.infer.DeepStream`).

Design decisions (see also :mod:`deep.config`). Figures: benchmark preset (fingerprint
``636fa80c1accfdf2`` unless noted), paper split, test part (20 recordings x 1000 frames, each
anchored at its first gt pose), RMSE over all frames, T mm / R deg / D deg (direction of the
magnet axis); baselines on the same data: magnetic-only 2.99 / - / 4.06, evo-only
4.35 / 3.27 / 2.74, a least-squares linear map of the raw magnetic sample to the body position
3.00 mm (so 3 mm is what "learning T_WS and the lever arm" alone gives).

Four configurations are registered and shipped (:mod:`deep.variants`):

- ``endo-vmfusenet`` (``benchmark-paper.pt``, :data:`deep.config.PAPER_CONFIG`): the paper's
  network given the initial pose every method gets, the motion composed from it (anchor
  ``residual``; docs/conventions.md, "Deep methods", says why). 5.30 / 7.55 / 6.26: worse than
  either sensor alone in translation and than EVO in rotation.
- ``endo-vmfusenet-unanchored`` (``benchmark.pt``): the paper's network read literally, without
  the initial pose. 3.22 / 104 / 27.9, roll 102 deg: absolute Euler-vector regression with an
  L2 loss averages over roll, which also corrupts the axis. That is a learning failure, not
  physics: roll is observable without an anchor once the magnet axis turns (the unanchored EKF
  recovers it; docs/conventions.md, "The one piece of ground truth a method gets").
- ``endo-vmfusenet-hall`` (``benchmark-hall.pt``, :data:`deep.config.HALL_CONFIG`): the paper's
  configuration, anchored as ``endo-vmfusenet``, with the 64 raw Hall readings in place of the
  solver's pose as its magnetic input (``mag_input``; docs/conventions.md, "Deep methods").
  5.36 / 7.57 / 6.25 against the pose input's 5.30 / 7.55 / 6.26: the network does as well
  without the solver, and as badly. In this configuration its output stays anchored EVO plus a
  small correction whichever magnetic input it reads (the untrained network, anchored EVO with
  identity calibration, gives 5.52 / 8.52 / 7.08).
- ``endo-vmfusenet-anchored`` (``benchmark-anchored.pt``, :data:`deep.config.ANCHORED_CONFIG`):
  beyond the paper. 2.49 / 4.11 / 3.18 (its hand-picked training hyperparameters; ``fusionlab
  tune``'s best trial, 2.54 / 4.10 / 3.23, was not confirmed under the tuning rule): it beats
  both single sensors in translation (by 16 % and 43 %) and magnetic-only in direction (by
  22 %), and does not beat evo-only in rotation
  (EVO through the hand-eye transform that ``baselines.calibration`` estimates: 3.27 deg). It
  learns a hand-eye transform and EVO scale per camera inside the network
  (``camera_extrinsics``): the learnt hand-eye rotations land within 0.4-0.9 deg of the
  simulator's (4.6-9.0 deg), the scales within 0.2-3.6 % (true errors 4-9 %). It stays far from
  calibrated classical fusion (graph-batch 1.17 mm).

Ablation (each line one change from the line it is indented under; 20-25 epochs, one seed, so
differences under about 0.1 mm are noise). **These figures are on the test part of development
seed 0**, measured before the protocol of docs/conventions.md ("Seeds and final data") existed:
they guided the design of :data:`deep.config.ANCHORED_CONFIG`, so seed 0's test part is not an
unbiased estimate for that variant. Its unbiased figures are the final seeds' (``fusionlab
study --seeds final``, ``reports/study-final/``); a new ablation is run on validation parts:

=====================================================================  =====================
configuration                                                          T / R / D
=====================================================================  =====================
paper (no anchor, Euler vector, 500-frame sequences)                   3.43 / 106 / 32
  + linear head skip of the magnetic sample (``head_skip``)            3.04 / 104 / 34
    + magnetic sample into the core LSTM (``mag_to_core``)             3.02 / 102 / -
      + 1000-frame sequences                                           3.04 / 99 / 27
      + weight decay 1e-4                                              3.07 / 109 / 32
anchor ``input``, 6-D rotation                                         3.37 / 17.4 / 14.1
  + head skip                                                          2.88 / 18.5 / 14.2
    + magnetic sample into the core, beta fixed at 0.002               2.88 / 18.7 / 14.7
    + magnetic sample into the core, 1000-frame sequences              2.64 / 22.8 / 19.1
anchor ``residual-rotation``, 6-D, head skip, core, 1000 frames        2.62 / 8.59 / 6.96
  + body-frame correction reading the axis (``body_rotation``)         2.73 / 6.61 / 4.14
    + learnt per-camera extrinsics (``camera_extrinsics``)             2.66 / 4.07 / 3.11
      + the calibrated base position as input (``base_input``)         2.49 / 4.24 / 3.18
        + auxiliary loss on the calibrated base (``base_loss`` 1)      2.48 / 4.18 / 3.20
  Euler vector instead of 6-D                                          2.67 / 8.07 / 6.84
  dropout 0.3 instead of 0.1                                           2.70 / 8.41 / 6.78
  without the head skip                                                3.44 / 8.24 / 6.76
anchor ``residual`` (pose), 6-D, core, 1000 frames                     5.25 / 7.87 / 6.46
  + learnt per-camera extrinsics (validation after 15 epochs)          4.87 mm (val.)
=====================================================================  =====================

What the ablation says: the linear skip is what lets the network use the magnetic position at
its precision (through the squashed LSTM states it lands 0.4-0.8 mm worse); sequences as long as
a test range matter once the network uses the anchor; building the rotation on anchored EVO is
what brings rotation to EVO's level, and correcting it in the body frame with the measured axis
expressed there (both linear then) what lets the magnetic axis fix the direction; residual
translation (anchored EVO plus a correction in the anchor's frame) inherits EVO's drift
(identity hand-eye: 13.8 mm over a test range) and never recovers from it, even with learnt
extrinsics (over 1000 frames EVO's drift, not its calibration, dominates; on smoke's 200-frame
test ranges the same residual form is the better one: ``tests/test_deep_train.py``). Learning
the hand-eye transform per camera (the camera is known from ``meta.camera``, as the calibrated
classical methods know it) is what the rotation lacked: the roll about the capsule axis comes
from EVO alone, and with an identity hand-eye it carried each camera's mounting error; with
``base_input`` the translation reads calibrated EVO too, and the lever arm and scale learn.
``base_loss`` (the pose loss of the calibrated base itself, which only the extrinsics shape)
brings the learnt extrinsics closer to the truth (hand-eye 0.15-0.87 deg, lever arms 0.1-0.5 mm,
scales 0.1-1.7 %; classical calibration: at most 0.19 deg, 0.08 mm, 0.24 %) but not the output,
so the shipped configuration leaves it off; on smoke it helps (0.72 -> 0.66 mm). On the frames
where EVO tracks, the anchored network's rotation is 3.42 deg against evo-only's 3.27 (which
reports no pose during its tracking losses); the 3 % of frames in tracking losses, where the
network holds EVO's last rotation and the magnetic axis corrects only the direction, bring it
to 4.11 deg over all frames. An experiment with a translation correction in W (static
least-squares blend of the magnetic sample and anchored EVO as its start, 3.7 mm) was dropped.

A linear least-squares filter of the same inputs (anchored EVO and the linearly mapped magnetic
sample, with exponential smoothers of their difference) reaches 2.49 mm, as the anchored network
now does; the rest of the gap to graph-batch's 1.17 mm is what a physical model of the sensors
buys: the array pose and the magnet's lever arm enter the classical methods as a few calibrated
parameters (the network has to learn their effect from 36 000 frames), and each recording's
clock offset (68 ms on average) is fitted per recording there, while the network sees raw
clocks.

More data from the same lab does not close the gap either: trained on the benchmark's training
part plus 20 further simulated recordings in the same lab (60 000 frames more, 2.7x), the paper's
configuration reached 3.07 / 104 / 23.1 (from 3.22 / 104 / 27.9) and the anchored one, before
``body_rotation``, 2.63 / 8.37 / 6.72 (from 2.65 / 7.81 / 6.27).

Further decisions:

1. *Validation.* Early stopping on the validation part of the training split, each part seen
   after the end of the training part it continues (``val_context``): on smoke, parts of 40
   frames seen alone always picked the untrained network (epoch 0).
2. *Windows.* Stateful truncated BPTT: sequences of ``chunks_per_sequence`` x 100 frames with
   the hidden state carried (detached) across windows. Without the anchor, independent random
   100-frame windows from a zero state did as well (4.03 vs 3.91 mm, older dataset
   ``6ace0bc80b96ca84``); with it, 1000-frame sequences gained 0.25 mm over 500.
3. *Inputs.* Per sample: time since the previous sample (``log dt``, shifted by the training
   median), validity flags, and zero-fill of every invalid value (NaN never reaches a weight;
   :class:`deep.model.FeatureNorm` writes exact zeros where a flag is off). EVO enters as
   frame-to-frame relative motion from the last tracked frame with a "spans a tracking loss"
   flag; magnetic samples as measured in S.
4. *beta.* The paper's rule (ratio of the expected position and orientation errors), estimated on
   validation after every epoch and stored at its end-of-training value (``benchmark.pt``:
   0.00161 m/rad; ``benchmark-anchored.pt``: 0.0266). Without an anchor the orientation error
   (roll) stays large, so the rule turns the orientation loss almost off.
5. *Rotation representation.* The paper's Euler vector is the default; ``quaternion`` and ``6d``
   avoid its jump at pi. Without an anchor 6-D did not help (direction 66 vs 30 deg, dataset
   ``6ace0bc80b96ca84``); with the anchor 6-D and the Euler vector do alike (table above).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fusionlab.errors import MethodError
from fusionlab.fuser import Estimate, FitContext, Fuser
from fusionlab.geometry import Pose
from fusionlab.types import OPTIONAL_RAW_STREAMS, Recording, Trajectory

from .checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from .config import DeepConfig
from .data import carve_validation
from .infer import DeepStream, predict_recordings
from .model import EndoVMFuseNetModel

# the checkpoint matching lives in deep.provider; its names stay importable from here
# (evaluation.sweeps imports find_shipped_checkpoint from deep.fuser)
from .provider import (
    CheckpointMatch,
    checkpoint_dirs,
    find_checkpoint,
    find_shipped_checkpoint,
    match_checkpoint,
    obtain,
)
from .variants import ANCHORED, HALL, PAPER, UNANCHORED, DeepVariant

__all__ = ["EndoVMFuseNet", "EndoVMFuseNetAnchored", "EndoVMFuseNetUnanchored",
           "EndoVMFuseNetHall",
           "CheckpointMatch", "checkpoint_dirs",
           "find_checkpoint", "find_shipped_checkpoint", "match_checkpoint"]

class EndoVMFuseNet(Fuser):
    """Endo-VMFuseNet (Turan et al.): two multi-rate LSTMs and a core LSTM, trained end to end."""

    #: the registered variant (:mod:`deep.variants`) whose config a dict config overrides
    variant: DeepVariant = PAPER
    name = PAPER.name
    causal = True
    #: The network reads no raw readings, but a checkpoint names its training data by a hash
    #: of every stream (:func:`deep.data.recordings_fingerprint`): the harness must hand it the
    #: recordings whole for a shipped or cached checkpoint to be found.
    raw_streams = OPTIONAL_RAW_STREAMS

    def __init__(self, config: DeepConfig | Mapping[str, Any] | None = None, *,
                 checkpoint: Path | str | None = "auto", device: str = "cpu") -> None:
        """``config``: a :class:`DeepConfig` (replaces the variant's), a dict (overrides
        single options of it) or None (the variant's). ``checkpoint``: 'auto' (``fit`` uses a
        shipped checkpoint when it matches the training data), a path (``fit`` loads it
        instead of training), or None (``fit`` always trains); :meth:`fit_with` follows its
        context's policy instead."""
        if config is None or isinstance(config, Mapping):
            config = DeepConfig.from_dict({**self.variant.config.to_dict(), **dict(config or {})})
        self.deep_config = DeepConfig.coerce(config)
        super().__init__(self.deep_config)
        self._checkpoint_opt = checkpoint
        self._device = device
        self.model: EndoVMFuseNetModel | None = None
        self.checkpoint: Checkpoint | None = None
        self.loaded_from: Path | None = None

    # --- construction from a file ---------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: Path | str, *, expected_fingerprint: str | None = None,
                        device: str = "cpu") -> EndoVMFuseNet:
        """A fitted instance from a checkpoint (``expected_fingerprint`` checks the dataset)."""
        ck = load_checkpoint(path, expected_fingerprint=expected_fingerprint, device=device)
        self = cls(ck.config, checkpoint=Path(path), device=device)
        self._use(ck, Path(path))
        self._fitted = True
        return self

    def _use(self, ck: Checkpoint, path: Path | None) -> None:
        self.checkpoint = ck
        self.model = ck.model.to(self._device).eval()
        self.deep_config = ck.config
        self.config = ck.config
        self.loaded_from = path

    def load(self, path: Path | str) -> EndoVMFuseNet:
        """Fit by loading the checkpoint at ``path`` (what ``fusionlab compare`` does with the
        checkpoint :func:`find_checkpoint` chose)."""
        self._use(load_checkpoint(path, device=self._device), Path(path))
        self._fitted = True
        return self

    def save(self, path: Path | str) -> Path:
        if self.checkpoint is None:
            raise MethodError("nothing to save: fit() first")
        return save_checkpoint(path, self.checkpoint)

    # --- Fuser API ------------------------------------------------------------------------------
    def _fit(self, train: list[Recording]) -> None:
        path: Path | None = None
        if self._checkpoint_opt == "auto":
            path, _ = find_checkpoint(train, config=self.deep_config)
        elif self._checkpoint_opt is not None:
            path = Path(self._checkpoint_opt)
        if path is not None:
            self._use(load_checkpoint(path, device=self._device), path)
            return
        tr, va = carve_validation(train, self.deep_config.val_fraction)
        self.fit_split(tr, va)

    def fit_with(self, train: Sequence[Recording], validation: Sequence[Recording], *,
                 context: FitContext | None = None) -> EndoVMFuseNet:
        """Fit as the harness does: a checkpoint that fits, else training now on ``train``
        with early stopping on ``validation``, as the context's policy allows
        (:func:`deep.provider.obtain`)."""
        c = context or FitContext()
        return obtain(self, train, validation, c.deep, dataset_fingerprint=c.dataset_fingerprint,
                      generator=c.generator, threads=c.threads, name=c.name or self.name,
                      progress=c.progress, note=c.note)

    def fit_split(self, train: Sequence[Recording], validation: Sequence[Recording], *,
                  dataset_fingerprint: str | None = None,
                  generator: Mapping[str, Any] | None = None,
                  callback: Callable[[Any], None] | None = None,
                  threads: int | None = None,
                  **kwargs: Any) -> EndoVMFuseNet:
        """Train on ``train`` with early stopping on ``validation``; ``generator`` is recorded
        in the checkpoint, ``callback`` gets each epoch's log, ``threads`` overrides the
        config's torch threads (kwargs: train_model's)."""
        from .train import train_model

        if threads:
            self.deep_config = self.deep_config.with_(num_threads=int(threads))
        result = train_model(train, validation, self.deep_config, device=self._device,
                             dataset_fingerprint=dataset_fingerprint, generator=generator,
                             callback=callback, **kwargs)
        self._use(result.checkpoint(dataset_fingerprint), None)
        self._fitted = True
        return self

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        model = self._require_model()
        (poses, ok), = predict_recordings(model, [recording], [initial_pose])
        traj = Trajectory.from_poses(recording.frame_times, poses, name=self.name,
                                     recording=recording.name)
        return Estimate(self.name, recording.name, traj, ok, 0.0, 6, None,
                        {"anchor": model.anchor_mode.value, "rotation": model.rotation_rep.value,
                         "checkpoint": str(self.loaded_from) if self.loaded_from else None})

    def estimate_many(self, recordings: Sequence[Recording],
                      initial_poses: Sequence[Pose | None] | None = None,
                      ) -> list[tuple[Pose, np.ndarray]]:
        """Batched inference over several recordings at once (one padded pass)."""
        return predict_recordings(self._require_model(), recordings, initial_poses)

    #: the checkpoint's training facts :meth:`training_info` passes on (deep/train.py)
    TRAINING_FACTS = ("train_seconds", "seconds_per_epoch", "epochs_run", "best_epoch",
                      "stopped_early", "train_frames", "threads", "device", "val_trans_rmse_mm",
                      "val_rot_rmse_deg")

    def training_info(self) -> dict[str, Any]:
        """How the weights in use were trained, as their checkpoint records it (seconds, epochs,
        training frames, device, the kept epoch's validation error); empty when unknown. The
        harness keeps it in the method's result (the learning curves' time per epoch)."""
        info = (self.checkpoint.info if self.checkpoint is not None else None) or {}
        return {k: info[k] for k in self.TRAINING_FACTS if k in info}

    def learnt_extrinsics(self) -> dict[str, dict[str, Any]]:
        """Per training camera, the hand-eye transform and EVO scale the network learnt
        (``camera_extrinsics``): ``{camera: {"T_BC": Pose, "evo_scale": s}}``; empty for a
        network without them. The harness scores them against the simulator's truth."""
        model = self._require_model()
        if not model.camera_extrinsics:
            return {}
        import torch

        out: dict[str, dict[str, Any]] = {}
        with torch.no_grad():
            r, t, sc = model.extrinsics(torch.arange(len(model.cameras),
                                                     device=model.target_shift.device))
        from scipy.spatial.transform import Rotation

        for k, cam in enumerate(model.cameras):
            out[cam] = {"T_BC": Pose(t[k].double().cpu().numpy(),
                                     Rotation.from_matrix(r[k].double().cpu().numpy())),
                        "evo_scale": float(sc[k, 0])}
        return out

    def stream(self, *, initial_pose: Pose | None = None, recording: Recording | None = None,
               camera: str | None = None) -> DeepStream:
        """A streaming form: push ``evo`` and ``mag`` measurements in time order. The camera
        (for a network with learnt per-camera extrinsics) is ``camera`` or ``recording``'s
        ``meta.camera``; without either it is unknown (the mean of the learnt ones)."""
        if camera is None and recording is not None:
            camera = recording.meta.camera
        return DeepStream(self._require_model(), initial_pose, camera)

    def _require_model(self) -> EndoVMFuseNetModel:
        if self.model is None:
            raise MethodError(f"method '{self.name}' is not fitted: call fit() first")
        return self.model


class EndoVMFuseNetAnchored(EndoVMFuseNet):
    """Endo-VMFuseNet beyond the paper: :data:`deep.variants.ANCHORED`, whose config is
    :data:`deep.config.ANCHORED_CONFIG` (a dict config overrides single options of it; a
    :class:`DeepConfig` replaces it)."""

    variant = ANCHORED
    name = ANCHORED.name


class EndoVMFuseNetUnanchored(EndoVMFuseNet):
    """The paper's network without the initial pose (:data:`deep.variants.UNANCHORED`): the
    pose regressed from the raw streams alone, a sensitivity variant beside the paper's
    configuration, which is given the initial pose every method gets."""

    variant = UNANCHORED
    name = UNANCHORED.name


class EndoVMFuseNetHall(EndoVMFuseNet):
    """The paper's configuration on the raw readings (:data:`deep.variants.HALL`,
    :data:`deep.config.HALL_CONFIG`): the magnetic LSTM reads the ``hall`` stream's readings in
    place of the 5-DoF solver's pose, everything else as ``endo-vmfusenet``."""

    variant = HALL
    name = HALL.name
