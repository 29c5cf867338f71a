"""A simulated study whose rows are on PostgreSQL, through the command line (docs/store.md,
"Where the rows live"): `tahsc study run --db postgresql://...` records every episode on the
server, the files stay in --data, and `tahsc study status`, `export`, `report` and `resume` read
it back by --db or by $TAHSC_DB_URL. Runs when TAHSC_TEST_PG_URL names a server (`.ci/run` and
`make test-postgres` start a throwaway local one); skipped otherwise."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from protocol_kit import PG_ADMIN_URL, rig_micro_protocol
from sqlalchemy.engine import make_url

from tahsc.protocol.plan import plan_for, plan_slots
from tahsc.protocol.schema import parse_protocol
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table

pytestmark = pytest.mark.skipif(
    not PG_ADMIN_URL, reason="set TAHSC_TEST_PG_URL (make test-postgres starts a local server)"
)

ROOT = Path(__file__).resolve().parents[1]
TAHSC = str(Path(sys.executable).with_name("tahsc"))
MICRO = rig_micro_protocol("pgmicro", 3)


def tahsc(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k != "TAHSC_DB_URL"}
    return subprocess.run(
        [TAHSC, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=900,
        env={**base, "OMP_NUM_THREADS": "1", **(env or {})},
    )


def test_study_run_export_report_resume_on_postgresql(pg_url: str, tmp_path: Path) -> None:
    # the URL as a person writes it: postgresql://, no driver named (psycopg is chosen)
    plain = make_url(pg_url).set(drivername="postgresql").render_as_string(hide_password=False)
    proto = tmp_path / "micro.toml"
    proto.write_text(MICRO)
    data = tmp_path / "data"
    run = tahsc(
        "study",
        "run",
        "--simulated",
        "--subjects",
        "1",
        "--protocol",
        str(proto),
        "--data",
        str(data),
        "--db",
        plain,
        "--quiet",
    )
    assert run.returncode == 0, run.stderr
    assert "study pgmicro" in run.stdout and "complete" in run.stdout
    assert not (data / "study.sqlite").exists()  # the rows are on the server
    assert (data / "simulated-study-pgmicro.json").is_file()  # the plan and files: in --data
    assert any((data / "policies").rglob("*.pt"))
    assert not (data / "backups").exists()  # no SQLite backup of a server's rows

    with Store(url=pg_url, data_dir=data) as store:
        episodes = episodes_table(store, "pgmicro")
        assert episodes["subject"].drop_duplicates().tolist() == ["S00", "S01"]
        protocol = parse_protocol(store.get_study("pgmicro")["protocol_toml"])
        for code in ("S00", "S01"):  # every planned slot recorded once (failed ones repeated)
            done = episodes[(episodes.subject == code) & (episodes.outcome != "failed")]
            assert len(done) == len(plan_slots(plan_for(protocol, code, 3)))
        assert store.policy_zero("pgmicro") is not None

    status = tahsc("study", "status", "--data", str(data), "--db", plain)
    assert status.returncode == 0, status.stderr
    assert "S00" in status.stdout and "S01" in status.stdout and "finished" in status.stdout

    out = tmp_path / "csv"  # by $TAHSC_DB_URL this time
    export = tahsc("export", "--data", str(data), "--out", str(out), env={"TAHSC_DB_URL": plain})
    assert export.returncode == 0, export.stderr
    exported = pd.read_csv(out / "episodes.csv")
    assert exported["episode_id"].tolist() == episodes["episode_id"].tolist()

    report = tahsc("report", "--data", str(data), "--out", str(tmp_path / "report"), "--db", plain)
    assert report.returncode == 0, report.stderr
    assert (tmp_path / "report" / "report.html").is_file()

    again = tahsc("study", "resume", "--data", str(data), "--db", plain, "--quiet")
    assert again.returncode == 0, again.stderr
    assert "complete" in again.stdout  # nothing left to run; nothing recorded twice
    with Store(url=pg_url, data_dir=data) as store:
        assert len(episodes_table(store, "pgmicro")) == len(episodes)
