"""Training of Endo-VMFuseNet (library function; ``fusionlab train`` is a thin wrapper).

Loss per frame (paper, eq. 13)::

    loss = ||x_hat - x||_2 + beta * ||q_hat - q||_2

with x the translation of B in W (m) and q the rotation representation (the Euler vector by
default; for quaternions the sign-invariant ``min(||q_hat - q||, ||q_hat + q||)`` of the
normalised output). Mean over the real (unpadded) frames of a chunk.

beta, the paper's rule ("the ratio between expected error of position and orientation at the end
of training"): unless ``config.beta`` fixes it, beta starts at the ratio of the untrained
network's mean validation errors ``e_x / e_q`` and is re-estimated after every epoch as that
ratio (exponentially smoothed), so that at the end of training it *is* the ratio of the expected
errors; the value stored in the checkpoint is the ratio measured at the selected (best) epoch.
Because beta moves, epochs are compared by the validation loss under the *current* beta, with
the best epoch's errors re-weighted by it (``e_x* + beta e_q*``): a comparison that stays fair.

Optimisation (paper): Adam(beta1 0.9, beta2 0.999, eps 1e-8), initial learning rate 1e-3,
back-propagation through time on windows, up to 200 epochs, dropout, early stopping on the
validation part of the training split (never the test part). Ours: the learning rate halves after
``lr_patience`` epochs without improvement; gradients are clipped; the hidden state crosses the
windows of a sequence (stateful truncated BPTT, :mod:`deep.data`). With learnt per-camera
extrinsics, ``config.base_loss`` adds the same loss, so weighted, of the calibrated base pose
itself (only the extrinsics shape it).

Reproducible: ``torch.manual_seed(config.seed)`` before the weights are drawn, a seeded
``numpy.random.Generator`` for the windows; ``torch.set_num_threads`` is set for the run and
restored. Device-agnostic: ``device`` is 'auto', 'cpu' or 'cuda'. Data-parallel over several
processes (``DistributedDataParallel``) inside a process group: :mod:`deep.distributed` says how
the batches are split, what each process seeds and what only process 0 does.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fusionlab.errors import CheckpointError, MethodError
from fusionlab.types import Recording

from . import distributed
from .checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from .config import ADAM_BETAS, ADAM_EPS, AnchorMode, DeepConfig, RotationRep, resolve_device
from .data import (
    PreparedRecording,
    SequenceArrays,
    build_sequence,
    epoch_batches,
    fit_normalization,
    hall_sensor_count,
    init_head_skip,
    recordings_fingerprint,
    sample_sequences,
)
from .features import target_to_rotation
from .infer import predict_sequences
from .model import EndoVMFuseNetModel, NetOutput

__all__ = ["EpochLog", "TrainResult", "pose_errors", "pose_loss", "validate", "train_model"]


@dataclass(frozen=True)
class EpochLog:
    """One epoch: training loss, validation errors, beta and learning rate."""

    epoch: int
    train_loss: float
    val_loss: float  #: e_x + beta e_q under this epoch's beta
    val_trans_mean_m: float  #: mean per-frame ||x_hat - x|| (m)
    val_rot_mean: float  #: mean per-frame ||q_hat - q|| (representation units)
    val_trans_rmse_mm: float
    val_rot_rmse_deg: float  #: geodesic
    beta: float
    lr: float
    seconds: float
    improved: bool

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class TrainResult:
    """A trained model (best epoch's weights, eval mode) and how it got there."""

    model: EndoVMFuseNetModel
    config: DeepConfig
    beta: float
    history: list[EpochLog]
    best_epoch: int
    stopped_early: bool
    train_seconds: float
    seconds_per_epoch: float
    train_fingerprint: str
    validation_fingerprint: str
    train_val_fingerprint: str
    info: dict[str, Any] = field(default_factory=dict)
    #: what the model was trained on (:func:`training_data_record`)
    training_data: dict[str, Any] | None = None

    def checkpoint(self, dataset_fingerprint: str | None = None) -> Checkpoint:
        return Checkpoint(self.model, self.config, self.beta, dataset_fingerprint,
                          self.train_fingerprint, self.validation_fingerprint,
                          self.train_val_fingerprint, [h.to_dict() for h in self.history],
                          dict(self.info), training_data=self.training_data)


def training_data_record(train: Sequence[Recording], validation: Sequence[Recording],
                         generator: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """What a checkpoint stores about its training data: the generator identity (None for
    imported data) and tolerant content signatures (:mod:`fusionlab.provenance`)."""
    from fusionlab.provenance import content_signature

    return {"generator": dict(generator) if generator else None,
            "train": content_signature(train), "validation": content_signature(validation)}


def pose_errors(out: NetOutput, pos: torch.Tensor, rot: torch.Tensor,
                rep: RotationRep) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-frame ``||x_hat - x||`` and ``||q_hat - q||`` (sign-invariant for quaternions)."""
    e_x = torch.sqrt(((out.translation - pos) ** 2).sum(-1) + 1e-12)
    q_hat = out.rotation
    if rep is RotationRep.QUATERNION:
        q_hat = q_hat / q_hat.norm(dim=-1, keepdim=True).clamp(min=1e-6)
        e_q = torch.minimum(torch.sqrt(((q_hat - rot) ** 2).sum(-1) + 1e-12),
                            torch.sqrt(((q_hat + rot) ** 2).sum(-1) + 1e-12))
    else:
        e_q = torch.sqrt(((q_hat - rot) ** 2).sum(-1) + 1e-12)
    return e_x, e_q


def pose_loss(out: NetOutput, targets: dict[str, torch.Tensor], beta: float,
              rep: RotationRep, frames: float | None = None) -> torch.Tensor:
    """Mean over real frames of ``||x_hat - x|| + beta ||q_hat - q||`` (paper eq. 13): the sum
    over the masked frames divided by their number, or by ``frames`` when given (data-parallel
    training: the frames of the whole batch over the number of processes, so that the gradient
    DDP averages is the whole batch's)."""
    e_x, e_q = pose_errors(out, targets["pos"], targets["rot"], rep)
    mask = targets["mask"].to(e_x.dtype)
    return ((e_x + beta * e_q) * mask).sum() / (mask.sum().clamp(min=1.0) if frames is None
                                                else frames)


@dataclass(frozen=True)
class _ValStats:
    trans_mean_m: float
    rot_mean: float
    trans_rmse_mm: float
    rot_rmse_deg: float


def validate(model: EndoVMFuseNetModel, seqs: Sequence[SequenceArrays]) -> _ValStats:
    """Validation errors over whole sequences, each from a zero state."""
    raw = predict_sequences(model, seqs)
    rep = model.rotation_rep
    ex, eq, ang = [], [], []
    for (t, r), s in zip(raw, seqs, strict=True):
        assert s.target_pos is not None and s.target_rot is not None
        k = s.score_from
        t, r, tp, tr = t[k:], r[k:], s.target_pos[k:], s.target_rot[k:]
        out = NetOutput(torch.from_numpy(t), torch.from_numpy(r))
        e_x, e_q = pose_errors(out, torch.tensor(tp), torch.tensor(tr), rep)
        ex.append(e_x.numpy())
        eq.append(e_q.numpy())
        rot_hat, _ = target_to_rotation(r, rep)
        rot_gt, _ = target_to_rotation(tr, rep)
        ang.append((rot_gt.inv() * rot_hat).magnitude())
    e_x_all, e_q_all, a_all = np.concatenate(ex), np.concatenate(eq), np.concatenate(ang)
    return _ValStats(float(e_x_all.mean()), float(e_q_all.mean()),
                     float(np.sqrt(np.mean(e_x_all ** 2)) * 1e3),
                     float(np.degrees(np.sqrt(np.mean(a_all ** 2)))))


def _val_sequences(preps: Sequence[PreparedRecording], config: DeepConfig,
                   context: Sequence[PreparedRecording] = ()) -> list[SequenceArrays]:
    """Whole validation parts; with ``config.val_context``, each preceded by the end of the
    training part of the same recording it continues (run through, not scored: ``score_from``),
    so that context and part together are ``config.sequence_frames`` long."""
    out = []
    for p in preps:
        if len(p) < 2:
            continue
        before = next((c for c in context if c.continued_by(p)), None) \
            if config.val_context else None
        if before is None:
            out.append(build_sequence(p, 0, len(p), config.rotation, config.anchor))
            continue
        # as much context as makes the whole validation sequence one training sequence long
        # (the horizon training teaches; all of the training part if it is shorter)
        n_ctx = min(len(before), max(0, config.sequence_frames - len(p)))
        joined = before.joined(p)
        seq = build_sequence(joined, len(before) - n_ctx, len(joined), config.rotation,
                             config.anchor)
        out.append(dataclasses.replace(seq, score_from=n_ctx))
    return out


def _finite_state(model: torch.nn.Module) -> bool:
    return all(torch.isfinite(p).all() for p in model.parameters())


def train_model(
    train: Sequence[Recording],
    validation: Sequence[Recording],
    config: DeepConfig | None = None,
    *,
    device: str = "auto",
    callback: Callable[[EpochLog], None] | None = None,
    checkpoint_path: Path | str | None = None,
    resume: bool = False,
    dataset_fingerprint: str | None = None,
    info: dict[str, Any] | None = None,
    generator: Mapping[str, Any] | None = None,
) -> TrainResult:
    """Train Endo-VMFuseNet on ``train`` with early stopping on ``validation``.

    With ``checkpoint_path`` the run is saved after every epoch (best weights plus what resuming
    needs); with ``resume`` it continues from that file, which must come from the same config and
    training data. ``generator`` (:func:`fusionlab.provenance.generator_identity` of the
    dataset) is recorded in the checkpoint beside the content signatures. Returns the best
    epoch's model in eval mode.

    Inside an initialised process group of N > 1 processes (torchrun, ``fusionlab train
    --nproc``; :mod:`deep.distributed`) every process calls this with the same arguments and
    the training is data-parallel (``DistributedDataParallel``): each process runs 1 / N of
    every batch, only process 0 calls ``callback`` and writes ``checkpoint_path``, and every
    process returns the same model. ``device`` 'cuda' then means each process's own GPU.
    """
    config = config or DeepConfig()
    if not train:
        raise MethodError("no training recordings")
    if not validation:
        raise MethodError("no validation recordings (early stopping needs them)")
    for r in list(train) + list(validation):
        if r.gt is None:
            raise MethodError("training / validation recording has no ground truth",
                              recording=r.name)
    dev = resolve_device(device)
    ctx = distributed.current()
    threads_before = torch.get_num_threads()
    # data-parallel: one thread per process unless the config says otherwise (the processes
    # share the cores; the load heuristic of DeepConfig.threads would oversubscribe them)
    torch.set_num_threads(config.threads() if ctx is None else (config.num_threads or 1))
    try:
        return _train(train, validation, config, dev, callback, checkpoint_path, resume,
                      dataset_fingerprint, dict(info or {}),
                      training_data_record(train, validation, generator), ctx)
    finally:
        torch.set_num_threads(threads_before)


def _train(train: Sequence[Recording], validation: Sequence[Recording], config: DeepConfig,
           dev: str, callback: Callable[[EpochLog], None] | None,
           checkpoint_path: Path | str | None, resume: bool, dataset_fingerprint: str | None,
           info: dict[str, Any], training_data: dict[str, Any],
           ctx: distributed.DistContext | None = None) -> TrainResult:
    train_fp = recordings_fingerprint(train)
    val_fp = recordings_fingerprint(validation)
    train_val_fp = recordings_fingerprint(list(train) + list(validation))

    def prepare(r: Recording) -> PreparedRecording:
        return PreparedRecording.from_recording(r, config.mag_input, config.hall_full_scale_T)

    preps = [prepare(r) for r in train]
    val_seqs = _val_sequences([prepare(r) for r in validation], config, preps)
    rep = config.rotation

    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    model = EndoVMFuseNetModel(config, cameras=sorted({p.camera for p in preps if p.camera}),
                               hall_sensors=hall_sensor_count(preps))
    fit_normalization(model, preps, config)
    if config.head_skip and config.anchor is not AnchorMode.RESIDUAL:
        # residual mode keeps its zero head (anchored EVO): a linear warm start on EVO's
        # displacement did not help there (measured: smoke and benchmark validation)
        init_head_skip(model, preps, config)
    model.to(dev)
    net: torch.nn.Module = model
    rank, world = (0, 1) if ctx is None else (ctx.rank, ctx.world_size)
    main = ctx is None or ctx.is_main
    if ctx is not None:
        from torch.nn.parallel import DistributedDataParallel as DDP

        dev = ctx.device(dev)
        model.to(dev)
        # the normalisation buffers are the same on every process (the same data): no
        # broadcast of them before every forward (the option's name since torch 2.13)
        no_sync = "forward_sync_buffers" if "forward_sync_buffers" in \
            inspect.signature(DDP.__init__).parameters else "broadcast_buffers"
        net = DDP(model, device_ids=[ctx.local_rank] if dev.startswith("cuda") else None,
                  **{no_sync: False})
        torch.manual_seed(config.seed + rank)  # dropout masks: each process its own
        info["distributed"] = {"world_size": world, "backend": ctx.backend,
                               "batch_per_process": config.batch_size / world}
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, betas=ADAM_BETAS, eps=ADAM_EPS,
                           weight_decay=config.weight_decay)

    history: list[EpochLog] = []
    start_epoch = 1
    bad = bad_lr = 0
    elapsed = 0.0
    lr = config.lr
    # the initial network is a candidate too ("epoch 0"): in residual mode it is anchored EVO
    v0 = _agreed(validate(model, val_seqs), ctx, dev)
    best: dict[str, Any] | None = {"state": copy.deepcopy(model.state_dict()), "epoch": 0,
                                   "trans_mean_m": v0.trans_mean_m, "rot_mean": v0.rot_mean,
                                   "trans_rmse_mm": v0.trans_rmse_mm,
                                   "rot_rmse_deg": v0.rot_rmse_deg}
    beta = float(config.beta) if config.beta is not None else \
        v0.trans_mean_m / max(v0.rot_mean, 1e-9)

    if resume:
        if checkpoint_path is None or not Path(checkpoint_path).is_file():
            raise CheckpointError("nothing to resume: no checkpoint at the output path",
                                  file=None if checkpoint_path is None else str(checkpoint_path))
        ck = load_checkpoint(checkpoint_path, expected_fingerprint=dataset_fingerprint)
        if ck.train_fingerprint != train_fp or \
                ck.config.with_(max_epochs=config.max_epochs) != config:
            raise CheckpointError("checkpoint to resume was trained with another config or on "
                                  "other recordings", file=str(checkpoint_path))
        if ck.resume is None:
            raise CheckpointError("checkpoint holds a finished training: nothing to resume",
                                  file=str(checkpoint_path))
        st = _checked_resume(ck.resume, str(checkpoint_path))
        try:
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["optimizer"])
            rng.bit_generator.state = st["numpy_rng"]
            ranks_rng = st.get("torch_rng_ranks")
            if isinstance(ranks_rng, list | tuple) and len(ranks_rng) == world:
                torch.set_rng_state(ranks_rng[rank])  # a data-parallel run of this size
            elif rank == 0:
                torch.set_rng_state(st["torch_rng"])
            else:
                torch.manual_seed(config.seed + rank)
            history = [EpochLog(**h) for h in st["history"]]
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise CheckpointError(f"checkpoint's resume section does not fit this training "
                                  f"({type(e).__name__}: {e})", file=str(checkpoint_path)
                                  ) from None
        start_epoch, bad, bad_lr = st["epoch"] + 1, st["bad"], st["bad_lr"]
        beta, lr, elapsed = st["beta"], st["lr"], st["elapsed"]
        best = {"state": ck.model.state_dict(), **st["best"]}

    stopped_early = False
    for epoch in range(start_epoch, config.max_epochs + 1):
        if bad >= config.patience:
            stopped_early = True
            break
        if config.time_budget_s is not None and elapsed >= config.time_budget_s:
            info["stopped_by_time_budget"] = True
            break
        t0 = time.perf_counter()
        for g in opt.param_groups:
            g["lr"] = lr
        net.train()
        losses, weights = [], []
        for steps in epoch_batches(sample_sequences(preps, config, rng), config, rng,
                                   rank=rank, world_size=world):
            state = None
            for step in steps:
                if step.stand_in:
                    state = None
                inp = step.inp.to(dev)
                targets = {k: v.to(dev) for k, v in step.targets.items()}
                out, state = net(inp, state)
                n = step.frames / world  # one process: the batch's real frames
                loss = pose_loss(out, targets, beta, rep, frames=n)
                if config.base_loss > 0 and out.base is not None:
                    base_out = NetOutput(out.base[..., :3], out.base[..., 3:9])
                    loss = loss + config.base_loss * pose_loss(base_out, targets, beta, rep,
                                                               frames=n)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
                opt.step()
                state = state.detach()
                losses.append(float(loss.detach()) * n)
                weights.append(n)
        train_loss = float(np.sum(losses) / max(np.sum(weights), 1.0)) if ctx is None else \
            ctx.sum(float(np.sum(losses)), dev) / max(float(np.sum(weights)) * world, 1.0)
        if not _finite_state(model):
            raise MethodError(f"training diverged at epoch {epoch} (non-finite weights): lower "
                              "the learning rate")
        v = _agreed(validate(model, val_seqs), ctx, dev)
        val_loss = v.trans_mean_m + beta * v.rot_mean
        best_loss = math.inf if best is None else best["trans_mean_m"] + beta * best["rot_mean"]
        improved = val_loss < best_loss * (1.0 - 1e-4)
        if improved:
            best = {"state": copy.deepcopy(model.state_dict()), "epoch": epoch,
                    "trans_mean_m": v.trans_mean_m, "rot_mean": v.rot_mean,
                    "trans_rmse_mm": v.trans_rmse_mm, "rot_rmse_deg": v.rot_rmse_deg}
            bad = bad_lr = 0
        else:
            bad += 1
            bad_lr += 1
            if bad_lr >= config.lr_patience and lr > config.lr_min:
                lr = max(lr * config.lr_factor, config.lr_min)
                bad_lr = 0
        seconds = time.perf_counter() - t0
        if ctx is not None:  # process 0's clock decides the time budget for all
            seconds = ctx.broadcast([seconds], dev)[0]
        elapsed += seconds
        log = EpochLog(epoch, train_loss, val_loss,
                       v.trans_mean_m, v.rot_mean, v.trans_rmse_mm, v.rot_rmse_deg, beta,
                       opt.param_groups[0]["lr"], seconds, improved)
        history.append(log)
        if config.beta is None:  # the paper's rule, re-estimated for the next epoch
            ratio = v.trans_mean_m / max(v.rot_mean, 1e-9)
            beta = config.beta_smoothing * beta + (1.0 - config.beta_smoothing) * ratio
        if checkpoint_path is not None:
            assert best is not None
            # every process's dropout stream, for a resume with as many processes
            extra = {} if ctx is None else {"torch_rng_ranks": ctx.gather(torch.get_rng_state())}
            if main:
                _save_progress(checkpoint_path, model, best, config, history,
                               (train_fp, val_fp, train_val_fp), dataset_fingerprint, info,
                               training_data, resume_state={
                                   "model": model.state_dict(), "optimizer": opt.state_dict(),
                                   "numpy_rng": rng.bit_generator.state,
                                   "torch_rng": torch.get_rng_state(), "epoch": epoch,
                                   "bad": bad, "bad_lr": bad_lr, "beta": beta, "lr": lr,
                                   "elapsed": elapsed,
                                   "history": [h.to_dict() for h in history],
                                   "best": {k: x for k, x in best.items() if k != "state"},
                                   **extra})
        if callback is not None and main:
            callback(log)
    else:
        stopped_early = bad >= config.patience

    assert best is not None
    if not config.keep_best and history:  # the last epoch's weights, described as such
        last = history[-1]
        best = {"state": copy.deepcopy(model.state_dict()), "epoch": last.epoch,
                "trans_mean_m": last.val_trans_mean_m, "rot_mean": last.val_rot_mean,
                "trans_rmse_mm": last.val_trans_rmse_mm, "rot_rmse_deg": last.val_rot_rmse_deg}
    model.load_state_dict(best["state"])
    model.cpu().eval()
    final_beta = float(config.beta) if config.beta is not None else \
        best["trans_mean_m"] / max(best["rot_mean"], 1e-9)
    n_epochs = len(history)
    result = TrainResult(
        model=model, config=config, beta=final_beta, history=history,
        best_epoch=int(best["epoch"]), stopped_early=stopped_early, train_seconds=elapsed,
        seconds_per_epoch=elapsed / max(n_epochs, 1), train_fingerprint=train_fp,
        validation_fingerprint=val_fp, train_val_fingerprint=train_val_fp,
        info={**info, "best_epoch": int(best["epoch"]), "epochs_run": n_epochs,
              "stopped_early": stopped_early, "train_seconds": elapsed,
              "seconds_per_epoch": elapsed / max(n_epochs, 1), "device": dev,
              "threads": torch.get_num_threads(), "train_frames": int(sum(len(p) for p in preps)),
              "val_trans_rmse_mm": best["trans_rmse_mm"], "val_rot_rmse_deg": best["rot_rmse_deg"],
              "val_initial_trans_rmse_mm": v0.trans_rmse_mm},
        training_data=training_data)
    if checkpoint_path is not None and main:
        save_checkpoint(checkpoint_path, result.checkpoint(dataset_fingerprint))
    return result


def _agreed(v: _ValStats, ctx: distributed.DistContext | None, dev: str) -> _ValStats:
    """Process 0's validation figures on every process (data-parallel: the decisions they
    drive, early stopping, the learning rate and beta, must be the same on all); ``v`` alone."""
    if ctx is None:
        return v
    return _ValStats(*ctx.broadcast([v.trans_mean_m, v.rot_mean, v.trans_rmse_mm,
                                     v.rot_rmse_deg], dev))


#: What ``--resume`` reads from a checkpoint's resume section, and what each must be.
_RESUME_COUNTERS = ("epoch", "bad", "bad_lr")
_RESUME_POSITIVE = ("beta", "lr")
_RESUME_BEST = ("epoch", "trans_mean_m", "rot_mean", "trans_rmse_mm", "rot_rmse_deg")


def _checked_resume(st: Any, path: str) -> dict[str, Any]:
    """The resume section with every field it needs present and of the right type and range;
    else a :class:`CheckpointError` naming the field (never a KeyError deep in the loop)."""
    def bad(what: str) -> CheckpointError:
        return CheckpointError(f"checkpoint's resume section: {what}; cannot resume (train "
                               "again without --resume)", file=path)

    if not isinstance(st, Mapping):
        raise bad("missing")
    out = dict(st)
    for key in ("model", "optimizer", "numpy_rng", "best"):
        if not isinstance(st.get(key), Mapping):
            raise bad(f"'{key}' is missing or not a mapping")
    if not isinstance(st.get("torch_rng"), torch.Tensor):
        raise bad("'torch_rng' is missing or not a tensor")
    if not isinstance(st.get("history"), list | tuple) or \
            not all(isinstance(h, Mapping) for h in st["history"]):
        raise bad("'history' is missing or not a list of epochs")
    for key in _RESUME_COUNTERS:
        v = st.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise bad(f"'{key}' must be a non-negative integer, got {type(v).__name__}")
        out[key] = int(v)
    for key in (*_RESUME_POSITIVE, "elapsed"):
        v = st.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or \
                v < 0 or (key in _RESUME_POSITIVE and v == 0):
            sign = "non-negative" if key == "elapsed" else "positive"
            raise bad(f"'{key}' must be a finite {sign} number, got {v!s:.40}")
        out[key] = float(v)
    best = st["best"]
    for key in _RESUME_BEST:
        v = best.get(key)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise bad(f"'best.{key}' must be a finite number")
    return out


def _save_progress(path: Path | str, model: EndoVMFuseNetModel, best: dict[str, Any],
                   config: DeepConfig, history: list[EpochLog],
                   fingerprints: tuple[str, str, str], dataset_fp: str | None,
                   info: dict[str, Any], training_data: dict[str, Any],
                   resume_state: dict[str, Any]) -> None:
    """Save the best weights so far (usable as is) plus the state a resume needs."""
    best_model = copy.deepcopy(model)
    best_model.load_state_dict(best["state"])
    beta = float(config.beta) if config.beta is not None else \
        best["trans_mean_m"] / max(best["rot_mean"], 1e-9)
    save_checkpoint(path, Checkpoint(best_model, config, beta, dataset_fp, *fingerprints,
                                     [h.to_dict() for h in history],
                                     {**info, "in_progress": True}, resume_state,
                                     training_data))
