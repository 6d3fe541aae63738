"""texrelief.mipmap: mip chain, level of detail, trilinear and anisotropic filtering."""
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from texrelief import TexreliefError
from texrelief.mipmap import (build_mips, downsample, lod_from_derivatives, mip_sizes, sample_anisotropic,
                              sample_trilinear)
from texrelief.sampling import prepare, sample

F64 = torch.float64


def checker(h, w, period=1, dtype=F64, device="cpu"):
    i = torch.arange(h, device=device)[:, None] // period
    j = torch.arange(w, device=device)[None, :] // period
    return ((i + j) % 2).to(dtype)[None, None]


def box_reference(x: np.ndarray) -> np.ndarray:
    """Slow, obviously correct area filter of one 2D level: exact overlaps with Fractions."""
    h, w = x.shape
    m, n = max(1, h // 2), max(1, w // 2)

    def weights(size, out):
        r = Fraction(size, out)
        wt = np.zeros((out, size))
        for j in range(out):
            for i in range(size):
                ov = min(Fraction(i + 1), (j + 1) * r) - max(Fraction(i), j * r)
                wt[j, i] = float(max(ov, 0) / r)
        return wt
    return weights(h, m) @ x @ weights(w, n).T


# ----------------------------------------------------------------------------- the chain

@pytest.mark.parametrize("h,w,expected", [
    (8, 8, [(8, 8), (4, 4), (2, 2), (1, 1)]),
    (5, 12, [(5, 12), (2, 6), (1, 3), (1, 1)]),
    (1, 7, [(1, 7), (1, 3), (1, 1)]),
    (13, 1, [(13, 1), (6, 1), (3, 1), (1, 1)]),
    (1, 1, [(1, 1)]),
])
def test_level_sizes(h, w, expected, device):
    assert mip_sizes(h, w) == expected
    mips = build_mips(torch.rand(2, 3, h, w, dtype=F64, device=device))
    assert [(pm.h, pm.w) for pm in mips] == expected
    for pm in mips:  # each level wrap-padded by one texel, batch and channels kept
        assert pm.data.shape == (2, 3, pm.h + 2, pm.w + 2)
        assert pm.data.device.type == torch.device(device).type


def test_constant_map_is_constant_at_every_level(device):
    mips = build_mips(torch.full((1, 2, 13, 6), 0.37, dtype=F64, device=device))
    for pm in mips:
        # odd axes use weights that are rounded ratios (e.g. 2/13): a few ulps off 1 in sum
        assert torch.allclose(pm.data, torch.full_like(pm.data, 0.37), rtol=0, atol=1e-15)


def test_box_filter_is_exact_on_a_checkerboard(device):
    tex = checker(8, 6, device=device)
    lvl1 = downsample(tex)
    assert lvl1.shape == (1, 1, 4, 3)
    assert torch.equal(lvl1, torch.full_like(lvl1, 0.5))  # 2x2 of 0 and 1 with weights 1/4: exact
    # a 2-texel checkerboard survives level 1 as a 1-texel one, exactly
    assert torch.equal(downsample(checker(8, 8, period=2, device=device)), checker(4, 4, device=device))


@pytest.mark.parametrize("h,w", [(7, 5), (6, 9), (1, 11), (3, 3), (10, 4)])
def test_box_filter_matches_the_area_reference_and_keeps_the_mean(h, w):
    x = torch.rand(1, 1, h, w, dtype=F64, generator=torch.Generator().manual_seed(h * 31 + w))
    got = downsample(x)[0, 0].numpy()
    ref = box_reference(x[0, 0].numpy())
    assert np.abs(got - ref).max() < 1e-15  # same sums, summed in another order
    level = x
    for _ in mip_sizes(h, w)[1:]:  # the footprints tile the map: every level has the map's mean
        level = downsample(level)
        assert abs(float(level.mean()) - float(x.mean())) < 1e-14


def test_build_mips_errors():
    with pytest.raises(TexreliefError, match=r"build_mips\(\): expected a map \(M, C, h, w\), got \(4, 4\)"):
        build_mips(torch.rand(4, 4))
    with pytest.raises(TexreliefError, match="floating-point map, got torch.int64"):
        build_mips(torch.ones(1, 1, 4, 4, dtype=torch.int64))


# ----------------------------------------------------------------------------- level of detail

@pytest.mark.parametrize("k", [0, 1, 2, 3])
@pytest.mark.parametrize("angle", [0.0, 0.7])
def test_lod_of_a_uniform_scale_is_its_log2(k, angle, device):
    h, w = 32, 64  # non-square: texel units are u * w and v * h
    c, s = math.cos(angle), math.sin(angle)
    # a footprint of 2^k texels along rotated axes: duv = R (2^k, 0) / size per component
    dx = torch.tensor([[2 ** k * c / w, 2 ** k * s / h]], dtype=F64, device=device)
    dy = torch.tensor([[-2 ** k * s / w, 2 ** k * c / h]], dtype=F64, device=device)
    lod = lod_from_derivatives(dx, dy, h, w)
    assert lod.shape == (1,) and lod.device.type == torch.device(device).type
    assert abs(float(lod) - k) < 1e-12


def test_lod_is_the_longer_axis_and_is_clamped(device):
    dx = torch.tensor([[8 / 16, 0.0], [1e-3, 0.0], [0.0, 0.0], [40.0, 0.0]], dtype=F64, device=device)
    dy = torch.tensor([[0.0, 2 / 16], [0.0, 1e-3], [0.0, 0.0], [0.0, 0.0]], dtype=F64, device=device)
    lod = lod_from_derivatives(dx, dy, 16, 16)
    # log2(8); magnification clamps to 0 (a zero footprint too); 640 texels clamp to the last level, 4
    assert torch.allclose(lod, torch.tensor([3.0, 0.0, 0.0, 4.0], dtype=F64, device=device))
    assert float(lod_from_derivatives(dx[3:], dy[3:], 16, 16, levels=3)) == 2.0
    with pytest.raises(TexreliefError, match=r"same shape, got \(4, 2\) and \(3, 2\)"):
        lod_from_derivatives(dx, dy[:3], 16, 16)


# ----------------------------------------------------------------------------- trilinear

def random_uv(n, seed=0, dtype=F64, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 2, generator=g, dtype=F64) * 3 - 1).to(device=device, dtype=dtype)  # wraps too


def test_lod_zero_equals_the_bilinear_sample(device):
    tex = torch.rand(1, 3, 10, 7, dtype=F64, device=device)
    uv = random_uv(200, device=device)
    got = sample_trilinear(build_mips(tex), uv, torch.zeros(200, dtype=F64, device=device))
    ref = sample(prepare(tex), uv[None, :, None])[0, :, 0]
    assert torch.equal(got, ref)


def test_trilinear_at_integer_lod_is_that_level_and_lerps_between(device):
    tex = torch.rand(1, 2, 16, 12, dtype=F64, device=device)
    mips = build_mips(tex)
    uv = random_uv(100, seed=1, device=device)
    lv = [sample(pm, uv[None, :, None])[0, :, 0] for pm in mips]
    for k in range(len(mips)):
        got = sample_trilinear(mips, uv, torch.full((100,), float(k), dtype=F64, device=device))
        assert torch.equal(got, lv[k])
    lod = torch.rand(100, dtype=F64, generator=torch.Generator().manual_seed(2)).to(device) * (len(mips) - 1)
    k0 = lod.floor().long()
    f = (lod - k0)[:, None]
    stack = torch.stack(lv + [lv[-1]])  # (L + 1, N, C)
    ar = torch.arange(100, device=device)
    ref = (1 - f) * stack[k0, ar] + f * stack[k0 + 1, ar]
    assert torch.allclose(sample_trilinear(mips, uv, lod), ref, rtol=0, atol=1e-14)
    big = sample_trilinear(mips, uv, torch.full((100,), 99.0, dtype=F64, device=device))  # clamped to the 1x1
    assert torch.allclose(big, tex.mean((2, 3)).expand(100, -1), atol=1e-14)


def test_per_view_maps_need_counts_and_match_views_one_by_one(device):
    tex = torch.rand(3, 1, 8, 8, dtype=F64, device=device)
    counts = [4, 0, 6]
    uv = random_uv(10, seed=3, device=device)
    lod = torch.linspace(0, 3, 10, dtype=F64, device=device)
    dx = torch.rand(10, 2, dtype=F64, device=device) * 0.3
    dy = torch.rand(10, 2, dtype=F64, device=device) * 0.05
    mips = build_mips(tex)
    got = sample_trilinear(mips, uv, lod, counts)
    got_a = sample_anisotropic(mips, uv, dx, dy, counts=counts)
    s = 0
    for v, k in enumerate(counts):
        one = build_mips(tex[v:v + 1])
        sl = slice(s, s + k)
        assert torch.equal(got[sl], sample_trilinear(one, uv[sl], lod[sl]))
        assert torch.allclose(got_a[sl], sample_anisotropic(one, uv[sl], dx[sl], dy[sl]), atol=1e-15)
        s += k
    with pytest.raises(TexreliefError, match="a map with 3 elements needs counts"):
        sample_trilinear(mips, uv, lod)
    with pytest.raises(TexreliefError, match="counts add up to 9 but uv has 10 points"):
        sample_trilinear(mips, uv, lod, [4, 0, 5])


# ----------------------------------------------------------------------------- anisotropic

def test_anisotropic_with_an_isotropic_footprint_is_trilinear(device):
    tex = torch.rand(1, 3, 32, 16, dtype=F64, device=device)
    mips = build_mips(tex)
    uv = random_uv(64, seed=4, device=device)
    g = torch.Generator().manual_seed(5)
    ang = torch.rand(64, generator=g, dtype=F64) * 6.3
    size = 2 ** (torch.rand(64, generator=g, dtype=F64) * 6 - 1)  # 0.5 .. 32 texels
    # equal lengths in texels, perpendicular: an isotropic footprint of any size and angle
    dx = torch.stack([torch.cos(ang) * size / 16, torch.sin(ang) * size / 32], -1).to(device)
    dy = torch.stack([-torch.sin(ang) * size / 16, torch.cos(ang) * size / 32], -1).to(device)
    dy = dy * (torch.linalg.norm(dx * torch.tensor([16.0, 32.0], dtype=F64, device=device), dim=-1)
               / torch.linalg.norm(dy * torch.tensor([16.0, 32.0], dtype=F64, device=device), dim=-1))[:, None]
    got = sample_anisotropic(mips, uv, dx, dy)
    ref = sample_trilinear(mips, uv, lod_from_derivatives(dx, dy, 32, 16))
    assert torch.allclose(got, ref, rtol=0, atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 0.5])
def test_grazing_footprint_on_a_checkerboard_aliases_far_less_than_bilinear(angle, device):
    n = 64
    mips = build_mips(checker(n, n, device=device))
    uv = random_uv(4000, seed=6, device=device)
    c, s = math.cos(angle), math.sin(angle)
    # a grazing view: 8 texels long along the view direction, 1 texel across
    dx = torch.tensor([[8 * c / n, 8 * s / n]], dtype=F64, device=device).expand(4000, 2)
    dy = torch.tensor([[-s / n, c / n]], dtype=F64, device=device).expand(4000, 2)
    bil = sample_trilinear(mips, uv, torch.zeros(4000, dtype=F64, device=device))
    ani = sample_anisotropic(mips, uv, dx, dy)
    # the checkerboard's true average over any such footprint is close to 0.5. The bilinear value at a
    # random point is 0.5 + 0.5 (1 - 2a)(1 - 2b), a, b uniform: variance 1/4 * (1/3)^2 = 1/36
    assert abs(float(bil.var()) - 1 / 36) < 0.004
    assert float(ani.var()) < 0.05 * float(bil.var())
    assert abs(float(ani.mean()) - 0.5) < 0.01


def test_anisotropic_keeps_detail_across_the_footprint_that_trilinear_blurs(device):
    n = 64
    v = (torch.arange(n, dtype=F64) + 0.5) / n
    stripes = (0.5 + 0.5 * torch.sin(2 * math.pi * 8 * v))[None, None, :, None].flip(2).expand(1, 1, n, n)
    mips = build_mips(stripes.to(device).contiguous())  # bands along u, period 8 texels in v
    uv = random_uv(500, seed=7, device=device)
    dx = torch.tensor([[16 / n, 0.0]], dtype=F64, device=device).expand(500, 2)   # 16 texels along the bands
    dy = torch.tensor([[0.0, 1 / n]], dtype=F64, device=device).expand(500, 2)    # 1 texel across them
    truth = 0.5 + 0.5 * torch.sin(2 * math.pi * 8 * uv[:, 1])
    tri = sample_trilinear(mips, uv, lod_from_derivatives(dx, dy, n, n))[:, 0]
    ani = sample_anisotropic(mips, uv, dx, dy)[:, 0]
    # trilinear reads level 4 (16 texels): the 8-texel bands are gone. 8 taps (the cap) at level 1 keep
    # them, their amplitude 0.5 cut to about 0.33 by the level-1 box and the bilinear lerp
    assert float((tri - 0.5).abs().max()) < 0.05
    assert 0.3 < float(ani.max() - ani.min()) / 2 < 0.5
    assert float(torch.corrcoef(torch.stack([ani, truth]))[0, 1]) > 0.99


def test_anisotropic_errors():
    mips = build_mips(torch.rand(1, 1, 4, 4))
    uv = torch.rand(3, 2)
    with pytest.raises(TexreliefError, match=r"expected duv_dx and duv_dy \(3, 2\) like uv"):
        sample_anisotropic(mips, uv, uv[:2], uv)
    with pytest.raises(TexreliefError, match="max_taps must be an integer >= 1, got 0"):
        sample_anisotropic(mips, uv, uv, uv, max_taps=0)
    with pytest.raises(TexreliefError, match=r"expected uv \(N, 2\), got \(3, 3\)"):
        sample_trilinear(mips, torch.rand(3, 3), torch.zeros(3))


# ----------------------------------------------------------------------------- dtype, device, gradients

@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_dtype_and_device_follow_the_inputs(dtype, device):
    mips = build_mips(torch.rand(1, 3, 8, 5, dtype=dtype, device=device))
    assert all(pm.data.dtype == dtype for pm in mips)
    uv = random_uv(7, dtype=dtype, device=device)
    d = torch.full((7, 2), 0.2, dtype=dtype, device=device)
    for out in (sample_trilinear(mips, uv, torch.ones(7, dtype=dtype, device=device)),
                sample_anisotropic(mips, uv, d, d * torch.tensor([1.0, -0.1], dtype=dtype, device=device))):
        assert out.shape == (7, 3) and out.dtype == dtype and out.device.type == torch.device(device).type
    assert sample_trilinear(mips, uv[:0], uv[:0, 0]).shape == (0, 3)
    assert sample_anisotropic(mips, uv[:0], uv[:0], uv[:0]).shape == (0, 3)


def test_gradcheck_trilinear_and_anisotropic(device):
    g = torch.Generator().manual_seed(8)
    tex = torch.rand(1, 2, 5, 6, generator=g, dtype=F64).to(device).requires_grad_()
    uv = torch.rand(6, 2, generator=g, dtype=F64).to(device).requires_grad_()
    # away from integer levels (the lerp weights have kinks there) and from texel centres
    lod = torch.tensor([0.3, 0.6, 1.2, 1.7, 2.4, 0.1], dtype=F64, device=device).requires_grad_()
    dx = (torch.tensor([[0.9, 0.1]], dtype=F64) * torch.linspace(0.3, 1.0, 6, dtype=F64)[:, None]).to(device)
    dy = torch.tensor([[-0.02, 0.15]], dtype=F64, device=device).expand(6, 2).contiguous()
    dx.requires_grad_()
    dy.requires_grad_()
    assert torch.autograd.gradcheck(lambda t, u, l: sample_trilinear(build_mips(t), u, l), (tex, uv, lod))
    assert torch.autograd.gradcheck(lambda t, u, a, b: sample_anisotropic(build_mips(t), u, a, b, max_taps=4),
                                    (tex, uv, dx, dy))
