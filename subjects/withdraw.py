"""A subject withdraws consent: every row and file of theirs is deleted, a tombstone stays.

    report = store.withdraw_subject("pilot", "S03", reason="asked by e-mail")

What goes (in ONE database transaction): the subject row, their sessions (engine state included),
episodes and samples, NASA-TLX questionnaires, checkpoint rows and policies. Then the files the
store keeps for them under the data dir: policy files, checkpoint files, demonstration files
(named in the engine state), task images (episodes' `first_frame_path`, when inside the data dir)
and strays of the same sessions / policies (a file written just before a crash). The empty
`policies/<code>/`, `checkpoints/<code>/`, `demos/<code>/` directories go too.

What stays: a row in `withdrawals` (study, code, time, reason; no data), so the code is never
given to anyone else and a report can say how many subjects withdrew.

Crash safety: the database part is one transaction (it all happens or nothing does), and it
commits before any file is touched. The tombstone lists the files still to delete
(`pending_files`); they are deleted after the commit and the list is then emptied. If that is
interrupted (a crash, a file that cannot be deleted), calling `withdraw_subject` again finishes it.

Refused (nothing deleted; `WithdrawalRefusedError` says what to do):
- the subject has a running session (pause, finish or abort it first);
- the subject owns the study's policy-zero and another subject has sessions (they use it):
  mark another policy-zero first, or withdraw the subjects who depend on it first;
- episodes of other subjects were run with one of the subject's policies, or a policy of another
  subject derives from one (lineage: `parent_id`) or was trained on the subject's episodes: the
  other subjects' data would lose what they name. Those subjects are named; withdraw them first
  (or the whole study). Their data are never changed behind their back.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import Connection, delete, insert, select, update

from . import schema as t
from .base import StoreBase
from .codes import validate_subject_code
from .db import AnyRow
from .errors import NotFoundError, SessionConflictError, StoreError
from .records import utc_now

_SUBJECT_DIRS = ("policies", "checkpoints", "demos", "frames")


class WithdrawalRefusedError(StoreError):
    """A withdrawal that would break other subjects' data or a running session; nothing deleted."""


class WithdrawalIncompleteError(StoreError):
    """The rows are deleted but some files could not be; rerun `withdraw_subject` to finish."""


class WithdrawMethods(StoreBase):
    """`withdraw_subject`, `list_withdrawals` and `withdrawn_codes` of `Store`."""

    def withdrawn_codes(self, study: str) -> set[str]:
        """The codes of the study's subjects who withdrew (never to be given again)."""
        with self._read() as conn:
            return self._withdrawn(conn, self._study_row(conn, study).id)

    def _withdrawn(self, conn: Connection, study_id: int) -> set[str]:
        if not self._has_table("withdrawals"):
            return set()
        w = t.withdrawals
        return set(conn.execute(select(w.c.code).where(w.c.study_id == study_id)).scalars())

    def list_withdrawals(self, study: str | None = None) -> list[dict[str, Any]]:
        """One dict per withdrawn subject: study, code, withdrawn_at, reason, pending_files."""
        if not self._has_table("withdrawals"):
            return []
        w = t.withdrawals
        query = (
            select(t.studies.c.name.label("study"), w.c.code, w.c.withdrawn_at, w.c.reason, w.c.pending_files)
            .join(t.studies, w.c.study_id == t.studies.c.id)
            .order_by(w.c.study_id, w.c.withdrawn_at, w.c.code)
        )
        with self._read() as conn:
            if study is not None:
                query = query.where(w.c.study_id == self._study_row(conn, study).id)
            return [dict(r._mapping) for r in conn.execute(query)]

    def withdraw_subject(self, study: str, code: str, *, reason: str | None = None) -> dict[str, Any]:
        """Delete every row and file of subject `code` of `study` and keep a tombstone (see the
        module docstring). Returns what was deleted: `deleted` (rows per table), `files`
        (deleted, relative to the data dir), `policy_zero_deleted`, `already_withdrawn`.

        Raises NotFoundError (no such subject, nor a withdrawn one), WithdrawalRefusedError,
        SessionConflictError (a running session), WithdrawalIncompleteError (rows gone, some
        files left; rerun to finish)."""
        validate_subject_code(code)
        if reason is not None and not isinstance(reason, str):
            raise ValueError(f"reason must be text or None, got {type(reason).__name__}")
        reason = (reason or "").strip() or None
        report: dict[str, Any] = {
            "study": study,
            "code": code,
            "deleted": {},
            "files": [],
            "policy_zero_deleted": False,
            "already_withdrawn": False,
        }
        with self._write() as conn:
            study_row = self._study_row(conn, study)
            subj = conn.execute(
                select(t.subjects).where(t.subjects.c.study_id == study_row.id, t.subjects.c.code == code)
            ).first()
            if subj is None:
                if code not in self._withdrawn(conn, study_row.id):
                    raise NotFoundError(f"no subject {code!r} in study {study!r}; nothing to withdraw")
                report["already_withdrawn"] = True
            else:
                self._refuse_if_needed(conn, study_row, subj)
                self._delete_rows(conn, study_row, subj, reason, report)
        report["files"] = self._finish_files(study_row.id, code)
        return report

    # ---- the checks --------------------------------------------------------------------------
    def _refuse_if_needed(self, conn: Connection, study_row: AnyRow, subj: AnyRow) -> None:
        s, p, e = t.sessions, t.policies, t.episodes
        code = subj.code
        running = conn.execute(
            select(s.c.id, s.c.number, s.c.owner_pid, s.c.owner_host).where(
                s.c.subject_id == subj.id, s.c.status == "running"
            )
        ).first()
        if running is not None:
            raise SessionConflictError(
                f"subject {code} has a running session (session {running.id}, number "
                f"{running.number}, pid {running.owner_pid} on {running.owner_host}); pause, "
                "finish or abort it first (abort_session works for a session whose process "
                "died), then withdraw the subject. Nothing was deleted."
            )
        own = {
            r.id: r
            for r in conn.execute(select(p.c.id, p.c.version, p.c.is_policy_zero).where(p.c.subject_id == subj.id))
        }
        zero = next((r for r in own.values() if r.is_policy_zero), None)
        if zero is not None:
            users = sorted(
                set(
                    conn.execute(
                        select(t.subjects.c.code)
                        .join(s, s.c.subject_id == t.subjects.c.id)
                        .where(t.subjects.c.study_id == study_row.id, t.subjects.c.id != subj.id)
                    ).scalars()
                )
            )
            if users:
                raise WithdrawalRefusedError(
                    f"subject {code} owns policy-zero {zero.id} (v{zero.version}) of study "
                    f"{study_row.name!r}, and subjects {', '.join(users)} have sessions that "
                    "depend on it. Mark another policy as policy-zero first (if none of their "
                    "episodes ran with this one yet), or withdraw the subjects who depend on it "
                    f"first ({', '.join(users)}), then {code}: that is withdrawing the whole "
                    "study. Nothing was deleted."
                )
        if own:
            used = conn.execute(
                select(t.subjects.c.code, e.c.policy_id)
                .join(s, e.c.session_id == s.c.id)
                .join(t.subjects, s.c.subject_id == t.subjects.c.id)
                .where(e.c.policy_id.in_(list(own)), t.subjects.c.id != subj.id)
                .distinct()
            ).all()
            if used:
                names = sorted({r.code for r in used})
                pids = sorted({r.policy_id[:8] for r in used})
                raise WithdrawalRefusedError(
                    f"episodes of subjects {', '.join(names)} were run with policies of {code} "
                    f"({', '.join(pids)}); deleting them would break those subjects' records. "
                    f"Withdraw {', '.join(names)} first (or the whole study). Nothing was deleted."
                )
            derived = conn.execute(
                select(p.c.id, t.subjects.c.code)
                .join(t.subjects, p.c.subject_id == t.subjects.c.id)
                .where(p.c.parent_id.in_(list(own)), p.c.subject_id != subj.id)
            ).all()
            if derived:
                listed = ", ".join(sorted(f"{r.code} {r.id[:8]}" for r in derived))
                raise WithdrawalRefusedError(
                    f"policies of other subjects derive from policies of {code} (lineage: "
                    f"{listed}); their lineage would name a deleted policy. Withdraw those "
                    "subjects first (or the whole study). Nothing was deleted."
                )
        episode_ids = set(self._episode_ids(conn, subj.id))
        if episode_ids:
            trained = [
                f"{r.code} {r.id[:8]}"
                for r in conn.execute(
                    select(p.c.id, p.c.trained_on_episode_ids, t.subjects.c.code)
                    .join(t.subjects, p.c.subject_id == t.subjects.c.id)
                    .where(p.c.study_id == study_row.id, p.c.subject_id != subj.id)
                )
                if episode_ids & set(r.trained_on_episode_ids or ())
            ]
            if trained:
                raise WithdrawalRefusedError(
                    f"policies of other subjects were trained on episodes of {code} "
                    f"({', '.join(sorted(trained))}). Withdraw those subjects first (or the whole "
                    "study). Nothing was deleted."
                )

    def _episode_ids(self, conn: Connection, subject_id: int) -> list[int]:
        s, e = t.sessions, t.episodes
        return list(
            conn.execute(select(e.c.id).join(s, e.c.session_id == s.c.id).where(s.c.subject_id == subject_id)).scalars()
        )

    # ---- the rows ----------------------------------------------------------------------------
    def _delete_rows(
        self, conn: Connection, study_row: AnyRow, subj: AnyRow, reason: str | None, report: dict[str, Any]
    ) -> None:
        s, e, p, c, q = t.sessions, t.episodes, t.policies, t.checkpoints, t.questionnaires
        sessions = conn.execute(select(s.c.id, s.c.engine_state).where(s.c.subject_id == subj.id)).all()
        session_ids = [r.id for r in sessions]
        # subqueries, not IN lists: no bound-parameter limit however many episodes there are
        their_sessions = select(s.c.id).where(s.c.subject_id == subj.id).scalar_subquery()
        their_episodes = select(e.c.id).where(e.c.session_id.in_(their_sessions)).scalar_subquery()
        episodes = conn.execute(
            select(e.c.first_frame_path).where(e.c.session_id.in_(their_sessions), e.c.first_frame_path.is_not(None))
        ).all()
        policies = conn.execute(select(p.c.id, p.c.path, p.c.is_policy_zero).where(p.c.subject_id == subj.id)).all()
        policy_ids = [r.id for r in policies]
        checkpoints = conn.execute(select(c.c.path).where(c.c.session_id.in_(their_sessions))).all()

        files: set[str] = set()
        files |= {r.path for r in policies}
        files |= {r.path for r in checkpoints}
        for r in sessions:
            demos = (r.engine_state or {}).get("demos")
            if isinstance(demos, dict) and isinstance(demos.get("path"), str):
                files.add(demos["path"])
        files |= {r.first_frame_path for r in episodes if r.first_frame_path}
        # strays: files of these sessions and policies that no row names (a crash between
        # writing a file and committing its row, or an older checkpoint)
        for sid in session_ids:
            files |= self._globbed(f"checkpoints/{subj.code}", f"session-{sid:05d}-*.ckpt")
            files |= self._globbed(f"demos/{subj.code}", f"session-{sid:05d}*")
            # task images (the camera task source), the calibration's too: no episode row names those
            files |= self._globbed(f"frames/{subj.code}/session-{sid:05d}", "*.png")
            files |= self._globbed(f"frames/{subj.code}/session-{sid:05d}", ".*.png.tmp")
        # a fitted twin of the subject (tahsc subject fit, docs/fit.md) is derived personal data
        files |= self._globbed(f"fits/{study_row.name}", f"{subj.code}.json")
        for pid in policy_ids:
            files |= self._globbed(f"policies/{subj.code}", f"{pid}.pt")
            files |= self._globbed(f"policies/{subj.code}", f".{pid}.pt.*.tmp")
        pending = sorted(rel for f in files if (rel := self._inside(f)) is not None)

        deleted: dict[str, int] = {}
        for name, table, where in (
            ("samples", t.samples, t.samples.c.episode_id.in_(their_episodes)),
            ("episodes", e, e.c.session_id.in_(their_sessions)),
            ("checkpoints", c, c.c.session_id.in_(their_sessions)),
            ("questionnaires", q, q.c.subject_id == subj.id),
        ):
            deleted[name] = int(conn.execute(delete(table).where(where)).rowcount)
        if self._has_table("questionnaire_declines"):
            d = t.questionnaire_declines
            deleted["questionnaires"] += int(conn.execute(delete(d).where(d.c.subject_id == subj.id)).rowcount)
        # lineage inside the subject's own policies: unlink parents first, then delete
        conn.execute(update(p).where(p.c.subject_id == subj.id).values(parent_id=None))
        deleted["policies"] = conn.execute(delete(p).where(p.c.subject_id == subj.id)).rowcount
        deleted["sessions"] = conn.execute(delete(s).where(s.c.subject_id == subj.id)).rowcount
        deleted["subjects"] = conn.execute(delete(t.subjects).where(t.subjects.c.id == subj.id)).rowcount
        conn.execute(
            insert(t.withdrawals).values(
                study_id=study_row.id, code=subj.code, withdrawn_at=utc_now(), reason=reason, pending_files=pending
            )
        )
        report["deleted"] = deleted
        report["policy_zero_deleted"] = any(r.is_policy_zero for r in policies)

    # ---- the files ---------------------------------------------------------------------------
    def _globbed(self, folder: str, pattern: str) -> set[str]:
        root = self.data_dir / folder
        if not root.is_dir():
            return set()
        return {f"{folder}/{p.name}" for p in root.glob(pattern)}

    def _inside(self, path: str) -> str | None:
        """`path` relative to the data dir if it lies inside it, else None (never delete a file
        the store does not keep)."""
        root = self.data_dir.resolve()
        full = (self.data_dir / path).resolve()
        if full == root or root not in full.parents:
            return None
        return full.relative_to(root).as_posix()

    def _finish_files(self, study_id: int, code: str) -> list[str]:
        """Delete the tombstone's pending files, then empty the list (what is left if some
        file cannot be deleted, and raise WithdrawalIncompleteError)."""
        w = t.withdrawals
        where = (w.c.study_id == study_id) & (w.c.code == code)
        with self._read() as conn:
            pending = list(conn.execute(select(w.c.pending_files).where(where)).scalar() or [])
        done, failed = [], []
        for rel in pending:
            path = self.data_dir / rel
            try:
                if path.exists() or path.is_symlink():
                    path.unlink()
                done.append(rel)
            except OSError as exc:
                failed.append((rel, exc))
        frames = self.data_dir / "frames" / code
        if frames.is_dir():
            for session_dir in frames.glob("session-*"):
                _rmdir_if_empty(session_dir)
        for folder in _SUBJECT_DIRS:
            _rmdir_if_empty(self.data_dir / folder / code)
        with self._write() as conn:
            conn.execute(update(w).where(where).values(pending_files=[r for r, _ in failed]))
        if failed:
            listed = "; ".join(f"{self.data_dir / r}: {exc}" for r, exc in failed)
            raise WithdrawalIncompleteError(
                f"subject {code}'s rows are deleted (tombstone kept), but {len(failed)} file(s) "
                f"could not be deleted: {listed}. Fix that and run the withdrawal again to finish."
            )
        return done


def _rmdir_if_empty(path: Path) -> None:
    try:
        path.rmdir()
    except OSError:
        pass  # not there, or still holds files of the same code in another study
