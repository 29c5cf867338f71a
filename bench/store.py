"""How long committing one episode takes: `bench_commit_episode(tmp_dir)` (`make bench`, "Store";
`python -m bench.store`). Also the synthetic episodes the benchmark (and the store's tests) commit:
`synthetic_samples`, `synthetic_episode_meta`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from tahsc.subjects.store import Store
from tahsc.vocabulary import SAMPLE_VALUE_COLUMNS, Outcome, Samples


def synthetic_samples(n_steps: int = 300, *, seed: int = 0, dt_s: float = 0.01) -> np.ndarray:
    """An (n_steps, 14) samples array with plausible values (mm, mm/s, N), SAMPLE_VALUE_COLUMNS order."""
    rng = np.random.default_rng(seed)
    out = np.empty((n_steps, len(SAMPLE_VALUE_COLUMNS)))
    out[:, Samples.TIME] = np.arange(n_steps) * dt_s
    out[:, Samples.HAPTIC_POS] = np.cumsum(rng.normal(0.0, 0.5, (n_steps, 3)), axis=0)
    out[:, Samples.HAPTIC_VEL] = rng.normal(0.0, 50.0, (n_steps, 3))
    out[:, Samples.FORCE] = rng.normal(0.0, 0.3, (n_steps, 3))
    out[:, Samples.MANIP_POS] = out[:, Samples.HAPTIC_POS] * 1.5 + 200.0
    out[:, Samples.REWARD] = -np.abs(rng.normal(0.5, 0.2, n_steps))
    return out


def synthetic_episode_meta(session_id: int, **overrides: Any) -> dict[str, Any]:
    """A valid `Store.add_episode` meta for an unassisted pre-training test episode."""
    meta: dict[str, Any] = {
        "session_id": session_id,
        "stage": "pre",
        "block": 0,
        "condition": "none",
        "epoch": 1,
        "phase": "test",
        "episode": 0,
        "direction": 1,
        "outcome": Outcome.SUCCESSFUL.value,
        "timeout": False,
        "duration_s": 3.0,
        "reward": -120.5,
        "mean_speed_mm_s": 85.0,
        "mean_force_n": 0.0,
        "policy_id": None,
        "x_mm_s": 140.0,
        "started_at": datetime.now(UTC),
        "info": {"jitter_p99_ms": 0.4, "overruns": 0},
    }
    meta.update(overrides)
    return meta


def bench_commit_episode(
    tmp_dir: str | os.PathLike[str],
    *,
    n_episodes: int = 200,
    n_steps: int = 300,
    warmup: int = 10,
    synchronous: str = "FULL",
) -> dict[str, Any]:
    """Median and p95 wall time (ms) of `Store.add_episode` for one `n_steps`-sample episode on a
    fresh SQLite store in `tmp_dir` (WAL, `synchronous`), including validation and the commit."""
    root = Path(tmp_dir) / "bench-commit-episode"
    store = Store.open(root, synchronous=synchronous)
    try:
        store.add_study("bench", "# bench protocol\n", seed=0, exist_ok=True)
        code = store.add_subject("bench")
        session_id = store.open_session(code, rig="sim", study="bench")
        samples = synthetic_samples(n_steps)
        times_ms: list[float] = []
        for i in range(warmup + n_episodes):
            meta = synthetic_episode_meta(
                session_id, epoch=1 + i // 2, episode=i % 2, direction=1 if i % 2 == 0 else -1
            )
            start = time.perf_counter()
            store.add_episode(meta, samples)
            if i >= warmup:
                times_ms.append((time.perf_counter() - start) * 1000.0)
        store.finish_session(session_id)
    finally:
        store.close()
    times_ms.sort()
    return {
        "what": f"Store.add_episode, {n_steps} samples, SQLite WAL synchronous={synchronous}",
        "n_episodes": n_episodes,
        "n_steps": n_steps,
        "median_ms": statistics.median(times_ms),
        "p95_ms": times_ms[min(len(times_ms) - 1, int(round(0.95 * (len(times_ms) - 1))))],
        "max_ms": times_ms[-1],
        "budget_ms": 20.0,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.store", description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--synchronous", choices=("FULL", "NORMAL"), default="FULL")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        print(bench_commit_episode(d, n_episodes=args.episodes, synchronous=args.synchronous))


if __name__ == "__main__":
    main()
