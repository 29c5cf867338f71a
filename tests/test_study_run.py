"""`tahsc study run / resume`, `tahsc export`, `tahsc demo`: a simulated study end to end through
the command line, and SIGKILL at random moments followed by resume, which must end in the same
complete study with no completed episode lost or duplicated."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
from protocol_kit import KEY, tiny_protocol

from tahsc.protocol.plan import ROLE_POLICY_ZERO, ROLE_SUBJECT, plan_slots, subject_index, subject_plan
from tahsc.protocol.schema import parse_protocol
from tahsc.protocol.study import plan_file
from tahsc.subjects import Store
from tahsc.subjects.errors import StoreMissingError
from tahsc.subjects.tables import episodes_table, samples_table

ROOT = Path(__file__).resolve().parents[1]
TAHSC = str(Path(sys.executable).with_name("tahsc"))
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}

TINY = tiny_protocol(5)


def tahsc(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([TAHSC, *args], capture_output=True, text=True, cwd=ROOT, env=ENV, timeout=timeout)


def expected_slots(codes: list[str]) -> dict[tuple, str]:
    """(subject, stage, block, epoch, phase, episode) -> condition, from the protocol."""
    protocol = parse_protocol(TINY)
    out = {}
    for code in codes:
        role = ROLE_POLICY_ZERO if code == "S00" else ROLE_SUBJECT
        for s in plan_slots(subject_plan(protocol, role, subject_index(code), protocol.seed)):
            out[(code, *s.key)] = s.condition
    return out


def run_args(data: Path, proto: Path) -> list[str]:
    """`tahsc study run` of the tiny protocol's simulated study: Subject 0 and 2 subjects."""
    return ["study", "run", "--simulated", "--subjects", "2", "--data", str(data), "--protocol", str(proto), "--quiet"]


def episodes_so_far(data: Path) -> int:
    """Completed episodes of a study being run beside this reader: 0 while its store is not
    there yet (or is the empty file the run is just creating)."""
    try:
        return len(completed(data))
    except StoreMissingError:
        return 0


def completed(data: Path) -> pd.DataFrame:
    with Store.open(data, read_only=True) as store:  # a reader only: a run may be writing beside it
        e = episodes_table(store)
    return e[e.outcome != "failed"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, float]:
    """An uninterrupted study through the CLI: Subject 0 and 2 subjects."""
    tmp = tmp_path_factory.mktemp("study")
    proto = tmp / "tiny.toml"
    proto.write_text(TINY)
    t0 = time.perf_counter()
    r = tahsc(*run_args(tmp / "ref", proto))
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    assert "complete" in r.stdout
    return tmp / "ref", proto, wall


def test_a_simulated_study_runs_end_to_end(reference: tuple[Path, Path, float]) -> None:
    data, _, _ = reference
    codes = ["S00", "S01", "S02"]
    store = Store.open(data)
    e = episodes_table(store)
    done = e[e.outcome != "failed"]
    want = expected_slots(codes)
    got = {tuple(r[k] for k in KEY): r.condition for _, r in done.iterrows()}
    assert got == want  # every planned episode, with its condition, exactly once
    assert not done.duplicated(KEY).any()
    stages = done.groupby("subject").stage.agg(set).to_dict()
    assert stages["S00"] == {"familiarization", "training"}
    assert stages["S01"] == stages["S02"] == {"familiarization", "pre", "training", "post"}
    assert all(s["status"] == "finished" for s in store.list_sessions()) and len(store.list_sessions()) == 3

    samples = samples_table(store)
    counts = samples.groupby("episode_id").size()
    assert set(counts.index) == set(e.episode_id[e.duration_s > 0])
    for _, r in e.iterrows():  # every sample of every episode, the return is their sum
        if r.duration_s > 0:
            assert counts[r.episode_id] == round(r.duration_s / 0.01)
            assert samples.reward[samples.episode_id == r.episode_id].sum() == pytest.approx(r.reward)

    pz = store.policy_zero("tiny")
    policies = {p["subject"]: p for p in store.list_policies()}
    assert sorted(policies) == codes and len(store.list_policies()) == 3
    assert policies["S00"]["id"] == pz and policies["S00"]["is_policy_zero"]
    for code in codes:
        p = policies[code]
        train = done[(done.subject == code) & (done.stage == "training") & (done.phase == "train")]
        assert sorted(p["trained_on_episode_ids"]) == sorted(train.episode_id)
        assert p["parent_id"] is None
        own = done[(done.subject == code) & (done.condition == "own") & (done.stage == "post")]
        assert set(own.policy_id) <= {p["id"]}
    assert set(done.policy_id[done.condition == "policy-zero"]) == {pz}
    assert set(done.policy_id[done.condition == "none"]) == {""}

    orders = {s["subject"]: s["condition_order"] for s in store.list_sessions()}
    assert orders["S01"] != orders["S02"]  # counterbalanced
    for code in ("S01", "S02"):
        pre = done[(done.subject == code) & (done.stage == "pre")].sort_values("block")
        assert list(dict.fromkeys(pre.condition)) == orders[code][:2]

    # the practice effect is a function of the episodes done, whatever the condition
    for code in codes:
        infos = [store.get_episode(int(i))["info"] for i in done.episode_id[done.subject == code]]
        ks = [(i["episodes_done"], i["k_u"]) for i in infos]
        assert all(b[1] > a[1] for a, b in zip(ks, ks[1:])) and [k[0] for k in ks] == list(range(len(ks)))
    store.close()


def test_export_writes_the_tidy_tables(reference: tuple[Path, Path, float], tmp_path: Path) -> None:
    data, _, _ = reference
    r = tahsc("export", "--data", str(data), "--out", str(tmp_path / "csv"))
    assert r.returncode == 0, r.stderr
    episodes = pd.read_csv(tmp_path / "csv" / "episodes.csv")
    samples = pd.read_csv(tmp_path / "csv" / "samples.csv")
    with Store.open(data) as store:
        assert len(episodes) == len(episodes_table(store))
        assert len(samples) == len(samples_table(store))
    assert {"subject", "stage", "condition", "x_mm_s", "policy_id"} <= set(episodes.columns)
    r = tahsc("export", "--data", str(data), "--out", str(tmp_path / "bids"), "--format", "bids")
    try:
        import tahsc.analysis.bids as _bids  # noqa: F401
    except ModuleNotFoundError:
        assert r.returncode == 2 and "analysis.bids" in r.stderr
    else:
        assert r.returncode == 0, r.stderr
        assert (tmp_path / "bids" / "dataset_description.json").exists()
    r = tahsc("export", "--data", str(tmp_path / "nothing"), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "does not exist; nothing was created" in r.stderr, r.stderr
    assert not (tmp_path / "nothing").exists() and not (tmp_path / "x").exists()


def test_sigkill_at_random_moments_then_resume_loses_and_duplicates_nothing(
    reference: tuple[Path, Path, float], tmp_path: Path
) -> None:
    """Three SIGKILLs, each at a random moment after a random number of completed episodes (a
    moment set by the study's progress, read from the store, not by the wall clock: on a loaded
    machine a delay scaled from the reference run's wall time missed the study), each followed
    by resume; then the study must be the uninterrupted one."""
    ref, proto, _ = reference
    data = tmp_path / "killed"
    total = len(expected_slots(["S00", "S01", "S02"]))
    rng = random.Random(20240611)
    # three distinct targets, the last a few episodes short of the end (the kill comes up to
    # 0.3 s after the poll sees the target, and a poll takes a while on a loaded machine)
    for target in sorted(rng.sample(range(1, total - 4), 3)):
        resume = plan_file(data, "tiny").exists()
        args = ["study", "resume", "--data", str(data), "--quiet"] if resume else run_args(data, proto)
        done = len(completed(data)) if resume else 0
        p = subprocess.Popen([TAHSC, *args], cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 600
        try:
            while p.poll() is None and time.monotonic() < deadline:
                if episodes_so_far(data) >= target:
                    break
                time.sleep(0.05)
            assert p.poll() is None, (f"the run ended before episode {target} of {total}", p.stderr.read()[-3000:])
            assert time.monotonic() < deadline, f"episode {target} of {total} not reached in 600 s"
            time.sleep(rng.uniform(0.0, 0.3))  # into the next episode, or its commit
        finally:
            p.send_signal(signal.SIGKILL)
            p.wait(30)
        assert done <= len(completed(data)) < total  # killed in the middle of the study
    r = tahsc("study", "resume", "--data", str(data), "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "complete" in r.stdout

    got, want = completed(data), completed(ref)
    assert not got.duplicated(KEY).any()
    assert len(got) == total
    a = got.set_index(KEY)[["condition", "reward", "duration_s", "outcome"]].sort_index()
    b = want.set_index(KEY)[["condition", "reward", "duration_s", "outcome"]].sort_index()
    pd.testing.assert_frame_equal(a, b, check_exact=True)  # same episodes as uninterrupted
    with Store.open(data) as store:
        assert len(store.list_policies()) == 3
        assert store.policy_zero("tiny") == {p["subject"]: p["id"] for p in store.list_policies()}["S00"]
        assert [s["status"] for s in store.list_sessions()] == ["finished"] * 3


# The interrupted run: `tahsc study run` itself (study.cli.main), with the simulator held in the
# middle of S01's fourth episode until the signal comes, so that the episode is in flight when it
# does whatever the scheduler does (a poll for "S01 is under way" raced a loaded machine's run).
HELD_RUN = r"""
import sys, time
import tahsc.protocol.participant as participant
import tahsc.rig.sim as sim
from tahsc.study.cli import main

first_seed, hold = [], {"armed": False, "ticks": 0}
before = participant.SimulatedParticipant.before_episode

def before_episode(self, rig, episodes_done):
    first_seed[:1] = first_seed[:1] or [self.subject.seed]   # Subject 0 runs first
    hold["armed"] = self.subject.seed != first_seed[0] and episodes_done == 3
    return before(self, rig, episodes_done)

tick = sim.SimClock.tick

def held_tick(self):
    tick(self)
    if hold["armed"]:
        hold["ticks"] += 1
        if hold["ticks"] == 20:  # 0.2 s into the episode
            print("HELD", flush=True)
            time.sleep(600)

participant.SimulatedParticipant.before_episode = before_episode
sim.SimClock.tick = held_tick
sys.exit(main(sys.argv[1:]))
"""


def test_ctrl_c_discards_the_episode_in_flight_says_how_to_resume_and_exits_130(
    reference: tuple[Path, Path, float], tmp_path: Path
) -> None:
    ref, proto, _ = reference
    data = tmp_path / "interrupted"
    p = subprocess.Popen(
        [sys.executable, "-c", HELD_RUN, *run_args(data, proto)],
        cwd=ROOT,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # Ctrl-C as at a terminal: a job started in the background by a shell without job control
        # (a CI script's `cmd &`) inherits SIGINT ignored, and then Python installs no handler
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    line = p.stdout.readline().strip()  # the child sleeps 600 s at most, so this returns
    assert line == "HELD", (line, p.stderr.read()[-3000:] if p.poll() is not None else "")
    with Store.open(data, read_only=True) as store:  # S01 is under way, 3 episodes in
        assert (episodes_table(store).subject == "S01").sum() == 3
    before = len(completed(data))
    p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        raise AssertionError(f"no exit within 120 s of the signal; its stderr: {err[-3000:]}") from None
    assert p.returncode == 130, (out, err)
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert f"Continue with: tahsc study resume --data {data}" in err
    assert "discarded" in err
    with Store.open(data, read_only=True) as store:
        # nothing half-recorded: every episode kept is whole, the session is paused, not running
        assert [s["status"] for s in store.list_sessions()] == ["finished", "paused"]
        e = episodes_table(store)
        counts = samples_table(store).groupby("episode_id").size()
        assert all(counts[r.episode_id] == round(r.duration_s / 0.01) for _, r in e.iterrows() if r.duration_s > 0)
    assert len(completed(data)) >= before
    r = tahsc("study", "resume", "--data", str(data), "--quiet")
    assert r.returncode == 0 and "complete" in r.stdout, r.stderr[-3000:]
    got, want = completed(data), completed(ref)
    a = got.set_index(KEY)[["condition", "reward", "duration_s", "outcome"]].sort_index()
    b = want.set_index(KEY)[["condition", "reward", "duration_s", "outcome"]].sort_index()
    pd.testing.assert_frame_equal(a, b, check_exact=True)  # as if never interrupted


def test_demo_runs_end_to_end_into_data_export_and_report(reference: tuple[Path, Path, float], tmp_path: Path) -> None:
    _, proto, _ = reference
    out = tmp_path / "demo"
    r = tahsc("demo", "--out", str(out), "--protocol", str(proto), "--subjects", "1", "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / "data" / "study.sqlite").exists()
    episodes = pd.read_csv(out / "export" / "episodes.csv")
    assert set(episodes.subject) == {"S00", "S01"}
    try:
        import tahsc.analysis.report as _report  # noqa: F401
    except ModuleNotFoundError:
        assert "no report" in r.stdout
    else:
        assert (out / "report" / "report.html").exists() and "report:" in r.stdout
        # the summary says what it ran and lists every output
        summary = r.stdout[r.stdout.index("demo done in") :]
        assert "Subject 0 (S00) and 1 simulated subject (S01) on the simulator" in summary
        for name in (
            "study.sqlite",
            "backups/",
            "episodes.csv",
            "samples.csv",
            "questionnaires.csv",
            "report.html",
            "report.pdf",
            "stats.csv",
            "figures/",
        ):
            assert name in summary, name


def test_report_command_writes_the_report_of_the_stored_study(
    reference: tuple[Path, Path, float], tmp_path: Path
) -> None:
    data, _, _ = reference
    out = tmp_path / "report"
    r = tahsc("report", "--data", str(data), "--out", str(out))
    assert r.returncode == 0, r.stderr
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "S01" in html
    assert (out / "report.pdf").read_bytes()[:4] == b"%PDF"
    stats = pd.read_csv(out / "stats.csv")
    assert {"measure", "scope", "contrast", "test", "p", "p_adj", "n_a", "n_b"} <= set(stats.columns)
    with Store.open(data) as store:
        n_policies = len(store.list_policies())
    for p in Path(data).glob("policies/*/*.pt"):
        assert p.stem in html or n_policies == 0  # the policy ids (and checksums) are listed
    r = tahsc("report", "--data", str(tmp_path / "nope"), "--out", str(tmp_path / "r2"))
    assert r.returncode == 2 and "does not exist" in r.stderr
