"""The tidy tables everything downstream reads (columns exactly as in docs/data-tables.md):
`episodes_table`, `samples_table`, `questionnaires_table`, and `export_csv` that writes them."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import pandas as pd
from sqlalchemy import select

from . import schema as t
from .records import TLX_SUBSCALES, iso_utc
from .samples import SAMPLE_COLUMNS
from .store import Store

EPISODE_COLUMNS: dict[str, str] = {
    "study": "study name",
    "subject": "pseudonymous subject code (S00 trains policy-zero)",
    "session": "session number of that subject (1-based)",
    "stage": "familiarization, pre, training or post",
    "block": "block index within the stage (0-based)",
    "condition": "none, policy-zero or own",
    "epoch": "epoch index within the block (1-based); one epoch = two episodes",
    "phase": "train (exploration + learning) or test (no noise, no learning)",
    "episode": "episode index within the epoch (0 or 1)",
    "episode_id": "unique id of the episode in the store",
    "direction": "+1 initial point -> goal, -1 back",
    "outcome": "successful, unsuccessful or failed (failed episodes are repeated, kept, flagged)",
    "timeout": "the episode hit the time limit",
    "duration_s": "episode duration, s",
    "reward": "the episode's return (sum of step rewards incl. terminal)",
    "mean_speed": "mean haptic tip speed, mm/s",
    "mean_force": "mean assistive force magnitude, N",
    "policy_id": "id of the policy that produced the force (empty for none)",
    "x_mm_s": "the subject's calibrated reward threshold x, mm/s",
    "started_at": "ISO 8601 UTC timestamp",
    "task_image": "the episode's first camera frame (PNG, path relative to the data directory); "
    "empty for the given task source",
}
SAMPLE_COLUMN_DOCS: dict[str, str] = {
    "episode_id": "joins to episodes",
    "step": "0-based control step index",
    "time_s": "time since episode start, s",
    **{f"haptic_{a}_mm": f"haptic tip position p_H, {a}, mm" for a in "xyz"},
    **{f"haptic_v{a}_mm_s": f"haptic tip velocity v_H, {a}, mm/s" for a in "xyz"},
    **{f"force_{a}_n": f"assistive force f_H as rendered (after limiting), {a}, N" for a in "xyz"},
    **{f"manip_{a}_mm": f"manipulator tip position p_M, {a}, mm" for a in "xyz"},
    "reward": "step reward r_F (the last step carries the terminal +10/-10)",
}
QUESTIONNAIRE_COLUMNS: dict[str, str] = {
    "subject": "pseudonymous subject code",
    "stage": "familiarization, pre, training or post",
    "condition": "none, policy-zero or own",
    **{k: f"NASA-TLX {k} subscale, 0-100" for k in TLX_SUBSCALES},
    "raw_tlx": "raw TLX: mean of the six subscales, 0-100",
}

DECLINED_COLUMNS: dict[str, str] = {
    "subject": "pseudonymous subject code",
    "stage": "pre or post (the test block whose NASA-TLX was declined)",
    "condition": "none, policy-zero or own",
    "reason": "why, as the operator noted it (may be empty)",
    "declined_at": "ISO 8601 UTC timestamp",
}

_INT_EPISODE = ("session", "block", "epoch", "episode", "episode_id", "direction")
_FLOAT_EPISODE = ("duration_s", "reward", "mean_speed", "mean_force", "x_mm_s")
_CHUNK = 500  # episode ids per IN (...) query: well under SQLite's bound-parameter limit


def episodes_table(store: Store, study: str | None = None) -> pd.DataFrame:
    """One row per stored episode (failed ones included, flagged by `outcome`), ordered by
    study, subject, session and episode id; columns `EPISODE_COLUMNS`."""
    e, s, sub, st = t.episodes, t.sessions, t.subjects, t.studies
    query = (
        select(
            st.c.name.label("study"),
            sub.c.code.label("subject"),
            s.c.number.label("session"),
            e.c.stage,
            e.c.block,
            e.c.condition,
            e.c.epoch,
            e.c.phase,
            e.c.episode,
            e.c.id.label("episode_id"),
            e.c.direction,
            e.c.outcome,
            e.c.timeout,
            e.c.duration_s,
            e.c.reward,
            e.c.mean_speed_mm_s.label("mean_speed"),
            e.c.mean_force_n.label("mean_force"),
            e.c.policy_id,
            e.c.x_mm_s,
            e.c.started_at,
            e.c.first_frame_path.label("task_image"),
        )
        .join(s, e.c.session_id == s.c.id)
        .join(sub, s.c.subject_id == sub.c.id)
        .join(st, sub.c.study_id == st.c.id)
        .order_by(st.c.name, sub.c.code, s.c.number, e.c.id)
    )
    if study is not None:
        query = query.where(st.c.name == study)
    with store._read() as conn:
        rows = [tuple(r) for r in conn.execute(query)]
    df = pd.DataFrame.from_records(rows, columns=list(EPISODE_COLUMNS))
    df["policy_id"] = df["policy_id"].fillna("").astype(str)
    df["task_image"] = df["task_image"].fillna("").astype(str)
    df["started_at"] = [iso_utc(v) for v in df["started_at"]]
    df["timeout"] = df["timeout"].astype(bool)
    for col in _INT_EPISODE:
        df[col] = df[col].astype("int64")
    for col in _FLOAT_EPISODE:
        df[col] = df[col].astype("float64")
    for col in ("study", "subject", "stage", "condition", "phase", "outcome"):
        df[col] = df[col].astype(str)
    return df


def _chunks(ids: list[int]) -> Iterator[list[int]]:
    for i in range(0, len(ids), _CHUNK):
        yield ids[i : i + _CHUNK]


def samples_table(store: Store, episode_ids: Iterable[int] | None = None) -> pd.DataFrame:
    """One row per control step of the given episodes (all if None), ordered by episode id and
    step; columns `SAMPLE_COLUMNS`."""
    cols = [t.samples.c[name] for name in SAMPLE_COLUMNS]
    order = (t.samples.c.episode_id, t.samples.c.step)
    frames: list[pd.DataFrame] = []
    with store._read() as conn:
        if episode_ids is None:
            batches: list[Any] = [select(*cols).order_by(*order)]
        else:
            ids = sorted({int(i) for i in episode_ids})
            batches = [select(*cols).where(t.samples.c.episode_id.in_(c)).order_by(*order) for c in _chunks(ids)]
        for query in batches:
            frames.append(
                pd.DataFrame.from_records([tuple(r) for r in conn.execute(query)], columns=list(SAMPLE_COLUMNS))
            )
    df = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(SAMPLE_COLUMNS))
    df = df.astype({"episode_id": "int64", "step": "int64", **{c: "float64" for c in SAMPLE_COLUMNS[2:]}})
    return df


def questionnaires_table(store: Store, study: str | None = None) -> pd.DataFrame:
    """One row per subject, stage and condition; the six raw NASA-TLX subscales and `raw_tlx`."""
    q, sub, st = t.questionnaires, t.subjects, t.studies
    query = (
        select(sub.c.code.label("subject"), q.c.stage, q.c.condition, *(q.c[k] for k in TLX_SUBSCALES))
        .join(sub, q.c.subject_id == sub.c.id)
        .join(st, sub.c.study_id == st.c.id)
        .order_by(st.c.name, sub.c.code, q.c.stage, q.c.condition)
    )
    if study is not None:
        query = query.where(st.c.name == study)
    with store._read() as conn:
        rows = [tuple(r) for r in conn.execute(query)]
    df = pd.DataFrame.from_records(rows, columns=list(QUESTIONNAIRE_COLUMNS)[:-1])
    for k in TLX_SUBSCALES:
        df[k] = df[k].astype("float64")
    df["raw_tlx"] = df[list(TLX_SUBSCALES)].mean(axis=1).astype("float64")
    return df


def declined_questionnaires_table(store: Store, study: str | None = None) -> pd.DataFrame:
    """One row per NASA-TLX a subject declined (recorded as declined, never as scores)."""
    rows = [
        {
            "subject": d["subject"],
            "stage": d["stage"],
            "condition": d["condition"],
            "reason": d["reason"] or "",
            "declined_at": iso_utc(d["declined_at"]),
        }
        for d in store.list_declined_questionnaires(study)
    ]
    return pd.DataFrame(rows, columns=list(DECLINED_COLUMNS))


def export_csv(
    store: Store, out_dir: str | os.PathLike[str], *, study: str | None = None, sidecars: bool = True
) -> dict[str, Path]:
    """Write `episodes.csv`, `samples.csv` (the samples of those episodes),
    `questionnaires.csv` and `questionnaires_declined.csv` to `out_dir`, each with a JSON sidecar of column descriptions and units
    unless `sidecars=False`. Returns the paths written, keyed by table name."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    episodes = episodes_table(store, study)
    written = {
        "episodes": out / "episodes.csv",
        "samples": out / "samples.csv",
        "questionnaires": out / "questionnaires.csv",
        "questionnaires_declined": out / "questionnaires_declined.csv",
    }
    episodes.to_csv(written["episodes"], index=False)
    questionnaires_table(store, study).to_csv(written["questionnaires"], index=False)
    declined_questionnaires_table(store, study).to_csv(written["questionnaires_declined"], index=False)
    ids = episodes["episode_id"].tolist()
    samples_path = written["samples"]
    # Chunked so a large study is never held in memory at once.
    samples_table(store, []).to_csv(samples_path, index=False)
    for chunk in _chunks(ids):
        samples_table(store, chunk).to_csv(samples_path, mode="a", header=False, index=False)
    if sidecars:
        for name, docs in (
            ("episodes", EPISODE_COLUMNS),
            ("samples", SAMPLE_COLUMN_DOCS),
            ("questionnaires", QUESTIONNAIRE_COLUMNS),
            ("questionnaires_declined", DECLINED_COLUMNS),
        ):
            sidecar = out / f"{name}.json"
            sidecar.write_text(json.dumps({"columns": docs}, indent=2) + "\n")
            written[f"{name}_sidecar"] = sidecar
    return written
