"""Speed (and accuracy) of Endo-VMFuseNet: ``bench_deep(...) -> dict``, printed as it runs.

Figures, each next to a simple reference measured in the same process (a ratio stays
meaningful on a shared, noisy machine):

- training: seconds per epoch on the preset's training part (a short run of ``train_epochs``),
  the projected time of ``max_epochs`` and, for a checkpoint, its recorded total training time;
  reference: the three bare ``nn.LSTM`` of the same size, forward + backward over one chunk;
- offline inference: frames per second, one pass per test recording (the Fuser API) and all test
  recordings in one padded batch; reference: the bare LSTMs' forward pass;
- streaming: latency per camera frame (the EVO push plus the magnetic pushes, ``mag`` and, where
  the data carry them, ``hall``, since the previous frame), median and 99th percentile;
  reference: one bare ``nn.LSTM`` step at batch 1;
- accuracy on the test part of the split (when the data carry ground truth and the simulator's
  truth): translational RMSE (mm), rotational RMSE (deg), direction RMSE (deg) of the magnet axis
  ``R m_B`` with the true ``m_B``.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from fusionlab.fuser import Fuser, Measurement, replay
from fusionlab.geometry import angle_between
from fusionlab.types import Dataset, Recording

from .config import DeepConfig
from .fuser import EndoVMFuseNet

__all__ = ["bench_deep", "bench_rows", "evaluate_split", "stream_measurements", "accuracy"]


def stream_measurements(rec: Recording) -> list[Measurement]:
    """The streams of a recording merged in raw-timestamp order, magnetic first on ties
    (:func:`fusionlab.fuser.replay` without a clock model); where the recording carries the raw
    readings, each ``hall`` sample right after the ``mag`` sample of its timestamp (the same
    magnetic clock), as an array would deliver both: each network reads the one it takes."""
    out = replay(rec)
    if "hall" not in rec.streams:
        return out
    hall = rec.streams["hall"]
    merged: list[Measurement] = []
    k = 0
    for m in out:
        merged.append(m)
        if m.stream == "mag":
            merged.append(Measurement("hall", m.t, hall.values[k], bool(hall.valid[k])))
            k += 1
    return merged


def accuracy(fuser: Fuser, tests: Sequence[Recording]) -> dict[str, float]:
    """RMSE over the valid frames of the test recordings (each anchored at its first gt pose);
    any fitted :class:`~fusionlab.fuser.Fuser`."""
    et, er, ed = [], [], []
    n_valid = n = 0
    for r in tests:
        if r.gt is None:
            raise ValueError(f"recording '{r.name}' has no ground truth")
        est = fuser.estimate(r.stripped(), initial_pose=r.gt.poses[0])
        ok = est.valid
        n += len(ok)
        n_valid += int(ok.sum())
        p, q = est.trajectory.positions_m[ok], est.trajectory.rotations[ok]
        g_p, g_r = r.gt.positions_m[ok], r.gt.rotations[ok]
        et.append(np.linalg.norm(p - g_p, axis=1))
        er.append((g_r.inv() * q).magnitude())
        if r.truth is not None:
            m_b = np.array(r.truth.m_B)
            ed.append(angle_between(q.apply(m_b), g_r.apply(m_b)))

    def rms(x: list[np.ndarray]) -> float:
        return float(np.sqrt(np.mean(np.concatenate(x) ** 2))) if x else float("nan")

    return {"trans_rmse_mm": rms(et) * 1e3, "rot_rmse_deg": float(np.degrees(rms(er))),
            "dir_rmse_deg": float(np.degrees(rms(ed))), "frames": n, "valid_frames": n_valid}


def evaluate_split(fuser: EndoVMFuseNet, dataset: Dataset, split: str = "paper",
                   part: str = "test") -> dict[str, float]:
    """:func:`accuracy` over one part of a split."""
    return accuracy(fuser, dataset.parts(split, part))


def _time(fn: Any, repeat: int = 3) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def _reference_lstms(h: int, batch: int, frames: int, mag_per_frame: float) -> dict[str, float]:
    torch.manual_seed(0)
    mag, evo, core = nn.LSTM(9, h, batch_first=True), nn.LSTM(12, h, batch_first=True), \
        nn.LSTM(2 * h, h, batch_first=True)
    n_mag = int(round(frames * mag_per_frame))
    xm, xe = torch.randn(batch, n_mag, 9), torch.randn(batch, frames, 12)
    idx = torch.linspace(0, n_mag - 1, frames).long()

    def fwd() -> torch.Tensor:
        om, _ = mag(xm)
        oe, _ = evo(xe)
        oc, _ = core(torch.cat([oe, om[:, idx]], dim=-1))
        return oc

    def fwd_bwd() -> None:
        fwd().sum().backward()

    with torch.no_grad():
        t_fwd = _time(fwd)
    t_fb = _time(fwd_bwd)
    one = nn.LSTM(12, h)
    x1, hc = torch.randn(1, 1, 12), (torch.zeros(1, 1, h), torch.zeros(1, 1, h))
    with torch.inference_mode():
        t_step = _time(lambda: one(x1, hc), repeat=200)
    return {"fwd_bwd_s": t_fb, "fwd_s": t_fwd, "step_s": t_step}


def bench_deep(
    checkpoint: Path | str | None = None,
    *,
    preset: str = "benchmark",
    dataset: Path | str | Dataset | None = None,
    split: str = "paper",
    train_epochs: int = 2,
    config: DeepConfig | None = None,
    threads: int = 1,
    stream_recordings: int = 1,
    quiet: bool = False,
) -> dict[str, Any]:
    """Measure training, inference and streaming speed (and test accuracy); see the module doc.

    ``checkpoint``: the model to time for inference (and whose recorded training time to report);
    without it, the model of the short training run is used. ``train_epochs = 0`` skips training.
    """
    from .checkpoint import read_checkpoint
    from .train import train_model

    def say(msg: str) -> None:
        if not quiet:
            print(msg, flush=True)

    threads_before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        if isinstance(dataset, Dataset):
            ds = dataset
        elif dataset is not None:
            from fusionlab.io import load_dataset

            ds = load_dataset(dataset)
        else:
            from fusionlab.sim import simulate_preset

            ds = simulate_preset(preset, seed=0)
        train, val, tests = (ds.parts(split, p) for p in ("train", "validation", "test"))
        out: dict[str, Any] = {"dataset": ds.name, "fingerprint": ds.fingerprint(),
                               "split": split, "threads": threads,
                               "device": "cpu", "torch": torch.__version__}
        fuser: EndoVMFuseNet | None = None
        if checkpoint is not None:
            fuser = EndoVMFuseNet.from_checkpoint(checkpoint)
            payload = read_checkpoint(checkpoint)
            info = payload.get("info") or {}
            out["checkpoint"] = {"path": str(checkpoint),
                                 "dataset_fingerprint": payload.get("dataset_fingerprint"),
                                 "fingerprint_matches": payload.get("dataset_fingerprint")
                                 == out["fingerprint"],
                                 "train_seconds": info.get("train_seconds"),
                                 "epochs_run": info.get("epochs_run"),
                                 "seconds_per_epoch": info.get("seconds_per_epoch"),
                                 "best_epoch": info.get("best_epoch"),
                                 "threads": info.get("threads"),
                                 "command": info.get("command")}
        cfg = config or (fuser.deep_config if fuser is not None else DeepConfig())
        frames_train = sum(len(r) for r in train)
        mag_per_frame = sum(len(r.mag) for r in train) / max(frames_train, 1)
        ref = _reference_lstms(cfg.hidden_size, cfg.batch_size, cfg.window_frames, mag_per_frame)

        if train_epochs > 0:
            say(f"training {train_epochs} epochs on {frames_train} frames ...")
            res = train_model(train, val, cfg.with_(max_epochs=train_epochs, patience=10**6,
                                                    time_budget_s=None, num_threads=threads),
                              device="cpu")
            spe = statistics.median(h.seconds for h in res.history)
            chunks = frames_train / (cfg.batch_size * cfg.window_frames)
            out["training"] = {
                "seconds_per_epoch": spe, "frames_per_epoch": frames_train,
                "projected_max_epochs_s": spe * cfg.max_epochs, "max_epochs": cfg.max_epochs,
                "reference_seconds_per_epoch": ref["fwd_bwd_s"] * chunks,
                "ratio_to_reference": spe / (ref["fwd_bwd_s"] * chunks)}
            if fuser is None:
                fuser = EndoVMFuseNet(cfg, checkpoint=None)
                fuser._use(res.checkpoint(out["fingerprint"]), None)
                fuser._fitted = True
            say(f"  {spe:.2f} s/epoch ({out['training']['ratio_to_reference']:.2f}x the bare "
                f"LSTMs); {cfg.max_epochs} epochs would take {spe * cfg.max_epochs / 60:.1f} min")
        if fuser is None:
            raise ValueError("nothing to time: give a checkpoint or train_epochs > 0")

        # --- offline inference ----------------------------------------------------------------
        stripped = [r.stripped() for r in tests]
        anchors = [r.gt.poses[0] if r.gt is not None else None for r in tests]
        n_frames = sum(len(r) for r in tests)
        fuser.estimate(stripped[0], initial_pose=anchors[0])  # warm-up
        t0 = time.perf_counter()
        for r, a in zip(stripped, anchors, strict=True):
            fuser.estimate(r, initial_pose=a)
        per_rec = time.perf_counter() - t0
        t0 = time.perf_counter()
        fuser.estimate_many(stripped, anchors)
        batched = time.perf_counter() - t0
        frames_per_rec = n_frames / len(tests)
        ref_fwd_1 = _reference_lstms(cfg.hidden_size, 1, int(frames_per_rec), mag_per_frame)
        out["inference"] = {
            "frames": n_frames, "recordings": len(tests),
            "frames_per_s": n_frames / per_rec, "batched_frames_per_s": n_frames / batched,
            "reference_frames_per_s": frames_per_rec / ref_fwd_1["fwd_s"]}
        say(f"offline inference: {n_frames / per_rec:,.0f} frames/s per recording, "
            f"{n_frames / batched:,.0f} frames/s batched ({len(tests)} recordings); bare LSTMs "
            f"{frames_per_rec / ref_fwd_1['fwd_s']:,.0f} frames/s")

        # --- streaming ------------------------------------------------------------------------
        lat: list[float] = []
        for r, a in list(zip(stripped, anchors, strict=True))[:stream_recordings]:
            s = fuser.stream(initial_pose=a, recording=r)
            t_last = time.perf_counter()
            for m in stream_measurements(r):
                s.push(m)
                if m.stream == "evo":
                    now = time.perf_counter()
                    lat.append(now - t_last)
                    t_last = now
        lat_a = np.array(lat[1:]) * 1e3
        out["streaming"] = {"frames": int(len(lat_a)),
                            "median_ms": float(np.median(lat_a)),
                            "p99_ms": float(np.percentile(lat_a, 99)),
                            "reference_lstm_step_ms": ref["step_s"] * 1e3,
                            "ratio_to_reference": float(np.median(lat_a)) / (ref["step_s"] * 1e3)}
        say(f"streaming: {np.median(lat_a):.3f} ms median, {np.percentile(lat_a, 99):.3f} ms p99 "
            f"per frame ({out['streaming']['ratio_to_reference']:.1f}x one bare LSTM step of "
            f"{ref['step_s'] * 1e3:.3f} ms)")

        if all(r.gt is not None for r in tests):
            out["accuracy"] = accuracy(fuser, tests)
            acc = out["accuracy"]
            say(f"test accuracy ({split}): {acc['trans_rmse_mm']:.3f} mm, "
                f"{acc['rot_rmse_deg']:.2f} deg, direction {acc['dir_rmse_deg']:.2f} deg")
        return out
    finally:
        torch.set_num_threads(threads_before)


def bench_rows(quick: bool = False) -> list[dict[str, Any]]:
    """Rows for :mod:`evaluation.bench` (``fusionlab bench``).

    Quick: the smoke preset, one training epoch of the default network. Otherwise the benchmark
    preset, for every registered variant (:data:`deep.variants.VARIANTS`: the paper's
    configuration and the anchored one): two training epochs (seconds per epoch) and, for
    inference and streaming, the shipped checkpoint of that configuration when its fingerprint
    matches (else the model of the two epochs).
    """
    from fusionlab.sim import simulate_preset

    from .provider import find_shipped_checkpoint
    from .variants import PAPER, VARIANTS

    ds = simulate_preset("smoke" if quick else "benchmark", seed=0)
    variants = [("deep" if v is PAPER else f"deep ({v.key})", v.config)
                for v in VARIANTS.values() if v is PAPER or not quick]
    rows = []
    for component, config in variants:
        ck = None if quick else find_shipped_checkpoint(dataset_fingerprint=ds.fingerprint(),
                                                        config=config)
        r = bench_deep(ck, dataset=ds, train_epochs=1 if quick else 2, quiet=True,
                       config=None if ck else config)
        rows += _rows(component, r)
    return rows


def _rows(component: str, r: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    tr, inf, st = r.get("training"), r["inference"], r["streaming"]
    if tr:
        rows.append(dict(
            component=component,
            figure=f"training seconds per epoch ({tr['frames_per_epoch']} frames)",
            value=tr["seconds_per_epoch"], unit="s", reference="bare 3x nn.LSTM fwd+bwd",
            reference_value=tr["reference_seconds_per_epoch"],
            ratio=tr["reference_seconds_per_epoch"] / tr["seconds_per_epoch"],
            aim="200 epochs (full training) <= 15 min",
            note=f"{tr['max_epochs']} epochs: {tr['projected_max_epochs_s'] / 60:.1f} min"))
    rows.append(dict(
        component=component,
        figure=f"offline inference ({inf['recordings']} recordings, one pass each)",
        value=inf["frames_per_s"], unit="frames/s", reference="bare 3x nn.LSTM forward",
        reference_value=inf["reference_frames_per_s"],
        ratio=inf["frames_per_s"] / inf["reference_frames_per_s"], aim=">= 10000 frames/s",
        note=f"all recordings in one batch: {inf['batched_frames_per_s']:.0f} frames/s"))
    rows.append(dict(
        component=component, figure="streaming latency per camera frame (median)",
        value=st["median_ms"], unit="ms", reference="one bare nn.LSTM step",
        reference_value=st["reference_lstm_step_ms"],
        ratio=st["reference_lstm_step_ms"] / st["median_ms"], aim="<= 1 ms",
        note=f"p99 {st['p99_ms']:.3f} ms"))
    return rows
