"""Chamfer distance vs brute force, with padding on both sides; official reductions."""

from __future__ import annotations

import torch

from unim2ae.ops.chamfer import chamfer_distance, chamfer_distance_reference, chamfer_loss


def _sets(dtype=torch.float32, n=7, k=5, m=9, seed=0):
    g = torch.Generator().manual_seed(seed)
    src = torch.randn(n, k, 3, generator=g, dtype=dtype)
    dst = torch.randn(n, m, 3, generator=g, dtype=dtype)
    src_pad = torch.rand(n, k, generator=g) < 0.2
    dst_pad = torch.rand(n, m, generator=g) < 0.4
    dst_pad[0] = True  # a set without any valid target
    src_pad[1] = True  # a set without any valid prediction
    return src, dst, src_pad, dst_pad


def test_matches_reference_values_and_grads():
    src, dst, sp, dp = _sets()
    res = []
    for fn in (chamfer_distance, chamfer_distance_reference):
        s, d = src.clone().requires_grad_(), dst.clone().requires_grad_()
        out = fn(s, d, sp, dp)
        a, b = chamfer_loss(out)
        (a + 2 * b).backward()
        res.append((out, a.detach(), b.detach(), s.grad, d.grad))
    (f, fa, fb, fs, fd), (r, ra, rb, rs, rd) = res
    torch.testing.assert_close(f.src_to_dst, r.src_to_dst)
    torch.testing.assert_close(f.dst_to_src, r.dst_to_src)
    assert torch.equal(f.src_valid, r.src_valid) and torch.equal(f.dst_valid, r.dst_valid)
    torch.testing.assert_close(fa, ra)
    torch.testing.assert_close(fb, rb)
    torch.testing.assert_close(fs, rs)
    torch.testing.assert_close(fd, rd)


def test_brute_force_official_reductions():
    src, dst, sp, dp = _sets(torch.float64, seed=2)
    out = chamfer_distance(src, dst, sp, dp)
    a, b = chamfer_loss(out)
    # brute force from the definitions in reference §2.7
    src_terms, dst_means = [], []
    for n in range(src.shape[0]):
        S, D = src[n][~sp[n]], dst[n][~dp[n]]
        if len(S) == 0 or len(D) == 0:
            continue
        dist = torch.tensor([[float(((p - q) ** 2).sum()) for q in D] for p in S], dtype=torch.float64)
        src_terms += dist.min(1).values.tolist()
        dst_means.append(float(dist.min(0).values.mean()))
    assert abs(float(a) - sum(src_terms) / len(src_terms)) < 1e-10
    assert abs(float(b) - sum(dst_means) / len(dst_means)) < 1e-10
    # padded slots and empty sets contribute exact zeros
    assert bool((out.src_to_dst[sp] == 0).all()) and bool((out.dst_to_src[dp] == 0).all())
    assert bool((out.src_to_dst[0] == 0).all()) and not bool(out.src_valid[0].any())


def test_gradcheck_float64():
    src, dst, sp, dp = _sets(torch.float64, n=3, k=3, m=4, seed=3)
    s, d = src.requires_grad_(), dst.requires_grad_()
    assert torch.autograd.gradcheck(lambda s, d: chamfer_loss(chamfer_distance(s, d, sp, dp)), (s, d))


def test_identical_sets_are_zero():
    p = torch.randn(4, 6, 3)
    a, b = chamfer_loss(chamfer_distance(p, p.flip(1)))
    assert float(a) == 0.0 and float(b) == 0.0
