"""The per-control-step samples of an episode: their column schema (units in the names) and the
conversion of an (n_steps, 14) array or a DataFrame into rows for one executemany insert.

Samples are stored as one row per step (not a blob) so `samples_table` and any SQL client see tidy
rows; a Core executemany of ~300 rows commits well inside the 20 ms budget (`bench.store`, `make bench`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

# the column order of a samples array (one row per control step, `step` is the row index),
# defined once in the bottom layer
from tahsc.vocabulary import SAMPLE_VALUE_COLUMNS

SAMPLE_COLUMNS: tuple[str, ...] = ("episode_id", "step", *SAMPLE_VALUE_COLUMNS)
"""Columns of the stored samples and of the tidy samples table."""


def sample_rows(episode_id: int, samples: np.ndarray | pd.DataFrame) -> list[tuple[Any, ...]]:
    """Rows (tuples in SAMPLE_COLUMNS order) for one episode's samples.

    `samples` is an array of shape (n_steps, 14) in SAMPLE_VALUE_COLUMNS order, or a DataFrame
    with those columns (and optionally `step`). Raises ValueError on a wrong shape, a missing or
    unknown column or a non-finite value, naming the column and step.
    """
    if isinstance(samples, pd.DataFrame):
        missing = [c for c in SAMPLE_VALUE_COLUMNS if c not in samples.columns]
        unknown = sorted(set(samples.columns) - set(SAMPLE_COLUMNS))
        if missing or unknown:
            raise ValueError(
                f"samples DataFrame for episode {episode_id}: missing columns {missing}, "
                f"unknown columns {unknown}; expected {list(SAMPLE_VALUE_COLUMNS)} (+ optional 'step')"
            )
        values = samples.loc[:, list(SAMPLE_VALUE_COLUMNS)].to_numpy(dtype=np.float64)
        steps = (
            samples["step"].to_numpy(dtype=np.int64)
            if "step" in samples.columns
            else np.arange(len(samples), dtype=np.int64)
        )
    else:
        values = np.asarray(samples, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != len(SAMPLE_VALUE_COLUMNS):
            raise ValueError(
                f"samples for episode {episode_id} must have shape (n_steps, "
                f"{len(SAMPLE_VALUE_COLUMNS)}) with columns {list(SAMPLE_VALUE_COLUMNS)}; "
                f"got shape {values.shape}"
            )
        steps = np.arange(len(values), dtype=np.int64)
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise ValueError(
            f"samples for episode {episode_id}: {SAMPLE_VALUE_COLUMNS[col]} at step "
            f"{int(steps[row])} is {values[row, col]}; the rig must turn non-finite readings "
            "into a fault, not a sample"
        )
    if len(np.unique(steps)) != len(steps) or (len(steps) and steps.min() < 0):
        raise ValueError(f"samples for episode {episode_id}: steps must be distinct and >= 0")
    return [(episode_id, step, *vals) for step, vals in zip(steps.tolist(), values.tolist())]


def insert_samples_sql(paramstyle: str) -> str | None:
    """A positional multi-row INSERT for the driver's paramstyle, or None if it has none.

    Executing it with `Connection.exec_driver_sql(sql, rows)` skips SQLAlchemy's per-row
    parameter processing, which costs more than SQLite's own insert (~4 ms per 300 rows)."""
    marker = {"qmark": "?", "format": "%s", "pyformat": "%s"}.get(paramstyle)
    if marker is None:
        return None
    return f"INSERT INTO samples ({', '.join(SAMPLE_COLUMNS)}) VALUES ({', '.join([marker] * len(SAMPLE_COLUMNS))})"
