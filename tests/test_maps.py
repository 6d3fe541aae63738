"""Tests of texrelief.maps: normal and ambient-occlusion maps derived from a height map."""
import math

import pytest
import torch

from texrelief._checks import TexreliefError
from texrelief.maps import ao_from_height, normal_from_height


def texel_uv(h, w, dtype=torch.float64):
    """(u, v) of the texel centres, SCENE.md: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H."""
    u = (torch.arange(w, dtype=dtype) + 0.5) / w
    v = 1 - (torch.arange(h, dtype=dtype) + 0.5) / h
    return u[None, :].expand(h, w), v[:, None].expand(h, w)


def analytic_normal(dh_du, dh_dv, scale):
    """Unit normal of y = scale * h over the 2 x 2 square, in the frame (T, B, N)."""
    n = torch.stack([-scale * dh_du / 2, -scale * dh_dv / 2, torch.ones_like(dh_du)])
    return n / n.norm(dim=0, keepdim=True)


def decode(rgb):
    return rgb * 2 - 1


# ----------------------------------------------------------------------------- normal_from_height

def test_normal_shapes_and_range():
    n = normal_from_height(torch.rand(3, 1, 20, 13))
    assert n.shape == (3, 3, 20, 13)
    assert n.dtype == torch.float32
    assert n.min() >= 0 and n.max() <= 1
    # Encoded unit vectors, pointing up.
    assert torch.allclose(decode(n).norm(dim=1), torch.ones(3, 20, 13), atol=1e-5)
    assert (decode(n)[:, 2] > 0).all()


@pytest.mark.parametrize("h,w", [(1, 1), (8, 8), (37, 23)])
def test_flat_height_gives_exactly_up(h, w):
    n = normal_from_height(torch.full((2, 1, h, w), 0.37))
    assert torch.equal(n, torch.tensor([0.5, 0.5, 1.0]).view(1, 3, 1, 1).expand(2, 3, h, w))


@pytest.mark.parametrize("k", [1, 3])
def test_normal_of_sine_in_u_matches_analytic(k):
    hh, ww, scale = 48, 64, 0.2
    u, _ = texel_uv(hh, ww)
    height = (0.5 + 0.4 * torch.sin(2 * math.pi * k * u))[None, None]
    got = decode(normal_from_height(height, scale))[0]
    want = analytic_normal(0.4 * 2 * math.pi * k * torch.cos(2 * math.pi * k * u), torch.zeros_like(u), scale)
    # The Sobel filter of a map varying in u only is the central difference, which
    # sees the slope times sin(w) / w, w = 2 pi k / W (one texel's phase): the
    # slope's relative error is at most 1 - sin(w)/w <= w^2 / 6, so the normal's
    # components are off by at most that times the largest slope. The wrap at the
    # borders is included (the sine is periodic).
    w_ = 2 * math.pi * k / ww
    max_slope = scale / 2 * 0.4 * 2 * math.pi * k
    bound = max_slope * w_ ** 2 / 6 + 1e-6
    err = (got - want).abs()
    assert err.max() <= bound, (err.max(), bound)
    assert err.mean() <= bound
    # And exactly (float32 rounding) the normal of the central-difference slope.
    exact = analytic_normal(0.4 * ww * math.sin(w_) * torch.cos(2 * math.pi * k * u), torch.zeros_like(u), scale)
    assert (got - exact).abs().max() < 2e-6


def test_normal_of_sine_in_v_green_points_to_increasing_v():
    hh, ww, scale, k = 64, 40, 0.2, 2
    _, v = texel_uv(hh, ww)
    height = (0.5 + 0.4 * torch.sin(2 * math.pi * k * v))[None, None]
    got = decode(normal_from_height(height, scale))[0]
    dh_dv = 0.4 * 2 * math.pi * k * torch.cos(2 * math.pi * k * v)
    want = analytic_normal(torch.zeros_like(v), dh_dv, scale)
    w_ = 2 * math.pi * k / hh                    # same bound as for u (see above)
    bound = scale / 2 * 0.4 * 2 * math.pi * k * w_ ** 2 / 6 + 1e-6
    assert (got - want).abs().max() <= bound
    # Sign: where the surface rises towards increasing v (image up), the normal leans
    # to -B, so the green channel is below 0.5 (OpenGL convention).
    rising = dh_dv > 0.5 * dh_dv.max()
    assert (got[1][rising] < -0.05).all()
    assert (got[1][dh_dv < -0.5 * dh_dv.max()] > 0.05).all()


def test_normal_of_a_ramp_leans_away_from_the_rise():
    # h rising to the right over the interior columns: normal's red < 0.5 there.
    height = torch.linspace(0, 1, 16).view(1, 1, 1, 16).expand(1, 1, 8, 16).contiguous()
    n = normal_from_height(height)
    assert (n[0, 0, :, 1:-1] < 0.5).all()
    assert torch.allclose(n[0, 1], torch.full((8, 16), 0.5))


def test_height_scale_scales_the_slope():
    height = torch.rand(1, 1, 16, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    a = decode(normal_from_height(height, 0.2))
    b = decode(normal_from_height(height, 0.4))
    # tangent components over z is the slope: doubles with the scale
    assert torch.allclose(b[:, :2] / b[:, 2:], 2 * a[:, :2] / a[:, 2:], atol=1e-12)
    assert torch.equal(normal_from_height(height, 0.0), torch.tensor([0.5, 0.5, 1.0], dtype=torch.float64)
                       .view(1, 3, 1, 1).expand(1, 3, 16, 16))


def test_flip_green_negates_green_only():
    height = torch.rand(2, 1, 12, 9, generator=torch.Generator().manual_seed(1))
    gl = normal_from_height(height)
    dx = normal_from_height(height, flip_green=True)
    assert torch.allclose(dx[:, 1], 1 - gl[:, 1], atol=1e-6)
    assert torch.equal(dx[:, 0], gl[:, 0]) and torch.equal(dx[:, 2], gl[:, 2])


def test_normal_batch_elements_independent_and_wrap():
    g = torch.Generator().manual_seed(2)
    height = torch.rand(3, 1, 10, 14, generator=g)
    batched = normal_from_height(height)
    for i in range(3):
        assert torch.equal(batched[i:i + 1], normal_from_height(height[i:i + 1]))
    # Textures repeat: rolling the map rolls its normals.
    rolled = normal_from_height(torch.roll(height, (3, -5), dims=(2, 3)))
    assert torch.allclose(rolled, torch.roll(batched, (3, -5), dims=(2, 3)), atol=1e-6)


def test_normal_follows_dtype_and_device():
    height = torch.rand(1, 1, 8, 8, dtype=torch.float64)
    n = normal_from_height(height)
    assert n.dtype == torch.float64 and n.device == height.device


def test_normal_gradcheck():
    height = torch.rand(1, 1, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda h: normal_from_height(h, 0.3), (height,))


@pytest.mark.parametrize("bad, match", [
    (torch.rand(8, 8), r"\(M, 1, H, W\), got \(8, 8\)"),
    (torch.rand(1, 3, 8, 8), r"got \(1, 3, 8, 8\)"),
    (torch.zeros(1, 1, 8, 8, dtype=torch.uint8), "floating-point"),
    ([[0.0]], "expected a tensor"),
])
def test_normal_bad_input(bad, match):
    with pytest.raises(TexreliefError, match=match):
        normal_from_height(bad)


# ----------------------------------------------------------------------------- ao_from_height

def gaussian(h, w, sigma, amp, dtype=torch.float32):
    """exp bump of height amp centred on the map (sigma in texels)."""
    i = torch.arange(h, dtype=dtype)[:, None] - (h - 1) / 2
    j = torch.arange(w, dtype=dtype)[None, :] - (w - 1) / 2
    return amp * torch.exp(-(i ** 2 + j ** 2) / (2 * sigma ** 2))


@pytest.mark.parametrize("h,w,radius", [(1, 1, 0.08), (8, 8, 0.08), (33, 20, 0.08), (8, 8, 3.0), (64, 64, 0.3)])
def test_flat_height_gives_exactly_one(h, w, radius):
    ao = ao_from_height(torch.full((2, 1, h, w), 0.61), radius=radius)
    assert ao.shape == (2, 1, h, w)
    assert torch.equal(ao, torch.ones_like(ao))


def test_pit_is_occluded_far_away_is_open():
    s = 64
    height = (1 - gaussian(s, s, 2.5, 0.8))[None, None]      # pit at the centre
    ao = ao_from_height(height, radius=0.08)                 # 0.08 world = 2.56 texels
    c = s // 2
    assert ao[0, 0, c - 1:c + 1, c - 1:c + 1].max() < 0.8
    # Texels more than (pit radius + search radius) away see only (numerically) flat ground.
    far = ao[0, 0, :10, :10]
    assert far.min() > 1 - 1e-6
    assert ao.min() >= 0 and ao.max() <= 1


def test_peak_stays_open():
    s = 64
    height = gaussian(s, s, 3.0, 0.9)[None, None]
    ao = ao_from_height(height)
    c = s // 2
    # From the top every direction goes down: no horizon above, ao exactly 1.
    assert torch.equal(ao[0, 0, c - 1:c + 1, c - 1:c + 1], torch.ones(2, 2))
    # Its foot is where the hill hides the sky.
    i, j = divmod(int(ao[0, 0].argmin()), s)
    assert 2 <= math.hypot(i - c + 0.5, j - c + 0.5) <= 8


def reference_ao(height, scale, directions, radius, steps):
    """Slow, obviously correct AO: one texel, one direction, one sample at a time,
    bilinear wrapped sampling at texel coordinates (align_corners=False)."""
    h, w = height.shape
    hv = height.tolist()

    def sample(row, col):                                   # continuous texel indices
        r0, c0 = math.floor(row), math.floor(col)
        fr, fc = row - r0, col - c0
        val = 0.0
        for dr, wr in ((0, 1 - fr), (1, fr)):
            for dc, wc in ((0, 1 - fc), (1, fc)):
                val += wr * wc * hv[(r0 + dr) % h][(c0 + dc) % w]
        return val

    out = torch.empty(h, w, dtype=torch.float64)
    for i in range(h):
        for j in range(w):
            occ = 0.0
            for d in range(directions):
                a = 2 * math.pi * d / directions
                t_dir, b_dir = math.cos(a), math.sin(a)             # in the (T, B) plane
                best = 0.0
                for k in range(1, steps + 1):
                    r = radius * k / steps                        # world units
                    col = j + t_dir * r * w / 2                   # +T = +u = columns right
                    row = i - b_dir * r * h / 2                   # +B = +v = rows up
                    elev = math.atan2(scale * (sample(row, col) - hv[i][j]), r)
                    best = max(best, elev)
                occ += math.sin(best)
            out[i, j] = 1 - occ / directions
    return out


@pytest.mark.parametrize("directions,steps,radius", [(4, 3, 0.5), (3, 2, 1.3), (5, 4, 0.2)])
def test_ao_matches_slow_reference(directions, steps, radius):
    g = torch.Generator().manual_seed(directions)
    height = torch.rand(1, 1, 9, 7, dtype=torch.float64, generator=g)
    got = ao_from_height(height, 0.5, directions=directions, radius=radius, steps=steps)
    want = reference_ao(height[0, 0], 0.5, directions, radius, steps)
    # float64 throughout; the two only differ by rounding order.
    assert (got[0, 0] - want).abs().max() < 1e-12


def test_ao_batch_dtype_and_resolution():
    g = torch.Generator().manual_seed(3)
    height = torch.rand(2, 1, 16, 12, dtype=torch.float64, generator=g)
    ao = ao_from_height(height)
    assert ao.dtype == torch.float64 and ao.device == height.device and ao.shape == (2, 1, 16, 12)
    assert torch.equal(ao[1:], ao_from_height(height[1:]))
    # Deeper relief hides more.
    assert (ao_from_height(height, 0.4) <= ao + 1e-12).all()
    assert ao_from_height(height, 0.4).mean() < ao.mean()


@pytest.mark.parametrize("kw, match", [
    (dict(radius=0.0), "radius"), (dict(directions=0), "directions"), (dict(steps=1.5), "steps"),
    (dict(height_scale=float("nan")), "height_scale"),
])
def test_ao_bad_arguments(kw, match):
    with pytest.raises(TexreliefError, match=match):
        ao_from_height(torch.rand(1, 1, 8, 8), **kw)


def test_ao_gradcheck():
    # Differentiable almost everywhere (max of horizon slopes); a random map is generic.
    height = torch.rand(1, 1, 5, 6, dtype=torch.float64, requires_grad=True,
                        generator=torch.Generator().manual_seed(4))
    assert torch.autograd.gradcheck(lambda h: ao_from_height(h, 0.5, directions=3, radius=0.7, steps=2), (height,))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16], ids=str)
def test_half_precision_maps_are_the_exact_maps_rounded_once(dtype):
    """A float16 / bfloat16 height map gives maps of its dtype (no error on any torch: some
    releases have no CPU replication pad, kornia's filter border, for them) that are the maps
    of the same heights computed exactly, rounded once to the dtype: the derived normals
    within the analytic central-difference normal's float32 error plus one rounding, the AO
    the slow reference's plus one rounding."""
    hh, ww, scale, k = 32, 24, 0.3, 1
    u, _ = texel_uv(hh, ww)
    height = (0.5 + 0.4 * torch.sin(2 * math.pi * k * u))[None, None].to(dtype)
    got = normal_from_height(height, scale)
    assert got.dtype == dtype
    hu = height.double()[0, 0]  # the heights the map holds, its dtype's rounding of the sine
    # central differences of those heights, wrapped (a map varying in u alone: Sobel's rows agree)
    slope = (torch.roll(hu, -1, 1) - torch.roll(hu, 1, 1)) * ww / 2
    want = (analytic_normal(slope, torch.zeros_like(slope), scale) + 1) / 2
    eps = torch.finfo(dtype).eps  # one rounding of a value in [0, 1] is at most eps / 2: eps bounds it, with room
    assert (got[0].double() - want).abs().max() <= eps + 1e-6
    g = torch.Generator().manual_seed(5)
    small = torch.rand(1, 1, 7, 6, generator=g).to(dtype)
    ao = ao_from_height(small, 0.5, directions=3, radius=0.4, steps=2)
    assert ao.dtype == dtype
    want_ao = reference_ao(small.double()[0, 0], 0.5, 3, 0.4, 2)
    assert (ao[0, 0].double() - want_ao).abs().max() <= eps + 1e-6
