"""Policies as bytes plus metadata: versioned per subject, with lineage (parent, training
episodes), a sha256 checked on every load, policy-zero, and a self-describing export file.

The store never unpickles: it reads and writes bytes. The controller turns them into networks
(`torch.load(io.BytesIO(data), weights_only=True)`).

Export format (`export_policy`): a zip holding `policy.pt` (the bytes) and `metadata.json`
(every column of the policy row, the subject code and study name, `sha256`, and
`format = "tahsc-policy"`, `format_version = 1`).
"""

from __future__ import annotations

import io
import json
import os
import re
import uuid
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import Connection, Select, func, insert, select, update

from tahsc.files import atomic_write, sha256_hex

from . import schema as t
from .base import StoreBase, code_version
from .db import AnyRow, json_dict, jsonable
from .errors import NotFoundError, PolicyChecksumError, PolicyImportError
from .records import integer, iso_utc, utc_now

EXPORT_FORMAT = "tahsc-policy"
EXPORT_FORMAT_VERSION = 1
_POLICY_ID = re.compile(r"^[0-9a-f]{32}$")
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_MAX_EXPORT_BYTES = 2**31  # refuse absurd members before reading them into memory


def _policy_query() -> Select[*tuple[Any, ...]]:
    return (
        select(*t.policies.c, t.subjects.c.code.label("subject"), t.studies.c.name.label("study"))
        .join(t.subjects, t.policies.c.subject_id == t.subjects.c.id)
        .join(t.studies, t.policies.c.study_id == t.studies.c.id)
    )


def _as_bytes(data: object) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) == 0:
        raise ValueError(
            f"policy data must be non-empty bytes (e.g. the bytes torch.save wrote), got {type(data).__name__}"
        )
    return bytes(data)


class PolicyMethods(StoreBase):
    """Policy methods of `Store`."""

    def _policy_row(self, conn: Connection, policy_id: str) -> AnyRow:
        row = conn.execute(_policy_query().where(t.policies.c.id == policy_id)).first()
        if row is None:
            raise NotFoundError(f"no policy {policy_id!r} in the store")
        return row

    def _next_version(self, conn: Connection, subject_id: int) -> int:
        return (
            conn.execute(
                select(func.coalesce(func.max(t.policies.c.version), 0)).where(t.policies.c.subject_id == subject_id)
            ).scalar_one()
            + 1
        )

    def _insert_policy(self, conn: Connection, data: bytes, row: dict[str, Any]) -> None:
        """Insert the row and write the file (before the commit, so a row never lacks its file;
        the caller removes the file if the transaction then fails)."""
        conn.execute(insert(t.policies).values(**row))
        atomic_write(self.data_dir / row["path"], data)

    def add_policy(
        self,
        subject: str,
        data: bytes,
        meta: Mapping[str, Any] | None = None,
        parent_id: str | None = None,
        trained_on_episode_ids: Sequence[int] = (),
        *,
        study: str | None = None,
    ) -> str:
        """Store a policy of `subject`; returns its id (32 hex digits).

        Args:
            data: the serialised policy (the store does not look inside).
            meta: `hyperparameters` (dict) and `code_version` (str) go to their own columns;
                any other keys (architecture, scaling, ...) to the `meta` JSON column.
            parent_id: the policy this one was trained from (lineage), if any.
            trained_on_episode_ids: the episodes whose transitions trained it; must exist.
        The file lands at `<data_dir>/policies/<subject>/<policy_id>.pt`; its version is the
        subject's next (1, 2, ...).
        """
        data = _as_bytes(data)
        meta = dict(meta or {})
        hyper = json_dict(meta.pop("hyperparameters", {}), "meta['hyperparameters']")
        version_str = meta.pop("code_version", None) or code_version()
        if not isinstance(version_str, str):
            raise ValueError(f"meta['code_version'] must be a string, got {version_str!r}")
        meta = json_dict(meta, "policy meta")
        episode_ids = [integer(e, "trained_on_episode_ids entry", minimum=1) for e in trained_on_episode_ids]
        policy_id = uuid.uuid4().hex
        path: Path | None = None
        try:
            with self._write() as conn:
                subj = self._subject_row(conn, subject, study)
                if parent_id is not None:
                    self._policy_row(conn, parent_id)
                if episode_ids:
                    found = set(
                        conn.execute(select(t.episodes.c.id).where(t.episodes.c.id.in_(set(episode_ids)))).scalars()
                    )
                    missing = sorted(set(episode_ids) - found)
                    if missing:
                        raise NotFoundError(f"trained_on_episode_ids name episodes not in the store: {missing}")
                rel = f"policies/{subj.code}/{policy_id}.pt"
                path = self.data_dir / rel
                self._insert_policy(
                    conn,
                    data,
                    dict(
                        id=policy_id,
                        subject_id=subj.id,
                        study_id=subj.study_id,
                        version=self._next_version(conn, subj.id),
                        parent_id=parent_id,
                        trained_on_episode_ids=episode_ids,
                        hyperparameters=hyper,
                        code_version=version_str,
                        meta=meta,
                        sha256=sha256_hex(data),
                        size_bytes=len(data),
                        path=rel,
                        is_policy_zero=False,
                        imported_from=None,
                        created_at=utc_now(),
                    ),
                )
        except BaseException:
            if path is not None:
                path.unlink(missing_ok=True)
            raise
        return policy_id

    def get_policy(self, policy_id: str) -> dict[str, Any]:
        """The policy row plus `subject` (code) and `study` (name)."""
        with self._read() as conn:
            return dict(self._policy_row(conn, policy_id)._mapping)

    def list_policies(self, subject: str | None = None, *, study: str | None = None) -> list[dict[str, Any]]:
        with self._read() as conn:
            query = _policy_query().order_by(t.policies.c.study_id, t.policies.c.subject_id, t.policies.c.version)
            if subject is not None:
                query = query.where(t.policies.c.subject_id == self._subject_row(conn, subject, study).id)
            elif study is not None:
                query = query.where(t.studies.c.name == study)
            return [dict(r._mapping) for r in conn.execute(query)]

    def policy_lineage(self, policy_id: str) -> list[dict[str, Any]]:
        """The policy, then its parent, grandparent, ... back to the first."""
        chain: list[dict[str, Any]] = []
        with self._read() as conn:
            current: str | None = policy_id
            while current is not None and len(chain) <= 10_000:
                row = dict(self._policy_row(conn, current)._mapping)
                chain.append(row)
                current = row["parent_id"]
        return chain

    def load_policy_bytes(self, policy_id: str) -> bytes:
        """The policy's bytes, re-hashed; PolicyChecksumError if they are not what was stored."""
        with self._read() as conn:
            row = self._policy_row(conn, policy_id)
        path = self.data_dir / row.path
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise NotFoundError(
                f"policy file {path} (policy {policy_id}, subject {row.subject} v{row.version}) is "
                "missing; restore it from a backup or re-import its export"
            ) from None
        actual = sha256_hex(data)
        if actual != row.sha256:
            raise PolicyChecksumError(
                f"policy file {path} (policy {policy_id}, subject {row.subject} v{row.version}) "
                f"does not match its record: expected sha256 {row.sha256}, actual {actual}. The "
                "file was modified or corrupted; restore it from a backup or an export."
            )
        return data

    def mark_policy_zero(self, policy_id: str) -> None:
        """Make this policy its study's policy-zero (the previous one, if any, stops being it).
        Its file is verified first: a corrupted policy cannot become policy-zero."""
        self.load_policy_bytes(policy_id)
        with self._write() as conn:
            row = self._policy_row(conn, policy_id)
            conn.execute(
                update(t.policies)
                .where(t.policies.c.study_id == row.study_id, t.policies.c.is_policy_zero.is_(True))
                .values(is_policy_zero=False)
            )
            conn.execute(update(t.policies).where(t.policies.c.id == policy_id).values(is_policy_zero=True))

    def policy_zero(self, study: str) -> str | None:
        """The id of the study's policy-zero, or None if none is marked yet."""
        with self._read() as conn:
            study_id = self._study_row(conn, study).id
            return conn.execute(
                select(t.policies.c.id).where(t.policies.c.study_id == study_id, t.policies.c.is_policy_zero.is_(True))
            ).scalar()

    # ---- export / import ---------------------------------------------------------------------
    def export_policy(self, policy_id: str, path: str | os.PathLike[str]) -> Path:
        """Write one self-describing zip (`policy.pt` + `metadata.json`) to `path` (atomically).
        The bytes are verified before they are exported."""
        data = self.load_policy_bytes(policy_id)
        row = self.get_policy(policy_id)
        metadata = {
            "format": EXPORT_FORMAT,
            "format_version": EXPORT_FORMAT_VERSION,
            "exported_at": iso_utc(utc_now()),
            **{
                k: (iso_utc(v) if k == "created_at" else v)
                for k, v in row.items()
                if k not in ("subject_id", "study_id", "path")
            },
        }
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
            zf.writestr("metadata.json", json.dumps(jsonable(metadata), indent=2, sort_keys=True))
            zf.writestr("policy.pt", data)
        out = Path(path)
        atomic_write(out, buf.getvalue())
        return out

    def import_policy(self, path: str | os.PathLike[str], subject: str, *, study: str | None = None) -> str:
        """Import an `export_policy` file as a policy of `subject`; returns its id.

        Everything is verified before anything is written: a malformed file, or bytes whose
        sha256 differs from the metadata's, is refused (PolicyImportError, PolicyChecksumError)
        and leaves no row and no file. The policy keeps its id (so episodes in both stores name the
        same policy); it gets the subject's next version here; the parent is kept if it is in
        this store; training episode ids, which name the other store's episodes, and the original
        row go to `imported_from`. Importing a policy already here returns its id unchanged.
        """
        src = Path(path)
        data, meta = read_policy_export(src)
        with self._read() as conn:
            existing = conn.execute(select(t.policies).where(t.policies.c.id == meta["id"])).first()
        if existing is not None:
            if existing.sha256 != meta["sha256"]:
                raise PolicyImportError(
                    f"{src}: policy id {meta['id']} is already in the store with sha256 "
                    f"{existing.sha256}, not {meta['sha256']}; refusing to import a different "
                    "policy under the same id"
                )
            return str(meta["id"])
        rel = None
        try:
            with self._write() as conn:
                subj = self._subject_row(conn, subject, study)
                parent = meta.get("parent_id")
                if (
                    parent is not None
                    and conn.execute(select(t.policies.c.id).where(t.policies.c.id == parent)).first() is None
                ):
                    parent = None
                rel = f"policies/{subj.code}/{meta['id']}.pt"
                self._insert_policy(
                    conn,
                    data,
                    dict(
                        id=meta["id"],
                        subject_id=subj.id,
                        study_id=subj.study_id,
                        version=self._next_version(conn, subj.id),
                        parent_id=parent,
                        trained_on_episode_ids=[],
                        hyperparameters=meta["hyperparameters"],
                        code_version=meta["code_version"],
                        meta=meta["meta"],
                        sha256=meta["sha256"],
                        size_bytes=len(data),
                        path=rel,
                        is_policy_zero=False,
                        imported_from={"file": src.name, "imported_at": iso_utc(utc_now()), **meta},
                        created_at=utc_now(),
                    ),
                )
        except BaseException:
            if rel is not None:
                (self.data_dir / rel).unlink(missing_ok=True)
            raise
        return str(meta["id"])


def read_policy_export(src: Path) -> tuple[bytes, dict[str, Any]]:
    """The verified bytes and metadata of a policy export file (`Store.export_policy`): its layout,
    fields and the policy's sha256 are checked; raises PolicyImportError or PolicyChecksumError
    before anything is written."""
    try:
        with zipfile.ZipFile(src) as zf:
            names = set(zf.namelist())
            if names != {"policy.pt", "metadata.json"}:
                raise PolicyImportError(
                    f"{src} is not a TAHSC policy export: it holds {sorted(names)}, expected "
                    "exactly policy.pt and metadata.json"
                )
            for info in zf.infolist():
                if info.file_size > _MAX_EXPORT_BYTES:
                    raise PolicyImportError(f"{src}: member {info.filename} is {info.file_size} bytes; refused")
            meta = json.loads(zf.read("metadata.json"))
            data = zf.read("policy.pt")
    except (
        zipfile.BadZipFile,
        zipfile.LargeZipFile,
        zlib.error,
        EOFError,
        NotImplementedError,
        json.JSONDecodeError,
        UnicodeDecodeError,
    ) as exc:
        raise PolicyImportError(f"{src} is not a readable TAHSC policy export: {exc}") from exc
    if not isinstance(meta, dict) or meta.get("format") != EXPORT_FORMAT:
        raise PolicyImportError(f"{src}: metadata.json is not a {EXPORT_FORMAT} export")
    if meta.get("format_version") != EXPORT_FORMAT_VERSION:
        raise PolicyImportError(
            f"{src}: export format version {meta.get('format_version')!r}; this tahsc reads "
            f"version {EXPORT_FORMAT_VERSION}"
        )
    checks = {
        "id": isinstance(meta.get("id"), str) and bool(_POLICY_ID.fullmatch(meta["id"])),
        "sha256": isinstance(meta.get("sha256"), str) and bool(_SHA256.fullmatch(meta["sha256"])),
        "hyperparameters": isinstance(meta.get("hyperparameters"), dict),
        "meta": isinstance(meta.get("meta"), dict),
        "code_version": isinstance(meta.get("code_version"), str),
        "parent_id": meta.get("parent_id") is None
        or (isinstance(meta["parent_id"], str) and bool(_POLICY_ID.fullmatch(meta["parent_id"]))),
    }
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise PolicyImportError(f"{src}: metadata.json has missing or malformed fields {bad}")
    actual = sha256_hex(data)
    if actual != meta["sha256"]:
        raise PolicyChecksumError(
            f"{src}: policy.pt does not match its metadata: expected sha256 {meta['sha256']}, "
            f"actual {actual}. The export was modified or corrupted; nothing was imported."
        )
    if len(data) == 0:
        raise PolicyImportError(f"{src}: policy.pt is empty")
    return data, meta
