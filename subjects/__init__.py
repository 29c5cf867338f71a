"""The embedded study store: studies, pseudonymous subjects, sessions, episodes and their
per-step samples, NASA-TLX questionnaires, policies (bytes + lineage + sha256) and checkpoints,
in SQLite (WAL) or any SQLAlchemy database. `subjects.tables` gives the tidy tables."""

from .codes import SUBJECT_CODE_RULE, next_subject_code, validate_subject_code
from .errors import (
    CheckpointChecksumError,
    NotFoundError,
    PolicyChecksumError,
    PolicyImportError,
    SchemaVersionError,
    SessionConflictError,
    SessionNotOwnedError,
    StoreError,
)
from .opening import DB_URL_ENV, database_url, open_store
from .policies import read_policy_export
from .samples import SAMPLE_COLUMNS, SAMPLE_VALUE_COLUMNS
from .schema import SCHEMA_VERSION
from .store import Store
from .withdraw import WithdrawalIncompleteError, WithdrawalRefusedError

__all__ = [
    "DB_URL_ENV",
    "SAMPLE_COLUMNS",
    "SAMPLE_VALUE_COLUMNS",
    "SCHEMA_VERSION",
    "SUBJECT_CODE_RULE",
    "CheckpointChecksumError",
    "NotFoundError",
    "PolicyChecksumError",
    "PolicyImportError",
    "SchemaVersionError",
    "SessionConflictError",
    "SessionNotOwnedError",
    "Store",
    "StoreError",
    "WithdrawalIncompleteError",
    "WithdrawalRefusedError",
    "database_url",
    "open_store",
    "next_subject_code",
    "read_policy_export",
    "validate_subject_code",
]
