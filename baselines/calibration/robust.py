"""Robust statistics the calibration fits share: a sigma from the MAD, the rms, IRLS weights."""

from __future__ import annotations

import numpy as np

from .config import RobustLoss

_MAD_TO_SIGMA = 1.4826  # sigma = 1.4826 MAD for a Gaussian


def _robust_sigma(x: np.ndarray, floor: float = 1e-12) -> float:
    """sigma = 1.4826 median|x - median x| over all entries."""
    x = np.asarray(x, dtype=np.float64).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return floor
    return max(_MAD_TO_SIGMA * float(np.median(np.abs(x - np.median(x)))), floor)


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def _irls_weights(r: np.ndarray, loss: RobustLoss, k: float) -> np.ndarray:
    """IRLS weights rho'(z) of a robust loss at normalized residuals r (z = (r / k)^2)."""
    z = (np.asarray(r) / k) ** 2
    if loss is RobustLoss.HUBER:
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    if loss is RobustLoss.SOFT_L1:
        return 1.0 / np.sqrt(1.0 + z)
    if loss is RobustLoss.CAUCHY:
        return 1.0 / (1.0 + z)
    return np.ones_like(z)

