"""`tahsc sim train`: run the reproduction and write curves.csv, summary.json, the figure and the
policies."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from tahsc.vocabulary import TaskSource

TASK_SOURCES: tuple[str, ...] = tuple(s.value for s in TaskSource)


def reproduction_figures(curves: pd.DataFrame, unassisted_time_s: float) -> dict[str, float | dict[str, float]]:
    """The figures the reproduction's targets are stated in (docs/simulation.md): the unassisted
    epoch time, and per testing epoch its mean time, reduction, reward and time-outs."""
    test = curves[curves.phase == "test"]
    out: dict[str, float | dict[str, float]] = {"unassisted_epoch_time_s": unassisted_time_s}
    for epoch in sorted(test.epoch.unique()):
        g = test[test.epoch == epoch]
        t = float(g.time_s.mean())
        out[f"test_epoch_{epoch}"] = {
            "time_s": t,
            "reduction_vs_unassisted": 1.0 - t / unassisted_time_s,
            "reward": float(g.reward.mean()),
            "timeouts": int(g.timeouts.sum()),
        }
    return out


def sim_train(
    out: Path,
    seeds: int = 5,
    epochs: int = 25,
    processes: int | None = None,
    demos: str | None = None,
    paper_lr: bool = False,
    task_source: str = "given",
    first_seed: int = 0,
    quiet: bool = False,
    user_model: str = "effort",
    task_aux_weight: float | None = None,
) -> dict:
    if seeds < 1 or epochs < 1:
        raise ValueError("--seeds and --epochs must be at least 1")
    if demos is not None and not Path(demos).exists():
        raise FileNotFoundError(f"demo dataset {demos} does not exist")
    # torch and the figures' libraries after the cheap checks: a bad argument is refused in 0.3 s,
    # not after 5 s of imports
    from tahsc.analysis.sim_curves import plot_learning_curves
    from tahsc.controller.ddpg import DDPGConfig
    from tahsc.controller.training import TrainConfig
    from tahsc.simstudy.config import RunConfig
    from tahsc.simstudy.reproduction import CURVE_COLUMNS, SimSetup, run_seeds

    ddpg = DDPGConfig(actor_lr=1e-3, critic_lr=1e-4) if paper_lr else DDPGConfig()
    if task_source not in TASK_SOURCES:
        raise ValueError(f"--task-source must be {' or '.join(TASK_SOURCES)}, not {task_source!r}")
    if task_aux_weight is not None:
        if not (task_aux_weight >= 0 and np.isfinite(task_aux_weight)):
            raise ValueError(f"--task-aux-weight must be a finite number >= 0, got {task_aux_weight}")
        ddpg = replace(ddpg, task_aux_weight=float(task_aux_weight))
    config = RunConfig(replace(TrainConfig(), epochs=epochs, ddpg=ddpg, task_source=task_source))
    out.mkdir(parents=True, exist_ok=True)
    seed_list = list(range(first_seed, first_seed + seeds))
    t0 = time.perf_counter()
    bar = None
    if not quiet:
        from tqdm import tqdm

        bar = tqdm(total=seeds * epochs, unit="epoch", desc=f"training {seeds} seed(s)")
    results = run_seeds(
        config,
        seed_list,
        setup=SimSetup(
            demos_path=demos,
            sim_overrides={} if user_model == "effort" else {"effort_gain": 0.0},
            camera=task_source == TaskSource.CAMERA,
            frames_dir=str(out / "frames") if task_source == TaskSource.CAMERA else None,
        ),
        processes=processes,
        on_progress=(lambda s, k, n: bar.update(1)) if bar else None,
    )
    if bar:
        bar.close()
    wall = time.perf_counter() - t0
    curves = pd.DataFrame([r for res in results for r in res.rows], columns=CURVE_COLUMNS)
    curves.to_csv(out / "curves.csv", index=False)
    unassisted = float(np.mean([r.summary["unassisted_epoch_time_s"] for r in results]))
    unassisted_reward = float(np.mean([r.summary["unassisted_epoch_reward"] for r in results]))
    (out / "policies").mkdir(exist_ok=True)
    for r in results:
        (out / "policies" / f"seed-{r.summary['seed']}.pt").write_bytes(r.policy)
    fig = plot_learning_curves(curves, unassisted, unassisted_reward)
    fig.savefig(out / "learning_curves.png", dpi=150)
    figures = reproduction_figures(curves, unassisted)
    figures["push_along_path_n"] = {str(r.summary["seed"]): r.summary["push_along_path_n"] for r in results}
    summary = {
        "unassisted_epoch_time_s": unassisted,
        "unassisted_epoch_reward": unassisted_reward,
        "x_mm_s": float(np.mean([r.summary["x_mm_s"] for r in results])),
        "x_mm_s_per_seed": {str(r.summary["seed"]): r.summary["x_mm_s"] for r in results},
        "seeds": seed_list,
        "epochs": epochs,
        "wall_time_s": wall,
        "config": config.to_dict(),
        "user_model": user_model,
        "figures": figures,
        "per_seed": [r.summary for r in results],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
