"""texrelief.shadows: self-shadowing of the height field."""
import math

import numpy as np
import pytest
import torch

from texrelief import TexreliefError
from texrelief.sampling import PointSampler, prepare
from texrelief.shadows import shadow_factor, tangent_light

F64 = torch.float64
SCALE = 0.2
#: a rough relief for the statistical tests: at 0.2 the smooth maps below cast almost no shadows
ROUGH = 0.5


def fetcher(tex):
    return PointSampler(prepare(tex))


def light_dir(azimuth_deg, elevation_deg, n=1, dtype=F64, device="cpu"):
    """Tangent-space unit vector: azimuth from +u toward +v, elevation above the base plane."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return torch.tensor([[math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e)]],
                        dtype=dtype, device=device).expand(n, 3).contiguous()


def wall_map(n=64, u0=0.40, u1=0.46, dtype=F64, device="cpu"):
    """h = 1 on the columns with u in [u0, u1], 0 elsewhere (a wall running along v)."""
    u = (torch.arange(n, dtype=F64) + 0.5) / n
    row = ((u >= u0) & (u <= u1)).to(F64)
    return row.expand(1, 1, n, n).to(dtype=dtype, device=device).contiguous()


def smooth_map(n=32, seed=0):
    """A random periodic smooth height map in [0, 1] (a few low Fourier modes)."""
    rng = np.random.default_rng(seed)
    y, x = np.meshgrid((np.arange(n) + 0.5) / n, (np.arange(n) + 0.5) / n, indexing="ij")
    h = np.zeros((n, n))
    for fx, fy in [(1, 0), (0, 1), (1, 1), (1, -1), (2, 1), (1, 2), (2, -1)]:
        h += rng.normal() * np.cos(2 * np.pi * (fx * x + fy * y) + rng.uniform(0, 2 * np.pi))
    h = (h - h.min()) / (h.max() - h.min())
    return torch.from_numpy(h)[None, None]


# ----------------------------------------------------------------------------- a slow, obviously correct reference

def bilinear_np(tex, uv):
    """Bilinear, repeat, texel centres at (j + 0.5) / w (SCENE.md), written out in numpy."""
    h, w = tex.shape
    u = uv[..., 0] % 1.0
    v = uv[..., 1] % 1.0
    x = u * w - 0.5
    y = (1 - v) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(int), y0.astype(int)
    a = tex[y0 % h, x0 % w]
    b = tex[y0 % h, (x0 + 1) % w]
    c = tex[(y0 + 1) % h, x0 % w]
    d = tex[(y0 + 1) % h, (x0 + 1) % w]
    return (1 - fy) * ((1 - fx) * a + fx * b) + fy * ((1 - fx) * c + fx * d)


def dense_hard_shadow(tex, uv, h0, lt, scale, steps=10000):
    """1 where the ray from the point toward the light stays above the field, sampled densely."""
    out = np.ones(len(uv))
    for i in range(len(uv)):
        if lt[i, 2] <= 0:
            out[i] = 0
            continue
        t = np.linspace(0, (scale - h0[i]) / lt[i, 2], steps + 1)[1:]
        p = uv[i] + t[:, None] * lt[i, :2] / 2
        pen = scale * bilinear_np(tex, p) - (h0[i] + t * lt[i, 2])
        inside = ((p >= 0) & (p <= 1)).all(-1)  # past the square's border nothing casts a shadow
        out[i] = 0.0 if (inside & (pen > 1e-12)).any() else 1.0
    return out


# ----------------------------------------------------------------------------- identities

@pytest.mark.parametrize("softness", [0.0, 1.0])
def test_flat_height_map_is_lit_everywhere(softness, device):
    g = torch.Generator().manual_seed(0)
    uv = torch.rand(50, 2, generator=g, dtype=F64).to(device)
    for level in (0.0, 0.6):
        fetch = fetcher(torch.full((1, 1, 8, 8), level, dtype=F64, device=device))
        for az, el in [(0, 10), (100, 45), (250, 80)]:
            vis = shadow_factor(uv, torch.full((50,), SCALE * level, dtype=F64, device=device),
                                light_dir(az, el, 50, device=device), fetch, SCALE, softness=softness)
            assert torch.equal(vis, torch.ones_like(vis))


def test_light_straight_above_lights_every_point_on_the_surface(device):
    tex = smooth_map(16, seed=1).to(device)
    fetch = fetcher(tex)
    uv = torch.rand(200, 2, generator=torch.Generator().manual_seed(1), dtype=F64).to(device)
    h0 = SCALE * fetch(uv)[:, 0]
    for softness in (0.0, 0.5):
        vis = shadow_factor(uv, h0, light_dir(0, 90, 200, device=device), fetch, SCALE, softness=softness)
        assert torch.equal(vis, torch.ones_like(vis))


def test_light_at_or_below_the_horizon_gives_zero(device):
    fetch = fetcher(torch.zeros(1, 1, 4, 4, dtype=F64, device=device))
    uv = torch.full((2, 2), 0.5, dtype=F64, device=device)
    lt = torch.tensor([[1.0, 0.0, 0.0], [0.6, 0.0, -0.8]], dtype=F64, device=device)
    vis = shadow_factor(uv, torch.zeros(2, dtype=F64, device=device), lt, fetch, SCALE, softness=1.0)
    assert torch.equal(vis, torch.zeros(2, dtype=F64, device=device))


# ----------------------------------------------------------------------------- features

@pytest.mark.parametrize("softness", [0.0, 0.25])
def test_a_wall_between_the_point_and_the_light_shadows_it_one_behind_does_not(softness, device):
    fetch = fetcher(wall_map(device=device))
    uv = torch.tensor([[0.34, 0.5]], dtype=F64, device=device)
    h0 = torch.zeros(1, dtype=F64, device=device)
    # light at 30 degrees along +u: the ray climbs s = 0.2 over 0.35 world units = 0.17 in u,
    # and crosses the wall (u 0.40 .. 0.46) at a height of at most 0.07 < 0.2
    toward = shadow_factor(uv, h0, light_dir(0, 30, device=device), fetch, SCALE, softness=softness)
    away = shadow_factor(uv, h0, light_dir(180, 30, device=device), fetch, SCALE, softness=softness)
    assert float(toward) == 0.0
    assert float(away) == 1.0


def test_hard_shadows_agree_with_a_dense_march(device):
    tex = smooth_map(32, seed=2)
    n = 600
    g = np.random.default_rng(3)
    uv = g.uniform(0, 1, (n, 2))
    az, el = g.uniform(0, 2 * np.pi, n), np.radians(g.uniform(5, 60, n))
    lt = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    h0 = ROUGH * bilinear_np(tex[0, 0].numpy(), uv)
    vis = shadow_factor(torch.from_numpy(uv).to(device), torch.from_numpy(h0).to(device),
                        torch.from_numpy(lt).to(device), fetcher(tex.to(device)), ROUGH, layers=32, softness=0.0)
    ref = dense_hard_shadow(tex[0, 0].numpy(), uv, h0, lt, ROUGH)
    vis = vis.cpu().numpy()
    assert set(np.unique(vis)) <= {0.0, 1.0}
    assert 0.1 < ref.mean() < 0.9  # both lit and shadowed points are tested
    # Not 100%: the march takes 8..32 samples per ray where the reference takes 10000, so a ray that
    # only grazes a crest (dips under it between two samples) or starts on a slope barely steeper
    # than the light is lit for the march and shadowed for the reference. A miss needs the ray to
    # pass within about one step of the surface, rare on a smooth map.
    agree = (vis == ref).mean()
    assert agree >= 0.98, f"hard shadows agree on {agree:.3f} of the points"
    # the march only ever misses shadows (it samples a subset of the reference's ray points,
    # up to the sample positions): where it says shadowed, the reference does too
    assert ((vis == 0) & (ref == 1)).mean() < 0.005


def test_soft_shadows_lie_between_hard_and_lit_and_harden_as_softness_falls(device):
    tex = smooth_map(32, seed=4).to(device)
    fetch = fetcher(tex)
    g = torch.Generator().manual_seed(5)
    uv = torch.rand(300, 2, generator=g, dtype=F64).to(device)
    h0 = ROUGH * fetch(uv)[:, 0]
    lt = light_dir(40, 20, 300, device=device)
    hard = shadow_factor(uv, h0, lt, fetch, ROUGH, softness=0.0)
    prev = torch.ones_like(hard)
    for softness in (4.0, 1.0, 0.1, 1e-3, 1e-9):
        soft = shadow_factor(uv, h0, lt, fetch, ROUGH, softness=softness)
        assert ((soft >= 0) & (soft <= 1)).all()
        assert (soft >= hard).all()              # a lit point is never darkened
        assert (soft <= prev + 1e-15).all()      # less softness: darker
        prev = soft
    assert ((hard < 1) == (prev < 1)).float().mean() > 0.99  # nearly hard at 1e-9
    assert 0.05 < float((hard == 0).double().mean()) < 0.95


def test_more_samples_at_grazing_light(device):
    calls = []

    def counting(p):
        calls.append(p.shape[0])
        return torch.zeros(p.shape[0], 1, dtype=p.dtype, device=p.device)
    uv = torch.zeros(1, 2, dtype=F64, device=device)
    for el, expected in [(90, 8), (0.001, 32)]:
        calls.clear()
        shadow_factor(uv, torch.zeros(1, dtype=F64, device=device), light_dir(0, el, device=device), counting,
                      SCALE, layers=32)
        assert len(calls) == expected  # lerp(layers / 4, layers, 1 - l_t.z)


def test_tangent_light_follows_the_scene_frame(device):
    p = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=F64, device=device)
    lt = tangent_light("point", (1.0, 1.0, 0.0), p)
    # T = +x, B = -z, N = +y: the light at +x +y is toward +u and up; straight above the second point
    assert torch.allclose(lt, torch.tensor([[2 ** -0.5, 0, 2 ** -0.5], [0, 0, 1]], dtype=F64, device=device))
    d = tangent_light("directional", torch.tensor([0.0, -1.0, 1.0], dtype=F64), p)  # travels down and to +z
    assert torch.allclose(d, torch.tensor([[0, 2 ** -0.5, 2 ** -0.5]] * 2, dtype=F64, device=device))
    with pytest.raises(TexreliefError, match="kind must be point or directional, got 'spot'"):
        tangent_light("spot", (0, 1, 0), p)


# ----------------------------------------------------------------------------- dtype, device, errors, gradients

@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_dtype_and_device_follow_the_inputs(dtype, device):
    tex = wall_map(16, dtype=dtype, device=device)
    uv = torch.tensor([[0.34, 0.5], [0.7, 0.2]], dtype=dtype, device=device)
    vis = shadow_factor(uv, torch.zeros(2, dtype=dtype, device=device), light_dir(0, 30, 2, dtype, device),
                        fetcher(tex), SCALE)
    assert vis.shape == (2,) and vis.dtype == dtype and vis.device.type == torch.device(device).type
    assert shadow_factor(uv[:0], uv[:0, 0], light_dir(0, 30, 0, dtype, device), fetcher(tex), SCALE).shape == (0,)


@pytest.mark.parametrize("softness", [0.0, 0.7])
def test_a_scale_of_each_point_shadows_each_point_as_its_own_scale_does(softness):
    """shadow_factor with a tensor (N,) of per-point height scales (render's view_height_scales):
    each point's visibility is, bit for bit, its visibility with that scale as a number (the
    working set shrinking as rays finish, each ray's scale, tolerance and 1 / scale with it)."""
    g = torch.Generator().manual_seed(2)
    tex = torch.nn.functional.interpolate(torch.rand(1, 1, 6, 6, generator=g), size=(32, 32), mode="bicubic",
                                          align_corners=False).clamp(0, 1)
    n = 1200
    uv = torch.rand(n, 2, generator=g)
    values = (0.1, 0.3, 0.0, 0.22)
    pick = torch.randint(0, len(values), (n,), generator=g)
    scale = torch.tensor(values)[pick]
    fetch = fetcher(tex)
    h0 = scale * fetch(uv)[:, 0]
    lt = torch.nn.functional.normalize(torch.cat([torch.randn(n, 2, generator=g), torch.rand(n, 1, generator=g)
                                                  * 0.6 + 0.05], 1), dim=1)
    subsets = []

    class Counting(PointSampler):
        def subset(self, idx):
            subsets.append(idx.numel())
            return super().subset(idx)
    got = shadow_factor(uv, h0, lt, Counting(prepare(tex)), scale, layers=24, softness=softness)
    assert subsets and 0 < float(got.mean()) < 1
    for k, s in enumerate(values):
        rows = (pick == k).nonzero()[:, 0]
        alone = shadow_factor(uv[rows], h0[rows], lt[rows], fetcher(tex), s, layers=24, softness=softness)
        assert torch.equal(got[rows], alone), s
    with pytest.raises(TexreliefError, match=r"expected scale a number or \(1200,\), got \(1200, 1\)"):
        shadow_factor(uv, h0, lt, fetch, scale[:, None])


def test_errors():
    fetch = fetcher(torch.zeros(1, 1, 4, 4))
    uv, h0, lt = torch.zeros(3, 2), torch.zeros(3), light_dir(0, 45, 3, torch.float32)
    with pytest.raises(TexreliefError, match=r"expected uv \(N, 2\), got \(3,\)"):
        shadow_factor(h0, h0, lt, fetch, SCALE)
    with pytest.raises(TexreliefError, match=r"expected height_at_point \(3,\), got \(3, 1\)"):
        shadow_factor(uv, h0[:, None], lt, fetch, SCALE)
    with pytest.raises(TexreliefError, match=r"expected light_t \(3, 3\), got \(3, 2\)"):
        shadow_factor(uv, h0, lt[:, :2], fetch, SCALE)
    with pytest.raises(TexreliefError, match="layers must be an integer >= 1, got 0"):
        shadow_factor(uv, h0, lt, fetch, SCALE, layers=0)
    with pytest.raises(TexreliefError, match="softness must be >= 0, got -1"):
        shadow_factor(uv, h0, lt, fetch, SCALE, softness=-1)


def test_gradcheck_soft_shadow(device):
    g = torch.Generator().manual_seed(6)
    tex = (0.3 + 0.4 * torch.rand(1, 1, 4, 4, generator=g, dtype=F64)).to(device).requires_grad_()
    uv = torch.rand(8, 2, generator=g, dtype=F64).to(device)
    lt = light_dir(30, 25, 8, device=device).requires_grad_()
    h0 = torch.full((8,), 0.03, dtype=F64, device=device).requires_grad_()

    def f(t, l, h):
        return shadow_factor(uv, h, l, fetcher(t), SCALE, layers=8, softness=2.0)
    vis = f(tex, lt, h0)
    assert ((vis > 0) & (vis < 1)).any()  # some points in the penumbra, where the gradient is not 0
    assert torch.autograd.gradcheck(f, (tex, lt, h0))


@pytest.mark.parametrize("softness", [0.0, 1.0])
@pytest.mark.parametrize("per_view_maps", [False, True])
def test_compaction_changes_nothing(softness, per_view_maps):
    """The march drops the rays whose result is final from its working set; a fetch that
    cannot be subset (a plain callable) marches every ray to the end: both give exactly the
    same visibility."""
    g = torch.Generator().manual_seed(5)
    m = 3 if per_view_maps else 1
    tex = torch.cat([smooth_map(32, seed=s) for s in range(m)])
    counts = [900, 0, 700] if per_view_maps else [1600]
    n = sum(counts)
    uv = torch.rand(n, 2, generator=g, dtype=F64)
    uv[:200] = uv[:200] * 0.05 + 0.95  # near a corner: those rays leave the square early
    az = torch.rand(n, generator=g, dtype=F64) * 2 * math.pi
    el = torch.rand(n, generator=g, dtype=F64) * 1.4 - 0.1  # from just below the horizon to near the top
    lt = torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], 1)
    sampler = PointSampler(prepare(tex), counts)
    h0 = ROUGH * sampler(uv)[:, 0]
    subsets = []

    class Counting(PointSampler):
        def subset(self, idx):
            subsets.append(idx.numel())
            return super().subset(idx)

    a = shadow_factor(uv, h0, lt, Counting(prepare(tex), counts), ROUGH, layers=32, softness=softness)
    b = shadow_factor(uv, h0, lt, lambda p: sampler(p), ROUGH, layers=32, softness=softness)
    assert subsets and subsets[-1] < n / 2  # the working set did shrink
    assert torch.equal(a, b)
    assert 0.05 < float((a < 1).to(F64).mean()) < 0.95  # shadows and light, not a trivial case
