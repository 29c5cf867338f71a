"""The frozen VGG16 base written as an ONNX model (`bench.vgg16_runtimes`) computes the task
detector's features through ONNX Runtime and OpenCV's dnn module, equal to torch's plain
convolutions to 1e-4 of the feature scale; the model file is cached, checked by its sha256."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench import vgg16_runtimes as vr

pytest.importorskip("onnx")


@pytest.fixture(autouse=True)
def cache_in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TAHSC_CACHE_DIR", str(tmp_path / "cache"))  # not the user's cache


def test_runtimes_give_the_reference_features():
    paths = ("torch", "opencv") + (("onnxruntime",) if vr.available(("onnxruntime",)) else ())
    out = vr.steady(paths, rounds=len(paths), warmup=0, seed=3)
    assert out["torch"]["max_abs_diff"] == 0.0  # the reference against itself
    assert out["feature_scale"] > 0
    for p in paths[1:]:
        assert 0.0 < out[p]["max_rel_diff"] < 1e-4, (p, out[p])


def test_a_runtime_path_is_the_network_of_its_seed():
    x = vr.frames(1, seed=5)[0]
    ref = vr.build_path("torch", seed=3)(x)
    other_seed = vr.build_path("opencv", seed=4)(x)
    assert np.abs(other_seed - ref).max() > 1e-2 * np.abs(ref).max()


def test_the_model_file_is_cached_and_rewritten_when_its_sha256_does_not_match(tmp_path: Path):
    from tahsc.controller.vgg16 import VGG16Base, file_sha256

    calls = []

    def weights():
        calls.append(1)
        return VGG16Base(seed=1).features.state_dict()

    assert vr.cache_dir() == tmp_path / "cache"
    tmp_path = tmp_path / "elsewhere"
    path = vr.onnx_model_file("seed1", weights, root=tmp_path)
    assert path.parent == tmp_path and path.stat().st_size > 50e6 and len(calls) == 1
    check = path.with_name(path.name + ".sha256")
    assert check.read_text().strip() == file_sha256(path)
    assert vr.onnx_model_file("seed1", weights, root=tmp_path) == path and len(calls) == 1
    with open(path, "r+b") as f:  # a torn or altered file
        f.seek(1000)
        f.write(b"\x00\x01\x02\x03")
    assert file_sha256(path) != check.read_text().strip()
    vr.onnx_model_file("seed1", weights, root=tmp_path)
    assert len(calls) == 2 and check.read_text().strip() == file_sha256(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name, check.name]  # no temp files left
    with pytest.raises(ValueError, match="letters, digits"):
        vr.onnx_model_file("../x", weights, root=tmp_path)
