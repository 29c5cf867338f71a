"""The first-frame benchmark (`bench.vision`) times what the task detector does, on one thread."""

from __future__ import annotations

from bench.vision import bench_feature_extraction


def test_bench_reports_ms_per_frame():
    out = bench_feature_extraction(n_frames=2, warmup=1, frame_size=(320, 240), verbose=False)
    assert out["threads"] == 1 and out["p50_ms"] > 0 and out["p99_ms"] >= out["p50_ms"]
    assert out["cpu_p50_ms"] > 0
    assert out["n_frames"] == 2 and out["input_px"] == 160 and out["frame_size"] == (320, 240)
