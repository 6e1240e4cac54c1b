"""Where fusionlab keeps what it can regenerate: simulated datasets and trained checkpoints.

The cache directory is ``$FUSIONLAB_CACHE`` when set; else ``.cache/`` at the root of the source
checkout when the package runs from one (an editable install, as the README's quick start makes);
else the user's cache directory (``$XDG_CACHE_HOME/fusionlab``, by default
``~/.cache/fusionlab``). Nothing in it is irreplaceable: deleting it costs only the time to
simulate or train again.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["CACHE_ENV", "cache_dir", "checkpoint_cache_dir"]

CACHE_ENV = "FUSIONLAB_CACHE"
_SOURCE_ROOT = Path(__file__).resolve().parent.parent


def cache_dir() -> Path:
    """``$FUSIONLAB_CACHE``, ``<checkout>/.cache`` or ``$XDG_CACHE_HOME/fusionlab``."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env).expanduser()
    if (_SOURCE_ROOT / "pyproject.toml").is_file():
        return _SOURCE_ROOT / ".cache"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "fusionlab"


def checkpoint_cache_dir() -> Path:
    """Where ``fusionlab compare`` keeps the networks it had to train (``<cache>/checkpoints``)."""
    return cache_dir() / "checkpoints"
