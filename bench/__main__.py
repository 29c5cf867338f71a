"""`python -m bench`: prints the platform's speed figures. One torch thread throughout.

Set BENCH_SKIP=repro,camera,report,app,... to skip parts (runtimes = the VGG16 base through ONNX
Runtime and OpenCV against torch, ~1-2 min; repro = the default 5-seed reproduction,
~2-3 min; camera = the camera task source, 3 seeds, ~3-4 min; ceiling = the personalization ceiling
at spreads 0 and 1, ~2 min; fit = the subject fit's parameter recovery over 12 subjects, ~3-7 min;
power = the quick power analysis, ~15-20 min).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

torch.set_num_threads(1)
SKIP = set(filter(None, os.environ.get("BENCH_SKIP", "").split(",")))
RESULTS: dict[str, Any] = {}


def section(name: str) -> None:
    print(f"\n== {name}", flush=True)


def make_ours() -> tuple[Callable[[int], None], Callable[[], object]]:
    from tahsc.controller.ddpg import DDPG

    ag = DDPG(7)
    rng = np.random.default_rng(0)
    m = 20_000
    ag.buffer.add_batch(
        rng.normal(size=(m, 7)),
        rng.uniform(-0.5, 0.5, (m, 3)),
        rng.normal(size=m),
        rng.normal(size=(m, 7)),
        np.zeros(m),
    )

    def step(n: int) -> None:
        for _ in range(n):
            ag.update()

    obs = rng.normal(size=7)
    return step, (lambda: ag.act(obs))


def make_sb3() -> tuple[Callable[[int], object], Callable[[], object]] | None:
    try:
        import gymnasium as gym
        from gymnasium import spaces
        from stable_baselines3 import DDPG as SB3DDPG
    except ImportError:
        return None

    class Env(gym.Env):
        observation_space = spaces.Box(-1, 1, (7,), np.float32)
        action_space = spaces.Box(-1, 1, (3,), np.float32)

        def reset(
            self, seed: int | None = None, options: dict[str, Any] | None = None
        ) -> tuple[np.ndarray, dict[str, Any]]:
            return np.zeros(7, np.float32), {}

        def step(self, a: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
            return np.random.randn(7).astype(np.float32), 0.0, False, False, {}

    model = SB3DDPG(
        "MlpPolicy",
        Env(),
        batch_size=64,
        policy_kwargs=dict(net_arch=[400, 300]),
        learning_starts=0,
        device="cpu",
        verbose=0,
    )
    model.learn(2000)
    obs = np.zeros(7, np.float32)
    return (lambda n: model.train(gradient_steps=n, batch_size=64)), (lambda: model.predict(obs, deterministic=True))


def latency_us(fn: Callable[[], object], n: int = 5000) -> tuple[float, float]:
    lat: list[int] = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        lat.append(time.perf_counter_ns() - t0)
    return float(np.percentile(lat, 50)) / 1e3, float(np.percentile(lat, 99)) / 1e3


def bench_updates(rounds: int = 6, block: int = 100) -> dict[str, Any]:
    """Both implementations' updates in interleaved blocks, so machine load hits both alike;
    the median block rate of each."""
    ours_step, ours_act = make_ours()
    sb3 = make_sb3()
    ours_step(20)
    if sb3:
        sb3[0](20)
    rates: dict[str, list[float]] = {"ours": [], "sb3": []}
    for _ in range(rounds):
        for name, step in (("ours", ours_step), ("sb3", sb3[0] if sb3 else None)):
            if step is None:
                continue
            t = time.perf_counter()
            step(block)
            rates[name].append(block / (time.perf_counter() - t))
    out = {"updates_per_s": float(np.median(rates["ours"]))}
    out["act_p50_us"], out["act_p99_us"] = latency_us(ours_act)
    if sb3:
        out["sb3_updates_per_s"] = float(np.median(rates["sb3"]))
        out["sb3_predict_p50_us"], out["sb3_predict_p99_us"] = latency_us(sb3[1], 2000)
    return out


def reproduction(check: bool = False, **options: Any) -> tuple[float, dict[str, Any]]:
    """`tahsc sim train` with these options into a scratch directory: wall time (s), figures.
    check: also `tahsc sim check` each seed's policy on fresh scenes (figures["fresh_scenes"], by
    seed; not in the wall time)."""
    from tahsc.study.sim_check import sim_check
    from tahsc.study.sim_train import sim_train

    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the camera's random VGG16 weights without a weights file
        t = time.perf_counter()
        summary = sim_train(Path(d), quiet=True, **options)
        wall = time.perf_counter() - t
        figures = summary["figures"]
        if check:
            figures["fresh_scenes"] = {
                str(s): sim_check(Path(d) / "policies" / f"seed-{s}.pt") for s in summary["seeds"]
            }
        return wall, figures


def command(args: list[str]) -> tuple[float, int]:
    """Run a command of the project as a user would (its own output printed); wall time, exit code."""
    t = time.perf_counter()
    code = subprocess.call(args, env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"))
    return time.perf_counter() - t, code


SECTIONS = (
    "updates",
    "store",
    "vision",
    "runtimes",
    "loop",
    "app",
    "report",
    "repro",
    "camera",
    "ceiling",
    "fit",
    "power",
)
"""The sections, in the order they run; BENCH_SKIP takes these names."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="sections: " + ", ".join(SECTIONS),
    )
    parser.parse_args(argv)
    unknown = SKIP - set(SECTIONS)
    if unknown:
        raise SystemExit(
            f"BENCH_SKIP names no section {', '.join(sorted(unknown))}; the sections: " + ", ".join(SECTIONS)
        )
    if "updates" not in SKIP:
        section("DDPG updates (batch 64, 400-300 networks, one thread) and action latency")
        r = bench_updates()
        RESULTS["ddpg"] = r
        print(
            f"TAHSC DDPG: {r['updates_per_s']:.0f} updates/s; act p50 {r['act_p50_us']:.1f} us, p99 {r['act_p99_us']:.1f} us (target p99 < 100 us)"
        )
        if "sb3_updates_per_s" in r:
            print(
                f"SB3 DDPG train(): {r['sb3_updates_per_s']:.0f} updates/s; predict() p50 {r['sb3_predict_p50_us']:.1f} us, p99 {r['sb3_predict_p99_us']:.1f} us"
            )
            print(
                f"ratio updates/s TAHSC / SB3: {r['updates_per_s'] / r['sb3_updates_per_s']:.2f}x (target >= 1.5x, stretch 3x)"
            )
        else:
            print("stable-baselines3 not installed: `pip install -e .[bench]`")

    if "store" not in SKIP:
        section("Store: commit one 300-sample episode (SQLite, WAL, synchronous=FULL)")
        from bench.store import bench_commit_episode

        with tempfile.TemporaryDirectory() as d:
            r = bench_commit_episode(d)
        RESULTS["store"] = r
        print({k: (round(v, 2) if isinstance(v, float) else v) for k, v in r.items()}, "(target < 20 ms)")

    if "vision" not in SKIP:
        section("Task detector: first-frame VGG16 features (160x160, one thread)")
        from bench.vision import bench_backends

        # every kernel choice, interleaved with a second "auto" run, so a lab sees which is
        # fastest on its CPU (TaskDetector(conv_backend=...) picks one)
        r = bench_backends()
        others = r.pop("p50_ms_by_backend")
        RESULTS["vision"] = dict(r, p50_ms_by_backend=others)
        print({k: (round(v, 1) if isinstance(v, float) else v) for k, v in r.items()}, "(target < 150 ms)")
        print("p50 ms by conv_backend:", others)

    if "runtimes" not in SKIP:
        section("The frozen VGG16 base through torch, ONNX Runtime and OpenCV dnn (interleaved, one thread)")
        from bench.vgg16_runtimes import PATHS, available, cold, steady, summary

        paths = available(PATHS)
        r = {
            "load_before": [round(v, 2) for v in os.getloadavg()],
            "steady": steady(paths, rounds=12),
            "cold": cold(paths, reps=3),
        }
        r["load_after"] = [round(v, 2) for v in os.getloadavg()]
        RESULTS["runtimes"] = r
        print(summary(r), "(target: steady p50 < 150 ms; features within 1e-4 of the scale)")

    if "loop" not in SKIP:
        section("Control loop at 100 Hz with the emulated rig (simulated user + pty Dobot), no training")
        from bench.loop import bench_loop_jitter

        r = bench_loop_jitter(5.0)
        RESULTS["loop"] = {k: v for k, v in r.items() if isinstance(v, (int, float, str))}
        print(RESULTS["loop"], "(target p99 < 1 ms)")

    if "app" not in SKIP:
        section("Control loop with the app's Session page open (emulated rig, Subject 0's first blocks)")
        from bench.app_jitter import page_jitter

        RESULTS["app"] = page_jitter()
        for r in RESULTS["app"]:
            print(r, "(target p99 < 1 ms)")

    if "report" not in SKIP:
        section("Report of a 20-subject simulated study")
        from bench.report import bench_report

        r = bench_report(20)
        RESULTS["report"] = {k: v for k, v in r.items() if isinstance(v, (int, float, str))}
        print(RESULTS["report"], "(target < 30 s)")

    if "repro" not in SKIP:
        section("Wall time of the default reproduction (tahsc sim train, 5 seeds, 25 epochs)")
        wall, figs = reproduction()
        RESULTS["repro"] = {"wall_s": wall, "figures": figs}
        print(f"wall time {wall:.0f} s on {os.cpu_count()} cores")
        print(json.dumps(figs, indent=1))

    if "camera" not in SKIP:
        section("Camera task source (tahsc sim train --task-source camera, 3 seeds, 25 epochs)")
        wall, figs = reproduction(check=True, seeds=3, task_source="camera")
        RESULTS["camera"] = {"wall_s": wall, "figures": figs}
        print(f"wall time {wall:.0f} s; unassisted {figs['unassisted_epoch_time_s']:.2f} s per epoch")
        for e in (20, 25):
            g = figs[f"test_epoch_{e}"]
            print(
                f"testing epoch {e}: {g['time_s']:.2f} s, {100 * g['reduction_vs_unassisted']:.1f}% below "
                f"unassisted (target >= 20%), {g['timeouts']} timeouts"
            )
        print("push along the path (N, mean +- standard error over each direction's episodes; target > 0 both ways):")
        for seed, push in figs["push_along_path_n"].items():
            print(
                f"  seed {seed}: "
                + ", ".join(
                    f"{d} {push[d]:+.2f} +- {push['se'][d]:.2f} ({push['episodes_positive'][d]:.0%} of "
                    f"{push['episodes']} episodes > 0)"
                    for d in ("+1", "-1")
                )
            )
        print("the same policies on fresh scenes (tahsc sim check, simulator seed 1000):")
        for seed, chk in figs["fresh_scenes"].items():
            push = chk["push_along_path_n"]
            print(
                f"  seed {seed}: {100 * chk['reduction_vs_unassisted']:.1f}% below unassisted; push "
                + ", ".join(
                    f"{d} {push[d]:+.2f} +- {push['se'][d]:.2f} ({push['episodes_positive'][d]:.0%} > 0)"
                    for d in ("+1", "-1")
                )
            )

    tahsc = str(Path(sys.executable).with_name("tahsc"))
    if "ceiling" not in SKIP:
        section("Personalization ceiling (tahsc population ceiling, personalization protocol, 8 subjects)")
        RESULTS["ceiling"] = {}
        for spread in ("1", "0"):
            out = f"runs/bench-ceiling-{spread}"
            wall, code = command(
                [
                    tahsc,
                    "population",
                    "ceiling",
                    "--protocol",
                    "personalization",
                    "--subjects",
                    "8",
                    "--spread",
                    spread,
                    "--out",
                    out,
                ]
            )
            import pandas as pd

            table = pd.read_csv(Path(out) / "ceiling.csv") if code == 0 else None
            gain = None if table is None else table[table["subject"] != "S00"]["personal_gain_s"]
            RESULTS["ceiling"][spread] = {
                "wall_s": wall,
                "exit": code,
                "median_gain_s": None if gain is None else float(gain.median()),
                "subjects_gain_ge_0_2": None if gain is None else int((gain >= 0.2).sum()),
            }
            print(
                f"spread {spread}: {RESULTS['ceiling'][spread]} (target: spread 1 gain >= 0.2 s for most "
                f"subjects; spread 0 ~0)"
            )

    if "fit" not in SKIP:
        section("Subject fit: parameter recovery over 12 simulated subjects (python -m protocol.fit recovery)")
        wall, code = command(
            [
                sys.executable,
                "-m",
                "tahsc.protocol.fit",
                "recovery",
                "--subjects",
                "12",
                "--out",
                "runs/bench-fit-recovery",
            ]
        )
        RESULTS["fit"] = {"wall_s": wall, "exit": code}
        print(f"wall time {wall:.0f} s (the median relative errors per trait are in the table above)")

    if "power" not in SKIP:
        section("Power analysis, quick run (tahsc study power, personalization-quick protocol)")
        out = tempfile.mkdtemp(prefix="bench-power-")  # a fresh pool (an existing one is continued)
        args = [
            tahsc,
            "study",
            "power",
            "--protocol",
            "personalization-quick",
            "--n",
            "3,4,6,8",
            "--spread",
            "0,1",
            "--pool",
            "12",
            "--pz-seeds",
            "3",
            "--simulations",
            "2000",
            "--seed",
            "0",
            "--out",
            out,
        ]
        wall, code = command(args)
        RESULTS["power"] = {"wall_s": wall, "exit": code, "command": " ".join(args[1:])}
        print(f"wall time {wall:.0f} s (target < 20 min = 1200 s)")

    results = Path("runs/bench.json")
    results.parent.mkdir(exist_ok=True)
    results.write_text(json.dumps(RESULTS, indent=2, default=float))
    print(f"\nwrote {results}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
