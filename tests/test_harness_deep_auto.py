"""``fusionlab compare`` is always complete: a deep method without a fitting checkpoint is
trained now, cached, and found in the cache by the next run (a tiny network on smoke)."""

from __future__ import annotations

from pathlib import Path

import pytest

from deep.config import DeepConfig
from deep.fuser import EndoVMFuseNet
from deep.provider import find_checkpoint
from evaluation.harness import MethodEntry, MethodStatus, compare
from fusionlab.paths import CACHE_ENV
from fusionlab.progress import Activity
from fusionlab.provenance import generator_identity
from fusionlab.types import Dataset

TINY = DeepConfig(hidden_size=8, max_epochs=2, patience=2)


def test_auto_trains_caches_and_reuses(smoke: Dataset, tmp_path: Path,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    entry = MethodEntry.from_fuser(EndoVMFuseNet(TINY, checkpoint=None), group="deep")
    events: list[str] = []
    first = compare(smoke, [entry], workers=1,
                    progress=lambda done, total, what: events.append(what))
    m = first.method(entry.name)
    assert m.status is MethodStatus.OK, m.error
    assert any("trained now" in n for n in m.notes)
    assert any(n.startswith("cached as") for n in m.notes), m.notes
    assert any("training epoch 2/2" in e for e in events), events  # progress per epoch
    # an epoch's line carries its time left as a field, not only in its words
    epoch = next(e for e in events if "training epoch 1/2" in e)
    assert isinstance(epoch, Activity) and epoch.left_s is not None and epoch.left_s >= 0
    cached = list((tmp_path / "cache" / "checkpoints").glob("*.pt"))
    assert len(cached) == 1
    # the cached checkpoint knows its data: the next run loads it instead of training
    path, _ = find_checkpoint(smoke.parts("paper", "train"), config=TINY,
                              generator=generator_identity(smoke.attrs))
    assert path == cached[0]
    second = compare(smoke, [entry], workers=1).method(entry.name)
    assert second.status is MethodStatus.OK
    assert any(n.startswith("uses the checkpoint") for n in second.notes), second.notes
    assert second.pooled is not None and m.pooled is not None
    assert second.pooled.translation_mm.rmse == pytest.approx(m.pooled.translation_mm.rmse,
                                                              rel=1e-6)
