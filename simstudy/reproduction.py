"""The paper's simulation study: Algorithm 1 on the simulator for several seeds, in parallel
processes, with the unassisted baseline measured in the same run."""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from tahsc.controller.policy_file import policy_bytes
from tahsc.rig.demos import DemoSet, default_demos
from tahsc.rig.sim import SimConfig, SimRig
from tahsc.rig.synthetic_camera import SyntheticCamera
from tahsc.simstudy.config import RunConfig
from tahsc.simstudy.training import train_run
from tahsc.vocabulary import TaskSource

CURVE_COLUMNS = ["seed", "epoch", "phase", "reward", "time_s", "mean_speed", "mean_force", "timeouts"]


@dataclass
class SeedResult:
    rows: list[dict[str, Any]]
    summary: dict[str, Any]
    policy: bytes
    wall_s: float


@dataclass(frozen=True)
class SimSetup:
    """How to build the simulator for one seed (picklable, so seeds can run in other processes)."""

    demos_path: str | None = None
    sim_overrides: dict[str, Any] = field(default_factory=dict)
    camera: bool = False
    """Give the simulator a synthetic camera (for task_source 'camera')."""
    frames_dir: str | None = None
    """Where the camera task source saves the first frames it used (one folder per seed)."""


def make_sim_rig(setup: SimSetup, seed: int) -> SimRig:
    """The simulator a seed trains (or is checked) on: the demos, the simulator settings and, for
    the camera task source, a synthetic camera seeded from the same seed."""
    demos = DemoSet.load(setup.demos_path) if setup.demos_path else default_demos()
    camera = SyntheticCamera(seed + 5000, width=320, height=240) if setup.camera else None
    return SimRig(demos, replace(SimConfig(), **setup.sim_overrides), seed=seed, camera=camera)


def run_seed(
    config: RunConfig, seed: int, setup: SimSetup = SimSetup(), progress: Callable[[str, int], None] | None = None
) -> SeedResult:
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rig = make_sim_rig(setup, seed)
    frame_dir = f"{setup.frames_dir}/seed-{seed}" if setup.frames_dir else None
    run = train_run(rig, config, seed, progress=progress, frame_dir=frame_dir)
    summary = run.summary
    source = config.train.task_source
    task_arch: dict[str, Any] = {"task_source": source, "task_dim": 1}
    if source == TaskSource.CAMERA:
        task_arch["detector"] = {
            "weights": "random" if summary.get("random_vgg_weights") else "file",
            "seed": seed,
            "mode": "first",
            "input_px": 160,
        }
    meta = {
        "omega_mm": config.train.episode.omega_mm,
        "f_max_n": config.train.episode.f_max_n,
        "x_mm_s": summary["x_mm_s"],
        "hyperparameters": config.to_dict(),
        "architecture": task_arch,
        "seed": seed,
        "trained_on": "simulator",
    }
    return SeedResult(run.rows, summary, policy_bytes(run.ctrl.agent.actor, meta), time.perf_counter() - t0)


def _worker(args: tuple[RunConfig, int, SimSetup, Any]) -> SeedResult:
    config, seed, setup, queue = args
    progress = (lambda kind, n: queue.put((seed, kind, n))) if queue is not None else None
    return run_seed(config, seed, setup, progress)


def _seed_progress(on_progress: Callable[[int, str, int], None] | None, seed: int) -> Callable[[str, int], None] | None:
    if on_progress is None:
        return None
    return lambda kind, n: on_progress(seed, kind, n)


def run_seeds(
    config: RunConfig,
    seeds: list[int],
    *,
    setup: SimSetup = SimSetup(),
    processes: int | None = None,
    on_progress: Callable[[int, str, int], None] | None = None,
) -> list[SeedResult]:
    """Run the seeds, `processes` at a time (default: the CPU count, at most 2 here), each on one
    torch thread. `on_progress(seed, kind, n)` is called in this process as epochs finish."""
    processes = processes or min(len(seeds), os.cpu_count() or 1)
    if processes <= 1:
        return [run_seed(config, s, setup, _seed_progress(on_progress, s)) for s in seeds]
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        queue = manager.Queue()
        with ctx.Pool(processes) as pool:
            pending = pool.map_async(_worker, [(config, s, setup, queue) for s in seeds])
            while not pending.ready() or not queue.empty():
                try:
                    seed, kind, n = queue.get(timeout=0.2)
                except Exception:
                    continue
                if on_progress is not None:
                    on_progress(seed, kind, n)
            results = pending.get()
    return results


__all__ = ["CURVE_COLUMNS", "SeedResult", "SimSetup", "make_sim_rig", "run_seed", "run_seeds"]
