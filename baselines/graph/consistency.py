"""The consistency check: frames whose pose the magnetic samples contradict are reported invalid
(see :attr:`baselines.graph.config.GraphConfig.consistency_check`), not returned as confident
wrong poses."""

from __future__ import annotations

import math

import numpy as np

from ..calibration.types import Calibration
from .config import GraphConfig
from .inputs import GraphInputs


def consistent_frames(inp: GraphInputs, R: np.ndarray, p: np.ndarray, cfg: GraphConfig,
                      calibration: Calibration | None) -> np.ndarray:
    """Frames whose pose the magnetic samples do not contradict (see
    :attr:`GraphConfig.consistency_check`): per frame, the samples available by then
    (released at or before it) whose own frame lies in the trailing window."""
    n = len(inp)
    if not cfg.consistency_check or not len(inp.mag_frame) or calibration is None:
        return np.ones(n, bool)
    j = inp.mag_frame
    Rj = R[j]
    axis = np.einsum("kab,kb->ka", Rj, inp.axis_B)
    cos = np.sum(axis * inp.mag_m_W, axis=1)
    pos = p[j] + np.einsum("kab,kb->ka", Rj, inp.lever_B) - inp.mag_p_W
    lim = cfg.consistency_pos_sigmas * calibration.noise.mag_pos_m
    bad = (cos < math.cos(cfg.consistency_axis_rad)) | (np.sum(pos * pos, axis=1) > lim ** 2)
    t_frame = inp.t[j]
    t_avail = np.maximum(t_frame, inp.t[inp.mag_release])
    start = np.searchsorted(inp.t, t_avail, side="left")

    def windowed(window_s: float) -> tuple[np.ndarray, np.ndarray]:
        stop = np.searchsorted(inp.t, t_frame + window_s, side="right")
        live = start < stop
        count = np.zeros(n + 1)
        nbad = np.zeros(n + 1)
        np.add.at(count, start[live], 1.0)
        np.add.at(count, stop[live], -1.0)
        np.add.at(nbad, start[live & bad], 1.0)
        np.add.at(nbad, stop[live & bad], -1.0)
        return np.cumsum(count)[:n], np.cumsum(nbad)[:n]

    def contradicted(window_s: float) -> np.ndarray:
        count, nbad = windowed(window_s)
        return (count >= 3) & (nbad > 0.5 * count)

    # EVO supports a frame it tracked into (an increment, or a span across a loss): there
    # a short contradiction is the magnetic sensor's fault (a burst), a long one is not
    spans = inp.spans or (None,) * n
    supported = inp.inc_valid | np.array([x is not None for x in spans], bool)
    supported[0] = True  # the prior
    short = contradicted(cfg.consistency_window_s)
    long = contradicted(3.0 * cfg.consistency_window_s)
    # neither sensor: EVO lost and no magnetic sample for a window (e.g. also stuck)
    blind = (windowed(cfg.consistency_window_s)[0] == 0) & ~supported
    return ~((short & ~supported) | long | blind)
