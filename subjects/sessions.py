"""Sessions: at most one running per subject, owned by one process, resumable after a crash;
the protocol engine's state (JSON) and checkpoints (bytes) saved against them.

Ownership and resume rule (details in `subjects.owner`):
- `open_session` starts a running session owned by this process. A second running session for
  the same subject is refused, by the check here and by a unique partial index in the database
  (`uq_one_running_session_per_subject`), so two processes racing cannot both win.
- Only the owner writes to a running session (episodes, engine state, checkpoints, pause,
  finish); a write from another process raises SessionNotOwnedError.
- `resume_session` takes over a paused session, or a running one whose owner is dead (same host:
  pid gone or reused; other host: heartbeat older than `stale_after_s`). A live owner is never
  displaced unless the caller passes `force=True` (the operator's word that it is gone).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import Connection, Select, delete, func, insert, select, update
from sqlalchemy.exc import IntegrityError

from tahsc.files import atomic_write, sha256_hex

from . import schema as t
from .base import StoreBase
from .db import AnyRow, inserted_id, json_dict
from .errors import CheckpointChecksumError, NotFoundError, SessionConflictError, SessionNotOwnedError
from .owner import owner_state, this_process
from .records import CONDITIONS, choice, utc_now

STALE_AFTER_S = 300.0
"""Default heartbeat age after which a session owned from another host may be resumed."""


def _session_query() -> Select[*tuple[Any, ...]]:
    return (
        select(*t.sessions.c, t.subjects.c.code.label("subject"), t.studies.c.name.label("study"))
        .join(t.subjects, t.sessions.c.subject_id == t.subjects.c.id)
        .join(t.studies, t.subjects.c.study_id == t.studies.c.id)
    )


class SessionMethods(StoreBase):
    """Session, engine-state and checkpoint methods of `Store`."""

    # ---- lookups -----------------------------------------------------------------------------
    def _session_row(self, conn: Connection, session_id: int) -> AnyRow:
        row = conn.execute(_session_query().where(t.sessions.c.id == session_id)).first()
        if row is None:
            raise NotFoundError(f"no session {session_id} in the store")
        return row

    def _owned_session(self, conn: Connection, session_id: int, row: AnyRow | None = None) -> AnyRow:
        """The session row (`row` if the caller just read it in this transaction), if it is
        running and owned by this process; else SessionNotOwnedError."""
        row = self._session_row(conn, session_id) if row is None else row
        if row.status != "running":
            raise SessionNotOwnedError(
                f"session {session_id} of subject {row.subject} is {row.status}, not running; "
                + (
                    "continue (resume) it first"
                    if row.status == "paused"
                    else "a new session starts the subject's plan over"
                )
            )
        state = owner_state(
            row.owner_host, row.owner_pid, row.owner_pid_start, row.heartbeat_at, utc_now(), STALE_AFTER_S
        )
        if state != "self":
            raise SessionNotOwnedError(
                f"session {session_id} of subject {row.subject} is owned by pid {row.owner_pid} on "
                f"{row.owner_host} ({state}), not by this process; "
                f"call resume_session({session_id}) to take it over"
            )
        return row

    def _describe_owner(self, row: AnyRow, stale_after_s: float) -> tuple[str, str]:
        state = owner_state(
            row.owner_host, row.owner_pid, row.owner_pid_start, row.heartbeat_at, utc_now(), stale_after_s
        )
        age = (utc_now() - row.heartbeat_at).total_seconds() if row.heartbeat_at else float("nan")
        who = f"owner pid {row.owner_pid} on {row.owner_host}, last heartbeat {age:.0f} s ago"
        return state, who

    def get_session(self, session_id: int) -> dict[str, Any]:
        """The session's columns plus `subject` (code) and `study` (name)."""
        with self._read() as conn:
            return dict(self._session_row(conn, session_id)._mapping)

    def list_sessions(self, subject: str | None = None, *, study: str | None = None) -> list[dict[str, Any]]:
        with self._read() as conn:
            query = _session_query().order_by(t.sessions.c.id)
            if subject is not None:
                query = query.where(t.sessions.c.subject_id == self._subject_row(conn, subject, study).id)
            elif study is not None:
                query = query.where(t.studies.c.name == study)
            return [dict(r._mapping) for r in conn.execute(query)]

    def active_session(self, subject: str, *, study: str | None = None) -> dict[str, Any] | None:
        """The subject's latest running or paused session (what a restarted engine resumes)."""
        with self._read() as conn:
            subject_id = self._subject_row(conn, subject, study).id
            row = conn.execute(
                _session_query()
                .where(t.sessions.c.subject_id == subject_id, t.sessions.c.status.in_(("running", "paused")))
                .order_by(t.sessions.c.number.desc())
            ).first()
        return None if row is None else dict(row._mapping)

    # ---- lifecycle ---------------------------------------------------------------------------
    def open_session(
        self,
        subject: str,
        *,
        rig: str,
        condition_order: Sequence[str] = (),
        engine_state: Mapping[str, Any] | None = None,
        study: str | None = None,
    ) -> int:
        """Start the subject's next session (number 1, 2, ...), running and owned by this process.

        Args:
            subject: the subject's code.
            rig: what is driven, e.g. `sim` or `touch+dobot`.
            condition_order: the counterbalanced order of the test conditions for this subject.
            engine_state: the protocol engine's initial state (JSON-serialisable dict).
        Raises SessionConflictError if the subject already has a running session.
        """
        if not isinstance(rig, str) or not rig:
            raise ValueError(f"rig must be a non-empty string naming the rig, got {rig!r}")
        order = [choice(c, CONDITIONS, "condition_order entry") for c in condition_order]
        state = json_dict(engine_state or {}, "engine_state")
        me, now = this_process(), utc_now()
        with self._write() as conn:
            subj = self._subject_row(conn, subject, study)
            running = conn.execute(
                _session_query().where(t.sessions.c.subject_id == subj.id, t.sessions.c.status == "running")
            ).first()
            if running is not None:
                raise SessionConflictError(self._conflict_message(running))
            number = (
                conn.execute(
                    select(func.coalesce(func.max(t.sessions.c.number), 0)).where(t.sessions.c.subject_id == subj.id)
                ).scalar_one()
                + 1
            )
            try:
                result = conn.execute(
                    insert(t.sessions).values(
                        subject_id=subj.id,
                        number=number,
                        status="running",
                        rig=rig,
                        condition_order=order,
                        engine_state=state,
                        started_at=now,
                        owner_host=me.host,
                        owner_pid=me.pid,
                        owner_pid_start=me.start,
                        heartbeat_at=now,
                    )
                )
            except IntegrityError as exc:  # another process won the race (PostgreSQL)
                raise SessionConflictError(
                    f"subject {subj.code} already has a running session (opened concurrently by "
                    "another process); call active_session() to find it"
                ) from exc
            return inserted_id(result, "sessions")

    def _conflict_message(self, row: AnyRow) -> str:
        state, who = self._describe_owner(row, STALE_AFTER_S)
        head = (
            f"subject {row.subject} already has running session {row.id} "
            f"(number {row.number}, started {row.started_at:%Y-%m-%d %H:%M:%S} UTC, {who}). "
        )
        if state == "self":
            return head + "This process owns it: pause, finish or abort it here first."
        if state == "alive":
            return head + "Its owner process is alive: finish or pause it there first."
        if state == "remote":
            return head + (
                f"It is owned from another host; if that process is gone, continuing "
                f"the session takes it over once its last heartbeat is older than "
                f"{STALE_AFTER_S:.0f} s."
            )
        return head + "Its owner process is gone: continuing the session takes it over."

    def resume_session(
        self, session_id: int, *, force: bool = False, stale_after_s: float = STALE_AFTER_S
    ) -> dict[str, Any]:
        """Make this process the owner of a paused session, or of a running one whose owner is
        dead (see the module docstring for the rule). `force=True` is the operator's word that the
        owner is gone when the store cannot tell. Returns the session (as `get_session`)."""
        me, now = this_process(), utc_now()
        with self._write() as conn:
            row = self._session_row(conn, session_id)
            if row.status in ("finished", "aborted"):
                raise SessionConflictError(
                    f"session {session_id} of subject {row.subject} is {row.status} and cannot be "
                    "resumed; a new session starts the subject's plan over"
                )
            if row.status == "running" and not force:
                state, who = self._describe_owner(row, stale_after_s)
                if state in ("alive", "remote"):
                    raise SessionConflictError(
                        f"session {session_id} of subject {row.subject} is running and its owner "
                        f"is {'alive' if state == 'alive' else 'on another host with a fresh heartbeat'} "
                        f"({who}); pause or finish it there first"
                    )
            if row.status == "paused":
                other = conn.execute(
                    select(t.sessions.c.id).where(
                        t.sessions.c.subject_id == row.subject_id, t.sessions.c.status == "running"
                    )
                ).scalar()
                if other is not None:
                    raise SessionConflictError(
                        f"cannot resume session {session_id}: subject {row.subject} has running "
                        f"session {other}; finish or pause that one first"
                    )
            conn.execute(
                update(t.sessions)
                .where(t.sessions.c.id == session_id)
                .values(
                    status="running",
                    owner_host=me.host,
                    owner_pid=me.pid,
                    owner_pid_start=me.start,
                    heartbeat_at=now,
                )
            )
            return dict(self._session_row(conn, session_id)._mapping)

    def _end(self, conn: Connection, session_id: int, status: str, **values: Any) -> None:
        conn.execute(
            update(t.sessions)
            .where(t.sessions.c.id == session_id)
            .values(status=status, owner_host=None, owner_pid=None, owner_pid_start=None, **values)
        )

    def pause_session(self, session_id: int) -> None:
        """Running -> paused (a break; `resume_session` continues it). Owner only."""
        with self._write() as conn:
            self._owned_session(conn, session_id)
            self._end(conn, session_id, "paused", heartbeat_at=utc_now())

    def finish_session(self, session_id: int) -> None:
        """Running -> finished, with `ended_at`. Owner only."""
        with self._write() as conn:
            self._owned_session(conn, session_id)
            self._end(conn, session_id, "finished", ended_at=utc_now())

    def abort_session(
        self,
        session_id: int,
        reason: str | None = None,
        *,
        force: bool = False,
        stale_after_s: float = STALE_AFTER_S,
    ) -> None:
        """-> aborted, with `ended_at` and `reason`. Allowed for the owner, for a paused session,
        for a running one whose owner is dead, or with `force=True`."""
        with self._write() as conn:
            row = self._session_row(conn, session_id)
            if row.status in ("finished", "aborted"):
                raise SessionConflictError(f"session {session_id} is already {row.status}")
            if row.status == "running" and not force:
                state, who = self._describe_owner(row, stale_after_s)
                if state in ("alive", "remote"):
                    raise SessionConflictError(
                        f"session {session_id} is running in another live process ({who}); abort it there"
                    )
            self._end(conn, session_id, "aborted", ended_at=utc_now(), abort_reason=reason)

    def heartbeat(self, session_id: int) -> None:
        """Refresh the owner's heartbeat (episodes, checkpoints and engine state do it too)."""
        with self._write() as conn:
            self._owned_session(conn, session_id)
            self._touch(conn, session_id)

    def _touch(self, conn: Connection, session_id: int, **values: Any) -> None:
        conn.execute(update(t.sessions).where(t.sessions.c.id == session_id).values(heartbeat_at=utc_now(), **values))

    # ---- engine state ------------------------------------------------------------------------
    def get_engine_state(self, session_id: int) -> dict[str, Any]:
        with self._read() as conn:
            return dict(self._session_row(conn, session_id).engine_state)

    def set_engine_state(self, session_id: int, state: Mapping[str, Any]) -> None:
        """Replace the session's engine state (one JSON dict) in one committed transaction."""
        value = json_dict(state, "engine state")
        with self._write() as conn:
            self._owned_session(conn, session_id)
            self._touch(conn, session_id, engine_state=value)

    # ---- checkpoints -------------------------------------------------------------------------
    def save_checkpoint(self, session_id: int, data: bytes, *, engine_state: Mapping[str, Any] | None = None) -> str:
        """Save the session's checkpoint (opaque bytes, e.g. networks + replay buffer) and, if
        given, the engine state with it in the same transaction. Returns the sha256.

        The file is content-addressed (`checkpoints/<subject>/session-<id>-<sha16>.ckpt`, written
        temp + fsync + os.replace) and the row is switched to it only after it is on disk, so a
        crash at any point leaves the previous checkpoint or the new one, both loadable."""
        if not isinstance(data, (bytes, bytearray, memoryview)):
            raise ValueError(f"checkpoint data must be bytes, got {type(data).__name__}")
        digest = sha256_hex(data)
        extra = {} if engine_state is None else {"engine_state": json_dict(engine_state, "engine state")}
        with self._read() as conn:
            row = self._owned_session(conn, session_id)
            old = conn.execute(select(t.checkpoints.c.path).where(t.checkpoints.c.session_id == session_id)).scalar()
        rel = f"checkpoints/{row.subject}/session-{session_id:05d}-{digest[:16]}.ckpt"
        atomic_write(self.data_dir / rel, data)
        try:
            with self._write() as conn:
                self._owned_session(conn, session_id)
                conn.execute(delete(t.checkpoints).where(t.checkpoints.c.session_id == session_id))
                conn.execute(
                    insert(t.checkpoints).values(
                        session_id=session_id,
                        path=rel,
                        sha256=digest,
                        size_bytes=len(data),
                        saved_at=utc_now(),
                    )
                )
                self._touch(conn, session_id, **extra)
        except BaseException:
            if rel != old:
                (self.data_dir / rel).unlink(missing_ok=True)
            raise
        if old is not None and old != rel:
            (self.data_dir / old).unlink(missing_ok=True)
        return digest

    def load_checkpoint(self, session_id: int) -> bytes | None:
        """The session's last checkpoint, verified against its sha256; None if it has none."""
        with self._read() as conn:
            self._session_row(conn, session_id)
            row = conn.execute(select(t.checkpoints).where(t.checkpoints.c.session_id == session_id)).first()
        if row is None:
            return None
        path = self.data_dir / row.path
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise NotFoundError(
                f"checkpoint file {path} of session {session_id} is missing; restore it from a "
                "backup or resume from the engine state alone"
            ) from None
        actual = sha256_hex(data)
        if actual != row.sha256:
            raise CheckpointChecksumError(
                f"checkpoint file {path} of session {session_id} is corrupted or was modified: "
                f"expected sha256 {row.sha256}, actual {actual}. Restore it from a backup."
            )
        return data
