"""VolumeConv3d / VolumeConvTranspose3d: the same function, parameters and state dict as the nn modules."""

import pytest
import torch
from torch import nn

from unim2ae.ops import volume_conv
from unim2ae.ops.volume_conv import VolumeConv3d, VolumeConvTranspose3d, z_first

CONV_CASES = [
    dict(in_channels=4, out_channels=6, kernel_size=3, padding=1, bias=False),  # the volume convs
    dict(in_channels=4, out_channels=6, kernel_size=3, stride=2, padding=1, bias=False),  # VolumeDeblock
    dict(in_channels=4, out_channels=6, kernel_size=(3, 1, 2), stride=(1, 2, 1), padding=(1, 0, 1), bias=True),
    dict(in_channels=4, out_channels=8, kernel_size=3, padding=2, dilation=(2, 1, 1), groups=2),
]
TRANSPOSE_CASES = [
    dict(in_channels=4, out_channels=6, kernel_size=2, stride=2, bias=False),  # the camera volume's upsampling
    dict(in_channels=4, out_channels=6, kernel_size=(3, 2, 1), stride=(2, 1, 1), padding=(1, 0, 0),
         output_padding=(1, 0, 0), bias=True),
]


@pytest.fixture(autouse=True)
def _permute_every_conv(monkeypatch):
    """The parity tests run the permuted path at their small channel counts."""
    monkeypatch.setattr(volume_conv, "Z_FIRST_MIN_CHANNELS", 1)


def _pair(ref_cls, ours_cls, kw, seed=0):
    torch.manual_seed(seed)
    ref = ref_cls(**kw).double()
    torch.manual_seed(seed)
    ours = ours_cls(**kw).double()
    return ref, ours


def _check(ref, ours, x):
    x1, x2 = x.clone().requires_grad_(), x.clone().requires_grad_()
    y1, y2 = ref(x1), ours(x2)
    assert y2.shape == y1.shape and y2.is_contiguous()
    torch.testing.assert_close(y2, y1, rtol=1e-10, atol=1e-10)
    g = torch.randn_like(y1)
    y1.backward(g)
    y2.backward(g)
    torch.testing.assert_close(x2.grad, x1.grad, rtol=1e-10, atol=1e-10)
    for (n, p1), (_, p2) in zip(ref.named_parameters(), ours.named_parameters()):
        torch.testing.assert_close(p2.grad, p1.grad, rtol=1e-10, atol=1e-10, msg=n)


@pytest.mark.parametrize("kw", CONV_CASES)
def test_volume_conv_matches_conv3d_outputs_and_gradients(kw):
    ref, ours = _pair(nn.Conv3d, VolumeConv3d, kw)
    assert all(torch.equal(a, b) for a, b in zip(ref.state_dict().values(), ours.state_dict().values()))  # same init
    _check(ref, ours, torch.randn(2, 4, 7, 6, 3, dtype=torch.float64))


@pytest.mark.parametrize("kw", TRANSPOSE_CASES)
def test_volume_conv_transpose_matches_conv_transpose3d(kw):
    ref, ours = _pair(nn.ConvTranspose3d, VolumeConvTranspose3d, kw)
    _check(ref, ours, torch.randn(2, 4, 5, 4, 1, dtype=torch.float64))


def test_a_known_kernel_on_a_z_thin_volume():
    """One tap at (x+1, y, z) (kernel index (2, 1, 1)): the output at a cell is the input one cell further in x,
    so the permutation keeps x as x (an x/z swap would shift along z instead)."""
    conv = VolumeConv3d(1, 1, 3, padding=1, bias=False)
    with torch.no_grad():
        conv.weight.zero_()
        conv.weight[0, 0, 2, 1, 1] = 1.0
    x = torch.arange(4 * 3 * 2, dtype=torch.float32).view(1, 1, 4, 3, 2)
    y = conv(x)
    torch.testing.assert_close(y[0, 0, :3], x[0, 0, 1:])
    assert torch.all(y[0, 0, 3] == 0)


def test_state_dicts_are_interchangeable_and_the_input_is_untouched():
    torch.manual_seed(1)
    ref = nn.Conv3d(3, 5, 3, padding=1)
    ours = VolumeConv3d(3, 5, 3, padding=1)
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(1, 3, 6, 5, 2)
    before = x.clone()
    torch.testing.assert_close(ours(x), ref(x), rtol=1e-5, atol=1e-5)
    assert torch.equal(x, before)
    assert isinstance(ours, nn.Conv3d)  # code that looks for Conv3d (init, interop) still finds it


def test_the_permuted_path_is_fp32_cpu_only():
    x = torch.zeros(1, 1, 2, 2, 1)
    assert z_first(x) and z_first(x.double()) and not z_first(x.bfloat16())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not z_first(x)


def test_under_cpu_bf16_autocast_it_is_the_plain_module_with_finite_weight_gradients(monkeypatch):
    """The shape where oneDNN's bf16 weight gradient of the permuted layout is non-finite (the tiny preset's
    LiDAR volume conv, [1, 32, 64, 64, 2] -> 24): on a CPU with oneDNN's bf16 kernels the module keeps the plain
    computation, bit for bit."""
    monkeypatch.setattr(volume_conv, "onednn_runs", lambda dtype: True)
    torch.manual_seed(2)
    ref = nn.Conv3d(32, 24, 3, padding=1, bias=False)
    ours = VolumeConv3d(32, 24, 3, padding=1, bias=False)
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(1, 32, 64, 64, 2)
    outs = []
    for m in (ref, ours):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = m(x)
        assert y.dtype == torch.bfloat16
        y.float().square().mean().backward()
        assert torch.isfinite(m.weight.grad).all()
        outs.append((y, m.weight.grad))
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])
    torch.testing.assert_close(outs[1][0].float(), ref(x), rtol=3e-2, atol=3e-2)


def test_refuses_what_it_cannot_permute():
    with pytest.raises(ValueError, match="zero padding"):
        VolumeConv3d(1, 1, 3, padding=1, padding_mode="circular")
    with pytest.raises(ValueError, match="zero padding"):
        VolumeConv3d(1, 1, 3, padding="same")
    with pytest.raises(ValueError, match=r"\[B, C, X, Y, Z\]"):
        VolumeConv3d(1, 1, 3)(torch.randn(1, 5, 5, 5))


def test_below_the_channel_threshold_it_is_the_plain_convolution(monkeypatch):
    monkeypatch.setattr(volume_conv, "Z_FIRST_MIN_CHANNELS", 256)
    torch.manual_seed(3)
    ref = nn.Conv3d(8, 8, 3, padding=1, bias=False)
    ours = VolumeConv3d(8, 8, 3, padding=1, bias=False)
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(1, 8, 6, 6, 2)
    assert torch.equal(ours(x), ref(x))  # the same kernel, bit for bit


def test_half_in_fp32_only_on_a_cpu_without_the_half_kernels(monkeypatch):
    x = torch.zeros(1, 1, 2, 2, 1)
    monkeypatch.setattr(volume_conv, "onednn_runs", lambda dtype: dtype not in (torch.bfloat16, torch.float16))
    assert volume_conv.half_in_fp32(x) is None and volume_conv.half_in_fp32(x.double()) is None
    assert volume_conv.half_in_fp32(x.bfloat16()) == torch.bfloat16
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert volume_conv.half_in_fp32(x) == torch.bfloat16
    with torch.autocast("cpu", dtype=torch.float16):
        assert volume_conv.half_in_fp32(x) == torch.float16
    monkeypatch.setattr(volume_conv, "onednn_runs", lambda dtype: True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert volume_conv.half_in_fp32(x) is None


@pytest.mark.parametrize("cls, kw", [(VolumeConv3d, CONV_CASES[2]), (VolumeConv3d, CONV_CASES[1]),
                                     (VolumeConvTranspose3d, TRANSPOSE_CASES[1])])
def test_without_the_half_kernels_autocast_gets_the_fp32_convolution_in_bf16(monkeypatch, cls, kw):
    """On a CPU without oneDNN's bf16 kernels (forced here), under bf16 autocast: the output is bf16, as autocast
    gives, and is the fp32 convolution rounded once (permuted path included); the gradients are the fp32 ones of
    that bf16 output; the parameters stay fp32."""
    monkeypatch.setattr(volume_conv, "onednn_runs", lambda dtype: dtype not in (torch.bfloat16, torch.float16))
    torch.manual_seed(4)
    ours = cls(**kw)
    x = torch.randn(2, 4, 6, 5, 4)
    want = ours(x).detach()  # fp32, the same module
    x1 = x.clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = ours(x1)
    assert y.dtype == torch.bfloat16 and ours.weight.dtype == torch.float32
    assert torch.equal(y, want.to(torch.bfloat16))
    y.float().sum().backward()
    ref = cls(**kw)
    ref.load_state_dict(ours.state_dict())
    x2 = x.clone().requires_grad_()
    ref(x2).sum().backward()  # d(sum)/d(out) = 1 either way: the fp32 gradients exactly
    torch.testing.assert_close(x1.grad, x2.grad, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(ours.weight.grad, ref.weight.grad, rtol=1e-6, atol=1e-6)
    # a bf16 input outside autocast: the same fp32 computation, bf16 out
    assert torch.equal(ours(x.bfloat16()), ours(x.bfloat16().float()).to(torch.bfloat16))
