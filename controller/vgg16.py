"""VGG16's convolutional base (Simonyan & Zisserman 2015) in plain torch, up to GlobalAveragePooling2D:
the task detector's frozen feature extractor, and the loading, checking and converting of its weights.

The network takes caffe-mode input (Keras `preprocess_input`: BGR, ImageNet mean subtracted, no
scaling), as the paper's Keras VGG16 did. Weights come from a local file, never from the internet:

- a torch state dict in torchvision's key layout (`0.weight` ... `28.bias`, or the same keys prefixed
  `features.`; a whole `vgg16()` state dict also works, its classifier is ignored). A plain state dict
  is taken to be torchvision's (RGB input scaled to [0, 1] and normalised by ImageNet mean and std):
  that normalisation is folded into the first convolution, so the caffe-mode input gives the same
  features (up to ~1e-4 at the image border, where the two conventions pad slightly differently);
- a file written by `save_vgg16_weights` (the state dict plus its input convention), e.g. one
  converted from Keras' `vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5` by `convert_keras_h5`.

Command line: `python -m tahsc.controller.vgg16 convert-keras IN.h5 OUT.pt` and
`python -m tahsc.controller.vgg16 check FILE.pt`.
"""

from __future__ import annotations

import argparse
import ctypes
import functools
import hashlib
import os
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn as nn
import torch.nn.functional as F

VGG16_CONFIG: tuple[int | str, ...] = (
    64,
    64,
    "M",
    128,
    128,
    "M",
    256,
    256,
    256,
    "M",
    512,
    512,
    512,
    "M",
    512,
    512,
    512,
    "M",
)
"""Output channels of each 3x3 convolution (each followed by ReLU); "M": 2x2 max-pool, stride 2."""

FEATURE_DIM = 512
"""Length of the pooled feature vector (channels of the last convolution)."""

CAFFE_MEAN_BGR = (103.939, 116.779, 123.68)
"""Keras VGG16 `preprocess_input` ("caffe" mode): per-channel mean subtracted from BGR 0..255 pixels."""

TORCHVISION_MEAN_RGB = (0.485, 0.456, 0.406)
TORCHVISION_STD_RGB = (0.229, 0.224, 0.225)
"""torchvision's ImageNet normalisation of RGB pixels scaled to [0, 1]."""

InputConvention = Literal["caffe", "torchvision"]
ConvBackend = Literal["auto", "nnpack", "mkldnn", "winograd"]

WEIGHTS_FORMAT = "tahsc.vgg16-features/1"
"""Tag of the files `save_vgg16_weights` writes."""

KERAS_CONV_NAMES = tuple(
    f"block{b}_conv{c}" for b, n in ((1, 2), (2, 2), (3, 3), (4, 3), (5, 3)) for c in range(1, n + 1)
)
"""Layer names of the 13 convolutions in Keras' VGG16, in order."""


def conv_indices() -> tuple[int, ...]:
    """Positions of the 13 convolutions in torchvision's `vgg16().features` (0, 2, 5, ..., 28)."""
    indices, i = [], 0
    for v in VGG16_CONFIG:
        if v == "M":
            i += 1
        else:
            indices.append(i)
            i += 2  # conv, ReLU
    return tuple(indices)


def expected_shapes() -> dict[str, tuple[int, ...]]:
    """Key -> tensor shape of a VGG16 features state dict in torchvision's layout (no prefix)."""
    shapes: dict[str, tuple[int, ...]] = {}
    in_ch = 3
    convs = iter(conv_indices())
    for v in VGG16_CONFIG:
        if v == "M":
            continue
        i = next(convs)
        shapes[f"{i}.weight"] = (int(v), in_ch, 3, 3)
        shapes[f"{i}.bias"] = (int(v),)
        in_ch = int(v)
    return shapes


class VGG16Base(nn.Module):
    """VGG16's 13 convolutions and 5 max-pools, then global average pooling: (N, 3, 160, 160)
    caffe-mode BGR -> (N, 512). Frozen: no parameter requires a gradient, always in eval mode.

    conv_backend: how the 3x3 convolutions are computed at inference (all agree to ~1e-6 relative):
        "mkldnn": every convolution through torch's default (oneDNN) direct kernels, channels-last;
        "nnpack": the 20x20-and-larger maps through NNPACK's Winograd F(6x6, 3x3) kernels, the rest
        oneDNN. NNPACK is called through its own inference entry point with the kernel transform
        computed once per layer (`NNPACKConv3x3`, ReLU fused); where that entry point is not
        reachable, through torch's `_nnpack_spatial_convolution`, which transforms the kernels on
        every call;
        "winograd": every convolution past the first through this module's Winograd F(4x4, 3x3)
        (weights transformed once, then 36 batched matrix products), the first one oneDNN;
        "auto" (default): per layer, what measured fastest on one AVX2 core at 160x160 input
        (`layer_plan`): NNPACK with precomputed kernel transforms for the maps of 20x20 and up,
        oneDNN for the 10x10 maps and the 3-channel first layer. Without the precomputed entry
        point: NNPACK for 40x40 and up, Winograd F(4x4, 3x3) at 20x20; without a working NNPACK:
        oneDNN, Winograd at 20x20. On a CPU where torch runs AVX-512 kernels, oneDNN throughout (it
        won there). The plan is a fixed rule, not timed at run time, so features do not depend on
        the machine's load. The precomputed transforms take 64/9 of their layers' weights: 217 MB
        for the 20x20-and-larger layers (plus NNPACK's 24 MB workspace), made on the first frame,
        which takes ~0.35 s longer for it.
    seed: seeds the random (Kaiming-normal) weights the base starts with, until `load_state_dict`.
    """

    def __init__(self, conv_backend: ConvBackend = "auto", seed: int = 0) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        in_ch = 3
        for v in VGG16_CONFIG:
            if v == "M":
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            else:
                layers += [nn.Conv2d(in_ch, int(v), kernel_size=3, padding=1), nn.ReLU(inplace=True)]
                in_ch = int(v)
        self.features = nn.Sequential(*layers)
        self.reset_random(seed)
        self.requires_grad_(False)
        self.eval()
        if conv_backend not in ("auto", "nnpack", "mkldnn", "winograd"):
            raise ValueError(f"conv_backend must be 'auto', 'nnpack', 'mkldnn' or 'winograd', got {conv_backend!r}")
        if conv_backend == "nnpack" and not nnpack_works():
            raise RuntimeError(
                "conv_backend='nnpack' asked for, but this torch build's NNPACK does not "
                "work here; use conv_backend='mkldnn' or 'auto'"
            )
        self.conv_backend: ConvBackend = conv_backend
        self._nnpack = conv_backend in ("auto", "nnpack") and nnpack_works()
        # NNPACK's own inference entry point with the kernel transform done once (NNPACKConv3x3),
        # where it is reachable; otherwise torch's NNPACK call, which transforms on every call
        self._nnpack_precomputed = self._nnpack and nnpack_precomputed_works()
        # NNPACK and this Winograd are tuned on AVX2; where torch's kernels have AVX-512, oneDNN's
        # direct convolutions won (an Intel Xeon core: oneDNN 111 ms, NNPACK 158 ms per frame)
        self._avx512 = cpu_capability().startswith("AVX512")
        # (layer index, kernel) -> the weights in that kernel's layout, made on first use
        self._derived: dict[tuple[int, str], torch.Tensor] = {}
        # (layer index, height, width) -> the precomputed NNPACK kernel, made on first use
        self._nnpack_plans: dict[tuple[int, int, int], NNPACKConv3x3] = {}
        # oneDNN's direct convolutions are ~15% faster with channels-last weights and input.
        self.features.to(memory_format=torch.channels_last)  # type: ignore[call-overload]  # Module.to takes it; torch's overloads omit it

    def layer_plan(self, size_px: int = 160) -> list[str]:
        """The kernel each of the 13 convolutions uses at inference for `size_px` square input:
        "mkldnn", "nnpack" or "winograd"."""
        plan, hw, in_ch = [], size_px, 3
        for v in VGG16_CONFIG:
            if v == "M":
                hw //= 2
            else:
                plan.append(self._kernel_for(in_ch, hw, hw))
                in_ch = int(v)
        return plan

    def _kernel_for(self, in_ch: int, h: int, w: int) -> str:
        if in_ch <= 3 or self.conv_backend == "mkldnn":
            return "mkldnn"
        big = h >= 40 and w >= 40
        if self.conv_backend == "nnpack":
            return "nnpack" if h >= 20 and w >= 20 else "mkldnn"
        if self.conv_backend == "winograd":
            return "winograd"
        # auto: measured per layer on one Zen 2 core, 160x160 input (ms, oneDNN / NNPACK through
        # torch / NNPACK with its kernel transform precomputed / F(4,3)), one run:
        # 64@160 26/30/29/90, 128@80 34/20/15/49, 256@40 34/20/15/26, 512@20 28/30/21/24,
        # 512@10 12/32/14/23; the whole network with the precomputed transform at 20x20 too:
        # 0.86x the time of the plan without it (p50 203 vs 234 ms, 12 frames each, interleaved).
        if self._avx512:
            return "mkldnn"
        if self._nnpack_precomputed and h >= 16 and w >= 16:
            return "nnpack"
        if big:
            return "nnpack" if self._nnpack else "mkldnn"
        if h >= 16 and w >= 16:
            return "winograd"
        return "mkldnn"

    def reset_random(self, seed: int) -> None:
        """Seeded random weights as torchvision initialises VGG (Kaiming normal, fan out, zero bias)."""
        g = torch.Generator().manual_seed(int(seed))
        self._derived, self._nnpack_plans = {}, {}
        with torch.no_grad():
            for m in self.features:
                if isinstance(m, nn.Conv2d):
                    # drawn in NCHW order whatever the parameter's memory layout (channels-last)
                    w = torch.empty(m.weight.shape)
                    nn.init.kaiming_normal_(w, mode="fan_out", nonlinearity="relu", generator=g)
                    m.weight.copy_(w)
                    if m.bias is not None:  # VGG's convolutions all have one
                        nn.init.zeros_(m.bias)

    def train(self, mode: bool = True) -> VGG16Base:
        # Frozen model: there is no training mode to switch to (VGG16 has no dropout or batch norm
        # in its base anyway; this keeps `.train()` on a parent module from suggesting otherwise).
        return super().train(False)

    def feature_maps(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) -> (N, 512, H/32, W/32): the last max-pool's output, (N, 512, 5, 5) at 160."""
        if torch.is_grad_enabled() or self.conv_backend == "mkldnn":
            maps: torch.Tensor = self.features(x.contiguous(memory_format=torch.channels_last))
            return maps
        # Layouts: NNPACK takes and gives NCHW, the Winograd path gives channels-last, oneDNN and
        # the max-pool keep the layout they get: a layout is converted only where a kernel needs
        # it (converting 64x160x160 costs 8-16 ms, more than some layers).
        relu_done = False  # the precomputed NNPACK kernel applies the ReLU that follows it
        for i, m in enumerate(self.features):
            if isinstance(m, nn.MaxPool2d):
                x = _max_pool_2x2(x)
                continue
            if not isinstance(m, nn.Conv2d):
                if not (relu_done and isinstance(m, nn.ReLU)):
                    x = m(x)
                relu_done = False
                continue
            kernel = self._kernel_for(m.in_channels, x.shape[-2], x.shape[-1])
            if kernel == "winograd" and x.shape[0] != 1:
                kernel = "mkldnn"  # the Winograd path takes one image (the first frame) at a time
            if kernel == "nnpack" and self._nnpack_precomputed:
                key = (i, x.shape[-2], x.shape[-1])
                if key not in self._nnpack_plans:
                    assert m.bias is not None  # VGG's convolutions all have one
                    self._nnpack_plans[key] = NNPACKConv3x3(m.weight, m.bias, x.shape[-2], x.shape[-1])
                x = self._nnpack_plans[key](x)
                relu_done = True
            elif kernel == "nnpack":
                if (i, "nchw") not in self._derived:
                    self._derived[(i, "nchw")] = m.weight.detach().contiguous()
                x = torch._nnpack_spatial_convolution(x.contiguous(), self._derived[(i, "nchw")], m.bias, [1, 1])
            elif kernel == "winograd":
                if (i, kernel) not in self._derived:
                    self._derived[(i, kernel)] = winograd_weights(m.weight)
                x = winograd_conv3x3(x, self._derived[(i, kernel)], m.bias)
            elif _channels_last(x):
                x = m(x)  # the module's weights are channels-last
            else:
                if (i, "nchw") not in self._derived:
                    self._derived[(i, "nchw")] = m.weight.detach().contiguous()
                x = F.conv2d(x.contiguous(), self._derived[(i, "nchw")], m.bias, padding=1)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 3, 160, 160) caffe-mode BGR -> (N, 512) features (GlobalAveragePooling2D)."""
        return self.feature_maps(x).mean(dim=(2, 3))

    def load_vgg16_state_dict(self, state_dict: dict[str, torch.Tensor]) -> None:
        """Load weights for caffe-mode input in torchvision's key layout (checked first)."""
        sd = validate_state_dict(state_dict)
        self.features.load_state_dict({k: v.to(torch.float32) for k, v in sd.items()}, strict=True)
        self._derived, self._nnpack_plans = {}, {}
        self.requires_grad_(False)

    def load_state_dict(self, *args: Any, **kwargs: Any) -> Any:
        self._derived, self._nnpack_plans = {}, {}  # the transformed weights are derived from the loaded ones
        return super().load_state_dict(*args, **kwargs)


# Winograd F(4x4, 3x3) (Lavin & Gray 2016): a 6x6 input tile d gives the 4x4 output tile
# A^T [(G g G^T) * (B^T d B)] A of the 3x3 cross-correlation with g; 36 products instead of 144.
_WINO_BT = torch.tensor(
    [
        [4, 0, -5, 0, 1, 0],
        [0, -4, -4, 1, 1, 0],
        [0, 4, -4, -1, 1, 0],
        [0, -2, -1, 2, 1, 0],
        [0, 2, -1, -2, 1, 0],
        [0, 4, 0, -5, 0, 1],
    ],
    dtype=torch.float64,
)
_WINO_G = torch.tensor(
    [
        [1 / 4, 0, 0],
        [-1 / 6, -1 / 6, -1 / 6],
        [-1 / 6, 1 / 6, -1 / 6],
        [1 / 24, 1 / 12, 1 / 6],
        [1 / 24, -1 / 12, 1 / 6],
        [0, 0, 1],
    ],
    dtype=torch.float64,
)
_WINO_AT = torch.tensor(
    [[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]], dtype=torch.float64
)
_WINO_KB = torch.kron(_WINO_BT, _WINO_BT).float()  # vec(B^T d B) = KB vec(d), row-major vec
_WINO_KA = torch.kron(_WINO_AT, _WINO_AT).float()  # vec(A^T m A) = KA vec(m)


def winograd_weights(weight: torch.Tensor) -> torch.Tensor:
    """(C_out, C_in, 3, 3) -> (36, C_in, C_out): G g G^T of every kernel (in float64, then float32)."""
    if weight.shape[-2:] != (3, 3):
        raise ValueError(f"Winograd F(4x4, 3x3) needs 3x3 kernels, got {tuple(weight.shape)}")
    u = torch.einsum("ai,ocij,bj->abco", _WINO_G, weight.detach().to(torch.float64), _WINO_G)
    return u.reshape(36, weight.shape[1], weight.shape[0]).to(torch.float32).contiguous()


def winograd_conv3x3(x: torch.Tensor, u: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """Stride-1, padding-1 3x3 convolution of a (1, C_in, H, W) batch by Winograd F(4x4, 3x3), with
    `u` from `winograd_weights`. Returns (1, C_out, H, W) in channels-last memory. Inference only."""
    if x.dim() != 4 or x.shape[0] != 1:
        raise ValueError(f"winograd_conv3x3 takes one image (1, C, H, W), got {tuple(x.shape)}")
    _, c, h, w = x.shape
    c_out = u.shape[2]
    nh, nw = (h + 3) // 4, (w + 3) // 4
    hwc = x[0].permute(1, 2, 0)  # a view when x is channels-last
    padded = F.pad(hwc, (0, 0, 1, 1 + 4 * nw - w, 1, 1 + 4 * nh - h))
    tiles = padded.unfold(0, 6, 4).unfold(1, 6, 4)  # (nh, nw, C, 6, 6), overlapping by 2
    t = nh * nw
    d = tiles.permute(3, 4, 0, 1, 2).reshape(36, t * c)
    v = (_WINO_KB @ d).view(36, t, c)
    m = torch.bmm(v, u)  # (36, tiles, C_out): the costly part, one matrix product per tile element
    y = (_WINO_KA @ m.view(36, t * c_out)).view(4, 4, nh, nw, c_out)
    y = y.permute(2, 0, 3, 1, 4).reshape(4 * nh, 4 * nw, c_out)[:h, :w]
    y = y + bias if bias is not None else y.contiguous()
    return y.view(1, h, w, c_out).permute(0, 3, 1, 2)


def _max_pool_2x2(x: torch.Tensor) -> torch.Tensor:
    """VGG's 2x2, stride-2 max-pool, in the layout x comes in. torch's own max-pool is fast on
    channels-last input only (0.8-1.1 ms at 64x160x160 on one core, 13 ms NCHW, 8 ms to convert);
    NNPACK's NCHW output is pooled by the maximum of row pairs, then of column pairs (2 ms)."""
    if _channels_last(x):
        return F.max_pool2d(x, 2, 2)
    x = x[..., : x.shape[-2] // 2 * 2, : x.shape[-1] // 2 * 2]
    rows = torch.maximum(x[..., 0::2, :], x[..., 1::2, :])
    return torch.maximum(rows[..., 0::2], rows[..., 1::2])


def _channels_last(x: torch.Tensor) -> bool:
    """True for channels-last memory (with more than one channel, so NCHW is ruled out)."""
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


class _Size(ctypes.Structure):
    _fields_ = [("width", ctypes.c_size_t), ("height", ctypes.c_size_t)]


class _Padding(ctypes.Structure):
    _fields_ = [
        ("top", ctypes.c_size_t),
        ("right", ctypes.c_size_t),
        ("bottom", ctypes.c_size_t),
        ("left", ctypes.c_size_t),
    ]


# NNPACK's enums (include/nnpack.h)
_NNP_WT8X8 = 3  # nnp_convolution_algorithm_wt8x8: Winograd F(6x6, 3x3)
_NNP_PRECOMPUTE, _NNP_REUSE = 2, 3  # nnp_convolution_transform_strategy
_NNP_RELU = 1  # nnp_activation_relu


@functools.lru_cache(maxsize=1)
def _nnp_convolution_inference() -> Callable[..., int] | None:
    """NNPACK's `nnp_convolution_inference`, from the copy linked into torch's CPU library (it is
    exported there), or None where that library or symbol is not found."""
    lib_dir = Path(torch.__file__).parent / "lib"
    for name in ("libtorch_cpu.so", "libtorch_cpu.dylib"):
        try:
            lib = ctypes.CDLL(str(lib_dir / name))
            fn = lib.nnp_convolution_inference
            init = lib.nnp_initialize
        except (OSError, AttributeError):
            continue
        init.restype = ctypes.c_int
        if init() != 0:
            return None
        p = ctypes.c_void_p
        fn.restype = ctypes.c_int
        fn.argtypes = [
            ctypes.c_int,
            ctypes.c_int,
            ctypes.c_size_t,
            ctypes.c_size_t,
            _Size,
            _Padding,
            _Size,
            _Size,
            p,
            p,
            p,
            p,
            p,
            ctypes.POINTER(ctypes.c_size_t),
            ctypes.c_int,
            p,
            p,
            p,
        ]
        return fn
    return None


_NNP_WORKSPACE: dict[str, torch.Tensor] = {}
"""NNPACK's scratch memory, shared by every `NNPACKConv3x3` of the process (grown to the largest
layer's need: 24 MB for 64 channels at 160x160) and used under `_NNP_WORKSPACE_LOCK`."""
_NNP_WORKSPACE_LOCK = threading.Lock()


class NNPACKConv3x3:
    """A stride-1, padding-1 3x3 convolution followed by ReLU, through NNPACK's Winograd F(6x6, 3x3)
    inference kernel with the kernel transform computed once, here, instead of on every call as
    torch's `_nnpack_spatial_convolution` does (that transform is most of NNPACK's time on the 20x20
    maps: 512x512 kernels). One image of (C_in, height, width), NCHW; on the calling thread (no
    thread pool), so one core. The transformed kernels take 64/9 of the weights' memory (67 MB for a
    512x512 layer). Calls are serialised by a lock: they share one workspace."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, height: int, width: int) -> None:
        fn = _nnp_convolution_inference()
        if fn is None:
            raise RuntimeError("NNPACK's nnp_convolution_inference is not reachable in this torch build")
        if tuple(weight.shape[-2:]) != (3, 3):
            raise ValueError(f"NNPACKConv3x3 needs 3x3 kernels, got {tuple(weight.shape)}")
        self._fn = fn
        self.out_channels, self.in_channels = int(weight.shape[0]), int(weight.shape[1])
        self.height, self.width = int(height), int(width)
        weight = weight.detach().to(torch.float32).contiguous()
        self.bias = bias.detach().to(torch.float32).contiguous()
        size = ctypes.c_size_t(0)
        self._call(_NNP_PRECOMPUTE, None, weight, None, None, None, size)
        self.kernel = torch.empty(size.value // 4 + 16)  # torch's CPU memory is 64-byte aligned
        self._call(_NNP_PRECOMPUTE, None, weight, None, None, self.kernel, size)
        size = ctypes.c_size_t(0)
        self._call(_NNP_REUSE, None, self.kernel, self.bias, None, None, size)
        self.workspace_bytes = int(size.value)

    def _call(
        self,
        strategy: int,
        x: torch.Tensor | None,
        kernel: torch.Tensor,
        bias: torch.Tensor | None,
        out: torch.Tensor | None,
        workspace: torch.Tensor | None,
        workspace_size: ctypes.c_size_t,
    ) -> None:
        def ptr(t: torch.Tensor | None) -> ctypes.c_void_p | None:
            return None if t is None else ctypes.c_void_p(t.data_ptr())

        status = self._fn(
            _NNP_WT8X8,
            strategy,
            self.in_channels,
            self.out_channels,
            _Size(self.width, self.height),
            _Padding(1, 1, 1, 1),
            _Size(3, 3),
            _Size(1, 1),
            ptr(x),
            ptr(kernel),
            ptr(bias),
            ptr(out),
            ptr(workspace),
            ctypes.byref(workspace_size),
            _NNP_RELU,
            None,
            None,
            None,
        )
        if status != 0:
            raise RuntimeError(
                f"nnp_convolution_inference failed with NNPACK status {status} "
                f"({self.in_channels}->{self.out_channels} channels, "
                f"{self.height}x{self.width})"
            )

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """(N, C_in, H, W) -> (N, C_out, H, W), NCHW, ReLU applied."""
        if x.dim() != 4 or tuple(x.shape[1:]) != (self.in_channels, self.height, self.width):
            raise ValueError(
                f"NNPACKConv3x3 for ({self.in_channels}, {self.height}, {self.width}) got {tuple(x.shape)}"
            )
        x = x.detach().to(torch.float32).contiguous()
        out = torch.empty(x.shape[0], self.out_channels, self.height, self.width)
        with _NNP_WORKSPACE_LOCK:
            workspace = _NNP_WORKSPACE.get("buffer")
            if workspace is None or workspace.numel() * 4 < self.workspace_bytes:
                workspace = _NNP_WORKSPACE["buffer"] = torch.empty(self.workspace_bytes // 4 + 16)
            size = ctypes.c_size_t(workspace.numel() * 4)
            for n in range(x.shape[0]):
                self._call(_NNP_REUSE, x[n], self.kernel, self.bias, out[n], workspace, size)
        return out


@functools.lru_cache(maxsize=1)
def nnpack_precomputed_works() -> bool:
    """True when `NNPACKConv3x3` is usable here and agrees with torch's convolution (checked once)."""
    if not nnpack_works() or _nnp_convolution_inference() is None:
        return False
    try:
        g = torch.Generator().manual_seed(0)
        x = torch.randn(2, 8, 24, 20, generator=g)
        w = torch.randn(16, 8, 3, 3, generator=g)
        b = torch.randn(16, generator=g)
        fast = NNPACKConv3x3(w, b, 24, 20)(x)
        ref = F.conv2d(x, w, b, padding=1).relu()
        return bool(torch.allclose(fast, ref, rtol=1e-3, atol=1e-3))
    except RuntimeError:
        return False


def cpu_capability() -> str:
    """The vector instruction set torch's CPU kernels use here: "AVX2", "AVX512", "DEFAULT", ..."""
    try:
        return str(torch.backends.cpu.get_cpu_capability())
    except (AttributeError, RuntimeError):
        return "DEFAULT"


def nnpack_works() -> bool:
    """True when torch's NNPACK convolution is there and agrees with the default one (checked on a
    small random convolution; this also initialises NNPACK, which its first call needs)."""
    try:
        if not torch._nnpack_available():
            return False
        g = torch.Generator().manual_seed(0)
        x = torch.randn(1, 8, 24, 24, generator=g)
        w = torch.randn(16, 8, 3, 3, generator=g)
        b = torch.randn(16, generator=g)
        with torch.inference_mode():
            fast = torch._nnpack_spatial_convolution(x, w, b, [1, 1])
            ref = F.conv2d(x, w, b, padding=1)
        return bool(torch.allclose(fast, ref, rtol=1e-3, atol=1e-3))
    except (AttributeError, RuntimeError):
        return False


# ----------------------------------------------------------------------------------------------
# weights: validate, convert, save, load


class VGG16WeightsError(ValueError):
    """A weights file or state dict that is not VGG16's convolutional base."""


def validate_state_dict(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Check a VGG16 features state dict and return it with keys without the `features.` prefix.

    Accepted keys: `0.weight` ... `28.bias`, optionally prefixed `features.`; `classifier.*` keys (a
    whole `vgg16()` state dict) are dropped. Anything missing, unexpected or of the wrong shape raises
    `VGG16WeightsError` naming the key.
    """
    if not isinstance(state_dict, dict):
        raise VGG16WeightsError(f"expected a state dict (a dict of tensors), got {type(state_dict).__name__}")
    expected = expected_shapes()
    out: dict[str, torch.Tensor] = {}
    for key, value in state_dict.items():
        if not isinstance(key, str):
            raise VGG16WeightsError(f"state dict key {key!r} is not a string")
        if key.startswith("classifier."):
            continue
        name = key.removeprefix("features.")
        if name not in expected:
            raise VGG16WeightsError(
                f"unexpected key {key!r} in the VGG16 state dict; expected torchvision's "
                f"vgg16().features keys ('0.weight' ... '28.bias', optionally prefixed 'features.')"
            )
        if name in out:
            raise VGG16WeightsError(f"key {name!r} appears twice (with and without the 'features.' prefix)")
        if not isinstance(value, torch.Tensor):
            raise VGG16WeightsError(f"value of key {key!r} is a {type(value).__name__}, not a tensor")
        if tuple(value.shape) != expected[name]:
            raise VGG16WeightsError(f"key {key!r} has shape {tuple(value.shape)}, VGG16 needs {expected[name]}")
        if not torch.isfinite(value).all():
            raise VGG16WeightsError(f"key {key!r} holds non-finite values")
        out[name] = value.detach().to(torch.float32)
    missing = [k for k in expected if k not in out]
    if missing:
        raise VGG16WeightsError(
            f"missing key {missing[0]!r} in the VGG16 state dict ({len(missing)} of {len(expected)} missing)"
        )
    return out


def fold_torchvision_normalization(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Weights trained on torchvision input (RGB / 255, minus mean, over std) -> the same network for
    caffe-mode input (BGR, minus `CAFFE_MEAN_BGR`): the per-channel affine map between the two is
    folded into the first convolution.

    With x_tv[c] = a[c] * x_caffe[2 - c] + d[c], a = 1 / (255 std), d = (caffe_mean_rgb / 255 - mean) / std:
    W'[:, 2 - c] = W[:, c] * a[c] and b' = b + sum_c d[c] * sum(W[:, c]). Exact except at the zero
    padding, where caffe input pads with d (|d| < 0.009) instead of 0.
    """
    sd = validate_state_dict(state_dict)
    w = sd["0.weight"].to(torch.float64)
    b = sd["0.bias"].to(torch.float64)
    std = torch.tensor(TORCHVISION_STD_RGB, dtype=torch.float64)
    mean = torch.tensor(TORCHVISION_MEAN_RGB, dtype=torch.float64)
    caffe_mean_rgb = torch.tensor(CAFFE_MEAN_BGR[::-1], dtype=torch.float64)
    a = 1.0 / (255.0 * std)
    d = (caffe_mean_rgb / 255.0 - mean) / std
    folded = dict(sd)
    folded["0.weight"] = (w * a[None, :, None, None]).flip(1).to(torch.float32).contiguous()
    folded["0.bias"] = (b + w.sum(dim=(2, 3)) @ d).to(torch.float32)
    return folded


def save_vgg16_weights(
    state_dict: dict[str, torch.Tensor], path: str | os.PathLike[str], input_convention: InputConvention
) -> Path:
    """Write a VGG16 features state dict with the input convention it was trained for, loadable with
    `torch.load(path, weights_only=True)` (no pickle of code)."""
    if input_convention not in ("caffe", "torchvision"):
        raise ValueError(f"input_convention must be 'caffe' or 'torchvision', got {input_convention!r}")
    sd = validate_state_dict(state_dict)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(
        {
            "format": WEIGHTS_FORMAT,
            "input_convention": input_convention,
            "state_dict": {k: v.contiguous() for k, v in sd.items()},
        },
        tmp,
    )
    os.replace(tmp, path)
    return path


def load_vgg16_weights(
    path: str | os.PathLike[str], input_convention: InputConvention | None = None
) -> dict[str, torch.Tensor]:
    """Read a weights file and return a validated state dict for **caffe-mode** input.

    path: a `.pt`/`.pth` torch file (a plain state dict, or one written by `save_vgg16_weights`) or
        Keras' `.h5` notop weights (needs h5py).
    input_convention: what the weights expect; None: the file's own tag, or "torchvision" for a
        plain state dict, or "caffe" for a Keras file. Torchvision weights are folded to caffe input.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"VGG16 weights file {str(path)!r} does not exist")
    if path.suffix.lower() in (".h5", ".hdf5"):
        sd, convention = convert_keras_h5(path), "caffe"
    else:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises several types for a non-torch or pickled-code file
            raise VGG16WeightsError(
                f"{str(path)!r} is not a torch state dict loadable with weights_only=True: {e}"
            ) from e
        if isinstance(obj, dict) and obj.get("format") == WEIGHTS_FORMAT:
            sd, convention = obj["state_dict"], obj["input_convention"]
        else:
            sd, convention = obj, "torchvision"
    if input_convention is not None:
        convention = input_convention
    if convention == "torchvision":
        return fold_torchvision_normalization(sd)
    if convention == "caffe":
        return validate_state_dict(sd)
    raise VGG16WeightsError(f"{str(path)!r}: unknown input convention {convention!r}")


def convert_keras_h5(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """Keras' `vgg16_weights_tf_dim_ordering_tf_kernels_notop.h5` (or a whole-model save holding
    the same layers) -> a state dict in torchvision's key layout, for caffe-mode input. Needs h5py.

    Keras kernels are (3, 3, in, out) cross-correlations on BGR caffe input: only the axes move.
    """
    try:
        import h5py  # optional: only this converter needs it
    except ImportError as e:
        raise ImportError(
            "converting Keras .h5 weights needs h5py (pip install h5py), or convert on another "
            "machine with `python -m tahsc.controller.vgg16 convert-keras IN.h5 OUT.pt`"
        ) from e
    import numpy as np

    out: dict[str, torch.Tensor] = {}
    with h5py.File(path, "r") as f:
        root = f["model_weights"] if "model_weights" in f else f
        for index, name in zip(conv_indices(), KERAS_CONV_NAMES):
            if name not in root:
                raise VGG16WeightsError(f"{str(path)!r} has no layer {name!r}: not Keras VGG16 weights")
            group = root[name]
            arrays: list[np.ndarray] = []

            def collect(_: str, obj: object, arrays: list[np.ndarray] = arrays) -> None:
                if isinstance(obj, h5py.Dataset):
                    arrays.append(np.asarray(obj))

            group.visititems(collect)
            kernels = [a for a in arrays if a.ndim == 4]
            biases = [a for a in arrays if a.ndim == 1]
            if len(kernels) != 1 or len(biases) != 1:
                raise VGG16WeightsError(f"{str(path)!r}: layer {name!r} does not hold one kernel and one bias")
            out[f"{index}.weight"] = torch.from_numpy(kernels[0].transpose(3, 2, 0, 1).copy()).float()
            out[f"{index}.bias"] = torch.from_numpy(biases[0].copy()).float()
    return validate_state_dict(out)


def file_sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tahsc.controller.vgg16", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    conv = sub.add_parser("convert-keras", help="Keras notop .h5 -> a torch weights file (caffe input)")
    conv.add_argument("h5")
    conv.add_argument("out")
    check = sub.add_parser("check", help="load and validate a weights file, print its checksum")
    check.add_argument("path")
    check.add_argument("--input-convention", choices=("caffe", "torchvision"), default=None)
    args = parser.parse_args(argv)
    if args.command == "convert-keras":
        out = save_vgg16_weights(convert_keras_h5(args.h5), args.out, input_convention="caffe")
        print(f"wrote {out} (sha256 {file_sha256(out)})")
    else:
        sd = load_vgg16_weights(args.path, args.input_convention)
        n = sum(v.numel() for v in sd.values())
        print(f"{args.path}: VGG16 base, {len(sd)} tensors, {n} parameters, sha256 {file_sha256(args.path)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
