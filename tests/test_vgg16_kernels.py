"""The VGG16 base's convolution kernels: Winograd F(4x4, 3x3), NNPACK with precomputed kernel
transforms, the 2x2 max-pool in both layouts, the per-layer plan of conv_backend="auto", and that
every backend gives the same features."""

import pytest
import torch
import torch.nn.functional as F

from tahsc.controller.vgg16 import (
    NNPACKConv3x3,
    VGG16Base,
    _max_pool_2x2,
    cpu_capability,
    nnpack_precomputed_works,
    nnpack_works,
    winograd_conv3x3,
    winograd_weights,
)

needs_precomputed = pytest.mark.skipif(
    not nnpack_precomputed_works(), reason="NNPACK's inference entry point is not reachable here"
)


@pytest.mark.parametrize("c_in,c_out,h,w", [(8, 16, 20, 20), (16, 8, 10, 10), (5, 7, 7, 9), (3, 4, 1, 6)])
def test_winograd_matches_the_direct_convolution(c_in, c_out, h, w):
    g = torch.Generator().manual_seed(c_in * 100 + h)
    x = torch.randn(1, c_in, h, w, generator=g)
    weight = torch.randn(c_out, c_in, 3, 3, generator=g)
    bias = torch.randn(c_out, generator=g)
    ref = F.conv2d(x.double(), weight.double(), bias.double(), padding=1)
    with torch.inference_mode():
        for layout in (torch.contiguous_format, torch.channels_last):
            got = winograd_conv3x3(x.contiguous(memory_format=layout), winograd_weights(weight), bias)
            assert got.shape == ref.shape
            assert got.is_contiguous(memory_format=torch.channels_last)
            err = (got.double() - ref).abs().max() / ref.abs().max()
            assert err < 1e-5, f"relative error {err:.1e}"
    # without a bias, too
    got = winograd_conv3x3(x, winograd_weights(weight), None)
    ref0 = F.conv2d(x, weight, None, padding=1)
    assert torch.allclose(got, ref0, rtol=1e-4, atol=1e-4 * float(ref0.abs().max()))


def test_winograd_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="3x3"):
        winograd_weights(torch.zeros(4, 4, 5, 5))
    with pytest.raises(ValueError, match="one image"):
        winograd_conv3x3(torch.zeros(2, 4, 8, 8), winograd_weights(torch.zeros(4, 4, 3, 3)), None)


@pytest.mark.parametrize("shape", [(1, 6, 8, 8), (1, 4, 7, 9), (1, 3, 3, 5)])
def test_max_pool_matches_torch_in_both_layouts(shape):
    x = torch.randn(*shape, generator=torch.Generator().manual_seed(3))
    ref = F.max_pool2d(x, 2, 2)
    for layout in (torch.contiguous_format, torch.channels_last):
        got = _max_pool_2x2(x.contiguous(memory_format=layout))
        assert torch.equal(got, ref)
    # NaN propagates (a broken frame must not pool into finite features)
    x[0, 0, 0, 0] = float("nan")
    assert torch.isnan(_max_pool_2x2(x)[0, 0, 0, 0])


def test_auto_plan_per_layer():
    base = VGG16Base("auto")
    plan = base.layer_plan(160)
    assert len(plan) == 13
    big = "nnpack" if nnpack_works() else "mkldnn"
    # 3-channel first layer, then 160/80/40 maps, then the 20x20 and the 10x10 maps
    want = ["mkldnn"] + [big] * 6 + ["winograd"] * 3 + ["mkldnn"] * 3
    if nnpack_precomputed_works():  # NNPACK without its per-call kernel transform wins at 20x20 too
        want = ["mkldnn"] + ["nnpack"] * 9 + ["mkldnn"] * 3
    assert plan == (["mkldnn"] * 13 if cpu_capability().startswith("AVX512") else want)
    without = VGG16Base("auto")
    without._nnpack_precomputed = False  # as where only torch's NNPACK call is reachable
    without._avx512 = False  # the AVX2 plan, whatever this CPU has (AVX-512 takes oneDNN, below)
    if nnpack_works():
        assert without.layer_plan(160) == ["mkldnn"] + ["nnpack"] * 6 + ["winograd"] * 3 + ["mkldnn"] * 3
    base._avx512 = True  # as on a CPU with AVX-512 kernels
    assert base.layer_plan(160) == ["mkldnn"] * 13
    assert set(VGG16Base("mkldnn").layer_plan()) == {"mkldnn"}
    assert VGG16Base("winograd").layer_plan()[1:] == ["winograd"] * 12
    with pytest.raises(ValueError, match="conv_backend"):
        VGG16Base("fast")


def test_every_backend_gives_the_same_features():
    x = torch.randn(1, 3, 160, 160, generator=torch.Generator().manual_seed(5)) * 60
    ref = VGG16Base("mkldnn", seed=2).double()
    with torch.inference_mode():
        want = ref(x.double())
        backends = ["mkldnn", "winograd", "auto"] + (["nnpack"] if nnpack_works() else [])
        for backend in backends:
            got = VGG16Base(backend, seed=2)(x)
            rel = float((got.double() - want).norm() / want.norm())
            assert rel < 1e-5, f"{backend}: relative error {rel:.1e}"


@pytest.mark.parametrize("missing", ["entry point", "nnpack"])
def test_auto_falls_back_by_itself_with_the_same_features(missing):
    """What `auto` does on a torch build without NNPACK's inference entry point (only torch's NNPACK
    call), or without a working NNPACK at all: another plan, the same features."""
    x = torch.randn(1, 3, 160, 160, generator=torch.Generator().manual_seed(6)) * 60
    base = VGG16Base("auto", seed=3)
    base._avx512 = False
    base._nnpack_precomputed = False
    want = ["mkldnn"] + ["nnpack"] * 6 + ["winograd"] * 3 + ["mkldnn"] * 3
    if missing == "nnpack" or not nnpack_works():
        base._nnpack = False
        want = ["mkldnn"] * 7 + ["winograd"] * 3 + ["mkldnn"] * 3
    assert base.layer_plan(160) == want
    with torch.inference_mode():
        ref = VGG16Base("mkldnn", seed=3)(x)
        got = base(x)
    assert float((got - ref).abs().max()) < 1e-4 * float(ref.abs().max())
    assert not base._nnpack_plans  # the ctypes path was not used


def test_a_batch_of_frames_gives_each_frames_features():
    x = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(4)) * 60
    with torch.inference_mode():
        for backend in ("auto", "winograd"):
            base = VGG16Base(backend, seed=3)
            batch = base(x)
            single = torch.cat([base(x[i : i + 1]) for i in range(3)])
            assert torch.allclose(batch, single, rtol=1e-4, atol=1e-5 * float(single.abs().max()))


@pytest.mark.parametrize("backend", ["winograd", "auto"])
def test_transformed_weights_follow_a_weight_change(backend):
    x = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(9)) * 60
    base = VGG16Base(backend, seed=0)
    with torch.inference_mode():
        first = base(x)
        base.reset_random(1)  # new weights: the cached transforms (Winograd, NNPACK) must not be reused
        second = base(x)
        want = VGG16Base("mkldnn", seed=1)(x)
        other = VGG16Base("mkldnn", seed=0)
        base.load_state_dict(other.state_dict())
        third = base(x)
    assert torch.allclose(second, want, rtol=1e-4, atol=1e-5 * float(want.abs().max()))
    assert torch.allclose(third, first, rtol=1e-4, atol=1e-5 * float(first.abs().max()))
    assert not torch.allclose(first, second)


def test_backend_env_var_overrides_auto_only(monkeypatch):
    import warnings

    from tahsc.controller.task_detector import BACKEND_ENV_VAR, RandomFeaturesWarning, TaskDetector

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RandomFeaturesWarning)
        monkeypatch.setenv(BACKEND_ENV_VAR, "mkldnn")
        assert TaskDetector().base.conv_backend == "mkldnn"
        assert TaskDetector(conv_backend="winograd").base.conv_backend == "winograd"  # explicit wins
        monkeypatch.setenv(BACKEND_ENV_VAR, "gpu")
        with pytest.raises(ValueError, match="TAHSC_VGG16_BACKEND='gpu'"):
            TaskDetector()
        monkeypatch.delenv(BACKEND_ENV_VAR)
        assert TaskDetector().base.conv_backend == "auto"


@needs_precomputed
@pytest.mark.parametrize("n,c_in,c_out,h,w", [(1, 8, 16, 20, 20), (2, 16, 8, 10, 12), (1, 3, 5, 7, 9), (1, 4, 4, 1, 6)])
def test_nnpack_precomputed_matches_the_direct_convolution_with_relu(n, c_in, c_out, h, w):
    g = torch.Generator().manual_seed(c_in * 10 + w)
    x = torch.randn(n, c_in, h, w, generator=g)
    weight = torch.randn(c_out, c_in, 3, 3, generator=g)
    bias = torch.randn(c_out, generator=g)
    ref = F.conv2d(x.double(), weight.double(), bias.double(), padding=1).relu()
    conv = NNPACKConv3x3(weight, bias, h, w)
    with torch.inference_mode():
        got = conv(x)
        again = conv(x.contiguous(memory_format=torch.channels_last))  # any layout in, NCHW out
    assert got.shape == ref.shape and got.is_contiguous()
    assert (got >= 0).all()  # the ReLU is applied
    err = float((got.double() - ref).abs().max() / ref.abs().max())
    assert err < 1e-5, f"relative error {err:.1e}"
    assert torch.equal(got, again)
    # the weights were transformed once: changing the tensor afterwards changes nothing
    weight.mul_(2)
    assert torch.equal(conv(x), got)


@needs_precomputed
def test_nnpack_precomputed_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="3x3"):
        NNPACKConv3x3(torch.zeros(4, 4, 5, 5), torch.zeros(4), 8, 8)
    conv = NNPACKConv3x3(torch.zeros(4, 4, 3, 3), torch.zeros(4), 8, 8)
    with pytest.raises(ValueError, match=r"\(4, 8, 8\) got \(1, 4, 8, 9\)"):
        conv(torch.zeros(1, 4, 8, 9))


@needs_precomputed
def test_precomputed_nnpack_gives_torchs_nnpack_results():
    # the same algorithm as torch's _nnpack_spatial_convolution, without the per-call transform
    x = torch.randn(1, 3, 160, 160, generator=torch.Generator().manual_seed(7)) * 60
    fast = VGG16Base("nnpack", seed=4)
    slow = VGG16Base("nnpack", seed=4)
    slow._nnpack_precomputed = False
    with torch.inference_mode():
        got, want = fast(x), slow(x)
    assert fast._nnpack_plans and all(isinstance(v, NNPACKConv3x3) for v in fast._nnpack_plans.values())
    assert not slow._nnpack_plans
    rel = float((got - want).norm() / want.norm())
    assert rel < 1e-6, f"relative difference {rel:.1e}"


@needs_precomputed
def test_nnpack_precomputed_propagates_nan():
    # the fused ReLU must not turn a NaN into 0: a broken input gives non-finite features
    g = torch.Generator().manual_seed(11)
    x = torch.randn(1, 4, 8, 8, generator=g)
    x[0, 0, 3, 3] = float("nan")
    y = NNPACKConv3x3(torch.randn(4, 4, 3, 3, generator=g), torch.zeros(4), 8, 8)(x)
    ref = torch.isnan(F.conv2d(x, torch.ones(4, 4, 3, 3), None, padding=1))
    assert torch.isnan(y)[ref].all()  # every output the NaN reaches is NaN
