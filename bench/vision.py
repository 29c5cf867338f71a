"""Speed of the task detector's first-frame features (`make bench`, "Task detector"): the time of
`TaskDetector.features` per frame on one thread, for each convolution backend, and the frozen base
through inference runtimes (`bench.vgg16_runtimes`). Target: p50 < 150 ms (docs/camera.md).

    python -m bench.vision            # the default backend, then every backend in turn
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from typing import Any

import numpy as np
import torch

from tahsc.controller.task_detector import TASK_IMAGE_SIZE_PX, RandomFeaturesWarning, TaskDetector
from tahsc.controller.vgg16 import ConvBackend, VGG16Base, nnpack_works


def bench_feature_extraction(
    n_frames: int = 30,
    *,
    conv_backend: ConvBackend = "auto",
    warmup: int = 3,
    frame_size: tuple[int, int] = (640, 480),
    seed: int = 0,
    verbose: bool = True,
) -> dict[str, Any]:
    """Time the first-frame feature extraction (resize + preprocess + VGG16 + pooling) on one
    thread, frames of `frame_size` (width, height). Returns wall-clock ms per frame (p50_ms, p99_ms,
    mean_ms, min_ms) and the thread's CPU ms (cpu_p50_ms, cpu_p99_ms): on a shared machine the wall
    time includes waiting for the core, the CPU time is what the extraction itself costs."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomFeaturesWarning)
        detector = TaskDetector(conv_backend=conv_backend, seed=seed, num_threads=1)
    rng = np.random.default_rng(seed)
    frames = [rng.integers(0, 256, (frame_size[1], frame_size[0], 3), dtype=np.uint8) for _ in range(4)]
    for i in range(warmup):
        detector.features(frames[i % 4])
    wall_ms, cpu_ms = [], []
    for i in range(n_frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        detector.features(frames[i % 4])
        wall_ms.append((time.perf_counter() - t0) * 1e3)
        cpu_ms.append((time.thread_time() - c0) * 1e3)
    t, c = np.asarray(wall_ms), np.asarray(cpu_ms)
    result = {
        "p50_ms": float(np.percentile(t, 50)),
        "p99_ms": float(np.percentile(t, 99)),
        "mean_ms": float(t.mean()),
        "min_ms": float(t.min()),
        "cpu_p50_ms": float(np.percentile(c, 50)),
        "cpu_p99_ms": float(np.percentile(c, 99)),
        "n_frames": int(n_frames),
        "threads": torch.get_num_threads(),
        "conv_backend": detector.base.conv_backend,
        "input_px": TASK_IMAGE_SIZE_PX,
        "frame_size": tuple(frame_size),
    }
    if verbose:
        print(
            f"task detector first-frame features ({frame_size[0]}x{frame_size[1]} -> "
            f"{TASK_IMAGE_SIZE_PX}x{TASK_IMAGE_SIZE_PX}, {result['conv_backend']}, "
            f"{result['threads']} thread): p50 {result['p50_ms']:.1f} ms, p99 {result['p99_ms']:.1f} ms "
            f"(CPU p50 {result['cpu_p50_ms']:.1f} ms)"
        )
    return result


def bench_backends(n_frames: int = 30) -> dict[str, Any]:
    """`bench_feature_extraction` with the default backend, then with every backend this machine
    runs (and "auto" again), with the per-layer plan of "auto"."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = bench_feature_extraction(n_frames, verbose=False)
        others = {}
        for backend in ("mkldnn", "nnpack", "winograd", "auto"):
            if backend == "nnpack" and not nnpack_works():
                continue
            others[backend] = round(
                bench_feature_extraction(
                    n_frames,
                    conv_backend=backend,
                    verbose=False,
                )["p50_ms"],
                1,
            )
    result["plan"] = ",".join(VGG16Base("auto").layer_plan())
    return dict(result, p50_ms_by_backend=others)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m bench.vision", description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=30)
    args = parser.parse_args(argv)
    print(json.dumps(bench_backends(args.frames)))


if __name__ == "__main__":
    main()
