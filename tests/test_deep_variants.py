"""The deep variants table and the one provider of a deep method's weights (deep.variants,
deep.provider.obtain): every deep registry entry is one variant; obtain loads a checkpoint that
fits, trains when the policy allows it, and is unavailable otherwise (a tiny network on smoke)."""

from __future__ import annotations

from pathlib import Path

import pytest

from deep.checkpoint import SHIPPED_DIR
from deep.config import ANCHORED_CONFIG, AnchorMode, DeepConfig
from deep.fuser import EndoVMFuseNet
from deep.provider import obtain
from deep.variants import ANCHORED, HALL, PAPER, UNANCHORED, VARIANTS, variant
from fusionlab.errors import ConfigError, UnavailableError
from fusionlab.fuser import DeepPolicy, FitContext
from fusionlab.options import option_specs
from fusionlab.paths import CACHE_ENV
from fusionlab.progress import Activity
from fusionlab.provenance import generator_identity
from fusionlab.registry import METHODS, make_method
from fusionlab.types import Dataset

TINY = {"hidden_size": 4, "max_epochs": 1, "patience": 1}


def test_one_variant_per_deep_registry_entry() -> None:
    deep_names = [n for n, s in METHODS.items() if s.group == "deep"]
    assert list(VARIANTS) == deep_names
    for name, v in VARIANTS.items():
        fuser = make_method(name)
        assert isinstance(fuser, EndoVMFuseNet)
        assert fuser.variant is v and fuser.name == name and fuser.deep_config == v.config
        assert (SHIPPED_DIR / v.shipped).is_file()
    # the paper's network, nothing changed but the anchor (composed EVO, output a correction)
    assert PAPER.config == DeepConfig(anchor=AnchorMode.RESIDUAL) and PAPER.anchored
    assert UNANCHORED.config == DeepConfig() and not UNANCHORED.anchored
    assert ANCHORED.config == ANCHORED_CONFIG and ANCHORED.anchored
    # a dict config overrides single options of the variant's, a DeepConfig replaces it
    assert make_method(ANCHORED.name, {"hidden_size": 8}).deep_config == \
        ANCHORED_CONFIG.with_(hidden_size=8)
    assert make_method(ANCHORED.name, DeepConfig()).deep_config == DeepConfig()


def test_the_raw_reading_variant_runs_only_when_named() -> None:
    """``endo-vmfusenet-hall`` is registered (group deep, ``--variant hall``) but not in the
    methods ``fusionlab compare`` runs when none are named: the list is what it was."""
    from fusionlab.registry import method_names

    assert variant("hall") is HALL and METHODS[HALL.name].group == "deep"
    assert HALL.name in method_names() and HALL.name not in method_names(default_only=True)
    from fusionlab.registry import resolve_mode

    by_name = [n for n in method_names() if resolve_mode(n)[0].in_default]
    assert method_names(default_only=True) == by_name


def test_variants_are_found_by_registry_name_or_train_key() -> None:
    assert variant("paper") is PAPER and variant("endo-vmfusenet") is PAPER
    assert variant("anchored") is ANCHORED and variant(ANCHORED.name) is ANCHORED
    with pytest.raises(ConfigError, match=r"unknown Endo-VMFuseNet variant 'nope'; known: "
                                          r"paper \(endo-vmfusenet\), anchored"):
        variant("nope")
    assert variant("unanchored") is UNANCHORED
    assert PAPER.with_(num_threads=1).config == PAPER.config.with_(num_threads=1)


def test_every_config_field_is_an_option() -> None:
    specs = option_specs(DeepConfig)
    assert [s.name for s in specs] == list(DeepConfig().to_dict())
    assert len({s.flag for s in specs}) == len(specs) and all(s.help for s in specs)
    by_name = {s.name: s for s in specs}
    assert by_name["hidden_size"].flag == "hidden" and by_name["hidden_size"].default == 200
    assert by_name["num_threads"].optional and by_name["num_threads"].type is int
    assert by_name["rotation"].text(by_name["rotation"].default) == "euler-vector"


def test_checkpoint_policy_without_a_fitting_checkpoint_is_unavailable(
        smoke: Dataset, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    train, val = smoke.parts("paper", "train"), smoke.parts("paper", "validation")
    notes: list[str] = []
    with pytest.raises(UnavailableError, match=r"no checkpoint fits this split's training part "
                                               r"\(dataset abc: benchmark-paper.pt: "):
        obtain("paper", train, val, DeepPolicy.CHECKPOINT, dataset_fingerprint="abc",
               generator=generator_identity(smoke.attrs), note=notes.append)
    assert notes == []


def test_obtain_trains_caches_and_then_loads(smoke: Dataset, tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "cache"))
    train, val = smoke.parts("paper", "train"), smoke.parts("paper", "validation")
    gen = generator_identity(smoke.attrs)
    tiny = PAPER.with_(**TINY)
    notes: list[str] = []
    lines: list[str] = []
    fuser = obtain(tiny, train, val, dataset_fingerprint=smoke.fingerprint(), generator=gen,
                   threads=1, progress=lines.append, note=notes.append)
    assert isinstance(fuser, EndoVMFuseNet) and fuser.model is not None
    assert fuser.checkpoint is not None and fuser.checkpoint.dataset_fingerprint == \
        smoke.fingerprint()
    assert notes[0] == "no checkpoint fits (no checkpoint of this configuration)"
    assert notes[1:3] == ["trained now on the split's training part", notes[2]]
    assert notes[2].startswith("trained in ") and notes[3].startswith("cached as ")
    assert lines[0] == "endo-vmfusenet: training"
    assert isinstance(lines[1], Activity) and lines[1].startswith(
        "endo-vmfusenet: training epoch 1/1 (val ") and lines[1].left_s == 0.0
    cached = list((tmp_path / "cache" / "checkpoints").glob("endo-vmfusenet-*.pt"))
    assert len(cached) == 1
    # the next time (and through the Fuser protocol, as the harness fits it) it is loaded
    again: list[str] = []
    fitted = make_method(PAPER.name, TINY).fit_with(
        train, val, context=FitContext(generator=gen, note=again.append))
    assert fitted.loaded_from == cached[0] and again[0].startswith("uses the checkpoint ")
    # RETRAIN trains again and leaves the cache alone
    again.clear()
    obtain(tiny, train, val, DeepPolicy.RETRAIN, note=again.append)
    assert again[0] == "trained now on the split's training part" and len(again) == 2
    assert list((tmp_path / "cache" / "checkpoints").glob("*.pt")) == cached
