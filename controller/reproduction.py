"""The paper's simulation study: Algorithm 1 on the simulator for several seeds, in parallel
processes, with the unassisted baseline measured in the same run."""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from typing import Callable

from tahsc.controller.policy_file import policy_bytes
from tahsc.controller.training import TrainConfig, train_run

CURVE_COLUMNS = ["seed", "epoch", "phase", "reward", "time_s", "mean_speed", "mean_force", "timeouts"]


@dataclass
class SeedResult:
    rows: list[dict]
    summary: dict
    policy: bytes
    wall_s: float


@dataclass(frozen=True)
class SimSetup:
    """How to build the simulator for one seed (picklable, so seeds can run in other processes)."""

    demos_path: str | None = None
    sim_overrides: dict = field(default_factory=dict)
    camera: bool = False
    """Give the simulator a synthetic camera (for task_source 'camera')."""
    frames_dir: str | None = None
    """Where the camera task source saves the first frames it used (one folder per seed)."""


def make_sim_rig(setup: SimSetup, seed: int):
    """The simulator a seed trains (or is checked) on: the demos, the simulator settings and, for
    the camera task source, a synthetic camera seeded from the same seed."""
    from dataclasses import replace

    from tahsc.rig.demos import DemoSet, default_demos
    from tahsc.rig.sim import SimConfig, SimRig

    demos = DemoSet.load(setup.demos_path) if setup.demos_path else default_demos()
    camera = None
    if setup.camera:
        from tahsc.rig.synthetic_camera import SyntheticCamera

        camera = SyntheticCamera(seed + 5000, width=320, height=240)
    return SimRig(demos, replace(SimConfig(), **setup.sim_overrides), seed=seed, camera=camera)


def run_seed(config: TrainConfig, seed: int, setup: SimSetup = SimSetup(), progress=None) -> SeedResult:
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    rig = make_sim_rig(setup, seed)
    frame_dir = f"{setup.frames_dir}/seed-{seed}" if setup.frames_dir else None
    rows, summary, ctrl = train_run(rig, config, seed, progress=progress, frame_dir=frame_dir)
    task_arch = {"task_source": config.task_source, "task_dim": 1}
    if config.task_source == "camera":
        task_arch["detector"] = {"weights": "random" if summary.get("random_vgg_weights") else "file",
                                 "seed": seed, "mode": "first", "input_px": 160}
    meta = {
        "omega_mm": config.episode.omega_mm,
        "f_max_n": config.episode.f_max_n,
        "x_mm_s": summary["x_mm_s"],
        "hyperparameters": config.to_dict(),
        "architecture": task_arch,
        "seed": seed,
        "trained_on": "simulator",
    }
    return SeedResult(rows, summary, policy_bytes(ctrl.agent.actor, meta), time.perf_counter() - t0)


def _worker(args):
    config, seed, setup, queue = args
    progress = (lambda kind, n: queue.put((seed, kind, n))) if queue is not None else None
    return run_seed(config, seed, setup, progress)


def run_seeds(
    config: TrainConfig,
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
        return [run_seed(config, s, setup, (lambda k, n, s=s: on_progress(s, k, n)) if on_progress else None) for s in seeds]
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
