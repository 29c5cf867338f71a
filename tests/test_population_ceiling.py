"""The personalization ceiling (protocol.ceiling, `tahsc population ceiling`): ideal fields
through the real episode loop, own path against Subject 0's, at spread 0 nothing to gain,
ceiling.csv's columns, and bad input refused before anything is written."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from tahsc.protocol.ceiling import (
    CEILING_COLUMNS,
    PathField,
    ceiling_table,
    mean_path,
    population_subject,
    write_ceiling,
)
from tahsc.protocol.schema import load_protocol, shipped_protocol
from tahsc.protocol.study import simulated_subject
from tahsc.rig.demos import Demo, DemoSet, DemoStyle
from tahsc.rig.simulated_subject import Population, SubjectTraits
from tahsc.study.cli import main


def _protocol(tmp_path, extra: str = "", name: str = "tiny"):
    text = shipped_protocol("quick").read_text()
    text = text.replace('name = "quick"', f'name = "{name}"')
    text = text.replace("duration_scale = 1.0", "duration_scale = 0.6")
    path = tmp_path / f"{name}.toml"
    path.write_text(text + extra)
    return load_protocol(path), path


def test_mean_path_and_the_field_follow_the_demonstrations() -> None:
    line = np.stack([np.linspace(0, 100, 50), np.zeros(50), np.zeros(50)], axis=1)
    bent = line + np.array([0.0, 10.0, 0.0])
    ds = DemoSet([Demo(line, line, 1), Demo(bent, bent, 1), Demo(line[::-1], line[::-1], -1)])
    path = mean_path(ds, 1, n=11)
    np.testing.assert_allclose(path[:, 1], 5.0)
    np.testing.assert_allclose(path[:, 0], np.linspace(0, 100, 11))
    field = PathField.from_demos(ds)
    np.testing.assert_allclose(field.action(1, np.array([40.0, 30.0, 0.0])), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(field.action(-1, np.array([40.0, 0.0, 0.0])), [-1.0, 0.0, 0.0])


def test_own_field_beats_no_assistance_and_subject_zeros_field(tmp_path) -> None:
    protocol, _ = _protocol(tmp_path)
    table = ceiling_table(protocol, 2, 1.0, seed=3, epochs=1)
    assert list(table.columns) == list(CEILING_COLUMNS)
    assert list(table["subject"]) == ["S01", "S02"]
    assert (table["own_field_s"] < table["none_s"]).all()
    assert (table["own_field_s"] <= table["subject0_field_s"]).all()
    np.testing.assert_allclose(table["personal_gain_s"], table["subject0_field_s"] - table["own_field_s"])


def test_at_spread_zero_there_is_nothing_personal_to_gain(tmp_path) -> None:
    protocol, _ = _protocol(tmp_path)
    table = ceiling_table(protocol, 2, 0.0, seed=3, epochs=1)
    assert (table["spread"] == 0.0).all()
    assert (table["own_field_s"] < table["none_s"]).all()  # assistance still helps
    assert np.abs(table["personal_gain_s"]).max() < 0.05, table


def test_twins_of_someone_unlike_subject_zero_gain_from_their_own_field(tmp_path) -> None:
    """At spread 0 around a centre with another route and stiffening, every subject is that
    person's twin: Subject 0's field suits none of them."""
    protocol, _ = _protocol(tmp_path)
    centre = SubjectTraits(index=0, style=DemoStyle(side_mm=-30.0, back_side_mm=45.0), stiffening=1.5)
    table = ceiling_table(protocol, 2, 0.0, seed=1, epochs=1, around=(centre,))
    assert (table["personal_gain_s"] > 0.2).all(), table


def test_the_ceiling_runs_the_protocols_episode_settings(tmp_path) -> None:
    protocol, _ = _protocol(tmp_path, "\n[hyperparameters.episode]\ntime_limit_s = 0.3\n", name="short")
    table = ceiling_table(protocol, 1, 1.0, epochs=1)
    # every episode stops at the protocol's time limit: an epoch is two of them
    assert table.loc[0, "none_s"] == pytest.approx(0.6, abs=0.011)


def test_cli_prints_the_table_and_writes_csv_and_figure(tmp_path, capsys) -> None:
    _, path = _protocol(tmp_path)
    out = tmp_path / "ceiling"
    assert (
        main(
            [
                "population",
                "ceiling",
                "--protocol",
                str(path),
                "--subjects",
                "1",
                "--spread",
                "0.5",
                "--epochs",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    printed = capsys.readouterr().out
    assert "S01" in printed and "personal gain" in printed
    csv = pd.read_csv(out / "ceiling.csv")
    assert list(csv.columns) == list(CEILING_COLUMNS) and len(csv) == 1
    assert csv.loc[0, "spread"] == 0.5
    assert (out / "ceiling.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args, message",
    [
        (["--subjects", "0"], "--subjects must be at least 1"),
        (["--spread", "-0.5"], "--spread must be 0 or more"),
        (["--protocol", "no-such-protocol"], "no shipped protocol 'no-such-protocol'"),
        (["--protocol", "missing/p.toml"], "protocol file missing/p.toml does not exist"),
        (["--epochs", "0"], "--epochs must be at least 1"),
        (["--population-from", "no/such/dir"], "fitted subjects"),
    ],
)
def test_cli_refuses_bad_input_saying_what_to_do_and_writes_nothing(tmp_path, capsys, args, message) -> None:
    out = tmp_path / "never"
    assert main(["population", "ceiling", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tahsc: error: ") and message in err and "Traceback" not in err
    assert not out.exists()


def test_ceiling_table_refuses_bad_arguments(tmp_path) -> None:
    protocol, _ = _protocol(tmp_path)
    with pytest.raises(ValueError, match="at least 1 subject"):
        ceiling_table(protocol, 0, 1.0)
    with pytest.raises(ValueError, match="spread must be a number >= 0"):
        ceiling_table(protocol, 1, -1.0)


def test_write_ceiling_keeps_exactly_the_documented_columns(tmp_path) -> None:
    table = pd.DataFrame(
        [
            {
                "subject": "S01",
                "spread": 1.0,
                "none_s": 4.0,
                "subject0_field_s": 3.5,
                "own_field_s": 3.0,
                "personal_gain_s": 0.5,
            }
        ]
    )
    csv, png = write_ceiling(table, tmp_path / "x")
    assert csv.read_text().splitlines()[0] == ",".join(CEILING_COLUMNS)
    assert png.exists()


def test_the_ceilings_subjects_are_the_simulated_studys_subjects() -> None:
    """protocol.ceiling builds subjects as protocol.study does (traits, demo seed, simulator)."""
    protocol = load_protocol(shipped_protocol("quick"))
    for code, index in (("S00", 0), ("S03", 3)):
        ours = population_subject(protocol, Population(seed=5), index)
        study = simulated_subject(protocol, 5, code)
        assert ours.traits == study.traits and ours.seed == study.seed
        assert ours.sim == study.sim and ours.duration_scale == study.duration_scale
