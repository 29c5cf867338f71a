"""The fitted twin (protocol.fit, `tahsc subject fit`): known traits recovered from simulated
recordings, the twin check telling a right twin from a wrong one, and the command on a real
simulated study's store (refusals write nothing)."""

from __future__ import annotations

import itertools
import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from protocol_kit import protocol_toml

from tahsc.protocol.fit import (
    FIT_FORMAT,
    MIN_UNASSISTED_EPISODES,
    Recordings,
    fit_path,
    fit_traits,
    load_fit,
    load_fitted,
    read_recordings,
    simulate_recordings,
    twin_check,
)
from tahsc.protocol.fit import main as fit_main
from tahsc.protocol.schema import parse_protocol
from tahsc.protocol.study import create_simulated_study, plan_around, run_simulated_study, simulated_subject
from tahsc.rig.simulated_subject import Population, SubjectTraits
from tahsc.study.cli import main as tahsc
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table, samples_table


# The paper's stages, few epochs: S00 records 6 unassisted episodes (too few to fit), every other
# subject 14 (familiarization 3 epochs, pre and post none 2 epochs each).
def _protocol_text(scale: float = 0.5, training: int = 1) -> str:
    """The fit's study: three familiarization epochs of four demos per direction, two epochs per
    test block, `training` training epochs (tested at the last), episodes at `scale`."""
    return protocol_toml(
        "fitstudy",
        5,
        fam_epochs=3,
        demos_per_direction=4,
        calibration_episodes=1,
        small_networks=True,
        duration_scale=scale,
        stages=(
            ("pre", "counterbalanced", (("none", 2, 0), ("policy-zero", 2, 0))),
            ("training", None, (("own", training, training),)),
            ("post", "counterbalanced", (("none", 2, 0), ("own", 2, 0))),
        ),
    )


# ---- recovery without a store --------------------------------------------------------------------
# The fit's model is the simulated user's own (rig/sim.py), so what is left is noise: a trait with
# a standard error must come out within 4 of them (a 1-in-15000 miss per trait for a correct fit;
# the seeds are fixed, so the test is deterministic). speed_floor and the demos' tremor have no
# standard error: they are read off thousands of samples, so 0.02 and 25 %.
SE_TOLERANCE = 4.0


def _values(t: SubjectTraits) -> dict[str, float]:
    d = t.to_dict()
    out = {k: float(v) for k, v in d.items() if k not in ("index", "style")}
    out.update({f"style.{k}": float(v) for k, v in d["style"].items()})
    return out


@pytest.fixture(scope="module")
def simulated() -> list[tuple[SubjectTraits, Recordings]]:
    # 20 training epochs: the post-test sits ~40 episodes later, where practice has built up
    protocol = parse_protocol(_protocol_text(scale=1.0, training=20))
    population = Population(seed=11)
    return [(population.traits(i), simulate_recordings(population.traits(i), protocol, seed=11)) for i in (1, 2)]


def test_known_traits_recovered_within_their_standard_errors(simulated):
    for truth, rec in simulated:
        fit, episodes = fit_traits(rec, index=truth.index)
        true, got, se = _values(truth), _values(fit.traits), fit.standard_errors
        for trait, s in se.items():
            if s is not None and trait != "practice_episodes":
                assert abs(got[trait] - true[trait]) <= SE_TOLERANCE * s, (
                    truth.index,
                    trait,
                    got[trait],
                    true[trait],
                    s,
                )
        # the gains themselves, not only within their (small) errors: within 3 %
        for trait in ("k_u", "k_s", "tremor_mm_s"):
            assert got[trait] == pytest.approx(true[trait], rel=0.03), (truth.index, trait)
        assert got["style.speed_floor"] == pytest.approx(true["style.speed_floor"], abs=0.02)
        assert got["style.tremor_mm"] == pytest.approx(true["style.tremor_mm"], rel=0.25)
        # how fast practice builds up shows only in the curve's bend, which 20 training epochs do
        # not reach: the count keeps Subject 0's value, and the fit says so ...
        assert fit.traits.practice_episodes == SubjectTraits(index=0, style=truth.style).practice_episodes
        assert any("practice_episodes not identified" in n for n in fit.notes)
        # ... while the free-motion gain k_u(n) k_s over the practice counts the episodes covered
        # is right within 1 %
        n = np.arange(0, max(r.episodes_done for r in rec.unassisted) + 1)
        k_true = np.array([truth.k_u_after(i) * truth.k_s for i in n])
        k_fit = np.array([fit.traits.k_u_after(i) * fit.traits.k_s for i in n])
        assert np.max(np.abs(k_fit / k_true - 1.0)) < 0.01
        assert fit.velocity_r2 > 0.5
        assert fit.traits.index == truth.index
        assert len(episodes) == len(rec.unassisted)


def test_without_any_force_k_s_keeps_subject0s_value_and_the_fit_says_so(simulated):
    truth, rec = simulated[0]
    fit, _ = fit_traits(replace(rec, assisted=()))
    assert fit.traits.k_s == SubjectTraits(index=0, style=truth.style).k_s
    assert any("k_s and stiffening not identified" in n for n in fit.notes)
    # what unassisted motion does identify, the product k_u k_s, is still right
    assert fit.traits.k_u * fit.traits.k_s == pytest.approx(truth.k_u * truth.k_s, rel=0.03)


def test_too_few_unassisted_episodes_refused(simulated):
    _, rec = simulated[0]
    short = replace(rec, unassisted=rec.unassisted[: MIN_UNASSISTED_EPISODES - 1])
    with pytest.raises(
        ValueError, match=f"{MIN_UNASSISTED_EPISODES - 1} unassisted episodes.*at least {MIN_UNASSISTED_EPISODES}"
    ):
        fit_traits(short)


def test_twin_check_tells_the_fitted_twin_from_a_slower_one(simulated):
    truth, rec = simulated[1]
    fit, _ = fit_traits(rec, index=truth.index)
    good = twin_check(fit.traits, rec, replicates=4, seed=1)
    slow = twin_check(replace(fit.traits, k_u=0.7 * fit.traits.k_u), rec, replicates=4, seed=1)
    assert good.ks_p > 0.05
    assert abs(good.twin_mean_s - good.recorded_mean_s) < 0.1 * good.recorded_mean_s
    assert slow.ks_p < 0.001 and slow.twin_mean_s > 1.2 * slow.recorded_mean_s
    assert good.recorded_epochs == len(rec.unassisted) // 2
    assert good.twin_epochs == 4 * good.recorded_epochs


def test_recovery_entry_point_refuses_no_subjects(capsys):
    assert fit_main(["recovery", "--subjects", "0", "--out", "unused"]) == 2
    assert "number of subjects must be >= 1" in capsys.readouterr().err


# ---- the command on a simulated study's store --------------------------------------------------
@pytest.fixture(scope="module")
def study_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("fit")
    path = root / "fitstudy.toml"
    path.write_text(_protocol_text())
    data = root / "data"
    create_simulated_study(data, path, 1)
    run_simulated_study(data)
    return data


def _store_snapshot(data: Path) -> tuple:
    with Store.open(data) as store:
        e = episodes_table(store)
        return len(e), int(e["episode_id"].sum()), len(samples_table(store, e["episode_id"]))


def test_subject_fit_writes_the_fit_and_only_the_fit(study_dir, capsys):
    before = _store_snapshot(study_dir)
    assert (
        tahsc(["subject", "fit", "--data", str(study_dir), "--study", "fitstudy", "--code", "S01", "--replicates", "2"])
        == 0
    )
    out = capsys.readouterr().out
    assert "twin check" in out and "wrote" in out
    path = fit_path(study_dir, "fitstudy", "S01")
    raw = json.loads(path.read_text())
    assert raw["format"] == FIT_FORMAT and raw["subject"] == "S01" and raw["code_version"]
    fit = load_fit(path)
    assert _store_snapshot(study_dir) == before  # the store was only read
    with Store.open(study_dir) as store:
        e = episodes_table(store, "fitstudy")
        state = store.get_engine_state(store.list_sessions("S01", study="fitstudy")[0]["id"])
    truth = SubjectTraits.from_dict(state["participant"]["traits"])
    mine = e[(e["subject"] == "S01") & (e["condition"] == "none") & (e["outcome"] != "failed")]
    assert list(fit.unassisted_episodes) == mine["episode_id"].tolist()
    assert len(fit.unassisted_episodes) == 14
    assert fit.demos == (state["demos"]["path"],)
    # the product k_u k_s (what free motion shows) and the tremor, from 14 short episodes
    assert fit.traits.k_u * fit.traits.k_s == pytest.approx(truth.k_u * truth.k_s, rel=0.03)
    assert fit.traits.tremor_mm_s == pytest.approx(truth.tremor_mm_s, rel=0.05)
    # recorded at duration_scale 0.5, the trait is the subject's own pace
    se = fit.standard_errors["style.duration_s"]
    assert abs(fit.traits.style.duration_s - truth.style.duration_s) <= SE_TOLERANCE * se
    assert fit.twin.recorded_epochs == 7 and fit.twin.twin_epochs == 14


def test_practice_counts_are_the_engines(study_dir):
    with Store.open(study_dir) as store:
        rec, _ = read_recordings(store, "fitstudy", "S01")
        for r in rec.unassisted + rec.assisted:
            assert r.episodes_done == store.get_episode(r.episode_id)["info"]["episodes_done"]
    assert rec.assisted and all(np.any(r.force_n != 0.0) for r in rec.assisted)


def test_population_drawn_around_the_fitted_subject(study_dir):
    if not fit_path(study_dir, "fitstudy", "S01").exists():
        assert (
            tahsc(
                [
                    "subject",
                    "fit",
                    "--data",
                    str(study_dir),
                    "--study",
                    "fitstudy",
                    "--code",
                    "S01",
                    "--replicates",
                    "1",
                ]
            )
            == 0
        )
    fitted = load_fitted(study_dir)
    assert fitted == (load_fit(fit_path(study_dir, "fitstudy", "S01")).traits,)
    assert load_fitted(study_dir / "fits" / "fitstudy") == fitted
    twin = Population(seed=3, spread=0.0, around=fitted).traits(1)
    assert twin.k_u == pytest.approx(fitted[0].k_u) and twin.style == fitted[0].style
    # a new simulated study drawn around the fit (--population-from): at spread 0 its S01 and S02
    # are the fitted twin, renumbered
    new = study_dir.parent / "around"
    plan = create_simulated_study(new, study_dir.parent / "fitstudy.toml", 2, spread=0.0, population_from=study_dir)
    assert plan["around"] == [fitted[0].to_dict()]
    with Store.open(new) as store:  # the protocol as the study stores it: with spread 0
        protocol = parse_protocol(store.get_study(plan["study"])["protocol_toml"])
    for code in ("S01", "S02"):
        drawn = simulated_subject(protocol, plan["seed"], code, plan_around(plan)).traits
        assert replace(drawn, index=fitted[0].index) == fitted[0]


@pytest.mark.parametrize(
    "argv, message",
    [
        (
            ["--study", "fitstudy", "--code", "S00"],
            "has 6 unassisted episodes.*at least 8: their protocol records no more",
        ),
        (["--study", "nostudy", "--code", "S01"], "no study 'nostudy'.*studies there: fitstudy"),
        (["--study", "fitstudy", "--code", "S07"], "no subject 'S07' in study 'fitstudy' \\(subjects: S00, S01\\)"),
    ],
)
def test_refusals_say_what_to_do_and_write_nothing(study_dir, tmp_path, capsys, argv, message):
    fits_before = sorted(p.name for p in (study_dir / "fits").rglob("*")) if (study_dir / "fits").exists() else []
    assert tahsc(["subject", "fit", "--data", str(study_dir), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tahsc: error: ")
    assert re.search(message, err), err
    assert "Traceback" not in err
    fits_after = sorted(p.name for p in (study_dir / "fits").rglob("*")) if (study_dir / "fits").exists() else []
    assert fits_after == fits_before


def test_unfinished_or_unstarted_session_refused_saying_run_it(tmp_path, capsys):
    (tmp_path / "p.toml").write_text(_protocol_text())
    create_simulated_study(tmp_path / "data", tmp_path / "p.toml", 1)
    steps = itertools.count()
    run_simulated_study(tmp_path / "data", should_stop=lambda: next(steps) > 600)  # S00 pauses
    for code, state in (("S00", "session is not finished"), ("S01", "session has not started")):
        assert tahsc(["subject", "fit", "--data", str(tmp_path / "data"), "--study", "fitstudy", "--code", code]) == 2
        err = capsys.readouterr().err
        assert f"their {state}: run it to its end (tahsc study resume, or the app)" in err, err
    assert not (tmp_path / "data" / "fits").exists()


def test_no_store_refused_and_not_created(tmp_path, capsys):
    assert tahsc(["subject", "fit", "--data", str(tmp_path / "none"), "--study", "s", "--code", "S01"]) == 2
    assert "does not exist; nothing was created" in capsys.readouterr().err
    assert not (tmp_path / "none").exists()
    (tmp_path / "empty").mkdir()
    assert tahsc(["subject", "fit", "--data", str(tmp_path / "empty"), "--study", "s", "--code", "S01"]) == 2
    assert "holds no study store" in capsys.readouterr().err
    assert list((tmp_path / "empty").iterdir()) == []


def test_load_fitted_refuses_empty_and_damaged(tmp_path):
    with pytest.raises(FileNotFoundError, match="tahsc subject fit"):
        load_fitted(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such directory"):
        load_fitted(tmp_path / "missing")
    bad = tmp_path / "fits" / "s" / "S01.json"
    bad.parent.mkdir(parents=True)
    bad.write_text(json.dumps({"format": FIT_FORMAT, "traits": {"k_u": 1.0}}))
    with pytest.raises(ValueError, match=f"{bad}: damaged subject fit file"):
        load_fitted(tmp_path)
