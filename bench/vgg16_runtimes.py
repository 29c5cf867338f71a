"""The frozen VGG16 base through each inference path, interleaved: `python -m bench.vgg16_runtimes`.

Paths (one thread each; `PATHS`): torch's plain convolutions (the reference), the task
detector's plan (docs/camera.md, "Speed of the first frame") and its fallback, ONNX Runtime's CPU
provider (`intra_op_num_threads=1`) and OpenCV's dnn module (`cv2.setNumThreads(1)`), the last two
on the ONNX model `onnx_model_file` keeps under the user's cache directory.

- steady state: every path built once in this process, then frames through them in turn (path
  order rotated every round), so a load that comes and goes hits every path alike;
- cold: one fresh subprocess per (path, repetition), the paths in turn: imports not timed, then
  building the path (weights, session / net creation) plus its first frame, as the task detector's
  first frame in a new process.

Each frame's features are compared with the reference's: max |difference| over the 512 features,
and that divided by the largest |reference feature| (the feature scale).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # torch itself is imported where a path runs (start-up time)
    import torch

    from tahsc.controller.vgg16 import ConvBackend

PATHS = ("torch", "auto", "auto-fallback", "onnxruntime", "opencv")
"""torch: VGG16Base(conv_backend="mkldnn"), the reference; auto: today's plan (docs/camera.md);
auto-fallback: "auto" as it runs where NNPACK's inference entry point is not reachable (a torch
build that stops exporting it): NNPACK through torch at 40x40 and up, the Winograd at 20x20."""

ONNX_INPUT, ONNX_OUTPUT, ONNX_OPSET = "input", "features", 17


def onnx_model_bytes(state_dict: dict[str, Any], size_px: int = 160) -> bytes:
    """The VGG16 base as a serialised ONNX model, written with onnx's helpers from the state dict
    (no exporter: torch 2.13's default `torch.onnx.export(dynamo=True)` needs onnxscript, and the
    TorchScript one, `dynamo=False`, works but is deprecated): (1, 3, size_px, size_px) caffe-mode
    input -> (1, 512); 13 Conv + Relu, 5 MaxPool, GlobalAveragePool, Flatten."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from tahsc.controller.vgg16 import FEATURE_DIM, VGG16_CONFIG, conv_indices, validate_state_dict

    sd = validate_state_dict(state_dict)
    nodes, inits, x, convs = [], [], ONNX_INPUT, iter(conv_indices())
    for n, v in enumerate(VGG16_CONFIG):
        if v == "M":
            nodes.append(helper.make_node("MaxPool", [x], [f"pool{n}"], kernel_shape=[2, 2], strides=[2, 2]))
            x = f"pool{n}"
            continue
        i = next(convs)
        for key in (f"{i}.weight", f"{i}.bias"):
            inits.append(numpy_helper.from_array(np.ascontiguousarray(sd[key].numpy(), np.float32), key))
        nodes.append(
            helper.make_node(
                "Conv",
                [x, f"{i}.weight", f"{i}.bias"],
                [f"conv{n}"],
                kernel_shape=[3, 3],
                pads=[1, 1, 1, 1],
                strides=[1, 1],
            )
        )
        nodes.append(helper.make_node("Relu", [f"conv{n}"], [f"relu{n}"]))
        x = f"relu{n}"
    nodes.append(helper.make_node("GlobalAveragePool", [x], ["gap"]))
    nodes.append(helper.make_node("Flatten", ["gap"], [ONNX_OUTPUT], axis=1))
    graph = helper.make_graph(
        nodes,
        "vgg16_base",
        [helper.make_tensor_value_info(ONNX_INPUT, TensorProto.FLOAT, [1, 3, size_px, size_px])],
        [helper.make_tensor_value_info(ONNX_OUTPUT, TensorProto.FLOAT, [1, FEATURE_DIM])],
        inits,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)], producer_name="tahsc bench.vgg16_runtimes"
    )
    model.ir_version = 8
    onnx.checker.check_model(model)
    serialized: bytes = model.SerializeToString()
    return serialized


def cache_dir() -> Path:
    """$TAHSC_CACHE_DIR, else $XDG_CACHE_HOME/tahsc, else ~/.cache/tahsc."""
    env = os.environ.get("TAHSC_CACHE_DIR", "").strip()
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(xdg) if xdg else Path.home() / ".cache") / "tahsc"


def onnx_model_file(
    key: str, state_dict: Callable[[], dict[str, torch.Tensor]], root: Path | None = None, size_px: int = 160
) -> Path:
    """The ONNX model of the weights named `key` (e.g. "seed0", or a weights file's sha256),
    kept as `<root>/vgg16-<key>-<size_px>-opset17.onnx` (58 MB, never in the repository) with its
    sha256 in a `.sha256` file beside it, both written with `tahsc.files.atomic_write`. A file whose
    sha256 does not match is made again from `state_dict()` (called only then)."""
    from tahsc.controller.vgg16 import file_sha256
    from tahsc.files import atomic_write, sha256_hex

    if not key.replace("-", "").isalnum():
        raise ValueError(f"model key {key!r}: letters, digits and '-' only")
    root = cache_dir() if root is None else Path(root)
    path = root / f"vgg16-{key}-{size_px}-opset{ONNX_OPSET}.onnx"
    check = path.with_name(path.name + ".sha256")
    if path.is_file() and check.is_file() and file_sha256(path) == check.read_text("ascii").strip():
        return path
    data = onnx_model_bytes(state_dict(), size_px)
    atomic_write(path, data)
    atomic_write(check, (sha256_hex(data) + "\n").encode("ascii"))
    return path


def _torch_path(conv_backend: ConvBackend, seed: int, precomputed: bool = True) -> Callable[[np.ndarray], np.ndarray]:
    import torch

    from tahsc.controller.vgg16 import VGG16Base

    base = VGG16Base(conv_backend=conv_backend, seed=seed)
    if not precomputed:
        base._nnpack_precomputed = False  # as where nnp_convolution_inference is not reachable

    def run(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            features: np.ndarray = base(torch.from_numpy(x))[0].numpy()
            return features

    return run


def build_path(name: str, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
    """A function (1, 3, 160, 160) float32 caffe-mode input -> (512,) float32 features, through
    the path `name` (one of `PATHS`), on the seeded random weights of `VGG16Base(seed=seed)`."""
    import torch

    torch.set_num_threads(1)
    if name == "torch":
        return _torch_path("mkldnn", seed)
    if name == "auto":
        return _torch_path("auto", seed)
    if name == "auto-fallback":
        return _torch_path("auto", seed, precomputed=False)
    if name not in ("onnxruntime", "opencv"):
        raise ValueError(f"unknown path {name!r}; one of {', '.join(PATHS)}")

    def weights() -> dict[str, Any]:
        from tahsc.controller.vgg16 import VGG16Base

        return {k: v.contiguous() for k, v in VGG16Base(seed=seed).features.state_dict().items()}

    path = onnx_model_file(f"seed{seed}", weights)
    if name == "onnxruntime":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return lambda x: session.run(None, {ONNX_INPUT: x})[0][0]
    import cv2

    cv2.setNumThreads(1)
    net = cv2.dnn.readNetFromONNX(str(path))

    def run_cv(x: np.ndarray) -> np.ndarray:
        net.setInput(x)
        return net.forward().reshape(-1).copy()

    return run_cv


def frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """n network inputs from random 640x480 camera frames, preprocessed as the task detector does."""
    from tahsc.controller.task_detector import preprocess

    rng = np.random.default_rng(seed)
    return [preprocess(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)).numpy() for _ in range(n)]


def _stats(ms: list[float]) -> dict[str, float]:
    a = np.asarray(ms)
    return {
        "p50_ms": round(float(np.percentile(a, 50)), 1),
        "p90_ms": round(float(np.percentile(a, 90)), 1),
        "min_ms": round(float(a.min()), 1),
        "n": int(a.size),
    }


def steady(paths: tuple[str, ...], rounds: int = 20, seed: int = 0, warmup: int = 2) -> dict[str, Any]:
    """Steady-state time per frame (wall and the thread's CPU ms), paths interleaved, and each
    path's largest difference from the reference over all the frames."""
    built = {p: build_path(p, seed) for p in paths}
    ref = built["torch"] if "torch" in built else build_path("torch", seed)
    xs = frames(4, seed)
    refs = [ref(x) for x in xs]
    for p in paths:
        for i in range(warmup):
            built[p](xs[i % 4])
    wall: dict[str, list[float]] = {p: [] for p in paths}
    cpu: dict[str, list[float]] = {p: [] for p in paths}
    diff: dict[str, float] = dict.fromkeys(paths, 0.0)
    for r in range(rounds):
        order = paths[r % len(paths) :] + paths[: r % len(paths)]
        for p in order:
            x = xs[r % 4]
            t0, c0 = time.perf_counter(), time.thread_time()
            out = built[p](x)
            wall[p].append((time.perf_counter() - t0) * 1e3)
            cpu[p].append((time.thread_time() - c0) * 1e3)
            diff[p] = max(diff[p], float(np.abs(out - refs[r % 4]).max()))
    scale = max(float(np.abs(f).max()) for f in refs)
    return {
        p: {"wall": _stats(wall[p]), "cpu": _stats(cpu[p]), "max_abs_diff": diff[p], "max_rel_diff": diff[p] / scale}
        for p in paths
    } | {"feature_scale": scale}


def cold_once(path: str, seed: int = 0) -> dict[str, float]:
    """In this (fresh) process: build the path and run its first frame; the imports are not timed."""
    import cv2  # noqa: F401  (imported before the clock: the project imports it anyway)
    import torch  # noqa: F401

    if path == "onnxruntime":
        import onnxruntime  # noqa: F401
    x = frames(1, seed)[0]
    t0, c0 = time.perf_counter(), time.process_time()
    run = build_path(path, seed)
    t1 = time.perf_counter()
    run(x)
    t2, c2 = time.perf_counter(), time.process_time()
    return {
        "build_ms": (t1 - t0) * 1e3,
        "first_ms": (t2 - t1) * 1e3,
        "cold_ms": (t2 - t0) * 1e3,
        "cold_cpu_ms": (c2 - c0) * 1e3,
    }


def cold(paths: tuple[str, ...], reps: int = 5, seed: int = 0) -> dict[str, Any]:
    """Cold first frame: a fresh `python -m bench.vgg16_runtimes --cold-one PATH` per
    (repetition, path), the paths in turn."""
    out: dict[str, list[dict[str, float]]] = {p: [] for p in paths}
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    root = Path(__file__).resolve().parent.parent
    for r in range(reps):
        order = paths[r % len(paths) :] + paths[: r % len(paths)]
        for p in order:
            res = subprocess.run(
                [sys.executable, "-m", "bench.vgg16_runtimes", "--cold-one", p, "--seed", str(seed)],
                capture_output=True,
                text=True,
                env=env,
                cwd=root,
                check=True,
            )
            out[p].append(json.loads(res.stdout.strip().splitlines()[-1]))
    return {p: {k: round(float(np.median([d[k] for d in v])), 1) for k in v[0]} | {"n": len(v)} for p, v in out.items()}


def available(paths: tuple[str, ...]) -> tuple[str, ...]:
    """The paths whose libraries are installed (onnx and onnxruntime are in the `bench` extra)."""
    import importlib.util

    needs = {"onnxruntime": ("onnx", "onnxruntime"), "opencv": ("onnx", "cv2")}
    ok = []
    for p in paths:
        if p not in PATHS:
            raise SystemExit(f"--paths: unknown path {p!r}; choose from {', '.join(PATHS)}")
        missing = [m for m in needs.get(p, ()) if importlib.util.find_spec(m) is None]
        if missing:
            print(f"{p}: skipped, {' and '.join(missing)} not installed (pip install -e '.[bench]')", file=sys.stderr)
        else:
            ok.append(p)
    return tuple(ok)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.vgg16_runtimes", description=__doc__.splitlines()[0])
    parser.add_argument("--paths", default=",".join(PATHS))
    parser.add_argument("--rounds", type=int, default=20, help="steady-state frames per path")
    parser.add_argument("--cold-reps", type=int, default=5, help="cold first frames per path (0: skip)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="also print the figures as JSON")
    parser.add_argument("--cold-one", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore")
    if args.cold_one:
        print(json.dumps(cold_once(args.cold_one, args.seed)))
        return 0
    paths = available(tuple(p for p in args.paths.split(",") if p))
    load = os.getloadavg()
    result = {"load_before": [round(v, 2) for v in load], "steady": steady(paths, args.rounds, args.seed)}
    if args.cold_reps:
        result["cold"] = cold(paths, args.cold_reps, args.seed)
    result["load_after"] = [round(v, 2) for v in os.getloadavg()]
    print(summary(result))
    if args.json:
        print(json.dumps(result))
    return 0


def summary(result: dict[str, Any]) -> str:
    """The figures as a few lines: per path, steady wall / CPU p50 (ms), cold, difference."""
    lines = [
        f"load average {result['load_before']} -> {result['load_after']}; "
        f"feature scale (max |reference feature|) {result['steady']['feature_scale']:.3g}"
    ]
    for p, r in result["steady"].items():
        if p == "feature_scale":
            continue
        line = (
            f"{p:12s} steady p50 {r['wall']['p50_ms']:6.1f} ms wall (min {r['wall']['min_ms']:.1f}), "
            f"CPU p50 {r['cpu']['p50_ms']:6.1f} ms; max |diff| {r['max_abs_diff']:.2e} "
            f"({r['max_rel_diff']:.1e} of the scale)"
        )
        if p in result.get("cold", {}):
            c = result["cold"][p]
            line += (
                f"; cold {c['cold_ms']:.0f} ms (build {c['build_ms']:.0f} + first {c['first_ms']:.0f}, "
                f"CPU {c['cold_cpu_ms']:.0f}, median of {c['n']})"
            )
        lines.append(line)
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
