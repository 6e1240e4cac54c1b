"""Tiny hand-made recordings for tests of Endo-VMFuseNet (no simulator needed).

:func:`synthetic_recording` builds a smooth capsule motion (B in W), the EVO stream (C in V, with
a hand-eye transform, scale error, small noise and optional tracking losses with NaN) at 25 or
30 Hz on the camera clock, and the magnetic stream (magnet position + axis in S, 50 Hz, on a clock
with an offset and drift, optional dropped and invalid NaN samples). It follows the conventions
of the data model (docs/conventions.md); it is not the physical simulator.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.geometry import Pose
from fusionlab.types import EVO_COLUMNS, MAG_COLUMNS, Recording, RecordingMeta, Stream, Trajectory

__all__ = ["synthetic_recording", "synthetic_set", "train_synthetic", "untrained_fuser"]

_T_WS = Pose(np.array([0.01, -0.02, 0.12]), Rotation.from_euler("xyz", [180.0, 0.0, 5.0],
                                                                  degrees=True))
_P_BM = np.array([0.0, 0.0, 0.003])
_M_B = np.array([0.0, 0.0, 1.0])


def synthetic_recording(name: str = "rec", *, n_frames: int = 200, rate_hz: float = 25.0,
                        seed: int = 0, t0_s: float = 0.0, clock_offset_s: float = 0.03,
                        mag_rate_hz: float = 50.0, evo_loss: tuple[int, int] | None = None,
                        mag_drop_fraction: float = 0.02, mag_invalid_fraction: float = 0.02,
                        mag_noise_m: float = 5e-4, with_gt: bool = True) -> Recording:
    """One recording; deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    t = t0_s + np.arange(n_frames) / rate_hz
    duration = n_frames / rate_hz

    def body(tq: np.ndarray) -> Pose:
        ph = rng_phase
        pos = 0.015 * np.stack([np.sin(0.7 * tq + ph[0]), np.sin(0.5 * tq + ph[1]),
                                0.5 * np.sin(0.3 * tq + ph[2])], axis=1)
        yaw = 0.6 * np.sin(0.4 * tq + ph[3])
        pitch = 0.3 * np.sin(0.6 * tq + ph[4])
        roll = 0.5 * np.sin(0.35 * tq + ph[5])
        rot = Rotation.from_euler("ZYZ", np.stack([yaw, np.pi / 2 - pitch, roll], axis=1))
        return Pose(pos, rot)

    rng_phase = rng.uniform(0, 2 * np.pi, size=6)
    T_WB = body(t)
    T_BC = Pose(np.array([0.0, 0.0, 0.006]), Rotation.from_euler("xyz", [2.0, -1.5, 1.0],
                                                                   degrees=True))
    T_WC = T_WB @ _bcast(T_BC, n_frames)
    T_VW = T_WC[0].inv()
    T_VC = _bcast(T_VW, n_frames) @ T_WC
    scale = 1.05
    p = np.asarray(T_VC.translation) * scale + rng.normal(0, 2e-5, (n_frames, 3)).cumsum(axis=0)
    r = Rotation.from_rotvec(rng.normal(0, 2e-4, (n_frames, 3)).cumsum(axis=0)) * T_VC.rotation
    evo_vals = np.concatenate([p, r.as_quat()], axis=1)
    evo_valid = np.ones(n_frames, bool)
    if evo_loss is not None:
        evo_valid[evo_loss[0]:evo_loss[1]] = False
        evo_vals[~evo_valid] = np.nan

    n_mag = int(duration * mag_rate_hz)
    t_mag_cam = np.arange(n_mag) / mag_rate_hz + rng.uniform(0, 1 / mag_rate_hz)
    keep = rng.random(n_mag) >= mag_drop_fraction
    t_mag_cam = t_mag_cam[keep]
    t_mag_cam = t_mag_cam[t_mag_cam < duration]
    T_WB_m = body(t_mag_cam)
    T_SW = _T_WS.inv()
    p_W = np.asarray(T_WB_m.translation) + T_WB_m.rotation.apply(_P_BM)  # p_WM = p_WB + R p_BM
    p_S = T_SW.apply(p_W) + rng.normal(0, mag_noise_m, p_W.shape)
    m_S = T_SW.rotation.apply(T_WB_m.rotation.apply(_M_B))
    m_S = m_S + rng.normal(0, 0.01, m_S.shape)
    m_S /= np.linalg.norm(m_S, axis=1, keepdims=True)
    mag_vals = np.concatenate([p_S, m_S], axis=1)
    mag_valid = rng.random(len(t_mag_cam)) >= mag_invalid_fraction
    mag_vals[~mag_valid] = np.nan
    t_mag = t0_s + clock_offset_s + (1 + 20e-6) * t_mag_cam + rng.normal(0, 1e-4, len(t_mag_cam))
    t_mag = np.maximum.accumulate(t_mag) + np.arange(len(t_mag)) * 1e-9

    evo = Stream("evo", t, evo_vals, evo_valid, frame="V", units="m", rate_hz=rate_hz, dof=6,
                 columns=EVO_COLUMNS)
    mag = Stream("mag", t_mag, mag_vals, mag_valid, frame="S", units="m", rate_hz=mag_rate_hz,
                 dof=5, columns=MAG_COLUMNS)
    gt = Trajectory.from_poses(t, T_WB, name="gt") if with_gt else None
    meta = RecordingMeta(stomach=0, camera=f"synthetic-{rate_hz:g}hz", trajectory_kind="synthetic",
                         camera_rate_hz=rate_hz, seed=seed)
    return Recording(name, {"evo": evo, "mag": mag}, gt=gt, meta=meta)


def synthetic_set(n: int = 4, *, n_frames: int = 200, seed: int = 0) -> list[Recording]:
    """``n`` recordings alternating 25 and 30 Hz cameras."""
    return [synthetic_recording(f"syn{k}", n_frames=n_frames, rate_hz=25.0 if k % 2 == 0 else 30.0,
                                seed=seed + k) for k in range(n)]


def _bcast(T: Pose, n: int) -> Pose:
    return Pose(np.tile(T.translation, (n, 1)), Rotation.concatenate([T.rotation] * n))


def train_synthetic(config: dict, n_train: int = 4, n_frames: int = 200,
                    checkpoint: str | None = None, device: str = "cpu") -> dict[str, np.ndarray]:
    """Train on :func:`synthetic_set` (``n_train`` recordings; one more recording validates)
    and return the final weights as arrays: in a process of :func:`deep.distributed.launch`
    (or torchrun) the training is data-parallel, else one process trains. The entry point of
    the data-parallel tests (``tests/test_deep_distributed.py``): it pickles, and the data are
    made in each process from their seeds."""
    from . import distributed
    from .config import DeepConfig
    from .train import train_model

    ctx = distributed.init_from_env(device)
    try:
        result = train_model(synthetic_set(n_train, n_frames=n_frames),
                             [synthetic_recording("val", n_frames=80, seed=100)],
                             DeepConfig.from_dict(config), device=device,
                             checkpoint_path=checkpoint)
        return {k: v.detach().cpu().numpy().copy() for k, v in result.model.state_dict().items()}
    finally:
        if ctx is not None:
            distributed.finish()


def untrained_fuser(config: Any, train: Sequence[Recording], *, cameras: Sequence[str] = (),
                    head_std: float = 0.1, seed: int = 0) -> Any:
    """An untrained :class:`deep.fuser.EndoVMFuseNet` of ``config`` behind the Fuser API, its
    normalisation fitted on ``train`` and its head drawn from N(0, ``head_std``) (a residual
    head starts at zero, which would hide the network behind its base pose): what the tests of
    batch against streaming run, without training. ``cameras``: the learnt extrinsics' rows."""
    import torch

    from .checkpoint import Checkpoint
    from .data import PreparedRecording, fit_normalization, hall_sensor_count
    from .fuser import EndoVMFuseNet
    from .model import EndoVMFuseNetModel

    torch.manual_seed(seed)
    preps = [PreparedRecording.from_recording(r, config.mag_input, config.hall_full_scale_T)
             for r in train]
    model = EndoVMFuseNetModel(config, cameras=cameras, hall_sensors=hall_sensor_count(preps))
    fit_normalization(model, preps, config)
    with torch.no_grad():
        for p in model.head.parameters():
            p.normal_(0.0, head_std)
    fuser = EndoVMFuseNet(config, checkpoint=None)
    fuser._use(Checkpoint(model.eval(), config, 0.01), None)
    fuser._fitted = True
    return fuser
