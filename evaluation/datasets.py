"""The default data of ``fusionlab compare``: a simulated preset, generated once and cached.

The cache file is ``<cache dir>/<preset>-seed<seed>.h5`` (``<preset>-x<takes>-seed<seed>.h5`` for
a preset scaled by ``takes``, ``<preset>-unseen-lab-seed<seed>.h5`` for the preset with its
``unseen-lab`` split, ``<preset>-x<takes>-scaling-seed<seed>.h5`` for the learning curves' data
with their :func:`scaling_splits`) (:func:`fusionlab.paths.cache_dir`:
``$FUSIONLAB_CACHE``, the checkout's ``.cache/`` or the user's cache directory). The file is
reused only if it is a readable dataset of the current schema whose stored fingerprint matches
its content, and whose ``cache_key`` attribute equals the current one: a hash of the preset name,
the seed, the HDF5 schema version and the source of the simulator and data model
(``fusionlab/sim/*.py``, ``fusionlab/types.py``). Any change to the simulator therefore
regenerates the data (seconds for ``smoke``, about 20-30 s for ``benchmark``).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path

from fusionlab.errors import ConfigError, FusionlabError
from fusionlab.paths import CACHE_ENV, cache_dir
from fusionlab.progress import ProgressFn, noop_progress
from fusionlab.types import Dataset, Split, SplitPart

__all__ = ["CACHE_ENV", "CachedDataset", "cache_dir", "cache_key", "cached_path", "cached_preset",
           "scaling_splits", "scaling_split_name", "parse_sizes", "takes_for_sizes"]


def cache_key(preset: str, seed: int, takes: int = 1, unseen_lab: bool = False,
              scaling: tuple[float, ...] = ()) -> str:
    """What the cached file must have been generated from (see the module docstring)."""
    import fusionlab
    from fusionlab.io import SCHEMA_VERSION

    root = Path(fusionlab.__file__).resolve().parent
    scale = ("" if takes == 1 else f"|takes{takes}") + ("|unseen-lab" if unseen_lab else "")
    if scaling:
        scale += "|scaling" + ",".join(_size_text(f) for f in scaling)
    h = hashlib.sha256(f"{preset}|{seed}|schema{SCHEMA_VERSION}{scale}".encode())
    for src in sorted((root / "sim").glob("*.py")) + [root / "types.py"]:
        h.update(src.name.encode())
        h.update(src.read_bytes())
    return h.hexdigest()[:16]


@dataclass(frozen=True, eq=False)
class CachedDataset:
    """A dataset and the file it lives in; ``generated`` says whether it was made just now."""

    dataset: Dataset
    path: Path
    generated: bool


def _load_if_current(path: Path, key: str) -> Dataset | None:
    """The cached file opened lazily (its recordings stay in the file, read one at a time, so a
    scaled preset is not held in memory), or None when it is not current or not intact."""
    from fusionlab.io import SCHEMA_VERSION, open_dataset, read_dataset_attrs

    if not path.is_file():
        return None
    try:
        header = read_dataset_attrs(path)
        if header.schema_version != SCHEMA_VERSION or header.attrs.get("cache_key") != key:
            return None
        return open_dataset(path)  # refuses content that does not hash to the stored print
    except FusionlabError:
        return None


def cached_path(preset: str, seed: int, takes: int = 1, *, directory: Path | None = None,
                unseen_lab: bool = False, scaling: tuple[float, ...] = ()) -> Path:
    """Where :func:`cached_preset` keeps ``preset`` at ``seed`` (and ``takes``, ``unseen_lab``,
    ``scaling``)."""
    directory = cache_dir() if directory is None else Path(directory)
    scale = ("" if takes == 1 else f"-x{takes}") + ("-unseen-lab" if unseen_lab else "")
    scale += "-scaling" if scaling else ""
    return directory / f"{preset}{scale}-seed{seed}.h5"


def cached_preset(preset: str = "benchmark", seed: int = 0, *, directory: Path | None = None,
                  progress: ProgressFn = noop_progress, takes: int = 1,
                  unseen_lab: bool = False, scaling: tuple[float, ...] = ()) -> CachedDataset:
    """Load ``<preset>-seed<seed>.h5`` from the cache, or simulate and save it (atomically).

    ``takes`` > 1: the preset scaled by recording each pair ``takes`` times; ``unseen_lab``: the
    preset with its ``unseen-lab`` split (:func:`fusionlab.sim.simulate_preset`); ``scaling``:
    also the learning curves' splits of those sizes (:func:`scaling_splits`; ``takes`` must be
    at least :func:`takes_for_sizes` of them).
    """
    from fusionlab.io import save_dataset
    from fusionlab.sim import simulate_preset

    if scaling and takes < takes_for_sizes(scaling):
        raise ConfigError(f"the scaling sizes {', '.join(map(_size_text, scaling))} need "
                          f"{takes_for_sizes(scaling)} takes, got {takes}")
    path = cached_path(preset, seed, takes, directory=directory, unseen_lab=unseen_lab,
                       scaling=scaling)
    directory = path.parent
    key = cache_key(preset, seed, takes, unseen_lab, scaling)
    ds = _load_if_current(path, key)
    if ds is not None:
        return CachedDataset(ds, path, False)
    ds = simulate_preset(preset, seed=seed, progress=progress, takes=takes,
                         unseen_lab=unseen_lab)
    splits = {**ds.splits, **scaling_splits(ds, scaling)} if scaling else ds.splits
    ds = Dataset(ds.name, ds.recordings, splits, {**ds.attrs, "cache_key": key})
    directory.mkdir(parents=True, exist_ok=True)
    save_dataset(ds, path)
    return CachedDataset(ds, path, True)


# ----------------------------------------------------------------------------------------------
# the learning curves' data (evaluation/scaling.py)
# ----------------------------------------------------------------------------------------------
_TAKE = re.compile(r"-t(\d+)$")


def _size_text(size: float) -> str:
    return f"{size:g}"


def parse_sizes(text: str) -> tuple[float, ...]:
    """Training-data sizes as multiples of the paper split's training part, e.g. ``0.25,1,4,16``:
    each either 1/k of the recordings (k an integer: 0.25, 0.5) or a whole number of takes."""
    try:
        sizes = tuple(float(p) for p in text.split(",") if p.strip())
    except ValueError:
        raise ConfigError(f"--sizes must be numbers separated by commas, got '{text}'") from None
    if not sizes or len(set(sizes)) != len(sizes):
        raise ConfigError(f"--sizes must name distinct sizes, got '{text}'")
    for f in sizes:
        if not (math.isfinite(f) and f > 0):
            raise ConfigError(f"--sizes: every size must be > 0, got {f:g}")
        if f >= 1 and f != int(f):
            raise ConfigError(f"--sizes: a size >= 1 is a whole number of takes, got {f:g}")
        if f < 1 and abs(1 / f - round(1 / f)) > 1e-9:
            raise ConfigError(f"--sizes: a size below 1 is 1/k of the recordings, got {f:g}")
    return tuple(sorted(sizes))


def takes_for_sizes(sizes: tuple[float, ...]) -> int:
    """How many takes of each (stomach, camera) pair the largest size needs."""
    return max(1, *(int(f) for f in sizes if f >= 1)) if sizes else 1


def scaling_split_name(size: float) -> str:
    """The split of one learning-curve size: ``x0.25``, ``x1``, ``x16``."""
    return f"x{_size_text(size)}"


def scaling_splits(dataset: Dataset, sizes: tuple[float, ...]) -> dict[str, Split]:
    """One split per training size, all with the **same** validation and test parts: those of
    the paper split on the first take (the preset's own recordings), so every size is scored
    on one fixed test set and early-stopped on one fixed validation set.

    Size ``K >= 1``: the paper split's training parts (frames 0-1799 of 3000 on the benchmark)
    of takes 1..K of every (stomach, camera) pair, K times the paper's training data. Size
    ``1/k``: the training parts of every k-th pair of the first take, in stomach-major order
    shifted by one camera per stomach, so every stomach and (for k <= the number of cameras)
    every camera keeps a training recording; whole training parts, not shorter ones, so a
    network's training sequences (500-1000 frames) still fit. The recordings whose training
    part is left out are still scored on their test parts (as unseen clocks for the calibrated
    classical methods, :mod:`baselines.calibration`).
    """
    paper = dataset.split("paper")

    def take(name: str) -> int:
        m = _TAKE.search(name)
        return int(m.group(1)) if m else 1

    first = [p for p in paper.train if take(p.recording) == 1]
    val = tuple(p for p in paper.validation if take(p.recording) == 1)
    test = tuple(p for p in paper.test if take(p.recording) == 1)
    have = max((take(p.recording) for p in paper.train), default=1)
    out: dict[str, Split] = {}
    for f in sizes:
        if f >= 1:
            if int(f) > have:
                raise ConfigError(f"size {f:g} needs {int(f)} takes; the dataset has {have}")
            train = tuple(p for p in paper.train if take(p.recording) <= int(f))
            how = f"training parts of takes 1-{int(f)}"
        else:
            k = round(1 / f)
            groups: dict[str, list[SplitPart]] = {}  # by stomach (the name's first field)
            for part in first:
                groups.setdefault(part.recording.split("-")[0], []).append(part)
            train = tuple(part for si, parts in enumerate(groups.values())
                          for j, part in enumerate(parts) if (j - si) % k == 0)
            how = f"the training parts of 1 in {k} recordings of take 1"
        name = scaling_split_name(f)
        out[name] = Split(name, train, val, test,
                          f"learning curve at {f:g}x the paper split's training data ({how}); "
                          "validation and test: the paper split's on take 1")
    return out
