"""Beyond the report, wired into render(): mipmapped filtering, self-shadowing, Blinn-Phong, several lights."""
import math

import numpy as np
import pytest
import torch

from texrelief import Cameras, Light, Material, Parallax, Phong, Scene, TexreliefError, render, scene_from_dict
from texrelief.gbuffer import grid_surface
from texrelief.grid import Heightfield
from texrelief.raster import rasterize_grid

F64 = torch.float64
TOP_FOV = math.degrees(2 * math.atan(1 / 3))


def checker(n, period=1):
    i = torch.arange(n)
    return (((i[:, None] // period) + (i[None, :] // period)) % 2).to(F64).expand(3, n, n)


def test_analytic_uv_derivatives_match_neighbour_differences():
    n = 6
    cams = Cameras.look_at((-0.4, 1.2, 2.0), (0.1, 0, 0), fov_y=50, width=64, height=48, dtype=F64)
    y = (torch.rand(1, n + 1, n + 1, generator=torch.Generator().manual_seed(0), dtype=F64) * 0.2)
    hf = Heightfield(n, y)
    s = grid_surface(hf, None, cams, rasterize_grid(hf, cams), derivatives=True)
    uv = torch.zeros(48 * 64, 2, dtype=F64)
    uv[s.index] = s.uv
    tid = torch.full((48 * 64,), -1)
    tid[s.index] = s.tri_id
    dx = torch.zeros(48 * 64, 2, dtype=F64)
    dx[s.index] = s.duv_dx
    dy = torch.zeros(48 * 64, 2, dtype=F64)
    dy[s.index] = s.duv_dy
    uv, tid, dx, dy = uv.view(48, 64, 2), tid.view(48, 64), dx.view(48, 64, 2), dy.view(48, 64, 2)
    # on one plane uv is a projective function of the pixel: the central difference of two
    # neighbours in the same triangle is within O(h^2) of the derivative
    same_x = (tid[:, 2:] == tid[:, 1:-1]) & (tid[:, :-2] == tid[:, 1:-1]) & (tid[:, 1:-1] >= 0)
    fd_x = (uv[:, 2:] - uv[:, :-2]) / 2
    assert same_x.sum() > 100
    assert torch.allclose(fd_x[same_x], dx[:, 1:-1][same_x], rtol=0.05, atol=1e-5)
    same_y = (tid[2:] == tid[1:-1]) & (tid[:-2] == tid[1:-1]) & (tid[1:-1] >= 0)
    fd_y = (uv[2:] - uv[:-2]) / 2
    assert same_y.sum() > 100
    assert torch.allclose(fd_y[same_y], dy[1:-1][same_y], rtol=0.05, atol=1e-5)


def test_trilinear_at_one_texel_per_pixel_equals_bilinear():
    alb = torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(1), dtype=F64)
    mat = Material.from_tensors(albedo=alb, dtype=F64)
    cams = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), TOP_FOV, 32, 32, dtype=F64)
    ph = Phong(ka=1, kd=0, ks=0)
    a = render(Scene(material=mat, grid=2, phong=ph), cams)
    for f in ("trilinear", "anisotropic"):
        b = render(Scene(material=mat, grid=2, phong=ph, filtering=f), cams)
        assert torch.allclose(a.rgb, b.rgb, atol=1e-9), f  # lod 0 everywhere: the base level


@pytest.mark.parametrize("filtering", ["trilinear", "anisotropic"])
def test_mipmaps_stop_a_grazing_checkerboard_from_aliasing(filtering):
    """A 1-texel checkerboard seen at a grazing angle: bilinear aliases (pixels jump between 0 and 1),
    mipmaps converge to the mean 0.5 far away."""
    mat = Material.from_tensors(albedo=checker(128), dtype=F64)
    cams = Cameras.look_at((0, 0.25, 1.6), (0, 0, -0.6), fov_y=40, width=64, height=48, dtype=F64)
    ph = Phong(ka=1, kd=0, ks=0)
    bil = render(Scene(material=mat, grid=2, phong=ph), cams)
    mip = render(Scene(material=mat, grid=2, phong=ph, filtering=filtering), cams)
    far = bil.mask[0] & (bil.depth[0] > 1.6)
    assert far.sum() > 100
    dev_bil = (bil.rgb[0, 0][far] - 0.5).abs().mean()
    dev_mip = (mip.rgb[0, 0][far] - 0.5).abs().mean()
    assert dev_bil > 0.1 and dev_mip < dev_bil / 3


def test_filtering_key_and_errors():
    from texrelief import SceneError
    assert scene_from_dict({"filtering": "trilinear"})[0].filtering == "trilinear"
    with pytest.raises(SceneError, match="filtering: expected one of bilinear, trilinear, anisotropic"):
        scene_from_dict({"filtering": "nearest"})


def _wall_height(n=64):
    h = torch.zeros(1, n, n, dtype=F64)
    h[:, :, n // 2 - 2:n // 2 + 2] = 1.0  # a wall along v at u = 0.5
    return h


def test_shadows_off_by_default_and_no_effect_on_flat_height():
    mat = Material.from_tensors(albedo=torch.ones(3, 4, 4, dtype=F64), height=torch.zeros(1, 8, 8, dtype=F64),
                                dtype=F64)
    cams = Cameras.orbit(2, elevation=40, distance=2.8, width=24, height=20, dtype=F64)
    lights = (Light(position=(1.5, 0.6, 0.0)),)
    a = render(Scene(material=mat, grid=4, lights=lights), cams)
    b = render(scene_from_dict({"shadows": {"enabled": True}, "grid": 4, "light": {"position": [1.5, 0.6, 0]}},
                               material=mat)[0], cams)
    assert torch.allclose(a.rgb, b.rgb, atol=1e-12)


@pytest.mark.parametrize("how", ["displace", "relief"])
def test_a_wall_shadows_the_side_away_from_the_light(how):
    """Light low on the +x side: the ground just beyond the wall (-x side) is in shadow, the ground on the
    +x side is lit, both in displaced geometry and in relief parallax."""
    mat = Material.from_tensors(albedo=torch.ones(3, 4, 4, dtype=F64), height=_wall_height(), dtype=F64)
    cams = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), TOP_FOV, 64, 64, dtype=F64)
    lights = (Light(position=(3.0, 0.5, 0.0)),)
    kw = dict(material=mat, grid=64, lights=lights, height_scale=0.3, phong=Phong(ka=0, kd=1, ks=0),
              normal="flat")
    if how == "relief":
        kw["parallax"] = Parallax(mode="relief", layers=32, discard=False)
    from texrelief.scene import Shadows
    lit = render(Scene(**kw), cams).rgb[0, 0]
    sh = render(Scene(**kw, shadows=Shadows(enabled=True, softness=0)), cams).rgb[0, 0]
    cols = torch.arange(64)
    behind = (cols >= 26) & (cols <= 28)   # just left of the wall (u < 0.47): the wall is between it and the light
    front = (cols >= 40) & (cols <= 50)    # right of the wall, facing the light
    rows = slice(10, 54)
    assert (sh[rows][:, behind] < 0.05).float().mean() > 0.9
    assert torch.allclose(sh[rows][:, front], lit[rows][:, front], atol=1e-9)


def test_blinn_phong_by_hand():
    mat = Material.from_tensors(albedo=torch.full((3, 2, 2), 0.5, dtype=F64), dtype=F64)
    cams = Cameras.look_at((0.3, 1.4, 1.2), (0, 0, 0), fov_y=50, width=16, height=12, dtype=F64)
    ph = Phong(ka=0.1, kd=0.6, ks=0.5, shininess=16, model="blinn")
    res = render(Scene(material=mat, grid=2, phong=ph, lights=(Light(position=(0.2, 1.0, 0.3)),)), cams)
    p = res.position[0].permute(1, 2, 0)[res.mask[0]].numpy()
    got = res.rgb[0].permute(1, 2, 0)[res.mask[0]].numpy()
    eye = cams.eye[0].numpy()
    for pi, gi in zip(p, got):
        ul = np.array([0.2, 1.0, 0.3]) - pi
        ul /= np.linalg.norm(ul)
        v = (eye - pi) / np.linalg.norm(eye - pi)
        hv = (ul + v) / np.linalg.norm(ul + v)
        n = np.array([0, 1.0, 0])
        want = np.clip((0.1 + 0.6 * max(ul @ n, 0)) * 0.5 + 0.5 * max(n @ hv, 0) ** 16, 0, 1)
        np.testing.assert_allclose(gi, want, atol=1e-12)


def test_several_lights_add_up_and_directional_lights():
    mat = Material.from_tensors(albedo=torch.full((3, 2, 2), 0.3, dtype=F64), dtype=F64)
    cams = Cameras.orbit(2, elevation=50, distance=2.6, width=20, height=16, dtype=F64)
    ph = Phong(ka=0.1, kd=0.5, ks=0.2, shininess=8)
    a = Light(position=(0.5, 1.5, 0.2), color=(1.0, 0.5, 0.2))
    d = Light(type="directional", direction=(-0.3, -1.0, 0.1), color=(0.2, 0.3, 0.4))
    both = render(Scene(material=mat, grid=2, phong=ph, lights=(a, d)), cams)
    ra = render(Scene(material=mat, grid=2, phong=ph, lights=(a,)), cams)
    rd = render(Scene(material=mat, grid=2, phong=ph, lights=(d,)), cams)
    amb = 0.1 * 0.3
    m = both.mask[:, None].expand(-1, 3, -1, -1)
    assert (both.rgb[m] < 1).all()  # no clamping, so the terms add
    assert torch.allclose(both.rgb[m], (ra.rgb + rd.rgb - amb)[m], atol=1e-12)
    # a directional light has the same n . u_L everywhere on the flat surface: diffuse is constant
    flat_d = render(Scene(material=mat, grid=2, phong=Phong(ka=0, kd=1, ks=0), lights=(d,)), cams)
    l = torch.nn.functional.normalize(torch.tensor([0.3, 1.0, -0.1], dtype=F64), dim=0)
    want = 0.3 * l[1] * torch.tensor([0.2, 0.3, 0.4], dtype=F64)
    got = flat_d.rgb.permute(0, 2, 3, 1)[flat_d.mask]
    assert torch.allclose(got, want.expand_as(got), atol=1e-12)


def _pom_scene(layers, min_layers=None, mode="occlusion"):
    g = torch.Generator().manual_seed(7)
    h = torch.nn.functional.interpolate(torch.rand(1, 1, 6, 6, generator=g, dtype=F64), size=(32, 32),
                                        mode="bicubic", align_corners=False).clamp(0, 1)[0]
    mat = Material.from_tensors(albedo=checker(32, 4), height=h, dtype=F64)
    return Scene(material=mat, grid=4, displace=False, height_scale=0.15,
                 parallax=Parallax(mode=mode, layers=layers, min_layers=min_layers))


@pytest.mark.parametrize("mode", ["steep", "occlusion", "relief"])
def test_adaptive_layers_top_down_is_the_fixed_count_min_layers(mode):
    """Seen straight from above |v_t.z| = 1 at the image centre and n = min_layers there: the
    adaptive march equals a fixed march with layers = min_layers where the count rounds to it."""
    cams = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), TOP_FOV, 40, 40, dtype=F64)
    adaptive = render(_pom_scene(32, 8, mode), cams)
    fixed8 = render(_pom_scene(8, None, mode), cams)
    fixed32 = render(_pom_scene(32, None, mode), cams)
    # |v_t.z| > 0.98 within the central 16x16 pixels (ray within 11 degrees of the normal):
    # n = round(32 - 24 |v_t.z|) = 8 there
    c = slice(12, 28)
    assert torch.allclose(adaptive.uv[..., c, c], fixed8.uv[..., c, c], atol=1e-12)
    assert not torch.equal(adaptive.uv[..., c, c], fixed32.uv[..., c, c])  # 8 layers there, not 32


def test_adaptive_layers_default_off_and_equal_counts_change_nothing():
    cams = Cameras.orbit(2, elevation=30.0, distance=2.5, width=40, height=32, dtype=F64)
    fixed = render(_pom_scene(16), cams)
    same = render(_pom_scene(16, 16), cams)
    assert torch.equal(fixed.rgb, same.rgb) and torch.equal(fixed.mask, same.mask)
    # grazing pixels keep more layers than steep ones: the result lies between min and max counts
    adaptive = render(_pom_scene(16, 4), cams)
    assert not torch.equal(adaptive.uv, fixed.uv)


def test_min_layers_key_and_errors():
    s, cams = scene_from_dict({"parallax": {"mode": "occlusion", "layers": 32, "min_layers": 8}})
    assert s.parallax.min_layers == 8
    from texrelief import scene_to_dict
    assert scene_to_dict(s, cams)["parallax"]["min_layers"] == 8
    with pytest.raises(TexreliefError, match="parallax.min_layers"):
        scene_from_dict({"parallax": {"mode": "occlusion", "layers": 16, "min_layers": 17}})
    with pytest.raises(TexreliefError, match="parallax.min_layers"):
        scene_from_dict({"parallax": {"mode": "occlusion", "min_layers": 0}})


@pytest.mark.parametrize("mode,min_layers", [("steep", None), ("occlusion", None), ("relief", None),
                                             ("occlusion", 4), ("relief", 6)])
@pytest.mark.parametrize("per_view_maps", [False, True])
def test_march_compaction_changes_nothing(mode, min_layers, per_view_maps):
    """The march drops rays that have hit from its working set; a fetch that cannot be subset
    (a plain callable) marches every ray to the end: both give exactly the same uv'."""
    from texrelief.parallax import march
    from texrelief.sampling import PointSampler, prepare
    g = torch.Generator().manual_seed(3)
    m = 3 if per_view_maps else 1
    h = torch.nn.functional.interpolate(torch.rand(m, 1, 5, 5, generator=g, dtype=F64), size=(24, 24),
                                        mode="bicubic", align_corners=False).clamp(0, 1)
    counts = [700, 0, 500] if per_view_maps else [1200]
    n = sum(counts)
    uv = torch.rand(n, 2, generator=g, dtype=F64)
    v = torch.randn(n, 3, generator=g, dtype=F64)
    v[:, 2] = v[:, 2].abs() + 0.05  # from grazing to straight above
    v_t = v / v.norm(dim=1, keepdim=True)
    sampler = PointSampler(prepare(h), counts)
    plain = lambda x: sampler(x)  # noqa: E731  (no .subset: no compaction)
    refine = {"steep": "none", "occlusion": "linear", "relief": "bisect"}[mode]
    subsets = []

    class Counting(PointSampler):
        def subset(self, idx):
            subsets.append(idx.numel())
            return super().subset(idx)

    a = march(uv, v_t, Counting(prepare(h), counts), 0.2, 24, refine, min_layers)
    b = march(uv, v_t, plain, 0.2, 24, refine, min_layers)
    assert subsets and subsets[-1] < n / 2  # the working set did shrink
    assert torch.equal(a, b)
    assert (a - uv).abs().max() > 1e-3  # the relief shifts uv


@pytest.mark.parametrize("mode,min_layers", [("offset", None), ("steep", None), ("occlusion", None),
                                             ("relief", None), ("occlusion", 4)])
def test_a_scale_of_each_ray_marches_each_ray_as_its_own_scale_does(mode, min_layers):
    """parallax_uv with a tensor (N, 1) of per-ray height scales (render's view_height_scales): each
    ray's uv' is, bit for bit, the one of the same rays marched with that scale as a number (the
    working set shrinking as rays hit, each ray's scale and tolerance with it)."""
    from texrelief.parallax import parallax_uv
    from texrelief.sampling import PointSampler, prepare
    g = torch.Generator().manual_seed(5)
    h = torch.nn.functional.interpolate(torch.rand(1, 1, 5, 5, generator=g), size=(24, 24), mode="bicubic",
                                        align_corners=False).clamp(0, 1)
    n = 1500
    uv = torch.rand(n, 2, generator=g)
    v = torch.randn(n, 3, generator=g)
    v[:, 2] = v[:, 2].abs() + 0.05
    v_t = v / v.norm(dim=1, keepdim=True)
    values = (0.05, 0.2, 0.0, 0.37)
    pick = torch.randint(0, len(values), (n,), generator=g)
    scale = torch.tensor(values)[pick][:, None]
    subsets = []

    class Counting(PointSampler):
        def subset(self, idx):
            subsets.append(idx.numel())
            return super().subset(idx)
    got = parallax_uv(mode, uv, v_t, Counting(prepare(h)), scale, 24, min_layers)
    assert subsets or mode == "offset"
    for k, s in enumerate(values):
        rows = (pick == k).nonzero()[:, 0]
        alone = parallax_uv(mode, uv[rows], v_t[rows], PointSampler(prepare(h)), s, 24, min_layers)
        assert torch.equal(got[rows], alone), s
    assert not torch.equal(got, uv)
