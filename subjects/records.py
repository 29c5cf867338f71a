"""The study's vocabulary and the validation of what callers hand the store (episode metadata,
NASA-TLX scores, demographics, timestamps). Pure functions; nothing here touches the database."""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, SupportsFloat, SupportsIndex

import numpy as np

from tahsc.vocabulary import OUTCOMES

STAGES = ("familiarization", "pre", "training", "post")
CONDITIONS = ("none", "policy-zero", "own")
PHASES = ("train", "test")
DIRECTIONS = (1, -1)
SESSION_STATUSES = ("running", "paused", "finished", "aborted")
HANDEDNESS = ("left", "right", "ambidextrous")
SEXES = ("female", "male", "other", "undisclosed")
TLX_SUBSCALES = ("mental", "physical", "temporal", "performance", "effort", "frustration")

_AGE_BAND = re.compile(r"^(\d{1,3})-(\d{1,3})$|^(\d{1,3})\+$")
_STUDY_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")

# Keys of the `meta` dict Store.add_episode takes. The session is named either by `session_id` or
# by `subject` + `session` (number) [+ `study`].
EPISODE_REQUIRED = (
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
    "mean_speed_mm_s",
    "mean_force_n",
    "x_mm_s",
    "started_at",
)
EPISODE_OPTIONAL = ("policy_id", "info", "first_frame_path")
EPISODE_SESSION_KEYS = ("session_id", "study", "subject", "session")


def utc_now() -> datetime:
    return datetime.now(UTC)


def to_utc(value: object, what: str) -> datetime:
    """A timezone-aware UTC datetime from an aware datetime, an ISO 8601 string with an offset
    (or `Z`), or POSIX seconds. Naive datetimes are refused: they are ambiguous."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return datetime.fromtimestamp(float(value), UTC)
    if isinstance(value, str):
        try:
            value = datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError as exc:
            raise ValueError(f"{what} {value!r} is not an ISO 8601 timestamp") from exc
    if not isinstance(value, datetime):
        raise ValueError(f"{what} must be a datetime, ISO 8601 string or POSIX seconds, got {value!r}")
    if value.tzinfo is None or value.utcoffset() is None:
        raise ValueError(
            f"{what} {value.isoformat()} has no time zone; pass an aware datetime "
            "(datetime.now(UTC)) or a string ending in Z / +hh:mm"
        )
    return value.astimezone(UTC)


def iso_utc(value: datetime | None) -> str:
    """ISO 8601 UTC with microseconds and a trailing Z; '' for None."""
    if value is None:
        return ""
    return value.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def choice(value: object, allowed: tuple, what: str) -> Any:
    if value not in allowed:
        raise ValueError(f"{what} {value!r} is not one of {', '.join(map(repr, allowed))}")
    return value


def integer(value: object, what: str, *, minimum: int | None = None) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{what} must be an integer, got the bool {value!r}")
    try:
        if not isinstance(value, SupportsIndex):
            raise TypeError
        out = operator.index(value)
    except TypeError:
        raise ValueError(f"{what} must be an integer, got {value!r}") from None
    if minimum is not None and out < minimum:
        raise ValueError(f"{what} must be >= {minimum}, got {out}")
    return out


def finite(value: object, what: str, *, minimum: float | None = None, maximum: float | None = None) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{what} must be a number, got the bool {value!r}")
    try:
        if not isinstance(value, (str, bytes, bytearray, memoryview, SupportsFloat, SupportsIndex)):
            raise TypeError  # what float() takes (or raises TypeError for)
        out = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a number, got {value!r}") from None
    if not math.isfinite(out):
        raise ValueError(f"{what} must be finite, got {out}")
    if minimum is not None and out < minimum:
        raise ValueError(f"{what} must be >= {minimum}, got {out}")
    if maximum is not None and out > maximum:
        raise ValueError(f"{what} must be <= {maximum}, got {out}")
    return out


def study_name(name: object) -> str:
    if not isinstance(name, str) or not _STUDY_NAME.fullmatch(name):
        raise ValueError(
            f"study name {name!r} refused: use 1-64 letters, digits, '_', '-' or '.', starting with a letter or digit"
        )
    return name


def age_band(value: object) -> str | None:
    """`'25-29'` or `'65+'` (a band, never an exact birth date), or None."""
    if value is None:
        return None
    m = _AGE_BAND.fullmatch(value) if isinstance(value, str) else None
    if not isinstance(value, str) or not m or (m.group(1) is not None and int(m.group(1)) >= int(m.group(2))):
        raise ValueError(f"age_band {value!r} refused: use a band such as '25-29' or '65+'")
    return value


def episode_fields(meta: Mapping[str, Any]) -> dict[str, Any]:
    """Validate the episode part of `Store.add_episode`'s meta; return the column values."""
    known = set(EPISODE_REQUIRED) | set(EPISODE_OPTIONAL) | set(EPISODE_SESSION_KEYS)
    unknown = sorted(set(meta) - known)
    if unknown:
        raise ValueError(
            f"episode meta has unknown key(s) {unknown}; allowed: {sorted(known)} "
            "(jitter figures and other extras go in meta['info'])"
        )
    missing = [k for k in EPISODE_REQUIRED if k not in meta]
    if missing:
        raise ValueError(f"episode meta is missing {missing}")
    condition = choice(meta["condition"], CONDITIONS, "condition")
    policy_id = meta.get("policy_id") or None
    if condition == "none" and policy_id is not None:
        raise ValueError(
            f"episode with condition 'none' names policy {policy_id!r}; an unassisted episode "
            "has no policy (pass policy_id=None)"
        )
    if policy_id is not None and not isinstance(policy_id, str):
        raise ValueError(f"policy_id must be a policy id string or None, got {policy_id!r}")
    timeout = meta["timeout"]
    if not isinstance(timeout, (bool, np.bool_)):
        raise ValueError(f"timeout must be a bool, got {timeout!r}")
    info = meta.get("info") or {}
    if not isinstance(info, Mapping):
        raise ValueError(f"info must be a dict, got {type(info).__name__}")
    frame = meta.get("first_frame_path")
    return {
        "stage": choice(meta["stage"], STAGES, "stage"),
        "block": integer(meta["block"], "block", minimum=0),
        "condition": condition,
        "epoch": integer(meta["epoch"], "epoch", minimum=1),
        "phase": choice(meta["phase"], PHASES, "phase"),
        "episode": choice(integer(meta["episode"], "episode"), (0, 1), "episode"),
        "direction": choice(integer(meta["direction"], "direction"), DIRECTIONS, "direction"),
        "outcome": choice(meta["outcome"], OUTCOMES, "outcome"),
        "timeout": bool(timeout),
        "duration_s": finite(meta["duration_s"], "duration_s", minimum=0.0),
        "reward": finite(meta["reward"], "reward"),
        "mean_speed_mm_s": finite(meta["mean_speed_mm_s"], "mean_speed_mm_s", minimum=0.0),
        "mean_force_n": finite(meta["mean_force_n"], "mean_force_n", minimum=0.0),
        "policy_id": policy_id,
        "x_mm_s": finite(meta["x_mm_s"], "x_mm_s", minimum=0.0),
        "started_at": to_utc(meta["started_at"], "started_at"),
        "info": dict(info),
        "first_frame_path": None if frame is None else str(Path(frame)),
    }


def tlx_scores(scores: Mapping[str, Any]) -> dict[str, float]:
    """The six raw NASA-TLX subscales, each 0-100; exactly these keys."""
    missing = [k for k in TLX_SUBSCALES if k not in scores]
    extra = sorted(set(scores) - set(TLX_SUBSCALES))
    if missing or extra:
        raise ValueError(f"NASA-TLX scores need exactly {list(TLX_SUBSCALES)}; missing {missing}, unknown {extra}")
    return {k: finite(scores[k], f"NASA-TLX {k}", minimum=0.0, maximum=100.0) for k in TLX_SUBSCALES}
