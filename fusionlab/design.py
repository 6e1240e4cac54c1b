"""Design values of the capsule and the lab: what an *uncalibrated* system assumes.

The simulator draws the as-built set-up around these values; the uncalibrated classical methods
use them as they are (docs/conventions.md, "Frames").
"""

from __future__ import annotations

import numpy as np

__all__ = ["DESIGN_P_BM_M", "DESIGN_M_B"]

#: Ring-magnet centre in B: 12 mm behind the camera (B's origin) along the capsule axis. A 26-31 mm
#: long capsule (MASCE, Son et al. 2017) carries its camera in the front dome and the ring magnet
#: around the middle of the shell.
DESIGN_P_BM_M = np.array([0.0, 0.0, -0.012])
DESIGN_P_BM_M.setflags(write=False)

#: Magnetization axis in B: along the capsule axis z_B.
DESIGN_M_B = np.array([0.0, 0.0, 1.0])
DESIGN_M_B.setflags(write=False)
