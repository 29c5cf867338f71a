"""What the app's pages show, as tables read from the store (never from engine objects), and the
report and export files the Analysis page offers. Plain functions of an open `subjects.Store`;
no Streamlit, no state. Every operation and every position in a plan is `study.services`, the
same the command line calls; this module only lays them out for a page."""

from __future__ import annotations

import importlib.util
import io
import json
import os
import shutil
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pandas as pd

from tahsc.analysis.metrics import epoch_metrics
from tahsc.protocol.plan import ROLE_POLICY_ZERO, Slot, block_progress
from tahsc.protocol.schema import Protocol
from tahsc.study.services import Position, export_tables, subject_position, tlx_due, write_study_report
from tahsc.subjects import Store
from tahsc.subjects.tables import episodes_table, questionnaires_table

AGE_BANDS = ("18-24", "25-29", "30-34", "35-39", "40-44", "45-49", "50-54", "55-59", "60-64", "65+")
TLX_SCALES = {
    "mental": "Mental demand: how mentally demanding was the task?",
    "physical": "Physical demand: how physically demanding was the task?",
    "temporal": "Temporal demand: how hurried or rushed was the pace of the task?",
    "performance": "Performance: how successful were you in accomplishing what you were asked "
    "to do? (0 = perfect, 100 = failure)",
    "effort": "Effort: how hard did you have to work to accomplish your level of performance?",
    "frustration": "Frustration: how insecure, discouraged, irritated, stressed and annoyed were you?",
}


# ---- studies and protocols ---------------------------------------------------------------------
def protocol_blocks(protocol: Protocol) -> pd.DataFrame:
    """The protocol's stages and blocks as a table (for Settings)."""
    rows = [
        {
            "stage": "familiarization",
            "block": 1,
            "condition": "none",
            "epochs": protocol.familiarization.epochs,
            "train": False,
            "order": "fixed",
            "note": f"{protocol.familiarization.demos_per_direction} demos per direction, "
            f"{protocol.familiarization.calibration_episodes} calibration episodes",
        }
    ]
    for stage in protocol.stages:
        for j, b in enumerate(stage.blocks):
            note = f"test every {b.test_every} epochs, init {b.init}" if b.train else ""
            rows.append(
                {
                    "stage": stage.name,
                    "block": j + 1,
                    "condition": b.condition,
                    "epochs": b.epochs,
                    "train": b.train,
                    "order": stage.order,
                    "note": note,
                }
            )
    return pd.DataFrame(rows)


# ---- where a subject is (study.services.subject_position) -------------------------------------
def describe_slot(slot: Slot | None, plan: list[dict[str, Any]]) -> str:
    """ "pre · block 2 of 2 (policy-zero) · epoch 1 of 3 · train · episode 1 of 2 (to the goal)"."""
    if slot is None:
        return "the plan is done"
    blocks = plan[slot.stage_index]["blocks"]
    epochs = blocks[slot.block]["epochs"]
    way = "to the goal" if slot.episode == 0 else "back"
    return (
        f"{slot.stage} · block {slot.block + 1} of {len(blocks)} ({slot.condition}) · "
        f"epoch {slot.epoch} of {epochs} · {slot.phase} · episode {slot.episode + 1} of 2 "
        f"({way})"
    )


def plan_table(position: Position) -> pd.DataFrame:
    """One row per block of the subject's plan: slots done / total and done / current / to do."""
    rows = [
        {
            "stage": b.stage,
            "block": b.block + 1,
            "condition": b.condition,
            "epochs": b.epochs,
            "train": b.train,
            "episodes": f"{b.done} / {b.slots}",
            "state": b.state(position.done),
        }
        for b in block_progress(position.plan, position.done)
    ]
    return pd.DataFrame(rows, columns=["stage", "block", "condition", "epochs", "train", "episodes", "state"])


def questionnaires(store: Store, study: str, code: str | None = None) -> pd.DataFrame:
    q = questionnaires_table(store, study)
    return q if code is None else q[q["subject"] == code].reset_index(drop=True)


def subjects_overview(store: Store, study: str) -> pd.DataFrame:
    """One row per subject: code, role, consent, demographics, sessions, progress, next slot."""
    rows = []
    for s in store.list_subjects(study):
        pos = subject_position(store, study, s["code"])
        sessions = store.list_sessions(s["code"], study=study)
        nxt = pos.next
        rows.append(
            {
                "subject": s["code"],
                "role": role_label(pos),
                "consent_at": ""
                if s["consent_at"] is None
                else s["consent_at"].astimezone(UTC).strftime("%Y-%m-%d %H:%M UTC"),
                "age_band": s["age_band"] or "",
                "handedness": s["handedness"] or "",
                "sex": s["sex"] or "",
                "sessions": len(sessions),
                "status": pos.status,
                "progress": pos.done / pos.total if pos.total else 0.0,
                "episodes": f"{pos.done} / {pos.total}",
                "next": "" if nxt is None else f"{nxt.stage} · {nxt.condition} · epoch {nxt.epoch}",
            }
        )
    return pd.DataFrame(
        rows,
        columns=[
            "subject",
            "role",
            "consent_at",
            "age_band",
            "handedness",
            "sex",
            "sessions",
            "status",
            "progress",
            "episodes",
            "next",
        ],
    )


def role_label(position: Position) -> str:
    return "trains policy-zero" if position.role == ROLE_POLICY_ZERO else "subject"


def held_policy(store: Store, study: str, code: str) -> str:
    """The subject's newest policy ("v2 · 1a2b3c4d", "(policy-zero)" if it is the study's), or
    "none yet"."""
    own = store.list_policies(code, study=study)
    if not own:
        return "none yet"
    p = max(own, key=lambda r: r["version"])
    return f"v{p['version']} · {p['id'][:8]}" + (" (policy-zero)" if p["is_policy_zero"] else "")


STATUS_COLUMNS = (
    "subject",
    "role",
    "consent",
    "status",
    "session",
    "rig",
    "episodes",
    "next",
    "last_episode",
    "policy",
    "tlx_due",
)


def study_status(store: Store, study: str) -> pd.DataFrame:
    """One row per subject: role, consent, where they are in the plan (status, session, rig,
    slots done / total, the next slot), their last episode (when, stage, condition, outcome),
    the policy they hold and the NASA-TLX forms they owe (`tahsc study status`, and the
    Subjects page's overview computes the same positions)."""
    episodes = episodes_table(store, study)
    consent_at = {s["code"]: s["consent_at"] for s in store.list_subjects(study)}
    rows = []
    for code in consent_at:
        pos = subject_position(store, study, code)
        mine = episodes[episodes["subject"] == code]
        if mine.empty:
            last = "none yet"
        else:
            e = mine.sort_values("episode_id").iloc[-1]
            last = (
                f"{str(e['started_at'])[:19].replace('T', ' ')} UTC · {e['stage']} · {e['condition']} · {e['outcome']}"
            )
        when = consent_at[code]
        due = tlx_due(store, study, code)
        rows.append(
            {
                "subject": code,
                "role": role_label(pos),
                "consent": "not recorded" if when is None else when.astimezone(UTC).strftime("%Y-%m-%d %H:%M UTC"),
                "status": pos.status,
                "session": pos.session or "",
                "rig": pos.rig or "",
                "episodes": f"{pos.done} / {pos.total}",
                "next": describe_slot(pos.next, pos.plan),
                "last_episode": last,
                "policy": held_policy(store, study, code),
                "tlx_due": ", ".join(f"{st} {c}" for st, c in due),
            }
        )
    return pd.DataFrame(rows, columns=list(STATUS_COLUMNS))


# ---- policies -------------------------------------------------------------------------------------
def policy_label(p: dict[str, Any]) -> str:
    star = " (policy-zero)" if p["is_policy_zero"] else ""
    return f"{p['subject']} v{p['version']}{star} · {p['id'][:8]}"


def policy_test_results(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per policy and subject: the test epochs run with it (pre/post blocks) and their means."""
    cols = [
        "policy_id",
        "subject",
        "test_epochs",
        "time_per_epoch_s",
        "reward",
        "success_rate",
        "mean_speed_mm_s",
        "mean_force_n",
    ]
    if episodes is None or episodes.empty:
        return pd.DataFrame(columns=cols)
    epochs = epoch_metrics(episodes)
    epochs = epochs[(epochs["phase"] == "test") & (epochs["policy_id"] != "")]
    if epochs.empty:
        return pd.DataFrame(columns=cols)
    g = epochs.groupby(["policy_id", "subject"])
    out = g.agg(
        test_epochs=("epoch", "size"),
        time_per_epoch_s=("time_per_epoch_s", "mean"),
        reward=("reward", "mean"),
        success_rate=("success_rate", "mean"),
        mean_speed_mm_s=("mean_speed_mm_s", "mean"),
        mean_force_n=("mean_force_n", "mean"),
    ).reset_index()
    return out[cols]


def policies_overview(store: Store, study: str, episodes: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per policy: subject, version, policy-zero, lineage, checksum, training episodes,
    and the mean test results over every subject tested with it."""
    policies = store.list_policies(study=study)
    episodes = episodes_table(store, study) if episodes is None else episodes
    results = policy_test_results(episodes)
    by_id = {p["id"]: p for p in policies}
    rows = []
    for p in policies:
        chain: list[str] = []
        parent = p["parent_id"]
        while parent is not None and parent in by_id and len(chain) < 20:
            chain.append(policy_label(by_id[parent]))
            parent = by_id[parent]["parent_id"]
        if parent is not None and parent not in by_id:
            chain.append(parent[:8] + " (not in this study)")
        r = results[results["policy_id"] == p["id"]]
        weights = r["test_epochs"]

        def mean(col: str, r: pd.DataFrame = r, weights: pd.Series = weights) -> float:
            return float((r[col] * weights).sum() / weights.sum()) if len(r) else float("nan")

        meta = p.get("meta") or {}
        rows.append(
            {
                "policy": policy_label(p),
                "policy_id": p["id"],
                "subject": p["subject"],
                "version": p["version"],
                "policy_zero": bool(p["is_policy_zero"]),
                "lineage": _lineage(chain, p, meta),
                "sha256": p["sha256"],
                "size_kb": round(p["size_bytes"] / 1024, 1),
                "training_episodes": len(p["trained_on_episode_ids"] or []),
                "tested_on": ", ".join(sorted(r["subject"])) if len(r) else "",
                "test_epochs": int(weights.sum()) if len(r) else 0,
                "test_time_per_epoch_s": mean("time_per_epoch_s"),
                "test_success_rate": mean("success_rate"),
                "test_mean_force_n": mean("mean_force_n"),
                "created_at": p["created_at"].astimezone(UTC).strftime("%Y-%m-%d %H:%M UTC"),
                "code_version": p["code_version"],
            }
        )
    return pd.DataFrame(
        rows,
        columns=[
            "policy",
            "policy_id",
            "subject",
            "version",
            "policy_zero",
            "lineage",
            "sha256",
            "size_kb",
            "training_episodes",
            "tested_on",
            "test_epochs",
            "test_time_per_epoch_s",
            "test_success_rate",
            "test_mean_force_n",
            "created_at",
            "code_version",
        ],
    )


def _lineage(chain: list[str], p: dict[str, Any], meta: dict[str, Any]) -> str:
    if chain:
        return "← " + " ← ".join(chain)
    if p.get("imported_from"):
        return "(imported; parent not in this store)"
    return "(trained from scratch)"


def compare_policies(store: Store, study: str, a: str, b: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Two policies side by side: (their test results per subject tested with either, one row
    per subject and measure; their metadata that differs: training episodes, lineage,
    hyperparameters)."""
    results = policy_test_results(episodes_table(store, study))
    pa, pb = store.get_policy(a), store.get_policy(b)
    la, lb = policy_label(pa), policy_label(pb)
    rows = []
    for subject in sorted(set(results[results["policy_id"].isin([a, b])]["subject"])):
        for measure, unit in (
            ("time_per_epoch_s", "s"),
            ("success_rate", ""),
            ("mean_speed_mm_s", "mm/s"),
            ("mean_force_n", "N"),
            ("reward", ""),
            ("test_epochs", ""),
        ):
            va = results[(results.policy_id == a) & (results.subject == subject)][measure]
            vb = results[(results.policy_id == b) & (results.subject == subject)][measure]
            rows.append(
                {
                    "subject": subject,
                    "measure": measure + (f" ({unit})" if unit else ""),
                    la: float(va.iloc[0]) if len(va) else float("nan"),
                    lb: float(vb.iloc[0]) if len(vb) else float("nan"),
                }
            )
    tests = pd.DataFrame(rows, columns=["subject", "measure", la, lb])
    diffs = [
        {
            "field": "training episodes",
            la: str(len(pa["trained_on_episode_ids"] or [])),
            lb: str(len(pb["trained_on_episode_ids"] or [])),
        },
        {"field": "parent", la: (pa["parent_id"] or "-")[:8], lb: (pb["parent_id"] or "-")[:8]},
    ]
    ha, hb = pa["hyperparameters"] or {}, pb["hyperparameters"] or {}
    for key in sorted(set(ha) | set(hb)):
        if ha.get(key) != hb.get(key):
            diffs.append({"field": f"hyperparameter {key}", la: str(ha.get(key)), lb: str(hb.get(key))})
    return tests, pd.DataFrame(diffs, columns=["field", la, lb])


# ---- reports and exports -----------------------------------------------------------------------
def report_dir(data_dir: str | os.PathLike[str], study: str, subject: str | None) -> Path:
    return Path(data_dir) / "reports" / study / (subject or "all-subjects")


@dataclass(frozen=True)
class ReportFiles:
    """The files of a report built for one scope (the study, or one subject); None: not there."""

    html: Path
    pdf: Path | None
    stats: Path | None
    """stats.csv: the planned tests."""
    epochs: Path | None
    """epochs.csv: one row per epoch."""
    summary: Path | None
    """subject_summary.csv: one row per subject."""
    figures_dir: Path | None
    figures: tuple[tuple[str, Path], ...]
    """(name, PNG) of each figure, in the order of their file names."""


def build_study_report(store: Store, study: str, subject: str | None = None) -> ReportFiles | None:
    """The study's report (or one subject's: `study.services.write_study_report`, as `tahsc
    report`) into `report_dir(...)` of the store's data directory, replaced whole when done;
    its files (`existing_report`)."""
    out = report_dir(store.data_dir, study, subject)
    tmp = out.with_name(out.name + ".building")
    shutil.rmtree(tmp, ignore_errors=True)
    write_study_report(store, tmp, study, subject=subject, require_episodes=True)
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return existing_report(store.data_dir, study, subject)


def existing_report(data_dir: str | os.PathLike[str], study: str, subject: str | None) -> ReportFiles | None:
    """The report files built earlier for this scope, or None."""
    out = report_dir(data_dir, study, subject)
    if not (out / "report.html").is_file():
        return None

    def there(path: Path) -> Path | None:
        return path if path.exists() else None

    return ReportFiles(
        html=out / "report.html",
        pdf=there(out / "report.pdf"),
        stats=there(out / "stats.csv"),
        epochs=there(out / "epochs.csv"),
        summary=there(out / "subject_summary.csv"),
        figures_dir=there(out / "figures"),
        figures=tuple((png.stem, png) for png in sorted((out / "figures").glob("*.png"))),
    )


def build_export_zip(store: Store, study: str, fmt: str) -> Path:
    """The study's tables as `tahsc export --format csv|bids` writes them (`study.services.
    export_tables`), zipped into `<data_dir>/exports/<study>-<fmt>.zip`."""
    exports = Path(store.data_dir) / "exports"
    exports.mkdir(parents=True, exist_ok=True)
    target = exports / f"{study}-{fmt}.zip"
    with tempfile.TemporaryDirectory(dir=exports) as tmp:
        root = Path(tmp) / f"{study}-{fmt}"
        export_tables(store, root, fmt, study)
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
            for path in sorted(root.rglob("*")):
                if path.is_file():
                    zf.write(path, path.relative_to(root.parent))
        part = target.with_suffix(".zip.part")
        part.write_bytes(buf.getvalue())
        os.replace(part, target)
    return target


def file_age(path: Path) -> str:
    when = datetime.fromtimestamp(path.stat().st_mtime, UTC)
    return when.strftime("%Y-%m-%d %H:%M:%S UTC")


# ---- device checks ----------------------------------------------------------------------------
def rig_check_available() -> bool:
    return importlib.util.find_spec("tahsc.study.rig_cmds") is not None


@dataclass(frozen=True)
class RigCheckRun:
    """What `tahsc rig check --json` did in its child process."""

    returncode: int
    report: dict[str, Any] | None
    """Its JSON report (`rig.check`: ok, devices, ...), or None when it printed none."""
    output: str
    """What it printed (stdout and stderr)."""
    command: str
    """The command line, from `-m` on."""


def rig_check(kind: str, *, port: str = "/dev/ttyUSB0", camera: str | None = None, seconds: float = 1.0) -> RigCheckRun:
    """`tahsc rig check --rig <kind> --json` in a child process (a device library that crashes
    takes the child down, not the app)."""
    if kind not in ("emulated", "real"):
        raise ValueError(f"rig must be emulated or real, got {kind!r}")
    cmd = [
        sys.executable,
        "-m",
        "tahsc.study.cli",
        "rig",
        "check",
        "--rig",
        kind,
        "--json",
        "--seconds",
        f"{seconds:g}",
    ]
    if kind == "real":
        cmd += ["--port", port]
    cmd += ["--camera", camera] if camera else ["--no-camera"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    report = None
    try:
        report = json.loads(proc.stdout) if proc.stdout.strip().startswith("{") else None
    except json.JSONDecodeError:
        report = None
    return RigCheckRun(
        returncode=proc.returncode,
        report=report,
        output=(proc.stdout + proc.stderr).strip(),
        command=" ".join(cmd[1:]),
    )


__all__ = [
    "AGE_BANDS",
    "STATUS_COLUMNS",
    "TLX_SCALES",
    "ReportFiles",
    "RigCheckRun",
    "build_export_zip",
    "build_study_report",
    "compare_policies",
    "describe_slot",
    "existing_report",
    "file_age",
    "held_policy",
    "plan_table",
    "policies_overview",
    "policy_label",
    "policy_test_results",
    "protocol_blocks",
    "questionnaires",
    "report_dir",
    "rig_check",
    "rig_check_available",
    "role_label",
    "study_status",
    "subjects_overview",
]
