"""The embedded study store: studies, pseudonymous subjects, sessions, episodes with their
per-step samples, NASA-TLX questionnaires, policies and checkpoints.

    store = Store.open("runs/pilot")                # runs/pilot/study.sqlite, WAL
    store = Store(url="postgresql+psycopg://lab@db/tahsc", data_dir="/srv/tahsc")

Sessions and checkpoints are in `subjects.sessions`, policies in `subjects.policies`, the tidy
tables for analysis in `subjects.tables`.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from typing import Any

import numpy as np
import pandas as pd
from sqlalchemy import Connection, insert, select, update

from tahsc.files import sha256_hex

from . import records
from . import schema as t
from .codes import next_subject_code, validate_subject_code
from .db import AnyRow, inserted_id, json_dict
from .errors import NotFoundError
from .policies import PolicyMethods
from .records import (
    CONDITIONS,
    HANDEDNESS,
    SEXES,
    STAGES,
    choice,
    episode_fields,
    integer,
    study_name,
    tlx_scores,
    to_utc,
    utc_now,
)
from .samples import SAMPLE_COLUMNS, insert_samples_sql, sample_rows
from .sessions import SessionMethods
from .withdraw import WithdrawMethods

__all__ = ["Store"]


class Store(SessionMethods, PolicyMethods, WithdrawMethods):
    """The study store. Open with `Store.open(data_dir)` (SQLite) or `Store(url=..., data_dir=...)`.

    Safe to open from several processes at once (SQLite in WAL mode: readers never block the
    writer; writers queue for `busy_timeout_s`).
    """

    # ---- studies -----------------------------------------------------------------------------
    def add_study(self, name: str, protocol_toml: str, seed: int, *, exist_ok: bool = False) -> str:
        """Register a study with its protocol (TOML text, hashed) and seed; returns its name.

        With `exist_ok`, re-adding the same name with the same protocol and seed is a no-op; a
        different protocol or seed under an existing name is always refused."""
        name = study_name(name)
        if not isinstance(protocol_toml, str):
            raise ValueError("protocol_toml must be the protocol file's text")
        seed = integer(seed, "seed")
        digest = sha256_hex(protocol_toml.encode("utf-8"))
        with self._write() as conn:
            row = conn.execute(select(t.studies).where(t.studies.c.name == name)).first()
            if row is not None:
                if exist_ok and row.protocol_sha256 == digest and row.seed == seed:
                    return name
                raise ValueError(
                    f"study {name!r} already exists (protocol sha256 {row.protocol_sha256[:12]}..., "
                    f"seed {row.seed}); pick a new name for a changed protocol or seed"
                )
            conn.execute(
                insert(t.studies).values(
                    name=name, protocol_toml=protocol_toml, protocol_sha256=digest, seed=seed, created_at=utc_now()
                )
            )
        return name

    def get_study(self, name: str) -> dict[str, Any]:
        with self._read() as conn:
            return dict(self._study_row(conn, name)._mapping)

    def list_studies(self) -> list[dict[str, Any]]:
        with self._read() as conn:
            return [dict(r._mapping) for r in conn.execute(select(t.studies).order_by(t.studies.c.id))]

    # ---- subjects ----------------------------------------------------------------------------
    def add_subject(
        self,
        study: str,
        code: str | None = None,
        *,
        age_band: str | None = None,
        handedness: str | None = None,
        sex: str | None = None,
        consent_at: datetime | str | None = None,
    ) -> str:
        """Add a subject to `study`; returns the code (generated `S01`, `S02`, ... if None).

        Codes are pseudonyms: user-entered ones must match `SUBJECT_CODE_RULE`. `age_band` is a
        band ('25-29', '65+'), `handedness` one of left/right/ambidextrous, `sex` one of
        female/male/other/undisclosed; all optional (simulated subjects have none)."""
        band = records.age_band(age_band)
        hand = None if handedness is None else choice(handedness, HANDEDNESS, "handedness")
        sx = None if sex is None else choice(sex, SEXES, "sex")
        consent = None if consent_at is None else to_utc(consent_at, "consent_at")
        if code is not None:
            validate_subject_code(code)
        with self._write() as conn:
            study_row = self._study_row(conn, study)
            taken = set(conn.execute(select(t.subjects.c.code).where(t.subjects.c.study_id == study_row.id)).scalars())
            withdrawn = self._withdrawn(conn, study_row.id)
            if code is None:
                code = next_subject_code(taken | withdrawn)
            elif code in taken:
                raise ValueError(f"subject {code!r} already exists in study {study!r}")
            elif code in withdrawn:
                raise ValueError(
                    f"subject code {code!r} belonged to a subject of study {study!r} who withdrew "
                    "consent; a withdrawn code is never reused: pick another code"
                )
            conn.execute(
                insert(t.subjects).values(
                    code=code,
                    study_id=study_row.id,
                    age_band=band,
                    handedness=hand,
                    sex=sx,
                    consent_at=consent,
                    created_at=utc_now(),
                )
            )
        return code

    def get_subject(self, code: str, *, study: str | None = None) -> dict[str, Any]:
        """The subject's columns plus `study` (name)."""
        with self._read() as conn:
            return dict(self._subject_row(conn, code, study)._mapping)

    def list_subjects(self, study: str | None = None) -> list[dict[str, Any]]:
        with self._read() as conn:
            query = (
                select(*t.subjects.c, t.studies.c.name.label("study"))
                .join(t.studies, t.subjects.c.study_id == t.studies.c.id)
                .order_by(t.subjects.c.study_id, t.subjects.c.code)
            )
            if study is not None:
                query = query.where(t.studies.c.name == study)
            return [dict(r._mapping) for r in conn.execute(query)]

    # ---- episodes ----------------------------------------------------------------------------
    def _episode_session(self, conn: Connection, meta: Mapping[str, Any]) -> AnyRow:
        """The running session, owned by this process, that `meta` names."""
        if meta.get("session_id") is not None:
            row = self._session_row(conn, integer(meta["session_id"], "session_id", minimum=1))
        else:
            if meta.get("subject") is None or meta.get("session") is None:
                raise ValueError("episode meta must name its session: session_id, or subject + session")
            subj = self._subject_row(conn, meta["subject"], meta.get("study"))
            sid = conn.execute(
                select(t.sessions.c.id).where(
                    t.sessions.c.subject_id == subj.id,
                    t.sessions.c.number == integer(meta["session"], "session", minimum=1),
                )
            ).scalar()
            if sid is None:
                raise NotFoundError(f"subject {subj.code} has no session {meta['session']}")
            row = self._session_row(conn, sid)
        for key, have in (("study", row.study), ("subject", row.subject), ("session", row.number)):
            if meta.get(key) is not None and meta[key] != have:
                raise ValueError(f"episode meta says {key}={meta[key]!r} but session {row.id} has {key}={have!r}")
        return self._owned_session(conn, row.id, row)

    def add_episode(
        self,
        meta: Mapping[str, Any],
        samples: np.ndarray | pd.DataFrame,
        *,
        engine_state: Mapping[str, Any] | None = None,
    ) -> int:
        """Commit one episode and its per-step samples in ONE transaction; returns the episode id.

        Args:
            meta: the episode's fields (`subjects.records.EPISODE_REQUIRED`, optional `policy_id`,
                `info` dict, `first_frame_path`) and its session: `session_id`, or `subject` +
                `session` number (+ `study`). The session must be running in this process.
            samples: (n_steps, 14) array in `subjects.samples.SAMPLE_VALUE_COLUMNS` order, or a
                DataFrame with those columns.
            engine_state: if given, the session's engine state is set in the same transaction, so
                a crash never leaves an episode the engine does not know it recorded.
        Either everything is written or nothing is (a bad sample array raises after the episode
        row was inserted, and the transaction rolls back).
        """
        fields = episode_fields(meta)
        fields["info"] = json_dict(fields["info"], "episode info")
        extra = {} if engine_state is None else {"engine_state": json_dict(engine_state, "engine state")}
        with self._write() as conn:
            session = self._episode_session(conn, meta)
            if (
                fields["policy_id"] is not None
                and conn.execute(select(t.policies.c.id).where(t.policies.c.id == fields["policy_id"])).first() is None
            ):
                raise NotFoundError(f"episode names policy {fields['policy_id']!r}, which is not in the store")
            episode_id = inserted_id(
                conn.execute(
                    insert(t.episodes).values(
                        session_id=session.id,
                        n_samples=len(samples),
                        created_at=utc_now(),
                        **fields,
                    )
                ),
                "episodes",
            )
            rows = sample_rows(episode_id, samples)
            if rows:
                sql = insert_samples_sql(conn.dialect.paramstyle)
                if sql is not None:
                    conn.exec_driver_sql(sql, rows)
                else:
                    conn.execute(insert(t.samples), [dict(zip(SAMPLE_COLUMNS, r)) for r in rows])
            self._touch(conn, session.id, **extra)
        return int(episode_id)

    def get_episode(self, episode_id: int) -> dict[str, Any]:
        """The episode's columns plus `study`, `subject` and `session` (number)."""
        with self._read() as conn:
            row = conn.execute(
                select(
                    *t.episodes.c,
                    t.studies.c.name.label("study"),
                    t.subjects.c.code.label("subject"),
                    t.sessions.c.number.label("session"),
                )
                .join(t.sessions, t.episodes.c.session_id == t.sessions.c.id)
                .join(t.subjects, t.sessions.c.subject_id == t.subjects.c.id)
                .join(t.studies, t.subjects.c.study_id == t.studies.c.id)
                .where(t.episodes.c.id == episode_id)
            ).first()
        if row is None:
            raise NotFoundError(f"no episode {episode_id} in the store")
        return dict(row._mapping)

    # ---- questionnaires ----------------------------------------------------------------------
    def add_questionnaire(
        self,
        subject: str,
        stage: str,
        condition: str,
        scores: Mapping[str, float],
        *,
        study: str | None = None,
        replace: bool = False,
    ) -> int:
        """Record a raw NASA-TLX (six subscales, each 0-100) for subject, stage and condition.
        One per (subject, stage, condition): a second is refused unless `replace=True`, and so is
        one the subject declined (`decline_questionnaire`)."""
        stage = choice(stage, STAGES, "stage")
        condition = choice(condition, CONDITIONS, "condition")
        values = tlx_scores(scores)
        with self._write() as conn:
            subj = self._subject_row(conn, subject, study)
            if self._declined(conn, subj.id, stage, condition):
                raise ValueError(
                    f"subject {subj.code} declined the NASA-TLX for stage {stage!r}, "
                    f"condition {condition!r}; it is recorded as declined"
                )
            q = t.questionnaires
            existing = conn.execute(
                select(q.c.id).where(q.c.subject_id == subj.id, q.c.stage == stage, q.c.condition == condition)
            ).scalar()
            if existing is not None:
                if not replace:
                    raise ValueError(
                        f"subject {subj.code} already has a NASA-TLX for stage {stage!r}, condition "
                        f"{condition!r}; it is kept as it is"
                    )
                conn.execute(update(q).where(q.c.id == existing).values(**values, created_at=utc_now()))
                return int(existing)
            return inserted_id(
                conn.execute(
                    insert(q).values(
                        subject_id=subj.id,
                        stage=stage,
                        condition=condition,
                        created_at=utc_now(),
                        **values,
                    )
                ),
                "questionnaires",
            )

    def decline_questionnaire(
        self,
        subject: str,
        stage: str,
        condition: str,
        *,
        study: str | None = None,
        reason: str | None = None,
    ) -> int:
        """Record that the subject declined the NASA-TLX of (stage, condition): stored as declined,
        no scores. Refused when they already filled it in or declined it."""
        stage = choice(stage, STAGES, "stage")
        condition = choice(condition, CONDITIONS, "condition")
        if reason is not None and not isinstance(reason, str):
            raise ValueError("the reason must be text")
        with self._write() as conn:
            subj = self._subject_row(conn, subject, study)
            q = t.questionnaires
            if (
                conn.execute(
                    select(q.c.id).where(q.c.subject_id == subj.id, q.c.stage == stage, q.c.condition == condition)
                ).first()
                is not None
            ):
                raise ValueError(
                    f"subject {subj.code} already filled in the NASA-TLX for stage "
                    f"{stage!r}, condition {condition!r}; it cannot be declined now"
                )
            if self._declined(conn, subj.id, stage, condition):
                raise ValueError(
                    f"subject {subj.code} already declined the NASA-TLX for stage {stage!r}, condition {condition!r}"
                )
            return inserted_id(
                conn.execute(
                    insert(t.questionnaire_declines).values(
                        subject_id=subj.id,
                        stage=stage,
                        condition=condition,
                        reason=reason or None,
                        created_at=utc_now(),
                    )
                ),
                "questionnaire_declines",
            )

    def _declined(self, conn: Connection, subject_id: int, stage: str, condition: str) -> bool:
        if not self._has_table("questionnaire_declines"):
            return False
        d = t.questionnaire_declines
        return (
            conn.execute(
                select(d.c.id).where(d.c.subject_id == subject_id, d.c.stage == stage, d.c.condition == condition)
            ).first()
            is not None
        )

    def list_declined_questionnaires(self, study: str | None = None) -> list[dict[str, Any]]:
        """One dict per declined NASA-TLX: study, subject, stage, condition, reason, declined_at."""
        if not self._has_table("questionnaire_declines"):
            return []
        d = t.questionnaire_declines
        query = (
            select(
                t.studies.c.name.label("study"),
                t.subjects.c.code.label("subject"),
                d.c.stage,
                d.c.condition,
                d.c.reason,
                d.c.created_at.label("declined_at"),
            )
            .join(t.subjects, d.c.subject_id == t.subjects.c.id)
            .join(t.studies, t.subjects.c.study_id == t.studies.c.id)
            .order_by(t.studies.c.name, t.subjects.c.code, d.c.stage, d.c.condition)
        )
        if study is not None:
            query = query.where(t.studies.c.name == study)
        with self._read() as conn:
            return [dict(r._mapping) for r in conn.execute(query)]

    def record_consent(self, study: str, code: str, consent_at: datetime | str) -> None:
        """Record the consent time of a subject registered without one (Subject 0, whom a study
        is created with, is a person at the real rig too). A recorded consent is never changed."""
        when = to_utc(consent_at, "consent_at")
        with self._write() as conn:
            subj = self._subject_row(conn, code, study)
            if subj.consent_at is not None:
                raise ValueError(
                    f"subject {subj.code} already has consent recorded "
                    f"({subj.consent_at:%Y-%m-%d %H:%M} UTC); it is kept as it is"
                )
            conn.execute(update(t.subjects).where(t.subjects.c.id == subj.id).values(consent_at=when))
