"""The matched tuning budget (evaluation/tuning.py, fusionlab tune): the validation score
equals the harness's on the same frames, every method gets the trials it is given, a search
resumes, final seeds are refused."""

from __future__ import annotations

import pytest

from fusionlab.errors import ConfigError

optuna = pytest.importorskip("optuna")


def test_suggest_follows_the_space() -> None:
    from evaluation.tuning import DEEP_SPACE, FILTER_SPACE, suggest

    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(20):
        t = study.ask()
        p = suggest(t, {**DEEP_SPACE, **FILTER_SPACE})
        assert p["hidden_size"] in (64, 128, 200, 256) and p["beta"] in (None, 0.01, 0.03, 0.1, 0.3)
        assert 1e-4 <= p["lr"] <= 3e-3 and 0.0 <= p["dropout"] <= 0.4
        assert 0.3 <= p["evo_noise_scale"] <= 10.0
        study.tell(t, 0.0)


def test_validation_error_equals_the_harness_on_the_same_frames() -> None:
    """Two paths: the tuner's own loop over the validation parts, and compare() on a split
    whose test part is that validation part."""
    from evaluation.datasets import cached_preset
    from evaluation.harness import compare
    from evaluation.tuning import validation_error
    from fusionlab.registry import make_method
    from fusionlab.types import Dataset, Split

    ds = cached_preset("smoke", 0).dataset
    paper = ds.split("paper")
    # (a split whose test part is a validation part is a leak, and refused: no validation here)
    probe = Split("probe", paper.train, (), paper.validation)
    mem = Dataset(ds.name, {n: ds.recording(n) for n in ds.recordings},
                  {**ds.splits, "probe": probe}, ds.attrs)
    res = compare(mem, ["ekf"], "probe", workers=1)
    pooled = res.methods[0].pooled
    fuser = make_method("ekf").fit(ds.parts("paper", "train"))
    t, r = validation_error(fuser, ds.parts("paper", "validation"))
    assert t == pytest.approx(pooled.translation_mm.rmse, rel=1e-9)
    assert r == pytest.approx(pooled.rotation_deg.rmse, rel=1e-9)


def test_search_runs_resumes_and_refuses_final_seeds(tmp_path) -> None:
    from evaluation.study import FINAL_SEEDS
    from evaluation.tuning import TunePlan, run_tuning, write_tuning_report

    with pytest.raises(ConfigError, match="final seed"):  # refused before any data is read
        TunePlan(seed=FINAL_SEEDS[0])
    plan = TunePlan(methods=("endo-vmfusenet", "ekf"), trials=3, preset="smoke", epochs=1,
                    patience=1, checks=False, confirm_on=())
    d = run_tuning(plan, tmp_path / "journal")
    for name in plan.methods:
        m = d["methods"][name]
        assert m["n_trials"] == 3 and m["n_complete"] + m["n_pruned"] == 3
        values = [t["value"] for t in m["trials"] if t["state"] == "complete"]
        assert m["best"]["value"] == min(values)
        assert m["registered"]["value"] > 0
    # the ekf trials all share one calibration: a trial at the registered values scores as the
    # registered configuration does (the multipliers are the only change)
    more = run_tuning(TunePlan(methods=("ekf",), trials=5, preset="smoke", checks=False,
                               confirm_on=()), tmp_path / "journal")
    assert more["methods"]["ekf"]["n_trials"] == 5  # 3 kept, 2 more run
    assert [t["params"] for t in more["methods"]["ekf"]["trials"][:3]] == \
        [t["params"] for t in d["methods"]["ekf"]["trials"]]
    # the registered value is kept in the study: the resumed run read it, not recomputed it
    assert more["methods"]["ekf"]["registered"] == d["methods"]["ekf"]["registered"]
    report = write_tuning_report(d, tmp_path / "out")
    assert "Matched tuning budget" in report.read_text()


def test_parallel_processes_share_the_cap_and_the_registered_value(tmp_path, monkeypatch
                                                                    ) -> None:
    """A second process on the same journal runs only what the cap leaves, and reads the
    registered value the first one computed; a stale lock of a dead process is taken over."""
    import evaluation.tuning as tuning

    calls = []
    real = tuning._registered_score
    monkeypatch.setattr(tuning, "_registered_score",
                        lambda *a: calls.append(a[0]) or real(*a))
    plan = tuning.TunePlan(methods=("ekf",), trials=2, preset="smoke", checks=False,
                           confirm_on=())
    journal = tmp_path / "journal"
    journal.mkdir()
    # a lock left by a process that no longer exists (pid 2**22 + 1 is above Linux's default
    # pid_max, so never alive)
    name = "ekf-smoke-seed0-paper-w1"
    (journal / f"{name}.registered.lock").write_text(str(2 ** 22 + 1))
    first = tuning.run_tuning(plan, journal)
    again = tuning.run_tuning(plan, journal)
    assert calls == ["ekf"]  # computed once, despite the stale lock and the second run
    assert again["methods"]["ekf"]["n_trials"] == 2  # the cap: no trial beyond the budget
    assert again["methods"]["ekf"]["registered"] == first["methods"]["ekf"]["registered"]
    assert not (journal / f"{name}.registered.lock").exists()


def _search_with_best(params: dict) -> dict:
    """A search summary (as :func:`run_tuning` returns it) whose ekf's best trial is ``params``."""
    return {"plan": {"preset": "smoke", "split": "paper"},
            "methods": {"ekf": {"best": {"params": params}}}}


def test_the_judge_cross_checks_two_paths_to_the_registered_numbers(tmp_path) -> None:
    """A 'best' configuration equal to the registered one scores as the registered one: run
    beside it (ratio exactly 1), and read from an earlier study of the same datasets (the units
    aligned by seed and recording, ratio exactly 1 again); another configuration moves the
    ratio; a study of other data is refused."""
    from evaluation.study import StudyCell, run_study
    from evaluation.tuning import JudgeCell, judge_summary, run_judge, run_judge_cell
    same = _search_with_best({})  # no option over the registered configuration
    d = run_judge(same, (0, 1), backend="serial", store_dir=tmp_path / "judge")
    row = d["methods"]["ekf"]
    assert row["seeds"] == [0, 1] and row["registered_from"] == "this run"
    t = row["translation_mm"]
    assert t["tuned"]["value"] == pytest.approx(t["registered"]["value"], rel=1e-12)
    assert t["paired"]["ratio"]["value"] == pytest.approx(1.0, abs=1e-12)
    earlier = run_study([StudyCell("smoke", s, "paper", ("ekf",)) for s in (0, 1)],
                        backend="serial").to_dict()
    reused = run_judge(same, (0, 1), backend="serial", reuse=("ekf",), earlier=earlier)
    r = reused["methods"]["ekf"]
    assert r["registered_from"] == "earlier study"
    assert r["translation_mm"]["registered"]["value"] == pytest.approx(
        t["registered"]["value"], rel=1e-12)
    assert r["translation_mm"]["paired"]["ratio"]["value"] == pytest.approx(1.0, abs=1e-12)
    other = run_judge_cell(JudgeCell("smoke", 0, "paper", "ekf",
                                     (("evo_noise_scale", 5.0),), registered=True))
    moved = judge_summary([other])["ekf"]["translation_mm"]
    assert moved["tuned"]["value"] != pytest.approx(moved["registered"]["value"], rel=1e-3)
    wrong = dict(earlier, cells=[{**c, "fingerprint": "0" * 16} for c in earlier["cells"]])
    with pytest.raises(ConfigError, match="not this run's"):
        run_judge(same, (0, 1), backend="serial", reuse=("ekf",), earlier=wrong)



#: the ekf the session-9 search on benchmark seed 0 liked best (EVO trusted more, the magnetic axis
#: less); the suite found it breaking under silent EVO jumps and losing roll without an anchor
_SESSION9_EKF = {"evo_noise_scale": 0.759, "mag_pos_noise_scale": 3.95,
                 "mag_axis_noise_scale": 7.26}


def test_development_checks_pass_the_registered_and_refuse_a_known_failure() -> None:
    from evaluation import faults as F
    from evaluation.datasets import cached_preset
    from evaluation.tuning import development_checks

    reg = development_checks("ekf", {})
    assert len(reg) > len(F.SMOKE_FAULTS) and all(v <= 0.0 for v in reg.values()), reg
    bad = development_checks("ekf", _SESSION9_EKF)
    assert bad["evo-silent-jumps: ratio"] > 0.0
    assert bad["ekf-unanchored: late roll deg over 10"] > 0.0
    # the check's ratio is the fault grid's, run on its own with the same options
    grid = F.run_faults(cached_preset("smoke", 0).dataset, ("evo-only", "magnetic-only", "ekf"),
                        ("evo-silent-jumps",), workers=1, configs={"ekf": _SESSION9_EKF})
    ratio = grid.cell("evo-silent-jumps", "ekf")["translation_ratio"]
    assert bad["evo-silent-jumps: ratio"] == pytest.approx(
        ratio - F.SMOKE_RATIOS["ekf", "evo-silent-jumps"] - F.SMOKE_MARGIN, rel=1e-12)
    with pytest.raises(ConfigError, match="configs"):
        F.run_faults(cached_preset("smoke", 0).dataset, ("ekf",), ("evo-silent-jumps",),
                     workers=1, configs={"ukf": {}})


def test_the_choice_keeps_the_registered_unless_confirmed(monkeypatch) -> None:
    """The confirmation's registered numbers equal the tuner's own score of the registered fit
    on the confirmation seed (two paths); the rule keeps the registered configuration unless
    the candidate is better and confirmed."""
    import evaluation.tuning as tuning
    from evaluation.datasets import cached_preset
    from fusionlab.registry import make_method

    plan = tuning.TunePlan(methods=("ekf",), preset="smoke", checks=False,
                           confirm_on=(("smoke", 1),))
    with pytest.raises(ConfigError, match="search's own"):
        tuning.TunePlan(preset="smoke", seed=1, confirm_on=(("smoke", 1),))
    from evaluation.study import FINAL_SEEDS

    with pytest.raises(ConfigError, match="final seed"):
        tuning.TunePlan(confirm_on=(("benchmark", FINAL_SEEDS[0]),))
    c = tuning.confirm("ekf", {"evo_noise_scale": 5.0}, plan)
    ds = cached_preset("smoke", 1).dataset
    val = ds.parts("paper", "validation")
    t, r = tuning.validation_error(make_method("ekf").fit(ds.parts("paper", "train")), val)
    (one,) = c["datasets"]
    assert one["registered"]["val_trans_rmse_mm"] == pytest.approx(t, rel=1e-12)
    assert one["registered"]["val_rot_rmse_deg"] == pytest.approx(r, rel=1e-12)
    assert c["n_recordings"] == len(val) and 0.0 < c["wilcoxon_p_less"] <= 1.0
    assert c["confirmed"] == (one["candidate"]["value"] < one["registered"]["value"]
                              and c["wilcoxon_p_less"] < plan.alpha)

    def summary(value: float, params: dict) -> dict:
        return {"registered": {"value": 5.0},
                "best": {"number": 3, "value": value, "params": params}}

    worse = tuning.select("ekf", summary(6.0, {"evo_noise_scale": 5.0}), plan)
    assert worse["choice"] == "registered" and "not better" in worse["reason"]
    same = tuning.select("ekf", summary(4.0, {"evo_noise_scale": 1.0}), plan)
    assert same["choice"] == "registered" and "is the registered" in same["reason"]
    assert tuning.select("ekf", {"registered": {"value": 5.0}, "best": None}, plan)[
        "choice"] == "registered"
    free = tuning.TunePlan(methods=("ekf",), preset="smoke", checks=False, confirm_on=())
    assert tuning.select("ekf", summary(4.0, {"evo_noise_scale": 5.0}), free)["adopt"]
    for verdict in (True, False):
        monkeypatch.setattr(tuning, "confirm", lambda *a, v=verdict, **k: {
            "confirmed": v, "wilcoxon_p_less": 0.01 if v else 0.4,
            "datasets": [{"preset": "smoke", "seed": 1, "better": v}]})
        sel = tuning.select("ekf", summary(4.0, {"evo_noise_scale": 5.0}), plan)
        assert sel["adopt"] is verdict and sel["choice"] == ("candidate" if verdict
                                                             else "registered")


def test_a_checked_search_tells_the_sampler_and_chooses_among_passing_trials(tmp_path) -> None:
    from evaluation.tuning import TunePlan, run_tuning, write_tuning_report

    plan = TunePlan(methods=("graph-batch",), trials=2, preset="smoke",
                    confirm_on=(("smoke", 1),))
    d = run_tuning(plan, tmp_path / "journal")
    m = d["methods"]["graph-batch"]
    assert (tmp_path / "journal" / "graph-batch-smoke-seed0-paper-w1-checked.jsonl").exists()
    assert m["checked"] and all("checks" in t["user_attrs"] for t in m["trials"])
    passing = [t for t in m["trials"] if all(v <= 0 for v in t["user_attrs"]["checks"].values())]
    assert m["n_passing"] == len(passing)
    if passing:
        assert m["best"]["value"] == min(t["value"] for t in passing)
    assert all(v <= 0 for v in m["registered"]["checks"].values())
    sel = m["selection"]
    assert sel["registered_passes"] is True and sel["choice"] in ("registered", "candidate")
    text = write_tuning_report(d, tmp_path / "out").read_text()
    assert "## The choice" in text and "development checks" in text
