"""The store's tables (SQLAlchemy Core), units in column names, and the schema version.

Bump SCHEMA_VERSION whenever a table changes; a database written with another version is refused
on open (`Store._check_schema`) rather than read wrongly.
"""

from __future__ import annotations

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    Column,
    Double,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Table,
    Text,
    UniqueConstraint,
    text,
)

from .db import UTCDateTime
from .records import CONDITIONS, OUTCOMES, PHASES, SESSION_STATUSES, STAGES
from .samples import SAMPLE_VALUE_COLUMNS

SCHEMA_VERSION = 3
"""Version of the tables below. Stored in table `schema_version`.

1: the first tables. 2: adds `withdrawals` (a store of version 1 is upgraded on open: the
change only adds that table, see `StoreBase._check_schema`). 3: adds `questionnaire_declines`
(a NASA-TLX the subject declined, recorded as such; additive too)."""

ADDED_IN = {2: ("withdrawals",), 3: ("questionnaire_declines",)}
"""Tables added by each version: an older store gains them on open (additive, no data change)."""

metadata = MetaData()


def _one_of(column: str, values: tuple) -> CheckConstraint:
    listed = ", ".join(repr(v) for v in values)
    return CheckConstraint(f"{column} IN ({listed})", name=f"ck_{column}_allowed")


schema_version = Table(
    "schema_version",
    metadata,
    Column("version", Integer, primary_key=True, autoincrement=False),
    Column("applied_at", UTCDateTime, nullable=False),
    Column("code_version", String(64), nullable=False),
)

studies = Table(
    "studies",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("name", String(64), nullable=False, unique=True),
    Column("protocol_toml", Text, nullable=False),
    Column("protocol_sha256", String(64), nullable=False),
    Column("seed", Integer, nullable=False),
    Column("created_at", UTCDateTime, nullable=False),
)

# Pseudonymous by construction: a code and coarse demographics, no name fields.
subjects = Table(
    "subjects",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("code", String(16), nullable=False),
    Column("study_id", Integer, ForeignKey("studies.id"), nullable=False),
    Column("age_band", String(16)),
    Column("handedness", String(16)),
    Column("sex", String(16)),
    Column("consent_at", UTCDateTime),
    Column("created_at", UTCDateTime, nullable=False),
    UniqueConstraint("study_id", "code", name="uq_subject_code_per_study"),
)

sessions = Table(
    "sessions",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("subject_id", Integer, ForeignKey("subjects.id"), nullable=False),
    Column("number", Integer, nullable=False),
    Column("status", String(16), nullable=False),
    Column("rig", String(64), nullable=False),
    Column("condition_order", JSON, nullable=False),
    Column("engine_state", JSON, nullable=False),
    Column("started_at", UTCDateTime, nullable=False),
    Column("ended_at", UTCDateTime),
    Column("abort_reason", Text),
    # The owning process: who may write, and whether a crashed owner's session can be reclaimed.
    Column("owner_host", String(255)),
    Column("owner_pid", Integer),
    Column("owner_pid_start", Integer),
    Column("heartbeat_at", UTCDateTime),
    UniqueConstraint("subject_id", "number", name="uq_session_number"),
    _one_of("status", SESSION_STATUSES),
)
# The DB-level guard: at most one running session per subject, whatever the processes do.
Index(
    "uq_one_running_session_per_subject",
    sessions.c.subject_id,
    unique=True,
    sqlite_where=text("status = 'running'"),
    postgresql_where=text("status = 'running'"),
)

policies = Table(
    "policies",
    metadata,
    Column("id", String(32), primary_key=True),
    Column("subject_id", Integer, ForeignKey("subjects.id"), nullable=False),
    Column("study_id", Integer, ForeignKey("studies.id"), nullable=False),
    Column("version", Integer, nullable=False),
    Column("parent_id", String(32), ForeignKey("policies.id")),
    Column("trained_on_episode_ids", JSON, nullable=False),
    Column("hyperparameters", JSON, nullable=False),
    Column("code_version", String(64), nullable=False),
    Column("meta", JSON, nullable=False),
    Column("sha256", String(64), nullable=False),
    Column("size_bytes", Integer, nullable=False),
    Column("path", String(255), nullable=False),  # relative to the data dir
    Column("is_policy_zero", Boolean, nullable=False),
    Column("imported_from", JSON),
    Column("created_at", UTCDateTime, nullable=False),
    UniqueConstraint("subject_id", "version", name="uq_policy_version_per_subject"),
)
Index(
    "uq_one_policy_zero_per_study",
    policies.c.study_id,
    unique=True,
    sqlite_where=text("is_policy_zero = 1"),
    postgresql_where=text("is_policy_zero"),
)

episodes = Table(
    "episodes",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("session_id", Integer, ForeignKey("sessions.id"), nullable=False, index=True),
    Column("stage", String(16), nullable=False),
    Column("block", Integer, nullable=False),
    Column("condition", String(16), nullable=False),
    Column("epoch", Integer, nullable=False),
    Column("phase", String(8), nullable=False),
    Column("episode", Integer, nullable=False),
    Column("direction", Integer, nullable=False),
    Column("outcome", String(16), nullable=False),
    Column("timeout", Boolean, nullable=False),
    Column("duration_s", Double, nullable=False),
    Column("reward", Double, nullable=False),
    Column("mean_speed_mm_s", Double, nullable=False),
    Column("mean_force_n", Double, nullable=False),
    Column("policy_id", String(32), ForeignKey("policies.id")),
    Column("x_mm_s", Double, nullable=False),
    Column("started_at", UTCDateTime, nullable=False),
    Column("n_samples", Integer, nullable=False),
    Column("info", JSON, nullable=False),
    Column("first_frame_path", String(1024)),
    Column("created_at", UTCDateTime, nullable=False),
    _one_of("stage", STAGES),
    _one_of("condition", CONDITIONS),
    _one_of("phase", PHASES),
    _one_of("outcome", OUTCOMES),
    CheckConstraint("direction IN (1, -1)", name="ck_direction"),
    CheckConstraint("episode IN (0, 1)", name="ck_episode_in_epoch"),
)

samples = Table(
    "samples",
    metadata,
    Column("episode_id", Integer, ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True),
    Column("step", Integer, primary_key=True, autoincrement=False),
    *(Column(name, Double, nullable=False) for name in SAMPLE_VALUE_COLUMNS),
)

questionnaires = Table(
    "questionnaires",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("subject_id", Integer, ForeignKey("subjects.id"), nullable=False),
    Column("stage", String(16), nullable=False),
    Column("condition", String(16), nullable=False),
    *(
        Column(name, Double, CheckConstraint(f"{name} BETWEEN 0 AND 100", name=f"ck_tlx_{name}"), nullable=False)
        for name in ("mental", "physical", "temporal", "performance", "effort", "frustration")
    ),
    Column("created_at", UTCDateTime, nullable=False),
    UniqueConstraint("subject_id", "stage", "condition", name="uq_tlx_per_subject_stage_condition"),
    _one_of("stage", STAGES),
    _one_of("condition", CONDITIONS),
)

# A NASA-TLX the subject declined to fill in (the operator marks it so): recorded as declined,
# never as scores. At most one of this and a `questionnaires` row per (subject, stage, condition).
questionnaire_declines = Table(
    "questionnaire_declines",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("subject_id", Integer, ForeignKey("subjects.id"), nullable=False),
    Column("stage", String(16), nullable=False),
    Column("condition", String(16), nullable=False),
    Column("reason", Text),
    Column("created_at", UTCDateTime, nullable=False),
    UniqueConstraint("subject_id", "stage", "condition", name="uq_tlx_decline_per_subject_stage_condition"),
    _one_of("stage", STAGES),
    _one_of("condition", CONDITIONS),
)

checkpoints = Table(
    "checkpoints",
    metadata,
    Column("session_id", Integer, ForeignKey("sessions.id"), primary_key=True, autoincrement=False),
    Column("path", String(255), nullable=False),  # relative to the data dir
    Column("sha256", String(64), nullable=False),
    Column("size_bytes", Integer, nullable=False),
    Column("saved_at", UTCDateTime, nullable=False),
)

# A subject who withdrew consent: every row and file of theirs is deleted (Store.withdraw_subject);
# this tombstone keeps only the code (never reused), when and why, and the files still to delete
# if the deletion of files was interrupted (relative to the data dir; a rerun finishes them).
withdrawals = Table(
    "withdrawals",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("study_id", Integer, ForeignKey("studies.id"), nullable=False),
    Column("code", String(16), nullable=False),
    Column("withdrawn_at", UTCDateTime, nullable=False),
    Column("reason", Text),
    Column("pending_files", JSON, nullable=False),
    UniqueConstraint("study_id", "code", name="uq_withdrawn_code_per_study"),
)
