"""BIDS-style export of the tidy tables (a pure writer: tables in, files out), following the BIDS
motion specification (BIDS 1.9+, `motion` datatype):

    dataset_description.json  README.md  participants.tsv  participants.json
    sub-<code>/[ses-<n>/]motion/
        sub-<code>[_ses-<n>]_task-pickplace_tracksys-haptic_run-<episode_id>_motion.tsv
        ..._motion.json   ..._channels.tsv   ..._channels.json
        ..._tracksys-manipulator_run-<episode_id>_{motion,channels}.{tsv,json}
    sub-<code>/[ses-<n>/]sub-<code>[_ses-<n>]_scans.tsv (+ .json)
    derivatives/tahsc/  dataset_description.json  episodes.tsv  epochs.tsv  policies.tsv (+ .json)

One run = one episode (run index = episode_id). The master side (haptic tip position, velocity,
and the assistive force f_H as documented MISC channels) and the slave side (manipulator tip) are
two tracking systems, as the spec requires for different devices. Motion files have no header;
their columns are the rows of the channels file. A ``ses-`` level appears only when some
subject has more than one session.
"""

from __future__ import annotations

import io
import json
import re
from collections.abc import Mapping
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from tahsc.analysis.metrics import episode_metrics, epoch_metrics, normalise_episodes

BIDS_VERSION = "1.10.0"
TASK = "pickplace"

# name in samples table, BIDS channel name, component, type, tracked point, units, description
HAPTIC_CHANNELS: list[tuple[str, str, str, str, str, str, str]] = [
    ("time_s", "latency", "n/a", "LATENCY", "n/a", "s", "time since the episode start"),
    ("haptic_x_mm", "stylus_pos_x", "x", "POS", "stylus_tip", "mm", "haptic tip position p_H"),
    ("haptic_y_mm", "stylus_pos_y", "y", "POS", "stylus_tip", "mm", "haptic tip position p_H"),
    ("haptic_z_mm", "stylus_pos_z", "z", "POS", "stylus_tip", "mm", "haptic tip position p_H"),
    ("haptic_vx_mm_s", "stylus_vel_x", "x", "VEL", "stylus_tip", "mm/s", "haptic tip velocity v_H"),
    ("haptic_vy_mm_s", "stylus_vel_y", "y", "VEL", "stylus_tip", "mm/s", "haptic tip velocity v_H"),
    ("haptic_vz_mm_s", "stylus_vel_z", "z", "VEL", "stylus_tip", "mm/s", "haptic tip velocity v_H"),
    (
        "force_x_n",
        "assist_force_x",
        "x",
        "MISC",
        "stylus_tip",
        "N",
        "assistive force f_H rendered on the haptic device (after limiting), x component",
    ),
    (
        "force_y_n",
        "assist_force_y",
        "y",
        "MISC",
        "stylus_tip",
        "N",
        "assistive force f_H rendered on the haptic device (after limiting), y component",
    ),
    (
        "force_z_n",
        "assist_force_z",
        "z",
        "MISC",
        "stylus_tip",
        "N",
        "assistive force f_H rendered on the haptic device (after limiting), z component",
    ),
    (
        "reward",
        "step_reward",
        "n/a",
        "MISC",
        "n/a",
        "n/a",
        "step reward r_F of the RL-controller (the last step carries the terminal +10/-10)",
    ),
]
MANIPULATOR_CHANNELS: list[tuple[str, str, str, str, str, str, str]] = [
    ("time_s", "latency", "n/a", "LATENCY", "n/a", "s", "time since the episode start"),
    ("manip_x_mm", "tip_pos_x", "x", "POS", "end_effector", "mm", "manipulator tip position p_M"),
    ("manip_y_mm", "tip_pos_y", "y", "POS", "end_effector", "mm", "manipulator tip position p_M"),
    ("manip_z_mm", "tip_pos_z", "z", "POS", "end_effector", "mm", "manipulator tip position p_M"),
]
TRACKING_SYSTEMS: dict[str, dict[str, object]] = {
    "haptic": {
        "channels": HAPTIC_CHANNELS,
        "reference_frame": "haptic_base",
        "TrackingSystemName": "master side: haptic device (3D Systems Touch, or its simulator)",
        "Manufacturer": "3D Systems",
        "ManufacturersModelName": "Touch",
        "frame": "the haptic device's base frame",
    },
    "manipulator": {
        "channels": MANIPULATOR_CHANNELS,
        "reference_frame": "arm_base",
        "TrackingSystemName": "slave side: robot arm (Dobot Magician, or its simulator)",
        "Manufacturer": "Dobot",
        "ManufacturersModelName": "Magician",
        "frame": "the arm's base frame",
    },
}
SCANS_COLUMNS = [
    "stage",
    "block",
    "condition",
    "epoch",
    "phase",
    "episode",
    "direction",
    "outcome",
    "timeout",
    "duration_s",
    "reward",
    "policy_id",
]


def bids_label(value: object) -> str:
    """A BIDS label: letters and digits only (``"S-01" -> "S01"``)."""
    label = re.sub(r"[^A-Za-z0-9]", "", str(value))
    if not label:
        raise ValueError(f"cannot make a BIDS label from {value!r}: it has no letters or digits")
    return label


def _write_json(path: Path, content: Mapping[str, Any]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(content, indent=2, default=_json_default) + "\n", encoding="utf-8")
    return path


def _json_default(value: object) -> object:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return None if not np.isfinite(value) else float(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return str(value)


def _write_tsv(path: Path, table: pd.DataFrame, *, header: bool = True) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    # BIDS writes missing values as n/a, also where the store has an empty string
    text = [c for c in table.columns if not pd.api.types.is_numeric_dtype(table[c])]
    if text:
        table = table.assign(**{c: table[c].mask(table[c].astype(str) == "") for c in text})
    table.to_csv(path, sep="\t", index=False, header=header, na_rep="n/a", float_format="%.6g", lineterminator="\n")
    return path


def _write_motion(path: Path, data: np.ndarray) -> Path:
    """A headerless motion TSV (pandas' float formatting is ~10x slower for thousands of runs)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.StringIO()
    np.savetxt(buffer, data, fmt="%.6g", delimiter="\t")
    text = buffer.getvalue()
    if np.isnan(data).any():
        text = re.sub(r"(?<![\w.])nan(?![\w.])", "n/a", text)
    path.write_text(text, encoding="utf-8")
    return path


def _version() -> str:
    try:
        return metadata.version("tahsc")
    except metadata.PackageNotFoundError:
        return "unknown"


def _column_descriptions(columns: list[str]) -> dict[str, dict[str, str]]:
    """participants/scans/derivative column descriptions with units where the name has one."""
    known = {
        "participant_id": "pseudonymous subject code with the sub- prefix",
        "filename": "motion file of the episode, relative to the subject folder",
        "acq_time": "episode start (ISO 8601, UTC)",
        "stage": "protocol stage: familiarization, pre, training, post",
        "block": "block index within the stage (0-based)",
        "condition": "assistance condition: none, policy-zero (generic policy), own (personal policy)",
        "epoch": "epoch index within the block (1-based); one epoch = two episodes",
        "phase": "train (exploration and learning) or test (no noise, no learning)",
        "episode": "episode index within the epoch (0 or 1)",
        "episode_id": "unique episode id in the store (= run index)",
        "direction": "+1 initial point to goal, -1 back",
        "outcome": "successful, unsuccessful, or failed (failed episodes are repeated)",
        "timeout": "the episode hit the time limit",
        "reward": "return of the episode or epoch (sum of step rewards incl. terminal)",
        "policy_id": "id of the policy that produced the force (empty for none)",
        "sha256": "SHA-256 checksum of the policy file",
        "n_sessions": "number of sessions",
        "n_episodes": "number of recorded episodes",
        "x_mm_s": "calibrated reward threshold x (the largest user speed under random forces)",
    }
    units = {"_s": "s", "_mm_s": "mm/s", "_mm": "mm", "_n": "N", "_deg": "deg", "_hz": "Hz"}
    out: dict[str, dict[str, str]] = {}
    for column in columns:
        entry = {"Description": known.get(column, column.replace("_", " "))}
        for suffix, unit in sorted(units.items(), key=lambda kv: -len(kv[0])):
            if column.endswith(suffix):
                entry["Units"] = unit
                break
        out[column] = entry
    return out


def write_bids(
    episodes: pd.DataFrame,
    samples: pd.DataFrame,
    out_dir: str | Path,
    *,
    metrics: pd.DataFrame | None = None,
    policies: pd.DataFrame | None = None,
    sampling_rate_hz: float = 100.0,
    task: str = TASK,
    dataset_name: str | None = None,
) -> dict[str, object]:
    """Write the study as a BIDS motion dataset into `out_dir` (see the module docstring).

    episodes, samples: the tidy tables.
    metrics: `analysis.metrics.episode_metrics(samples)` if already computed (else computed);
        written with the episode columns to ``derivatives/tahsc/episodes.tsv``, and the epochs
        to ``derivatives/tahsc/epochs.tsv``.
    policies: policy rows (``policy_id``, ``sha256``, ...) for ``derivatives/tahsc/policies.tsv``.
    sampling_rate_hz: the nominal control rate (``SamplingFrequency``); the effective rate of each
        run is computed from its time stamps (``SamplingFrequencyEffective``).
    task: the BIDS task label.

    Returns ``{"root": Path, "motion": [paths of *_motion.tsv], "files": [every path written]}``.
    """
    root = Path(out_dir)
    root.mkdir(parents=True, exist_ok=True)
    eps = normalise_episodes(episodes) if len(episodes) else episodes.copy()
    written: list[Path] = []
    motion_paths: list[Path] = []
    name = dataset_name or ", ".join(sorted(set(map(str, eps.get("study", pd.Series(dtype=str)))))) or "TAHSC study"

    written.append(
        _write_json(
            root / "dataset_description.json",
            {
                "Name": name,
                "BIDSVersion": BIDS_VERSION,
                "DatasetType": "raw",
                "GeneratedBy": [
                    {
                        "Name": "tahsc",
                        "Version": _version(),
                        "Description": "TAHSC study platform, analysis.bids.write_bids",
                    }
                ],
            },
        )
    )
    readme = root / "README.md"
    readme.write_text(
        f"# {name}\n\nTeleoperated pick-and-place with haptic shared control (TAHSC). One run is "
        "one episode; one epoch is two episodes, one in each direction. `tracksys-haptic` holds "
        "the master side (haptic tip position/velocity and the assistive force as MISC "
        "channels, N), `tracksys-manipulator` the slave side. Episode labels (stage, condition, "
        "epoch, outcome) are in each subject's `*_scans.tsv`; derived measures in "
        "`derivatives/tahsc/`.\n",
        encoding="utf-8",
    )
    written.append(readme)

    multi_session = bool(len(eps)) and bool((eps.groupby("subject")["session"].nunique() > 1).any())
    by_episode = {k: g for k, g in samples.groupby("episode_id", sort=False)} if len(samples) else {}

    participants = []
    for subject, sub_eps in eps.groupby("subject", sort=True) if len(eps) else []:
        label = bids_label(subject)
        participants.append(
            {
                "participant_id": f"sub-{label}",
                "n_sessions": int(sub_eps["session"].nunique()),
                "n_episodes": int(len(sub_eps)),
                "x_mm_s": float(pd.to_numeric(sub_eps["x_mm_s"], errors="coerce").median())
                if "x_mm_s" in sub_eps
                else np.nan,
            }
        )
        for session, ses_eps in sub_eps.groupby("session", sort=True):
            ses = f"_ses-{int(session)}" if multi_session else ""
            base = root / f"sub-{label}" / (f"ses-{int(session)}" if multi_session else "")
            scans = []
            for _, row in ses_eps.sort_values("episode_id").iterrows():
                episode_samples = by_episode.get(row["episode_id"])
                if episode_samples is None or episode_samples.empty:
                    continue
                episode_samples = episode_samples.sort_values("step")
                for tracksys, spec in TRACKING_SYSTEMS.items():
                    stem = f"sub-{label}{ses}_task-{task}_tracksys-{tracksys}_run-{int(row['episode_id'])}"
                    paths = _write_run(base / "motion", stem, episode_samples, spec, row, sampling_rate_hz, task)
                    written += paths
                    motion_paths.append(paths[0])
                    scans.append(
                        {
                            "filename": f"motion/{stem}_motion.tsv",
                            "acq_time": row.get("started_at", "") or "n/a",
                            **{c: row[c] for c in SCANS_COLUMNS if c in row},
                        }
                    )
            if scans:
                scans_table = pd.DataFrame(scans)
                scans_stem = base / f"sub-{label}{ses}_scans"
                written.append(_write_tsv(scans_stem.with_suffix(".tsv"), scans_table))
                written.append(
                    _write_json(scans_stem.with_suffix(".json"), _column_descriptions(list(scans_table.columns)))
                )
    participants_table = pd.DataFrame(participants, columns=["participant_id", "n_sessions", "n_episodes", "x_mm_s"])
    written.append(_write_tsv(root / "participants.tsv", participants_table))
    written.append(_write_json(root / "participants.json", _column_descriptions(list(participants_table.columns))))
    written += _write_derivatives(root, eps, samples, metrics, policies)
    return {"root": root, "motion": motion_paths, "files": written}


def _write_run(
    folder: Path,
    stem: str,
    samples: pd.DataFrame,
    spec: Mapping[str, Any],
    episode: pd.Series,
    sampling_rate_hz: float,
    task: str,
) -> list[Path]:
    """One run of one tracking system: motion.tsv (no header), motion.json, channels.tsv/json."""
    channels = [c for c in spec["channels"] if c[0] in samples]
    motion_tsv = _write_motion(folder / f"{stem}_motion.tsv", samples[[c[0] for c in channels]].to_numpy(dtype=float))
    channel_table = pd.DataFrame(
        [
            {
                "name": c[1],
                "component": c[2],
                "type": c[3],
                "tracked_point": c[4],
                "units": c[5],
                "reference_frame": spec["reference_frame"]
                if c[3] in ("POS", "VEL", "MISC") and c[2] != "n/a"
                else "n/a",
                "description": c[6],
            }
            for c in channels
        ]
    )
    channels_tsv = folder / f"{stem}_channels.tsv"
    channels_tsv.write_text(channel_table.to_csv(sep="\t", index=False, lineterminator="\n"), encoding="utf-8")
    time = samples["time_s"].to_numpy(float) if "time_s" in samples else np.array([])
    effective = float((len(time) - 1) / (time[-1] - time[0])) if len(time) > 1 and time[-1] > time[0] else None
    counts = channel_table["type"].value_counts().to_dict()
    sidecar = {
        "TaskName": task,
        "TaskDescription": "teleoperated pick-and-place over an obstacle; one episode carries "
        "the ball one way (direction +1 to the goal, -1 back)",
        "SamplingFrequency": float(sampling_rate_hz),
        "SamplingFrequencyEffective": effective,
        "TrackingSystemName": spec["TrackingSystemName"],
        "Manufacturer": spec["Manufacturer"],
        "ManufacturersModelName": spec["ManufacturersModelName"],
        "RecordingDuration": float(time[-1] - time[0]) if len(time) > 1 else 0.0,
        "MotionChannelCount": int(len(channel_table)),
        **{f"{kind}ChannelCount": int(n) for kind, n in sorted(counts.items())},
        "TrackedPointsCount": 1,
        "MissingValues": "n/a",
        "SubjectArtefactDescription": f"episode outcome: {episode.get('outcome', 'n/a')}",
        # not BIDS keys: the units of every channel (also in channels.tsv) and the episode labels
        "ChannelUnits": {c[1]: c[5] for c in channels},
        "EpisodeLabels": {c: episode[c] for c in SCANS_COLUMNS if c in episode},
    }
    motion_json = _write_json(folder / f"{stem}_motion.json", sidecar)
    channels_json = _write_json(
        folder / f"{stem}_channels.json",
        {
            "reference_frame": {
                "Description": "reference frame of the channel",
                "Levels": {
                    spec["reference_frame"]: {
                        "Description": f"{spec['frame']} (positions in mm, velocities in mm/s, forces in N)",
                        "SpatialAxes": "n/a",
                        "RotationRule": "n/a",
                        "RotationOrder": "n/a",
                    }
                },
            },
            "description": {"Description": "what the channel holds"},
        },
    )
    return [motion_tsv, motion_json, channels_tsv, channels_json]


def _write_derivatives(
    root: Path,
    episodes: pd.DataFrame,
    samples: pd.DataFrame,
    metrics: pd.DataFrame | None,
    policies: pd.DataFrame | None,
) -> list[Path]:
    folder = root / "derivatives" / "tahsc"
    written = [
        _write_json(
            folder / "dataset_description.json",
            {
                "Name": "TAHSC episode and epoch measures",
                "BIDSVersion": BIDS_VERSION,
                "DatasetType": "derivative",
                "GeneratedBy": [
                    {
                        "Name": "tahsc",
                        "Version": _version(),
                        "Description": "analysis.metrics.episode_metrics / epoch_metrics",
                    }
                ],
                "SourceDatasets": [{"URL": "../../"}],
            },
        )
    ]
    if metrics is None and samples is not None and len(samples):
        metrics = episode_metrics(samples)
    if len(episodes):
        table = episodes
        if metrics is not None and len(metrics):
            table = episodes.merge(metrics.drop(columns=["duration_s"], errors="ignore"), on="episode_id", how="left")
        table = table.assign(participant_id=["sub-" + bids_label(s) for s in table["subject"]])
        written.append(_write_tsv(folder / "episodes.tsv", table))
        written.append(_write_json(folder / "episodes.json", _column_descriptions(list(table.columns))))
        epochs = epoch_metrics(episodes, metrics)
        written.append(_write_tsv(folder / "epochs.tsv", epochs))
        written.append(_write_json(folder / "epochs.json", _column_descriptions(list(epochs.columns))))
    if policies is not None and len(policies):
        written.append(_write_tsv(folder / "policies.tsv", policies))
        written.append(_write_json(folder / "policies.json", _column_descriptions(list(policies.columns))))
    return written
