"""The simulator's assembly: ground truth, EVO, magnetic localization, clocks -> a Dataset.

One seed determines everything (same seed, same bytes). Randomness is organised so that parts do
not disturb each other: the set-up of the lab (array instance and its pose ``T_WS``, the capsule's
``p_BM`` and ``m_B``, each camera's ``T_BC``) is drawn once per dataset from its own stream, and
every recording draws from ``SeedSequence([seed, stomach, camera])`` split into independent
children for trajectory, EVO, clock and magnetics. Changing one recording, or which recordings a
preset holds, never changes another recording.

Frames. W is the motion-capture frame; the lab placed its origin at the nominal centre of the
Hall array, z up, so the nominal ``T_WS`` is the identity (the *uncalibrated* assumption) and the
true one deviates by a few mm and degrees. The workspace lies below the array (z_W < 0). B is the
capsule body as the motion-capture markers define it, with its origin at the camera's nominal
optical centre and z_B along the capsule's axis, so the nominal ``T_BC`` is the identity; the
ring magnet sits behind the camera at the nominal lever arm ``p_BM = (0, 0, -12 mm)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from ..design import DESIGN_P_BM_M
from ..errors import ConfigError
from ..geometry import Pose
from ..lie import tangent_bases
from ..progress import ProgressFn, noop_progress
from ..provenance import OMIT_DEFAULT, config_hash
from ..types import (
    EVO_COLUMNS,
    MAG_COLUMNS,
    Dataset,
    Recording,
    RecordingMeta,
    Split,
    SplitPart,
    Stream,
    Trajectory,
    Truth,
)
from .clock import ClockParams, magnetic_sample_times
from .conditions import InVivoParams, RecordingConditions, draw_conditions
from .evo import CAMERAS, CameraProfile, frame_times, simulate_evo
from .mag_solver import solve_batch
from .magnetics import (
    DEFAULT_MAGNETIC_PARAMS,
    HallArray,
    MagneticParams,
    draw_array,
    ring_moment,
    simulate_hall,
)
from .trajectory import STOMACHS, SmoothTrajectory, Stomach, TrajectoryKind, generate_trajectory

__all__ = [
    "SIM_VERSION",
    "NOMINAL_P_BM_M",
    "MountParams",
    "SimConfig",
    "LabSetup",
    "draw_lab",
    "simulate_recording",
    "simulate_recordings",
    "simulate_dataset",
    "recording_name",
    "make_splits",
    "unseen_lab_split",
    "UNSEEN_LAB",
    "RECORDING_STREAMS",
    "recording_rngs",
    "dataset_layout",
]

#: The simulator's version, recorded in every simulated dataset (``attrs["sim_version"]``) and so
#: in every checkpoint trained on one (:mod:`fusionlab.provenance`). Bump it when the same
#: configuration and seed would give other data (a model change, a new random draw), not for
#: refactors that leave the output as it was.
SIM_VERSION = 1

#: Design lever arm of the ring magnet in B (see :mod:`fusionlab.design`).
NOMINAL_P_BM_M = DESIGN_P_BM_M

KIND_CYCLE = (TrajectoryKind.SLOW, TrajectoryKind.SCAN, TrajectoryKind.FAST)


@dataclass(frozen=True)
class MountParams:
    """How far the as-built set-up departs from its design (1-sigma per axis)."""

    T_BC_rot_std_rad: float = float(np.deg2rad(3.0))
    """Camera optical axis vs the capsule axis: a camera glued into a soft capsule shell sits a
    few degrees off (assumed; the sweeps vary it 0-10 deg)."""
    T_BC_trans_std_m: float = 1.0e-3
    """Camera centre vs its design position: about a millimetre of assembly tolerance."""
    p_BM_std_m: float = 0.8e-3
    """Ring-magnet centre vs its design lever arm (magnet pressed onto a soft shell)."""
    m_B_tilt_std_rad: float = float(np.deg2rad(2.0))
    """Magnetization axis vs z_B: ring seating plus the magnet's own axis error (~1 deg)."""
    T_WS_rot_std_rad: float = float(np.deg2rad(1.5))
    """Array plate vs the motion-capture frame: aligned by eye against markers, ~1-2 deg."""
    T_WS_trans_std_m: float = 3.0e-3
    """Array centre vs the motion-capture origin: a few mm when set by markers on the plate."""
    magnetization_tilt_std_rad: float = field(default=0.0, metadata=OMIT_DEFAULT)
    """The magnet's magnetization vs its own geometric axis, per axis, on top of
    ``m_B_tilt_std_rad`` (which then is the geometric axis's seating in the capsule); drawn after
    everything else, so 0 leaves every lab as it was (the benchmark)."""


@dataclass(frozen=True)
class SimConfig:
    """Every parameter of a simulation; a preset is one instance of it (data, not code)."""

    magnetic: MagneticParams = DEFAULT_MAGNETIC_PARAMS
    clock: ClockParams = field(default_factory=ClockParams)
    mount: MountParams = field(default_factory=MountParams)
    cameras: tuple[CameraProfile, ...] = CAMERAS
    stomachs: tuple[Stomach, ...] = STOMACHS
    include_hall: bool = True
    """Store the 64 raw Hall readings beside the solved 5-DoF stream."""
    in_vivo: InVivoParams = field(default_factory=InVivoParams, metadata=OMIT_DEFAULT)
    """Breathing, gastric contractions, texture-poor and fast stretches
    (:mod:`fusionlab.sim.conditions`); off by default."""


@dataclass(frozen=True, eq=False)
class LabSetup:
    """What is constant over a dataset: one lab, one array, one capsule, its cameras."""

    array: HallArray
    T_WS: Pose
    p_BM_m: np.ndarray
    m_B: np.ndarray
    T_BC: tuple[Pose, ...]  #: one per camera profile
    moment_Am2: float
    #: the magnet's geometric axis in B when its magnetization ``m_B`` deviates from it
    m_geo_B: np.ndarray | None = None


def _small_rotation(rng: np.random.Generator, std_rad: float) -> Rotation:
    return Rotation.from_rotvec(rng.normal(scale=std_rad, size=3))


#: The lab index of the ``unseen-lab`` split's test recordings (:func:`draw_lab`'s ``lab``).
UNSEEN_LAB = 1


def draw_lab(config: SimConfig, seed: int, lab: int = 0) -> LabSetup:
    """Draw the dataset-wide set-up from its own random stream.

    ``lab`` > 0 draws another lab from the same configuration: another capsule (lever arm,
    magnet axis), array instance and pose, coils, and camera mountings, from the stream
    ``SeedSequence([seed, 1_000_003, lab])``, which no other seed's lab 0 uses; lab 0 is every
    dataset's own lab.
    """
    if isinstance(lab, bool) or not isinstance(lab, int) or lab < 0:
        raise ConfigError(f"lab must be an integer >= 0, got {lab!r}")
    key = [seed, 1_000_003] + ([lab] if lab else [])
    rng = np.random.default_rng(np.random.SeedSequence(key))
    m = config.mount
    array = draw_array(config.magnetic, rng)
    T_WS = Pose(rng.normal(scale=m.T_WS_trans_std_m, size=3),
                _small_rotation(rng, m.T_WS_rot_std_rad))
    p_BM = NOMINAL_P_BM_M + rng.normal(scale=m.p_BM_std_m, size=3)
    tilt = np.r_[rng.normal(scale=m.m_B_tilt_std_rad, size=2), 0.0]
    m_B = Rotation.from_rotvec(tilt).apply([0.0, 0.0, 1.0])
    T_BC = tuple(
        Pose(rng.normal(scale=m.T_BC_trans_std_m, size=3), _small_rotation(rng, m.T_BC_rot_std_rad))
        for _ in config.cameras
    )
    m_geo = None
    if m.magnetization_tilt_std_rad > 0:  # the magnetization off the magnet's geometric axis
        m_geo = m_B
        dev = rng.normal(scale=m.magnetization_tilt_std_rad, size=2)
        e1, e2 = (np.asarray(e)[0] for e in tangent_bases(m_geo[None, :]))
        m_B = Rotation.from_rotvec(dev[0] * e1 + dev[1] * e2).apply(m_geo)
    return LabSetup(array, T_WS, p_BM, m_B, T_BC, ring_moment(config.magnetic), m_geo)


def recording_name(stomach: Stomach, camera: CameraProfile) -> str:
    return f"s{stomach.index}-{camera.name.split('-')[0]}"


class _ShiftedTrajectory:
    """A trajectory of the generator (array at +depth) re-expressed in the mocap frame W; with
    in-vivo ``conditions``, run through their time warp and moved by the breathing."""

    def __init__(self, traj: SmoothTrajectory, shift_W_m: np.ndarray,
                 conditions: RecordingConditions | None = None) -> None:
        self.traj = traj
        self.shift = np.asarray(shift_W_m, dtype=np.float64)
        self.conditions = conditions
        self.duration_s = traj.duration_s

    def poses(self, t: np.ndarray) -> Pose:
        c = self.conditions
        if c is None:
            return Pose(self.traj.positions(t) + self.shift, self.traj.rotations(t))
        t = np.asarray(t, dtype=np.float64)
        tp = np.minimum(c.path_time(t), self.traj.duration_s)
        return Pose(self.traj.positions(tp) + self.shift + c.breathing(t), self.traj.rotations(tp))


#: The order of the independent random streams of one recording (:func:`recording_rngs`).
RECORDING_STREAMS = ("trajectory", "evo", "clock", "magnetics", "in_vivo")


def recording_rngs(seed: int, stomach_id: int, camera: int, take: int = 0
                   ) -> tuple[np.random.Generator, ...]:
    """The independent generators of one recording, in :data:`RECORDING_STREAMS` order:
    children of ``SeedSequence([seed, stomach_id, camera] (+ [take] for take > 0))``, with
    ``stomach_id`` the stomach's 1-based ``index`` and ``camera`` the profile's index in the
    configuration. The fifth child (in-vivo conditions) leaves the first four as they were
    without it."""
    ss = np.random.SeedSequence([seed, stomach_id, camera] + ([take] if take else []))
    return tuple(np.random.default_rng(s) for s in ss.spawn(len(RECORDING_STREAMS)))


def simulate_recording(
    config: SimConfig,
    lab: LabSetup,
    *,
    seed: int,
    stomach: int,
    camera: int,
    n_frames: int,
    trajectory: SmoothTrajectory | None = None,
    kind: TrajectoryKind | None = None,
    evo_force_loss: list[tuple[float, float]] | None = None,
    take: int = 0,
) -> Recording:
    """Simulate one recording: ``stomach`` and ``camera`` are indices into the config's tuples.

    ``trajectory`` replaces the drawn ground truth (an imported one, already in W). ``take``
    (0-based) is which of several recordings of the same stomach with the same camera this is:
    take 0 is the recording every preset has (its draws and name do not depend on takes), take
    ``k > 0`` draws its own trajectory, class, EVO, clock and magnetic noise in the same lab and
    is named ``<name>-t<k+1>``.
    """
    if isinstance(take, bool) or not isinstance(take, int) or take < 0:
        raise ConfigError(f"take must be an integer >= 0, got {take!r}")
    if not 0 <= stomach < len(config.stomachs):
        raise ConfigError(f"stomach index {stomach} outside 0..{len(config.stomachs) - 1}")
    if not 0 <= camera < len(config.cameras):
        raise ConfigError(f"camera index {camera} outside 0..{len(config.cameras) - 1}")
    st, cam = config.stomachs[stomach], config.cameras[camera]
    rng_traj, rng_evo, rng_clock, rng_mag, rng_vivo = recording_rngs(seed, st.index, camera, take)
    name = recording_name(st, cam) + (f"-t{take + 1}" if take else "")
    kind = kind or KIND_CYCLE[(stomach + camera + take) % len(KIND_CYCLE)]

    t_frames = frame_times(cam.rate_hz, n_frames)
    duration = float(n_frames / cam.rate_hz)  # one period past the last frame
    cond = None
    if config.in_vivo.active:  # an imported trajectory keeps its timing: no fast stretches
        vivo = config.in_vivo if trajectory is None else replace(config.in_vivo,
                                                                 fast_rate_per_min=0.0)
        cond = draw_conditions(vivo, duration, rng_vivo)
    if trajectory is None:
        path_s = duration if cond is None else max(cond.path_duration_s, duration)
        gen = generate_trajectory(st, kind, path_s, rng_traj)
        traj = _ShiftedTrajectory(gen, np.array([0.0, 0.0, -st.array_height_W_m]), cond)
        kind_name = kind.value
    else:
        if trajectory.duration_s < duration - 1e-9:
            raise ConfigError(f"trajectory lasts {trajectory.duration_s:.3f} s, "
                              f"{n_frames} frames need {duration:.3f} s")
        traj = _ShiftedTrajectory(trajectory, np.zeros(3), cond)
        kind_name = "imported"

    # Ground truth and camera poses at the frames: T_WC = T_WB T_BC.
    T_WB = traj.poses(t_frames)
    T_BC = lab.T_BC[camera]
    T_WC = T_WB @ Pose(np.tile(T_BC.translation, (n_frames, 1)),
                       Rotation.concatenate([T_BC.rotation] * n_frames))
    # EVO sees the camera against the wall it images (fusionlab.sim.conditions)
    p_seen = np.array(T_WC.translation) if cond is None else \
        np.array(T_WC.translation) - cond.wall(t_frames)
    evo = simulate_evo(t_frames, p_seen, T_WC.rotation, cam, st.texture, rng_evo,
                       force_loss=evo_force_loss,
                       step_factor=None if cond is None else cond.step_factor(t_frames))
    evo_values = np.c_[evo.positions_V, evo.quats_V]
    evo_stream = Stream("evo", t_frames, evo_values, evo.valid, frame="V", units="m",
                        rate_hz=cam.rate_hz, dof=6, columns=EVO_COLUMNS)

    # Magnetic samples: their own clock; ground truth at their true camera-clock instants.
    times = magnetic_sample_times(duration, config.clock, rng_clock)
    T_WB_m = traj.poses(times.t_cam)
    p_WM = T_WB_m.apply(lab.p_BM_m)
    m_W = T_WB_m.rotation.apply(lab.m_B)
    T_SW = lab.T_WS.inv()
    p_SM = T_SW.apply(p_WM)
    m_S = T_SW.rotation.apply(m_W)
    m_S /= np.linalg.norm(m_S, axis=1, keepdims=True)
    hall = simulate_hall(p_SM, m_S, times.t_mag, lab.array, config.magnetic, rng_mag)
    sol = solve_batch(hall.bz_T, lab.array, lab.moment_Am2)
    mag_values = np.c_[sol.positions_S, sol.axes_S]
    streams = {
        "evo": evo_stream,
        "mag": Stream("mag", times.t_mag, mag_values, sol.valid, frame="S", units="m",
                      rate_hz=config.clock.rate_hz, dof=5, columns=MAG_COLUMNS),
        "mag_quality": Stream("mag_quality", times.t_mag,
                              np.c_[sol.residual_rms_T, sol.iterations.astype(np.float64)],
                              np.isfinite(sol.residual_rms_T), frame="S", units="T,1",
                              rate_hz=config.clock.rate_hz,
                              columns=("residual_rms_T", "iterations")),
    }
    if config.include_hall:
        streams["hall"] = Stream("hall", times.t_mag, hall.bz_T,
                                 np.isfinite(hall.bz_T).all(axis=1), frame="S", units="T",
                                 rate_hz=config.clock.rate_hz, dof=0)
    gt = Trajectory.from_poses(t_frames, T_WB, name="gt")
    # V: the camera at the first frame, as EVO saw it (against the wall); the first map's
    T_WV = T_WC[0] if cond is None else Pose(p_seen[0], T_WC.rotation[0])
    truth = Truth(
        T_BC=T_BC, T_WS=lab.T_WS, T_WV=T_WV, p_BM_m=lab.p_BM_m, m_B=lab.m_B,
        evo_scale=float(cam.scale), clock_offset_s=times.clock.offset_s,
        clock_drift=times.clock.drift, magnet_moment_Am2=lab.moment_Am2,
        magnet_geometric_axis_B=lab.m_geo_B,
    )
    meta = RecordingMeta(stomach=st.index, camera=cam.name, trajectory_kind=kind_name,
                         camera_rate_hz=cam.rate_hz, seed=seed)
    return Recording(name, streams, gt=gt, meta=meta, truth=truth)


def make_splits(
    recordings: list[Recording],
    *,
    test_fraction: float,
    validation_fraction: float,
    unseen_test_stomachs: tuple[int, ...],
) -> dict[str, Split]:
    """The paper's split by time inside each recording, and the held-out-stomach split.

    paper: the first ``1 - test_fraction`` of each recording's frames train (its last
    ``validation_fraction`` is the validation part), the rest tests. unseen-stomach: whole
    recordings of the other stomachs train (last ``validation_fraction`` validates), the
    stomachs in ``unseen_test_stomachs`` test.
    """
    train, val, test = [], [], []
    u_train, u_val, u_test = [], [], []
    for r in recordings:
        t = r.frame_times
        n = len(t)
        end = float(t[-1] + (t[-1] - t[-2]))  # one period past the last frame
        i_test = int(round(n * (1.0 - test_fraction)))
        i_val = int(round(i_test * (1.0 - validation_fraction)))
        train.append(SplitPart(r.name, float(t[0]), float(t[i_val])))
        val.append(SplitPart(r.name, float(t[i_val]), float(t[i_test])))
        test.append(SplitPart(r.name, float(t[i_test]), end))
        if r.meta.stomach in unseen_test_stomachs:
            u_test.append(SplitPart(r.name, float(t[0]), end))
        else:
            j_val = int(round(n * (1.0 - validation_fraction)))
            u_train.append(SplitPart(r.name, float(t[0]), float(t[j_val])))
            u_val.append(SplitPart(r.name, float(t[j_val]), end))
    splits = {
        "paper": Split("paper", tuple(train), tuple(val), tuple(test),
                       "by time inside each recording (Turan et al.): first frames train, "
                       "last frames test; validation carved from the end of training"),
    }
    if u_train and u_test:
        splits["unseen-stomach"] = Split(
            "unseen-stomach", tuple(u_train), tuple(u_val), tuple(u_test),
            f"whole stomachs held out for testing: {', '.join(map(str, unseen_test_stomachs))}")
    return splits


def unseen_lab_split(paper: Split, tested: list[Recording], *, test_fraction: float,
                     lab: int) -> Split:
    """The ``unseen-lab`` split: the paper split's training and validation parts (the dataset's
    own lab), and as test the paper test ranges of ``tested``, the same recordings simulated in
    lab ``lab`` (docs/conventions.md, "Splits")."""
    test = []
    for r in tested:
        t = r.frame_times
        end = float(t[-1] + (t[-1] - t[-2]))
        test.append(SplitPart(r.name, float(t[int(round(len(t) * (1.0 - test_fraction)))]), end))
    return Split("unseen-lab", paper.train, paper.validation, tuple(test),
                 f"trained (and calibrated) in the dataset's lab, tested on the same recordings "
                 f"simulated in another lab (lab {lab}: another capsule, array, array pose, coils "
                 f"and camera mountings), with no retraining and no recalibration")


def simulate_recordings(
    config: SimConfig,
    lab: LabSetup,
    *,
    seed: int,
    stomachs: tuple[int, ...],
    cameras: tuple[int, ...],
    n_frames: int,
    progress: ProgressFn = noop_progress,
    takes: int = 1,
    suffix: str = "",
) -> list[Recording]:
    """Every (stomach, camera) recording in ``lab``, stomach-major; indices are 0-based.
    ``suffix`` is appended to every name (the recordings of another lab).

    ``seed`` draws the recordings (:func:`simulate_recording`), ``lab`` is given: the recordings
    of another seed, or of a changed configuration (:mod:`fusionlab.sim.variations`), in the
    same lab. ``takes`` recordings of each (stomach, camera) pair (``take`` of
    :func:`simulate_recording`): more data of the same lab.
    """
    if isinstance(takes, bool) or not isinstance(takes, int) or takes < 1:
        raise ConfigError(f"takes must be an integer >= 1, got {takes!r}")
    recordings: list[Recording] = []
    total = len(stomachs) * len(cameras) * takes
    progress(0, total, "recordings")
    for s in stomachs:
        for c in cameras:
            for k in range(takes):
                r = simulate_recording(config, lab, seed=seed, stomach=s, camera=c,
                                       n_frames=n_frames, take=k)
                recordings.append(replace(r, name=r.name + suffix) if suffix else r)
                progress(len(recordings), total, recordings[-1].name)
    return recordings


def simulate_dataset(
    name: str,
    config: SimConfig,
    *,
    seed: int,
    stomachs: tuple[int, ...],
    cameras: tuple[int, ...],
    n_frames: int,
    test_fraction: float = 1.0 / 3.0,
    validation_fraction: float = 0.1,
    unseen_test_stomachs: tuple[int, ...] = (),
    progress: ProgressFn = noop_progress,
    attrs: dict | None = None,
    takes: int = 1,
    unseen_lab: bool = False,
) -> Dataset:
    """Simulate every (stomach, camera) recording (``takes`` of each) and the splits. Indices
    are 0-based.

    ``unseen_lab``: also the same recordings simulated in another lab (:data:`UNSEEN_LAB`,
    named ``<name>-lab1``) and the ``unseen-lab`` split that tests on them
    (:func:`unseen_lab_split`); the paper and unseen-stomach splits keep to the dataset's own
    lab, so their parts are what they are without it."""
    with_lab = unseen_lab
    n_labs = 2 if with_lab else 1

    def lab_progress(lab: int) -> ProgressFn:
        def f(done: int, total: int, what: str) -> None:
            progress(lab * total + done, n_labs * total, what)
        return f

    recordings = simulate_recordings(config, draw_lab(config, seed), seed=seed,
                                     stomachs=stomachs, cameras=cameras, n_frames=n_frames,
                                     progress=lab_progress(0) if with_lab else progress,
                                     takes=takes)
    splits = make_splits(recordings, test_fraction=test_fraction,
                         validation_fraction=validation_fraction,
                         unseen_test_stomachs=unseen_test_stomachs)
    if with_lab:
        other = simulate_recordings(config, draw_lab(config, seed, UNSEEN_LAB), seed=seed,
                                    stomachs=stomachs, cameras=cameras, n_frames=n_frames,
                                    progress=lab_progress(1), takes=takes,
                                    suffix=f"-lab{UNSEEN_LAB}")
        splits["unseen-lab"] = unseen_lab_split(splits["paper"], other,
                                                test_fraction=test_fraction, lab=UNSEEN_LAB)
        recordings = recordings + other
    layout = dataset_layout(name, config, stomachs=stomachs, cameras=cameras, n_frames=n_frames,
                            test_fraction=test_fraction, validation_fraction=validation_fraction,
                            unseen_test_stomachs=unseen_test_stomachs, takes=takes,
                            unseen_lab=with_lab)
    return Dataset(name, {r.name: r for r in recordings}, splits,
                   {"seed": seed, "generator": "fusionlab.sim", "sim_version": SIM_VERSION,
                    "config_hash": config_hash(layout), **(attrs or {})})


def dataset_layout(name: str, config: SimConfig, *, stomachs: tuple[int, ...],
                   cameras: tuple[int, ...], n_frames: int, test_fraction: float,
                   validation_fraction: float, unseen_test_stomachs: tuple[int, ...],
                   takes: int = 1, unseen_lab: bool = False) -> dict:
    """What :func:`simulate_dataset` hashes into a dataset's ``config_hash`` attribute
    (:func:`fusionlab.provenance.config_hash`): the layout and the whole configuration, so a
    reader can tell which configuration made a dataset."""
    layout = {"name": name, "stomachs": stomachs, "cameras": cameras, "n_frames": n_frames,
              "test_fraction": test_fraction, "validation_fraction": validation_fraction,
              "unseen_test_stomachs": unseen_test_stomachs, "config": config}
    if takes != 1:  # one take: the layout (and its hash) of every preset before takes existed
        layout["takes"] = takes
    if unseen_lab:
        layout["unseen_lab"] = UNSEEN_LAB
    return layout
