"""The simulator's variations: each sets one factor exactly and leaves everything else as it was."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from fusionlab.errors import ConfigError
from fusionlab.sim import SimConfig
from fusionlab.sim.simulate import MountParams, draw_lab, simulate_dataset, simulate_recordings
from fusionlab.sim.variations import (
    same_lab,
    scaled_camera_noise,
    with_clock_offset,
    with_misalignment,
    with_noise_scale,
)

SHORT = {"stomachs": (0,), "cameras": (0, 2), "n_frames": 200}


def _angle_deg(pose) -> float:
    return math.degrees(float(np.linalg.norm(pose.rotation.as_rotvec())))


@pytest.mark.parametrize("offset_s", [0.0, 0.07, -0.2])
def test_clock_offset_is_every_recordings_offset(offset_s: float) -> None:
    config = with_clock_offset(SimConfig(include_hall=False), offset_s)
    recs = simulate_recordings(config, draw_lab(config, 0), seed=5, **SHORT)
    assert [r.truth.clock_offset_s for r in recs] == pytest.approx([offset_s] * 2, abs=1e-15)
    base = SimConfig().clock
    assert (config.clock.drift_max, config.clock.jitter_rms_s, config.clock.drop_prob) == \
        (base.drift_max, base.jitter_rms_s, base.drop_prob)


def test_noise_scale_touches_only_the_random_errors_of_the_chosen_sensor() -> None:
    base = SimConfig()
    hall = with_noise_scale(base, 3.0, evo=False)
    assert hall.magnetic.array.noise_T == 3.0 * base.magnetic.array.noise_T
    assert hall.magnetic.array.gain_std == base.magnetic.array.gain_std
    assert hall.cameras == base.cameras
    evo = with_noise_scale(base, 2.0, hall=False)
    assert evo.magnetic == base.magnetic
    for c, c0 in zip(evo.cameras, base.cameras, strict=True):
        assert c == scaled_camera_noise(c0, 2.0)
        assert c.rot_bias_walk_rad_per_m_sqrt_m == 2.0 * c0.rot_bias_walk_rad_per_m_sqrt_m
        assert (c.scale, c.outlier_prob, c.loss_rate_per_min) == \
            (c0.scale, c0.outlier_prob, c0.loss_rate_per_min)
    assert with_noise_scale(base, 1.0) == base


def test_misalignment_has_exact_magnitudes_in_directions_fixed_by_the_seed() -> None:
    lab = draw_lab(SimConfig(), 0)
    zero = with_misalignment(lab, 0.0, 0.0, seed=1)
    for pose in (zero.T_WS, *zero.T_BC):
        assert _angle_deg(pose) == 0.0
        np.testing.assert_array_equal(pose.translation, np.zeros(3))
    a, b = with_misalignment(lab, 2.0, 3.0, seed=1), with_misalignment(lab, 6.0, 9.0, seed=1)
    for pa, pb in zip((a.T_WS, *a.T_BC), (b.T_WS, *b.T_BC), strict=True):
        assert _angle_deg(pa) == pytest.approx(2.0, rel=1e-9)
        assert 1e3 * np.linalg.norm(pa.translation) == pytest.approx(3.0, rel=1e-9)
        np.testing.assert_allclose(3 * pa.rotation.as_rotvec(), pb.rotation.as_rotvec(),
                                   atol=1e-15)  # same axes at every magnitude
        np.testing.assert_allclose(3 * pa.translation, pb.translation, atol=1e-15)
    other = with_misalignment(lab, 2.0, 3.0, seed=2)
    assert not np.allclose(other.T_WS.translation, a.T_WS.translation)
    np.testing.assert_array_equal(a.p_BM_m, lab.p_BM_m)
    assert a.array is lab.array and a.moment_Am2 == lab.moment_Am2
    with pytest.raises(ConfigError, match="angle_deg"):
        with_misalignment(lab, -1.0, 0.0, seed=0)
    with pytest.raises(ConfigError, match="distance_mm"):
        with_misalignment(lab, 0.0, math.nan, seed=0)


def test_same_lab_sees_the_set_up_not_the_recording_parameters() -> None:
    base = SimConfig()
    assert same_lab(base, SimConfig(include_hall=False), 0)
    assert same_lab(base, with_clock_offset(base, 0.1), 3)
    assert not same_lab(base, replace(base, mount=MountParams(T_WS_trans_std_m=1e-3)), 0)


def test_recordings_in_a_lab_are_the_datasets_recordings() -> None:
    config = SimConfig(include_hall=False)
    ds = simulate_dataset("x", config, seed=4, **SHORT)
    recs = simulate_recordings(config, draw_lab(config, 4), seed=4, **SHORT)
    assert [r.name for r in recs] == list(ds.recordings)
    for r in recs:
        np.testing.assert_array_equal(r.evo.values, ds[r.name].evo.values)
        np.testing.assert_array_equal(r.mag.t, ds[r.name].mag.t)
