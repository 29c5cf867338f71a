"""A whole simulated study: Subject 0 trains policy-zero, then every other simulated subject goes
through the four stages, one after another, each with their own traits; crash-safe and resumable
from the store alone (plus a small plan file naming the subjects). The simulated subjects drive
the simulator, or (`rig="emulated"`) the emulated real-time rig, in wall time.

    info = create_simulated_study("runs/pilot", shipped_protocol("quick"), n_subjects=2)
    summary = run_simulated_study("runs/pilot")        # also what `tahsc study resume` calls

`make_participant` / `make_rig_participant` build the engine's participant for one subject code
(the app's runner uses them too).
"""

from __future__ import annotations

import importlib
import json
import re
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from tahsc.files import atomic_write
from tahsc.protocol.engine import EngineStatus, EpisodeRecord, SubjectEngine
from tahsc.protocol.engine_state import EngineState
from tahsc.protocol.participant import Participant, SimulatedParticipant
from tahsc.protocol.plan import (
    ROLE_POLICY_ZERO,
    ROLE_SUBJECT,
    counterbalance_rows,
    plan_for,
    plan_slots,
    policy_zero_candidate,
    role_of,
    subject_index,
    subject_plan,
)
from tahsc.protocol.schema import Protocol, ProtocolError, load_protocol, parse_protocol
from tahsc.protocol.seeds import derive_seed
from tahsc.rig.assembly import RigConfig, RigParticipant
from tahsc.rig.assembly import participant as rig_participant
from tahsc.rig.simulated_subject import DEFAULT_SPREAD, Population, SimulatedSubject, SubjectTraits
from tahsc.subjects import NotFoundError, Store, open_store
from tahsc.vocabulary import RigKind

PLAN_FORMAT = "tahsc-simulated-study/1"
STUDY_RIGS = (RigKind.SIMULATOR, RigKind.EMULATED)
"""Where a simulated study's subjects run: the simulator, or the emulated real-time rig."""
Progress = Callable[[str, EpisodeRecord | None, int, int], None]
"""progress(subject, record, slots done in the study, slots in the study)."""


@dataclass(frozen=True)
class StudySummary:
    """Where one simulated study stands after `run_simulated_study`."""

    study: str
    subjects: list[str]
    """Subject 0, then the simulated subjects, in run order."""
    statuses: dict[str, EngineStatus]
    """Each subject's engine status after the run (subjects after an unfinished one: absent)."""
    rig: RigKind
    complete: bool
    """Every subject finished their plan."""
    policy_zero: str | None
    """The study's policy-zero id (None until Subject 0 has trained it)."""
    wall_s: float
    """How long this run took."""


def plan_file(data_dir: str | Path, study: str) -> Path:
    return Path(data_dir) / f"simulated-study-{study}.json"


def subject_codes(protocol: Protocol, n_subjects: int) -> list[str]:
    """Subject 0 (policy_zero.subject), then S01, S02, ... (skipping Subject 0's code)."""
    codes = [protocol.policy_zero.subject]
    k = 1
    while len(codes) < n_subjects + 1:
        code = f"S{k:02d}"
        if code not in codes:
            codes.append(code)
        k += 1
    return codes


def protocol_spread(protocol: Protocol) -> float:
    """The population spread a protocol's simulated subjects are drawn with (`[simulation]
    spread`, default rig.simulated_subject.DEFAULT_SPREAD)."""
    spread = protocol.simulation.spread
    return DEFAULT_SPREAD if spread is None else float(spread)


def population(protocol: Protocol, study_seed: int, around: tuple[SubjectTraits, ...] = ()) -> Population:
    """The study's simulated population: seeded by the study seed, the protocol's spread, drawn
    around Subject 0 or around fitted subjects (`around`)."""
    return Population(int(study_seed), protocol_spread(protocol), tuple(around))


def simulated_subject(
    protocol: Protocol, study_seed: int, code: str, around: tuple[SubjectTraits, ...] = ()
) -> SimulatedSubject:
    """The simulated subject behind `code`: `population(protocol, study_seed, around)`'s traits
    for the subject index; their demonstrations seeded from the study seed and the index."""
    index = subject_index(code)
    return SimulatedSubject(
        population(protocol, study_seed, around).traits(index),
        seed=derive_seed(study_seed, index, "demos"),
        sim=protocol.sim_config(),
        duration_scale=protocol.simulation.duration_scale,
    )


def make_participant(
    protocol: Protocol, study_seed: int, code: str, *, around: tuple[SubjectTraits, ...] = ()
) -> SimulatedParticipant:
    """The simulated subject behind `code` on the simulator (`around`: the fitted subjects the
    population is drawn around, as the study's plan file records them)."""
    return SimulatedParticipant(
        simulated_subject(protocol, study_seed, code, around),
        rig_seed=derive_seed(study_seed, subject_index(code), "rig"),
        camera_seed=_camera_seed(protocol, study_seed, code),
    )


def plan_around(plan: dict[str, Any]) -> tuple[SubjectTraits, ...]:
    """The fitted subjects a simulated study's population is drawn around (its plan file's
    `around`; empty: around Subject 0)."""
    return tuple(SubjectTraits.from_dict(d) for d in plan.get("around") or ())


def load_population_from(directory: str | Path) -> tuple[SubjectTraits, ...]:
    """The fitted subjects in `directory` (`tahsc subject fit`'s output), read with
    protocol.fit.load_fitted."""
    try:
        fit = importlib.import_module("tahsc.protocol.fit")
    except ImportError:
        raise RuntimeError(
            "drawing a population around fitted subjects (--population-from) needs "
            "the subject fit (protocol/fit.py, `tahsc subject fit`), which this "
            "installation does not have"
        ) from None
    traits = tuple(fit.load_fitted(directory))
    if not traits:
        raise ValueError(f"{directory}: holds no fitted subjects; fit some with `tahsc subject fit`")
    return traits


def with_spread(text: str, spread: float, source: str = "<protocol>") -> str:
    """The protocol TOML `text` with `[simulation] spread` set to `spread` (a line in its
    `[simulation]` table, added or replaced; the table is added when missing). The study stores
    this text, so whatever reads the study's protocol sees the spread it ran with."""
    if isinstance(spread, bool) or not isinstance(spread, (int, float)) or not spread >= 0:
        raise ValueError(
            f"--spread must be a number >= 0 (0 = every subject is Subject 0's twin, "
            f"{DEFAULT_SPREAD:g} = the documented population), got {spread!r}"
        )
    line = f"spread = {float(spread)!r}  # set when the study was created (--spread)"
    lines = text.splitlines()
    head = next((i for i, ln in enumerate(lines) if re.fullmatch(r"\s*\[simulation\]\s*(#.*)?", ln)), None)
    if head is None:
        out = text.rstrip("\n") + f"\n\n[simulation]\n{line}\n"
    else:
        end = next((i for i in range(head + 1, len(lines)) if re.match(r"\s*\[", lines[i])), len(lines))
        body = [ln for ln in lines[head + 1 : end] if not re.match(r"\s*spread\s*=", ln)]
        out = "\n".join(lines[: head + 1] + [line] + body + lines[end:]) + "\n"
    try:
        got = parse_protocol(out, source).simulation.spread
    except ProtocolError as e:
        raise ValueError(
            f"{source}: cannot set its spread ({e}); set [simulation] spread in the file instead"
        ) from None
    if got != float(spread):
        raise ValueError(
            f"{source}: cannot set its spread (the file sets it in a form this "
            "command does not edit); set [simulation] spread in the file instead"
        )
    return out


def _camera_seed(protocol: Protocol, study_seed: int, code: str) -> int | None:
    """The synthetic scene camera's seed (the camera task source), or None (no camera)."""
    if protocol.task.source != "camera":
        return None
    return derive_seed(study_seed, subject_index(code), "camera")


def make_rig_participant(
    protocol: Protocol,
    study_seed: int,
    code: str,
    config: RigConfig | None = None,
    *,
    around: tuple[SubjectTraits, ...] = (),
) -> RigParticipant:
    """The subject behind `code` at the real-time rig `config` (default: the emulated rig).

    On the emulated rig with the simulated master, the subject is the same simulated subject
    `make_participant` gives (traits, demonstrations), in wall time; at the real rig it is the
    person at the Touch. The recording episodes use the protocol's episode settings
    (time limit, teleoperation map), as the engine's episodes do."""
    config = config or RigConfig()
    simulated = config.simulated_master  # the simulated user is the only one with traits here
    return rig_participant(
        config,
        episode=protocol.train_config().episode,
        subject=simulated_subject(protocol, study_seed, code, around) if simulated else None,
        rig_seed=derive_seed(study_seed, subject_index(code), "rig"),
        n_intended=protocol.familiarization.demos_per_direction,
        synthetic_camera_seed=_camera_seed(protocol, study_seed, code),
    )


@dataclass(frozen=True)
class StudyRequest:
    """A new simulated study, checked: what `create_simulated_study` writes once it is open."""

    data_dir: Path
    protocol_path: Path
    protocol: Protocol
    text: str
    """The protocol text the study stores (with `spread` written in when one was given)."""
    name: str
    seed: int
    rig: RigKind
    codes: list[str]
    population_from: Path | None
    around: tuple[SubjectTraits, ...]


def check_simulated_study(
    data_dir: str | Path,
    protocol_path: str | Path,
    n_subjects: int,
    *,
    seed: int | None = None,
    study: str | None = None,
    rig: str = RigKind.SIMULATOR,
    spread: float | None = None,
    population_from: str | Path | None = None,
) -> StudyRequest:
    """Everything `create_simulated_study` checks before it writes, without writing: a bad
    protocol file, subject count, seed, rig or fitted population is refused here, so a caller
    can check before it opens (and so creates) a store."""
    if isinstance(n_subjects, bool) or not isinstance(n_subjects, int) or n_subjects < 0:
        raise ValueError(f"the number of subjects must be an integer >= 0, got {n_subjects!r}")
    kind = RigKind.parse(rig) if isinstance(rig, str) else rig
    if kind not in STUDY_RIGS:
        raise ValueError(f"a simulated study runs on one of {', '.join(STUDY_RIGS)}, not {rig!r}")
    if kind != RigKind.SIMULATOR:
        problems = RigConfig(kind=kind).problems()
        if problems:
            raise RuntimeError(f"the {kind} rig cannot run here: {'; '.join(problems)}")
    text_path = Path(protocol_path)
    protocol = load_protocol(text_path)
    text = text_path.read_text(encoding="utf-8")
    if spread is not None:
        text = with_spread(text, spread, text_path.name)
        protocol = parse_protocol(text, text_path.name)
    name = study or protocol.name
    seed = protocol.seed if seed is None else int(seed)
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    if plan_file(data_dir, name).exists():
        raise ValueError(
            f"{data_dir} already holds the simulated study {name!r}; continue it "
            f"with `tahsc study resume --data {data_dir}` or pick another --data"
        )
    around = () if population_from is None else tuple(load_population_from(population_from))
    return StudyRequest(
        Path(data_dir),
        text_path,
        protocol,
        text,
        name,
        seed,
        kind,
        subject_codes(protocol, n_subjects),
        None if population_from is None else Path(population_from),
        around,
    )


def create_simulated_study(
    data_dir: str | Path,
    protocol_path: str | Path,
    n_subjects: int,
    *,
    seed: int | None = None,
    study: str | None = None,
    rig: str = RigKind.SIMULATOR,
    spread: float | None = None,
    population_from: str | Path | None = None,
    store: Store | None = None,
) -> dict[str, Any]:
    """Register a simulated study in `data_dir`: the protocol (validated first, by
    `check_simulated_study`: a bad file writes nothing), its seed, Subject 0 and `n_subjects`
    more, and the rig they run on (`sim`, or `emulated`: the emulated real-time rig). `spread`
    (None: the protocol's `[simulation] spread`) is written into the protocol the study stores;
    `population_from`: a directory of fitted subjects (`tahsc subject fit`) the population is
    drawn around, recorded in the plan. `store`: the store of `data_dir` the caller has open
    (`subjects.open_store`, e.g. with the rows on PostgreSQL); otherwise the SQLite store in
    `data_dir` is opened.
    Returns the plan (also saved as `simulated-study-<name>.json` next to the database): the
    subject codes, the spread, and per subject their counterbalancing rows and policy-zero
    candidate."""
    r = check_simulated_study(
        data_dir,
        protocol_path,
        n_subjects,
        seed=seed,
        study=study,
        rig=rig,
        spread=spread,
        population_from=population_from,
    )
    with _store_of(data_dir, store) as store:
        store.add_study(r.name, r.text, r.seed, exist_ok=True)
        plan: dict[str, Any] = {
            "format": PLAN_FORMAT,
            "study": r.name,
            "seed": r.seed,
            "subjects": r.codes,
            "protocol_file": str(r.protocol_path),
            "created_at": datetime.now(UTC).isoformat(),
        }
        if r.rig != RigKind.SIMULATOR:  # a plan without "rig" runs on the simulator
            plan["rig"] = r.rig.value
        plan["spread"] = protocol_spread(r.protocol)
        if r.around:
            plan["population_from"] = str(r.population_from)
            plan["around"] = [t.to_dict() for t in r.around]
        plan["policy_zero_seeds"] = r.protocol.policy_zero.seeds
        plan["assignments"] = subject_assignments(r.protocol, r.seed, r.codes)
        atomic_write(plan_file(data_dir, r.name), json.dumps(plan, indent=2).encode())
        _add_missing_subjects(store, r.name, r.codes)
    return plan


def subject_assignments(protocol: Protocol, seed: int, codes: list[str]) -> dict[str, dict[str, Any]]:
    """What each subject of a study is assigned, as the plan file records it: their Williams row
    per counterbalanced test stage (`counterbalance_rows`, the row index of
    protocol.plan.williams_rows; the session records the resulting `condition_order`) and the
    policy-zero candidate they meet (`policy_zero_candidate`, 0..K-1; Subject 0 trains them)."""
    out: dict[str, dict[str, Any]] = {}
    for code in codes:
        index = subject_index(code)
        if role_of(protocol, code) == ROLE_POLICY_ZERO:
            out[code] = {"role": ROLE_POLICY_ZERO, "trains_candidates": protocol.policy_zero.seeds}
            continue
        plan = subject_plan(protocol, ROLE_SUBJECT, index, seed)
        out[code] = {
            "role": ROLE_SUBJECT,
            "counterbalance_rows": counterbalance_rows(protocol, ROLE_SUBJECT, index, seed),
            "post_order": [b["condition"] for s in plan if s["stage"] == "post" for b in s["blocks"]],
            "policy_zero_candidate": policy_zero_candidate(protocol, index, seed),
        }
    return out


def simulated_studies(data_dir: str | Path) -> list[dict[str, Any]]:
    """The plans of the simulated studies in `data_dir`."""
    out = []
    for path in sorted(Path(data_dir).glob("simulated-study-*.json")):
        plan = json.loads(path.read_text())
        if plan.get("format") != PLAN_FORMAT:
            raise ValueError(f"{path}: not a {PLAN_FORMAT} file")
        out.append(plan)
    return out


def study_progress(store: Store, study: str, codes: list[str]) -> tuple[int, int]:
    """(episode slots done, slots planned) over the study's subjects."""
    protocol = parse_protocol(store.get_study(study)["protocol_toml"], f"study {study!r}")
    seed = int(store.get_study(study)["seed"])
    done = total = 0
    for code in codes:
        n = len(plan_slots(plan_for(protocol, code, seed)))
        total += n
        try:
            sessions = [s for s in store.list_sessions(code, study=study) if s["status"] != "aborted"]
        except NotFoundError:
            sessions = []
        if sessions:
            last = sessions[-1]
            state = EngineState.read_stored(last["engine_state"], f"session {last['id']} of {code}")
            done += 0 if state is None else min(state.cursor, n)
    return done, total


def run_simulated_study(
    data_dir: str | Path,
    *,
    study: str | None = None,
    progress: Progress | None = None,
    should_stop: Callable[[], bool] | None = None,
    spread: float | None = None,
    population_from: str | Path | None = None,
    store: Store | None = None,
) -> list[StudySummary]:
    """Run (or continue) every simulated study in `data_dir` (or the one named) to its end:
    each subject's session is opened, or resumed where it stopped (sessions whose process died
    are reclaimed). A study runs with the spread and population it was created with; `spread`
    and `population_from`, when given, must be those (a check, so a resume never mixes two
    populations). `store`: the store of `data_dir` the caller already has open (then this
    process reads and writes through one store, e.g. with its backups); otherwise one is opened.
    Returns one summary per study."""
    plans = [p for p in simulated_studies(data_dir) if study is None or p["study"] == study]
    if not plans:
        raise FileNotFoundError(
            f"no simulated study{'' if study is None else ' ' + repr(study)} "
            f"in {data_dir}; create one with `tahsc study run --simulated`"
        )
    for plan in plans:
        _check_same_population(plan, spread, population_from)
    with _store_of(data_dir, store) as opened:
        return [_run_one(opened, plan, progress, should_stop) for plan in plans]


def _check_same_population(plan: dict[str, Any], spread: float | None, population_from: str | Path | None) -> None:
    name = plan["study"]
    recorded = float(plan.get("spread", DEFAULT_SPREAD))
    if spread is not None and float(spread) != recorded:
        raise ValueError(
            f"simulated study {name!r} was created with spread {recorded:g}, not "
            f"{float(spread):g}; a study keeps its population: create a new study "
            "(another --data) for another spread"
        )
    if population_from is not None:
        around = [t.to_dict() for t in load_population_from(population_from)]
        if json.loads(json.dumps(around)) != json.loads(json.dumps(plan.get("around") or [])):
            raise ValueError(
                f"simulated study {name!r} was not created around the fitted subjects "
                f"in {population_from}; a study keeps its population: create a new "
                "study (another --data) for another population"
            )


def _run_one(
    store: Store, plan: dict[str, Any], progress: Progress | None, should_stop: Callable[[], bool] | None
) -> StudySummary:
    name, codes = plan["study"], list(plan["subjects"])
    row = store.get_study(name)
    protocol = parse_protocol(row["protocol_toml"], f"study {name!r} protocol")
    _add_missing_subjects(store, name, codes)
    done, total = study_progress(store, name, codes)
    if progress is not None:
        progress("", None, done, total)
    t0 = time.perf_counter()
    statuses: dict[str, EngineStatus] = {}
    try:
        rig = RigKind.parse(plan.get("rig", RigKind.SIMULATOR))
    except ValueError:
        rig = None
    if rig not in STUDY_RIGS:
        raise ValueError(f"simulated study {name!r}: unknown rig {plan.get('rig')!r} in its plan file")
    around = plan_around(plan)
    for code in codes:
        if rig == RigKind.SIMULATOR:
            participant: Participant = make_participant(protocol, int(row["seed"]), code, around=around)
        else:
            participant = make_rig_participant(protocol, int(row["seed"]), code, RigConfig(kind=rig), around=around)
        engine = SubjectEngine(store, name, code, participant)

        def on_episode(record: EpisodeRecord, code: str = code) -> None:
            nonlocal done
            if not record.repeated:
                done += 1
            if progress is not None:
                progress(code, record, done, total)

        try:
            if engine.start() != "finished":
                engine.run(on_episode=on_episode, should_stop=should_stop)
        finally:
            participant.close()  # the rig: force off, arm force-stopped and disconnected
        statuses[code] = engine.status
        if engine.status != "finished":
            break
    return StudySummary(
        study=name,
        subjects=codes,
        statuses=statuses,
        rig=rig,
        complete=all(statuses.get(c) == "finished" for c in codes),
        policy_zero=store.policy_zero(name),
        wall_s=time.perf_counter() - t0,
    )


@contextmanager
def _store_of(data_dir: str | Path, store: Store | None) -> Iterator[Store]:
    """`store` when the caller has the store of `data_dir` open, else that store opened (the
    SQLite file, or the database $TAHSC_DB_URL names: `subjects.open_store`) and closed after."""
    if store is not None:
        yield store
        return
    with open_store(data_dir) as opened:
        yield opened


def _add_missing_subjects(store: Store, study: str, codes: list[str]) -> None:
    have = {s["code"] for s in store.list_subjects(study)}
    for code in codes:
        if code not in have:
            store.add_subject(study, code)


__all__ = [
    "ProtocolError",
    "STUDY_RIGS",
    "StudySummary",
    "create_simulated_study",
    "load_population_from",
    "make_participant",
    "make_rig_participant",
    "plan_around",
    "plan_file",
    "population",
    "protocol_spread",
    "run_simulated_study",
    "simulated_studies",
    "simulated_subject",
    "study_progress",
    "subject_assignments",
    "subject_codes",
    "with_spread",
]
