"""3-D convolutions over x-major volumes ``[B, C, X, Y, Z]`` computed with ``z`` as the depth axis.

Every volume of the model is x-major with a short ``z`` (1-2 layers) last. oneDNN, which runs CPU convolutions,
vectorises along the last (width) axis; with ``Z`` there, a 3^3 convolution of ``[1, 256, 100, 100, 1]`` took
2.6 s backward under CPU bf16 autocast and 0.08 s with the axes as ``[B, C, Z, X, Y]`` (fp32 forward 0.77 vs
0.14 s; docs/performance.md). :class:`VolumeConv3d` and :class:`VolumeConvTranspose3d` are ``nn.Conv3d`` /
``nn.ConvTranspose3d`` with the same parameters, state-dict keys and weight layout ``[out, in, kx, ky, kz]`` (so
checkpoints and the official weight import are unchanged) whose forward permutes the input, the weight and the
per-axis arguments to ``(z, x, y)``, convolves, and permutes back: the same function (a convolution commutes
with a consistent permutation of its spatial axes), summed in another order. The plain ``nn`` modules are the
reference of the parity tests. The output is contiguous x-major, as the reference's.

Which layout is faster depends on the channel count (oneDNN picks its algorithm by shape). Measured fwd + bwd on
one thread, plain vs permuted: 256 -> 256 over ``100 x 100 x 1`` 1.27 vs 0.92 s, 256 -> 192 over ``200 x 200 x 2``
6.68 vs 4.92 s, but 128 -> 128 over ``100 x 100 x 1`` 0.24 vs 0.72 s, 192 -> 192 0.69 vs 1.09 s and 24-64 channels
3-4x slower permuted. So :class:`VolumeConv3d` permutes only from :data:`Z_FIRST_MIN_CHANNELS` input channels
(the paper preset's camera volume and its deblock); the transposed convolution was faster permuted at every
size measured (256 channels 1.89 vs 1.25 s, 16 channels 0.014 vs 0.007 s).

The permuted path is taken for fp32 / fp64 on the CPU only. Under CPU bf16 autocast it would be the fastest
(0.08 vs 2.6 s above), but oneDNN's bf16 weight gradient of a 3^3 convolution over ``[Z, 64, 64]`` (Z 1-4, any
channel count tried) is non-finite in torch 2.13 (``[Z, 32, 32]``, ``[Z, 48, 48]`` and the x-major ``[64, 64, Z]``
are fine), so low-precision inputs and autocast keep the plain module's computation. On other devices the plain
module runs too (cuDNN's choice of layout is not measured yet).

That bf16 path is oneDNN's, and oneDNN has bf16 (fp16) kernels only on CPUs with AVX512-BF16 or AMX (AVX512-FP16 /
AMX-FP16). Elsewhere (an AVX2 CPU) torch's CPU convolution in bf16 is its slow reference loop: the paper preset's
camera-volume convolution on a 32 m crop took 15.9 s per call in bf16 (profile: ``aten::slow_conv3d_forward``,
223 of a 313 s forward + backward) against a fraction of a second in fp32. So on such a CPU (:func:`half_in_fp32`)
a half-precision convolution (autocast's or the input's dtype) is computed in fp32 with autocast off, by the
fp32 path above, and its output cast to that dtype: what follows sees the dtype autocast would have given, and the
values are the fp32 convolution's rounded once (closer to fp32 than the bf16 kernel).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

Z_FIRST_MIN_CHANNELS = 256  # VolumeConv3d permutes from this many input channels (measured; see above)
_TO_ZXY = (0, 1, 4, 2, 3)  # [B, C, X, Y, Z] -> [B, C, Z, X, Y] (and a weight's [o, i, kx, ky, kz] alike)
_TO_XYZ = (0, 1, 3, 4, 2)


def z_first(x: torch.Tensor) -> bool:
    """Whether the permuted computation is used for input ``x``: fp32 / fp64 on the CPU, outside autocast."""
    return x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and not torch.is_autocast_enabled("cpu")


def onednn_runs(dtype: torch.dtype) -> bool:
    """Whether oneDNN has CPU kernels for ``dtype`` on this CPU (always for fp32 / fp64; bf16 needs AVX512-BF16 or
    AMX, fp16 AVX512-FP16 or AMX-FP16)."""
    if dtype == torch.bfloat16:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    if dtype == torch.float16:
        return bool(torch.ops.mkldnn._is_mkldnn_fp16_supported())
    return True


def half_in_fp32(x: torch.Tensor) -> torch.dtype | None:
    """The half dtype a CPU convolution of ``x`` would run in (autocast's when CPU autocast is on, else ``x``'s)
    when this CPU has no oneDNN kernel for it: the volume convolutions then compute in fp32 and return that dtype.
    None where the convolution runs as it is (fp32 / fp64, a CPU with the kernels, another device)."""
    if x.device.type != "cpu":
        return None
    dtype = torch.get_autocast_dtype("cpu") if torch.is_autocast_enabled("cpu") else x.dtype
    if dtype not in (torch.bfloat16, torch.float16) or onednn_runs(dtype):
        return None
    return dtype


def _run(module, x: torch.Tensor) -> torch.Tensor:
    """``module._conv(x, weight, bias)``, in fp32 with autocast off (output cast back) where :func:`half_in_fp32`."""
    half = half_in_fp32(x)
    if half is None:
        return module._conv(x, module.weight, module.bias)
    bias = None if module.bias is None else module.bias.float()
    with torch.autocast("cpu", enabled=False):
        return module._conv(x.float(), module.weight.float(), bias).to(half)


def _zxy(t: tuple[int, int, int]) -> tuple[int, int, int]:
    """A per-axis ``(x, y, z)`` argument in the permuted order ``(z, x, y)``."""
    return (t[2], t[0], t[1])


class VolumeConv3d(nn.Conv3d):
    """``nn.Conv3d`` on ``[B, C, X, Y, Z]`` volumes, computed as ``[B, C, Z, X, Y]`` where :func:`z_first` and
    from :data:`Z_FIRST_MIN_CHANNELS` input channels (zero padding only); in fp32 where :func:`half_in_fp32`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.padding_mode != "zeros" or isinstance(self.padding, str):
            raise ValueError(f"VolumeConv3d: only numeric zero padding, got {self.padding_mode!r} / {self.padding!r}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() != 5:
            raise ValueError(f"VolumeConv3d: expected [B, C, X, Y, Z], got {tuple(x.shape)}")
        return _run(self, x)

    def _conv(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if self.in_channels < Z_FIRST_MIN_CHANNELS or not z_first(x):
            return self._conv_forward(x, weight, bias)
        y = F.conv3d(x.permute(_TO_ZXY), weight.permute(_TO_ZXY), bias, _zxy(self.stride),
                     _zxy(self.padding), _zxy(self.dilation), self.groups)
        return y.permute(_TO_XYZ).contiguous()


class VolumeConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d`` on ``[B, C, X, Y, Z]`` volumes, computed as ``[B, C, Z, X, Y]`` where
    :func:`z_first`; in fp32 where :func:`half_in_fp32`."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        if self.padding_mode != "zeros":
            raise ValueError(f"VolumeConvTranspose3d: only zero padding, got {self.padding_mode!r}")

    def forward(self, x: torch.Tensor, output_size: list[int] | None = None) -> torch.Tensor:
        if x.dim() != 5:
            raise ValueError(f"VolumeConvTranspose3d: expected [B, C, X, Y, Z], got {tuple(x.shape)}")
        if output_size is not None:
            raise ValueError("VolumeConvTranspose3d: output_size is not supported; set output_padding")
        return _run(self, x)

    def _conv(self, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
        if not z_first(x):
            return F.conv_transpose3d(x, weight, bias, self.stride, self.padding, self.output_padding, self.groups,
                                      self.dilation)
        y = F.conv_transpose3d(x.permute(_TO_ZXY), weight.permute(_TO_ZXY), bias, _zxy(self.stride),
                               _zxy(self.padding), _zxy(self.output_padding), self.groups, _zxy(self.dilation))
        return y.permute(_TO_XYZ).contiguous()
