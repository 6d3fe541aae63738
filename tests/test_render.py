"""render(): the conventions of SCENE.md against independent, analytic truth."""
import math
import sys

import numpy as np
import pytest
import torch

from texrelief import Cameras, Light, Material, Parallax, Phong, Scene, render

TOP_FOV = math.degrees(2 * math.atan(1 / 3))  # from (0, 3, 0) the square exactly fills the image


def top_down(n, dtype=torch.float64, device="cpu"):
    return Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), TOP_FOV, n, n, dtype=dtype, device=device)


def rays(cams, i=0):
    s, u, b = [t[i].double().cpu() for t in cams.basis()]
    h, w = cams.height, cams.width
    th = math.tan(math.radians(float(cams.fov_y[i])) / 2)
    x = (2 * (torch.arange(w, dtype=torch.float64) + 0.5) / w - 1) * th * w / h
    y = (1 - 2 * (torch.arange(h, dtype=torch.float64) + 0.5) / h) * th
    return x[None, :, None] * s + y[:, None, None] * u - b


def test_top_down_camera_reproduces_the_albedo_image(device):
    g = torch.Generator().manual_seed(0)
    alb = torch.rand(3, 24, 24, generator=g, dtype=torch.float64)
    scene = Scene(material=Material.from_tensors(albedo=alb, dtype=torch.float64, device=device), grid=5,
                  phong=Phong(ka=1, kd=0, ks=0))
    res = render(scene, top_down(24, device=device))
    assert res.mask.all()
    # pixel centres land on texel centres: the bilinear fetch is exact up to float64 rounding
    assert torch.allclose(res.rgb[0].cpu(), alb, atol=1e-12)
    assert torch.allclose(res.albedo[0].cpu(), alb, atol=1e-12)


def test_gray_albedo_broadcasts_and_alpha_is_ignored(device):
    g = torch.Generator().manual_seed(0)
    gray = torch.rand(1, 8, 8, generator=g, dtype=torch.float64)
    rgba = torch.cat([gray.expand(3, -1, -1), torch.zeros(1, 8, 8, dtype=torch.float64)])
    sc = Phong(ka=1, kd=0, ks=0)
    a = render(Scene(material=Material.from_tensors(albedo=gray, dtype=torch.float64), grid=2, phong=sc),
               top_down(8))
    b = render(Scene(material=Material.from_tensors(albedo=rgba, dtype=torch.float64), grid=2, phong=sc),
               top_down(8))
    assert torch.allclose(a.rgb, gray.expand(3, -1, -1)[None], atol=1e-12)
    assert torch.equal(a.rgb, b.rgb)


def test_height_ramp_seen_from_the_side_has_analytic_depth_and_position(device):
    """h(u) = u (texel centres) displaces the grid into the plane y = s (x + 1) / 2."""
    w_tex, n, s = 16, 8, 0.3
    ramp = ((torch.arange(w_tex, dtype=torch.float64) + 0.5) / w_tex).expand(1, 4, -1)
    scene = Scene(material=Material.from_tensors(height=ramp, dtype=torch.float64, device=device), grid=n,
                  height_scale=s, normal="geometry")
    cams = Cameras.look_at((0.4, 0.5, 2.6), (0.0, 0.15, 0.0), fov_y=40, width=64, height=48, dtype=torch.float64,
                           device=device)
    res = render(scene, cams)
    d = rays(cams)
    o = cams.eye[0].cpu()
    t = (s / 2 * (o[0] + 1) - o[1]) / (d[..., 1] - s / 2 * d[..., 0])
    p = o + t[..., None] * d
    # inside the first and last column of quads the repeat wrap bends the ramp: compare the interior
    interior = (p[..., 0].abs() < 1 - 2 / n) & (p[..., 2].abs() < 0.98)
    assert interior.sum() > 200
    m = res.mask[0].cpu() & interior
    assert m.sum() == interior.sum()
    fwd = -cams.basis()[2][0].cpu()
    depth = t * (d * fwd).sum(-1)
    assert torch.allclose(res.depth[0].cpu()[m], depth[m], atol=1e-9)
    assert torch.allclose(res.position[0].permute(1, 2, 0).cpu()[m], p[m], atol=1e-9)
    # the geometry normal of a plane is its normal (-s/2, 1, 0) normalised, away from the wrapped border
    nrm = torch.nn.functional.normalize(torch.tensor([-s / 2, 1.0, 0.0], dtype=torch.float64), dim=0)
    inner = m & (p[..., 0].abs() < 1 - 4 / n)
    got = res.normal[0].permute(1, 2, 0).cpu()[inner]
    assert inner.sum() > 100 and torch.allclose(got, nrm.expand_as(got), atol=1e-9)


@pytest.mark.parametrize("flip", [False, True])
def test_constant_tangent_normal_gives_the_tbn_world_normal(flip, device):
    n_t = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), dim=0)
    stored = n_t.clone()
    if flip:  # a DirectX map stores green negated
        stored[1] = -stored[1]
    enc = ((stored + 1) / 2).view(3, 1, 1).expand(3, 5, 7)
    scene = Scene(material=Material.from_tensors(normal=enc, flip_green=flip, dtype=torch.float64, device=device),
                  grid=3, normal="map")
    cams = Cameras.orbit(3, elevation=50, distance=3, width=20, height=20, dtype=torch.float64, device=device)
    res = render(scene, cams)
    # T = +x, B = -z, N = +y: world = (n_t.x, n_t.z, -n_t.y)
    expect = torch.tensor([n_t[0], n_t[2], -n_t[1]], dtype=torch.float64)
    got = res.normal.permute(0, 2, 3, 1)[res.mask].cpu()
    assert res.mask.sum() > 200
    assert torch.allclose(got, expect.expand_as(got), atol=1e-12)


def _phong_by_hand(p, n, c, eye, light, lc, ka, kd, ks, es, ao=1.0):
    ul = (light - p) / np.linalg.norm(light - p)
    v = (eye - p) / np.linalg.norm(eye - p)
    r = 2 * np.dot(n, ul) * n - ul
    ia = ka * ao
    idf = kd * min(max(np.dot(n, ul), 0), 1)
    isp = ks * min(max(np.dot(r, v), 0), 1) ** es
    return np.clip((ia + idf * lc) * c + isp * lc, 0, 1)


def test_phong_matches_the_equations_at_every_pixel(device):
    g = torch.Generator().manual_seed(3)
    alb = torch.rand(3, 6, 6, generator=g, dtype=torch.float64)
    lc = np.array([1.0, 0.7, 0.4])
    scene = Scene(material=Material.from_tensors(albedo=alb, dtype=torch.float64, device=device), grid=2,
                  lights=(Light(position=(0.3, 1.2, -0.2), color=tuple(lc)),),
                  phong=Phong(ka=0.15, kd=0.7, ks=0.5, shininess=8))
    cams = Cameras.look_at((0.2, 1.5, 1.8), (0, 0, 0), fov_y=50, width=24, height=20, dtype=torch.float64,
                           device=device)
    res = render(scene, cams)
    pos = res.position[0].permute(1, 2, 0).cpu().numpy()
    col = res.albedo[0].permute(1, 2, 0).cpu().numpy()
    rgb = res.rgb[0].permute(1, 2, 0).cpu().numpy()
    m = res.mask[0].cpu().numpy()
    assert m.sum() > 100
    for r_, c_ in zip(*np.nonzero(m)):
        want = _phong_by_hand(pos[r_, c_], np.array([0, 1.0, 0]), col[r_, c_], cams.eye[0].cpu().numpy(),
                              np.array([0.3, 1.2, -0.2]), lc, 0.15, 0.7, 0.5, 8)
        np.testing.assert_allclose(rgb[r_, c_], want, atol=1e-12)


def test_shininess_zero_gives_full_specular(device):
    scene = Scene(grid=1, phong=Phong(ka=0, kd=0, ks=0.37, shininess=0), material=Material.neutral(dtype=torch.float64))
    res = render(scene, top_down(8))
    assert torch.allclose(res.rgb[res.mask.expand(1, 8, 8)[:, None].expand(-1, 3, -1, -1)],
                          torch.tensor(0.37, dtype=torch.float64))


def test_specular_is_not_masked_by_n_dot_l(device):
    """Light below the surface: I_d = 0, but r . v can still be positive (SCENE.md)."""
    scene = Scene(grid=1, material=Material.neutral(dtype=torch.float64),
                  lights=(Light(position=(0.0, -1.0, 0.0)),), phong=Phong(ka=0, kd=1, ks=1, shininess=1))
    cams = Cameras.look_at((0, -2, 0.001), (0, 0, 0), (0, 0, -1), 30, 9, 9, dtype=torch.float64)
    res = render(scene, cams)  # seen from below: the back of the surface is drawn (no culling)
    assert res.mask.all()
    # n = +y, u_L = -y, r = 2 (n.u_L) n - u_L = -y; v = -y: r . v = 1 at the centre
    assert res.rgb[0, :, 4, 4].min() > 0.99


def test_background_and_empty_buffers(device):
    scene = Scene(grid=2, material=Material.neutral(dtype=torch.float64), background=(0.1, 0.2, 0.3))
    cams = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), 60, 16, 16, dtype=torch.float64)
    res = render(scene, cams)
    empty = ~res.mask[0]
    assert empty.sum() > 20
    assert torch.allclose(res.rgb[0][:, empty], torch.tensor([[0.1], [0.2], [0.3]], dtype=torch.float64))
    for f in ("position", "normal", "uv", "albedo"):
        assert (getattr(res, f)[0][:, empty] == 0).all(), f
    assert (res.depth[0][empty] == 0).all() and (res.ao[0][empty] == 0).all()


def _rand_material(seed, dtype=torch.float64, sizes=((5, 7), (6, 4), (9, 3), (4, 11)), m=1):
    g = torch.Generator().manual_seed(seed)
    (ha, wa), (hh, wh), (hn, wn), (ho, wo) = sizes
    nt = torch.rand(m, 3, hn, wn, generator=g, dtype=dtype)
    nt[:, 2] = 0.75 + 0.25 * nt[:, 2]
    return Material.from_tensors(albedo=torch.rand(m, 3, ha, wa, generator=g, dtype=dtype),
                                 height=torch.rand(m, 1, hh, wh, generator=g, dtype=dtype), normal=nt,
                                 ao=torch.rand(m, 1, ho, wo, generator=g, dtype=dtype), dtype=dtype)


@pytest.mark.parametrize("mode", ["none", "offset", "relief"])
def test_batch_equals_views_one_by_one(mode, device):
    mat = _rand_material(4, m=3)
    scene = Scene(material=mat.to(device=device), grid=6, normal="geometry" if mode == "none" else "map",
                  parallax=Parallax(mode=mode, layers=8))
    cams = Cameras.orbit(3, elevation=40, distance=2.8, width=24, height=18, dtype=torch.float64, device=device)
    full = render(scene, cams)
    chunked = render(scene, cams, batch_size=2)
    assert torch.equal(full.mask, chunked.mask)
    # not bitwise: torch's vectorised pow/sqrt (Sleef) and its scalar tail loop can differ by an ulp,
    # and a pixel's place in the flat array depends on the chunking
    for f in ("rgb", "depth", "position", "normal", "uv", "albedo", "ao"):
        assert torch.allclose(getattr(full, f), getattr(chunked, f), atol=1e-12, rtol=0), f
    for i in range(3):
        one_mat = Material(**{k: getattr(mat, k)[i:i + 1] for k in ("albedo", "height", "normal", "ao")},
                           given=mat.given)
        one = render(Scene(material=one_mat.to(device=device), grid=6, normal=scene.normal,
                           parallax=scene.parallax), cams[i])
        for f in ("rgb", "mask", "depth", "uv"):
            assert torch.allclose(getattr(one, f)[0].double(), getattr(full, f)[i].double(), atol=1e-12), (f, i)


def test_neutral_maps_equal_missing_maps(device):
    """Identity tests: a neutral normal map = no map, AO = 1 = AO off, albedo 1 = no albedo."""
    cams = Cameras.orbit(2, elevation=35, distance=2.6, width=20, height=16, dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    h = torch.rand(1, 6, 6, generator=g, dtype=torch.float64)
    base = render(Scene(material=Material.from_tensors(height=h, dtype=torch.float64), grid=5), cams)
    neutral = Material.from_tensors(height=h, albedo=torch.ones(3, 3, 3, dtype=torch.float64),
                                    normal=torch.tensor([0.5, 0.5, 1.0], dtype=torch.float64).view(3, 1, 1).expand(3, 4, 5),
                                    ao=torch.ones(1, 2, 2, dtype=torch.float64), dtype=torch.float64)
    same = render(Scene(material=neutral, grid=5), cams)
    no_ao = render(Scene(material=neutral, grid=5, ao=False), cams)
    for r in (same, no_ao):
        assert torch.equal(r.mask, base.mask)
        assert torch.allclose(r.rgb, base.rgb, atol=1e-12)


@pytest.mark.parametrize("mode", ["offset", "offset_limited", "steep", "occlusion", "relief"])
def test_flat_height_gives_no_parallax_shift(mode, device):
    mat = Material.from_tensors(albedo=torch.rand(3, 8, 8, dtype=torch.float64),
                                height=torch.zeros(1, 8, 8, dtype=torch.float64), dtype=torch.float64)
    cams = Cameras.orbit(2, elevation=20, distance=2.5, width=24, height=16, dtype=torch.float64)
    a = render(Scene(material=mat, grid=4), cams)
    b = render(Scene(material=mat, grid=4, parallax=Parallax(mode=mode, layers=6)), cams)
    assert torch.equal(a.mask, b.mask)
    # relief returns the midpoint of its last bisection interval [0, s / layers / 2^8], so on a flat
    # map it stays s / layers / 2^9 above the base: a shift of at most that times |v_t.xy| / (2 v_t.z)
    # (about 2 at elevation 20 degrees); every other mode lands exactly on the base.
    tol = 0.2 / 6 / 2 ** 9 * 2 if mode == "relief" else 1e-12
    assert (a.uv - b.uv).abs().max() <= tol


@pytest.mark.parametrize("mode", ["offset", "offset_limited", "steep", "occlusion", "relief"])
def test_parallax_vanishes_looking_straight_down(mode, device):
    g = torch.Generator().manual_seed(6)
    mat = Material.from_tensors(height=torch.rand(1, 9, 9, generator=g, dtype=torch.float64), dtype=torch.float64)
    cams = Cameras.look_at((0, 3, 0), (0, 0, 0), (0, 0, -1), TOP_FOV, 15, 15, dtype=torch.float64)
    res = render(Scene(material=mat, grid=4, parallax=Parallax(mode=mode, discard=False)), cams)
    flat = render(Scene(material=mat, grid=4, displace=False), cams)
    # the centre ray is vertical: v_t.xy = 0, no shift at all
    assert torch.allclose(res.uv[0, :, 7, 7], flat.uv[0, :, 7, 7], atol=1e-15)
    # elsewhere the shift is bounded by s * max(h) * |v_t.xy| / (2 v_t.z) (<= 0.2 / 2 * (1 / 3))
    shift = (res.uv - flat.uv).norm(dim=1)
    v = torch.nn.functional.normalize(cams.eye[0].view(1, 3, 1, 1) - flat.position, dim=1)
    bound = 0.2 * v[:, [0, 2]].norm(dim=1) / (2 * v[:, 1]) + 1e-12
    assert (shift <= bound).all()


@pytest.mark.parametrize("mode", ["offset", "offset_limited", "steep", "occlusion", "relief"])
def test_discard_removes_exactly_the_pixels_leaving_the_texture(mode, device):
    g = torch.Generator().manual_seed(7)
    mat = Material.from_tensors(height=torch.rand(1, 12, 12, generator=g, dtype=torch.float64), dtype=torch.float64)
    cams = Cameras.look_at((0.3, 0.6, 2.4), (0, 0, 0), fov_y=55, width=48, height=36, dtype=torch.float64)
    bg = (0.2, 0.4, 0.6)
    keep = render(Scene(material=mat, grid=4, parallax=Parallax(mode=mode, discard=False), background=bg), cams)
    disc = render(Scene(material=mat, grid=4, parallax=Parallax(mode=mode, discard=True), background=bg), cams)
    inside = ((keep.uv >= 0) & (keep.uv <= 1)).all(1)
    assert (keep.mask & ~inside).sum() > 5  # some pixels do leave
    assert torch.equal(disc.mask, keep.mask & inside)
    # every buffer: the kept pixels as without discard, the discarded ones as never drawn
    # (rgb the background, the others 0, as the pixels no triangle covers)
    for f in ("rgb", "depth", "position", "normal", "uv", "albedo", "ao", "coverage"):
        got, want = getattr(disc, f), getattr(keep, f)
        m = disc.mask if got.dim() == 3 else disc.mask[:, None].expand_as(got)
        assert torch.equal(got[m], want[m]), f
        empty = torch.tensor(bg, dtype=got.dtype)[:, None, None].expand_as(got[0]) if f == "rgb" \
            else torch.zeros_like(got[0])
        for v in range(got.shape[0]):
            gone = ~disc.mask[v] if got.dim() == 3 else (~disc.mask[v])[None].expand_as(got[v])
            assert torch.equal(got[v][gone], empty[gone]), f


def test_ao_darkens_only_the_ambient_term(device):
    ao = torch.full((1, 4, 4), 0.25, dtype=torch.float64)
    cams = Cameras.orbit(1, elevation=45, distance=2.5, width=16, height=16, dtype=torch.float64)
    with_ao = render(Scene(material=Material.from_tensors(ao=ao, dtype=torch.float64), grid=2), cams)
    no_ao = render(Scene(material=Material.from_tensors(ao=ao, dtype=torch.float64), grid=2, ao=False), cams)
    diff = (no_ao.rgb - with_ao.rgb)[no_ao.mask[:, None].expand(-1, 3, -1, -1)]
    # albedo 1: the difference is K_a (1 - ao) = 0.15 unless the sum saturates at 1
    sat = (no_ao.rgb >= 1)[no_ao.mask[:, None].expand(-1, 3, -1, -1)]
    assert torch.allclose(diff[~sat], torch.tensor(0.2 * 0.75, dtype=torch.float64), atol=1e-12)


def test_displace_and_parallax_together_is_an_error():
    from texrelief import SceneError
    with pytest.raises(SceneError, match="displace"):
        Scene(displace=True, parallax=Parallax(mode="offset"))
    assert Scene(parallax=Parallax(mode="offset")).displaced is False
    assert Scene().displaced is True


def test_dtype_and_device_follow_the_scene(device):
    mat = _rand_material(8, dtype=torch.float32).to(device=device)
    cams = Cameras.orbit(2, width=12, height=10, device=device)
    res = render(Scene(material=mat, grid=3), cams)
    for f in ("rgb", "depth", "position", "normal", "uv", "albedo", "ao"):
        t = getattr(res, f)
        assert t.dtype == torch.float32 and t.device.type == device.type, f
    assert res.mask.dtype == torch.bool
    assert res.rgb.shape == (2, 3, 10, 12) and res.uv.shape == (2, 2, 10, 12) and res.depth.shape == (2, 10, 12)


FIELDS = ("depth", "position", "normal", "uv", "albedo", "ao", "coverage")


@pytest.mark.parametrize("samples", [1, 4])
@pytest.mark.parametrize("batch_size", [None, 1])
@pytest.mark.parametrize("outputs", [(), ("depth", "uv"), ("normal", "coverage", "ao"), FIELDS])
def test_outputs_returns_exactly_the_buffers_asked_for(outputs, batch_size, samples, device):
    """Each buffer asked for equals the full render's, bit for bit (parallax discard, chunks of one
    view and 4 samples per pixel included); the others are None."""
    mat = Material.preset("bricks", size=32, device=device)
    scene = Scene(material=mat, grid=6, displace=False, parallax=Parallax(mode="occlusion", layers=8),
                  samples=samples)
    cams = Cameras.orbit(3, elevation=25.0, width=20, height=16, device=device)
    full = render(scene, cams, batch_size=batch_size)
    part = render(scene, cams, batch_size=batch_size, outputs=outputs)
    assert (~full.mask).any() and full.mask.any()
    assert torch.equal(part.rgb, full.rgb) and torch.equal(part.mask, full.mask)
    for f in FIELDS:
        if f in outputs:
            assert torch.equal(getattr(part, f), getattr(full, f)), f
        else:
            assert getattr(part, f) is None, f
    npz = part.numpy_buffers()
    assert set(npz) == {"rgb", "mask"} | ({"depth", "normal", "uv", "position"} & set(outputs))


def test_outputs_bad_names_are_errors():
    from texrelief import TexreliefError
    scene = Scene(material=Material.neutral(), grid=2)
    cams = Cameras.orbit(1, width=4, height=4)
    with pytest.raises(TexreliefError, match="unknown output 'colour' in outputs"):
        render(scene, cams, outputs=("depth", "colour"))
    with pytest.raises(TexreliefError, match="outputs must be a list"):
        render(scene, cams, outputs=3)
    assert render(scene, cams, outputs="depth").uv is None  # one name as a string


def test_outputs_lower_the_memory_estimate():
    from texrelief.render import estimate_memory
    scene = Scene(material=Material.neutral(), grid=2)
    cams = Cameras.orbit(2, width=10, height=10)
    full = estimate_memory(scene, cams, 2)["outputs"]
    assert full == 2 * 100 * (17 * 4 + 1)  # 17 float32 channels and the mask byte
    assert estimate_memory(scene, cams, 2, outputs=())["outputs"] == 2 * 100 * (3 * 4 + 1)
    assert estimate_memory(scene, cams, 2, outputs=("uv", "depth"))["outputs"] == 2 * 100 * (6 * 4 + 1)


def _drawn_groups(monkeypatch, ahead: int) -> list:
    """Force render() to draw ``ahead`` views' z-buffers at once (texrelief.render._raster_ahead,
    which groups by itself compiled on a CPU only) and record each group it draws: the list of
    ``(first view, views, chunks)``, filled as render() runs."""
    rm = sys.modules["texrelief.render"]
    groups = []
    draw = rm._rasterize_views

    def spy(prep, c, sl, chunks):
        groups.append((sl.start, len(c), chunks))
        return draw(prep, c, sl, chunks)
    monkeypatch.setattr(rm, "_raster_ahead", lambda *a: ahead)
    monkeypatch.setattr(rm, "_rasterize_views", spy)
    return groups


def test_z_buffers_drawn_ahead_give_the_chunks_own_renders(monkeypatch, device):
    """render() draws the z-buffers of several chunks in one call where texrelief.render._raster_ahead
    says so (compiled on a CPU); each chunk is then shaded from its slice of them. Forced here
    (eager, any device), in groups that do not divide the batch: every buffer equals the render
    whose chunks draw their own."""
    scene = Scene(material=Material.preset("stones", size=32).to(device), grid=16)
    cams = Cameras.orbit(7, elevation=35.0, distance=2.8, width=40, height=32)
    plain = render(scene, cams, batch_size=2)
    groups = _drawn_groups(monkeypatch, 4)
    ahead = render(scene, cams, batch_size=2)
    assert groups == [(0, 4, 2), (4, 3, 2)]
    assert plain.mask.any()
    for f in ("rgb", "mask", "depth", "position", "normal", "uv", "albedo", "ao"):
        assert torch.equal(getattr(ahead, f), getattr(plain, f)), f


def test_z_buffers_drawn_ahead_only_where_max_memory_leaves_room(monkeypatch):
    """The group of z-buffers drawn ahead and its larger blocks are outside estimate_memory's plan:
    with max_memory, render() draws ahead only where the budget also holds them
    (render._ahead_bytes), and the images are the same either way. The group is forced here
    (eager)."""
    from texrelief.render import estimate_memory, plan_batch
    rm = sys.modules["texrelief.render"]
    scene = Scene(material=Material.preset("stones", size=32), grid=16)
    cams = Cameras.orbit(16, elevation=35.0, distance=2.8, width=256, height=256)
    bs = plan_batch(scene, cams, None)
    ahead = 2 * bs
    groups = _drawn_groups(monkeypatch, ahead)
    free = render(scene, cams)
    assert [g[0] for g in groups] == list(range(0, 16, ahead))
    need = estimate_memory(scene, cams, bs)["total"] + rm._ahead_bytes(cams, ahead, bs)
    assert rm._ahead_bytes(cams, ahead, bs) >= ahead * 256 * 256 * 8  # at least the group's z-buffer
    groups.clear()
    tight = render(scene, cams, max_memory=need - 1)
    assert groups == []  # chunk by chunk, each chunk its own z-buffer
    roomy = render(scene, cams, max_memory=need)
    assert [g[0] for g in groups] == list(range(0, 16, ahead))
    assert free.mask.any()
    for f in ("rgb", "mask", "depth", "normal", "uv"):
        assert torch.equal(getattr(tight, f), getattr(free, f)), f
        assert torch.equal(getattr(roomy, f), getattr(free, f)), f


def test_raster_ahead_on_a_cpu_in_whole_chunks():
    """The views drawn ahead, on a CPU: none with several samples per pixel or on fine grids.
    Compiled, none where one chunk is all the group would hold; else a multiple of the chunk, at
    most RASTER_AHEAD_PIXELS pixels. Eager, two chunks where the batch holds at least
    EAGER_AHEAD_MIN_CHUNKS of them, else none."""
    import dataclasses

    from texrelief._compile import compiling
    rm = sys.modules["texrelief.render"]
    scene = Scene(material=Material.preset("stones", size=32), grid=16)
    cpu = torch.device("cpu")
    for views, size, bs in [(16, 256, 4), (32, 256, 8), (7, 256, 2), (64, 512, 1), (40, 64, 64)]:
        cams = Cameras.orbit(views, width=size, height=size)
        eager = 2 * bs if views >= rm.EAGER_AHEAD_MIN_CHUNKS * bs else 0
        assert rm._raster_ahead(scene, cams, bs, cpu) == eager
        assert rm._raster_ahead(dataclasses.replace(scene, samples=4), cams, bs, cpu) == 0
        with compiling(True):
            got = rm._raster_ahead(scene, cams, bs, cpu)
            assert rm._raster_ahead(dataclasses.replace(scene, samples=4), cams, bs, cpu) == 0
        if got:
            assert got % bs == 0 and bs < got <= views and got * size * size <= rm.RASTER_AHEAD_PIXELS
        else:
            assert 2 * bs > min(views, rm.RASTER_AHEAD_PIXELS // (size * size))
    assert rm._raster_ahead(scene, Cameras.orbit(32, width=256, height=256), 4, cpu) == 8  # eager
    assert rm._raster_ahead(scene, Cameras.orbit(31, width=256, height=256), 4, cpu) == 0
    assert rm._raster_ahead(dataclasses.replace(scene, grid=200), Cameras.orbit(32, width=256, height=256), 4,
                            cpu) == 0  # a fine grid
    with compiling(True):
        assert rm._raster_ahead(scene, Cameras.orbit(16, width=256, height=256), 4, cpu) == 16
        # a fine grid (triangles about a pixel: raster.fine_grid) draws chunk by chunk
        fine = dataclasses.replace(scene, grid=200)
        assert rm._raster_ahead(fine, Cameras.orbit(16, width=256, height=256), 4, cpu) == 0
        assert rm._raster_ahead(fine, Cameras.orbit(16, width=512, height=512), 1, cpu) == 4


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_a_precision_below_float32_is_refused_naming_it(dtype):
    """float16 indices and depths are not exact (a half-precision render used to fail with an
    IndexError, a bfloat16 one to return NaN images): refused, with what to do instead."""
    from texrelief import TexreliefError
    cams = Cameras.orbit(1, width=8, height=8)
    with pytest.raises(TexreliefError, match=rf"dtype must be torch.float32 or torch.float64, got {dtype}: .*"
                                             r"render in float32 and convert"):
        render(Scene(material=Material.neutral(), grid=4), cams, dtype=dtype)
    # a material of that precision: the message says to pass dtype=
    with pytest.raises(TexreliefError, match=r"\(the material's; pass dtype=torch.float32\)"):
        render(Scene(material=Material.preset("stones", size=16, dtype=dtype), grid=4), cams)
    res = render(Scene(material=Material.preset("stones", size=16, dtype=dtype), grid=4), cams, dtype=torch.float32)
    assert res.rgb.dtype == torch.float32 and torch.isfinite(res.rgb).all()


def test_a_device_torch_cannot_use_is_a_clear_error():
    from texrelief import TexreliefError
    scene, cams = Scene(material=Material.neutral(), grid=4), Cameras.orbit(1, width=8, height=8)
    with pytest.raises(TexreliefError, match=r"render\(\): device 'gpu0' is not usable here"):
        render(scene, cams, device="gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(TexreliefError, match=r"render\(\): device 'cuda' is not usable here"):
            render(scene, cams, device="cuda")


def test_cameras_iterate_and_index_like_a_sequence():
    cams = Cameras.orbit(3, width=8, height=8)
    views = list(cams)
    assert len(views) == 3 and all(len(v) == 1 for v in views)
    for i, v in enumerate(views):
        assert torch.equal(v.eye, cams.eye[i:i + 1]) and torch.equal(v.eye, cams[i - 3].eye)
    for bad in (3, -4):
        with pytest.raises(IndexError, match=rf"Cameras: view {bad} out of range for 3 views"):
            cams[bad]
    assert torch.equal(cams[[2, 0]].eye, cams.eye[[2, 0]]) and len(cams[1:]) == 2


def test_derived_cameras_equal_checked_ones_and_are_checked_where_they_can_turn_invalid(monkeypatch):
    """Views taken from checked cameras (a slice, indices, the same values on a device, another pixel
    offset) are not checked again, and are the cameras a full construction gives; an empty
    selection, and a dtype change that rounds a value to infinity, are still refused; a render checks
    the cameras it is given once, and none of those it derives from them (each check is ~25
    tensor ops), so cameras written in place since they were made are still refused."""
    from dataclasses import fields

    from texrelief import TexreliefError
    cams = Cameras.orbit(4, elevation=(10.0, 30.0, 50.0, 70.0), width=12, height=8, dtype=torch.float64)

    def checked(c):  # the same fields through the checking constructor
        return Cameras(c.eye, c.target, c.up, c.fov_y, c.width, c.height, c.pixel_offset)
    for got, want in ((cams[1:3], (cams.eye[1:3], cams.fov_y[1:3])), (cams[[3, 0]], (cams.eye[[3, 0]], cams.fov_y[[3, 0]])),
                      (cams[torch.tensor([2])], (cams.eye[2:3], cams.fov_y[2:3])), (cams[-1], (cams.eye[3:], cams.fov_y[3:])),
                      (cams.with_pixel_offset(0.25, -0.5), (cams.eye, cams.fov_y))):
        ref = checked(got)
        assert type(got) is Cameras and torch.equal(got.eye, want[0]) and torch.equal(got.fov_y, want[1])
        for f in fields(Cameras):
            a, b = getattr(got, f.name), getattr(ref, f.name)
            assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, f.name
    assert cams.with_pixel_offset(0.25, -0.5).pixel_offset == (0.25, -0.5)
    assert cams.to() is cams and cams.to(dtype=torch.float64) is cams and cams.to(device="cpu") is cams
    assert cams.to(dtype=torch.float32).eye.dtype == torch.float32
    for take in (slice(2, 2), [], torch.zeros(0, dtype=torch.long)):
        with pytest.raises(TexreliefError, match="Cameras: no views"):
            cams[take]
    far = Cameras.look_at((1e39, 1.0, 0.0), dtype=torch.float64)  # finite in float64, not in float32
    with pytest.raises(TexreliefError, match=r"Cameras.eye: holds non-finite values"):
        far.to(dtype=torch.float32)
    scene = Scene(material=Material.preset("stones", size=16), grid=6)
    three, two64 = Cameras.orbit(3, width=16, height=12), Cameras.orbit(2, width=16, height=12, dtype=torch.float64)
    calls = []
    real = Cameras.__post_init__
    monkeypatch.setattr(Cameras, "__post_init__", lambda self: calls.append(1) or real(self))
    checks = []
    real_check = Cameras._check
    monkeypatch.setattr(Cameras, "_check", lambda self: checks.append(1) or real_check(self))
    render(scene, three, batch_size=1)  # three chunks: the given cameras checked once, nothing derived checked
    assert calls == [] and checks == [1]
    render(scene, two64)  # float64 cameras, a float32 render: converted, so checked once too
    assert calls == [1] and checks == [1, 1]
    three.eye[1] = three.target[1]  # written in place since it was checked: the render says so
    with pytest.raises(TexreliefError, match=r"Cameras\[1\]: eye equals target"):
        render(scene, three)


def _fresh(mat):
    """The same maps in a new material (nothing prepared)."""
    return Material(mat.albedo.clone(), mat.height.clone(), mat.normal.clone(), mat.ao.clone(), name=mat.name,
                    flip_green=mat.flip_green, given=mat.given)


def test_a_material_keeps_its_prepared_maps_and_sees_changes_made_in_place(monkeypatch):
    """The second render of a material reuses the padded textures and heightfield the first built
    (none is built again), gives the images of a fresh material, and an in-place change of a map
    is seen by the next render."""
    rm = sys.modules["texrelief.render"]
    built = []
    real = rm.prepare_packed
    monkeypatch.setattr(rm, "prepare_packed", lambda *a, **k: built.append(1) or real(*a, **k))
    mat = Material.preset("stones", size=32)
    scene = Scene(material=mat, grid=12)
    cams = Cameras.orbit(2, width=32, height=24)
    first = render(scene, cams)
    assert len(built) == 1 and len(mat._prepared) == 3  # height, packed maps, heightfield
    again = render(scene, cams)
    assert len(built) == 1  # reused
    fresh = render(Scene(material=_fresh(mat), grid=12), cams)
    assert len(built) == 2  # (the fresh material's)
    for f in ("rgb", "depth", "normal", "uv"):
        assert torch.equal(getattr(again, f), getattr(first, f)) and torch.equal(getattr(again, f), getattr(fresh, f))
    with torch.no_grad():
        mat.albedo.mul_(0.5)  # in place: the albedo's version changes
        mat.height.pow_(2)
    changed = render(scene, cams)
    assert len(built) == 3
    want = render(Scene(material=_fresh(mat), grid=12), cams)
    assert torch.equal(changed.rgb, want.rgb) and torch.equal(changed.depth, want.depth)
    assert not torch.equal(changed.rgb, first.rgb) and not torch.equal(changed.depth, first.depth)


def test_what_a_material_keeps_is_bounded_and_nothing_is_kept_for_gradients(monkeypatch):
    from texrelief.materials import PREPARED_KEPT
    rm = sys.modules["texrelief.render"]
    mat = Material.preset("stones", size=16)
    cams = Cameras.orbit(1, width=16, height=16)
    for grid in range(2, 12):
        render(Scene(material=mat, grid=grid), cams)
        assert len(mat._prepared) <= PREPARED_KEPT
    monkeypatch.setattr(rm, "HEIGHTFIELD_KEPT", 12 ** 2)  # grids above 11 x 11: made again each render
    mat2 = Material.preset("stones", size=16)
    render(Scene(material=mat2, grid=12), cams)
    assert [k[0] for k in mat2._prepared] == ["height", "maps"]
    # maps that require grad: each render builds its own graph, so two backward passes work
    h = Material.preset("stones", size=16).height.clone().requires_grad_(True)
    gm = Material.from_tensors(albedo=torch.full((3, 4, 4), 0.7), height=h)
    for _ in range(2):
        render(Scene(material=gm, grid=6), cams).rgb.sum().backward()
    # only what does not come from the height map is kept (the albedo, normal and ao texture)
    assert [k[0] for k in gm._prepared] == ["maps"] and h.grad is not None and bool(h.grad.abs().sum() > 0)


def test_a_material_made_in_inference_mode_renders_in_and_out_of_it():
    """Inference tensors keep no version counter: nothing is kept for them (reading one failed)."""
    cams = Cameras.orbit(1, width=16, height=12)
    want = render(Scene(material=Material.preset("stones", size=16), grid=6), cams)
    with torch.inference_mode():
        mat = Material.preset("stones", size=16)
        inside = render(Scene(material=mat, grid=6), cams)
    outside = render(Scene(material=mat, grid=6), cams)
    assert torch.equal(inside.rgb, want.rgb) and torch.equal(outside.rgb, want.rgb) and len(mat._prepared) == 0
    # a material of ordinary tensors rendered in inference mode keeps nothing from it: a later render
    # with gradients (here through the camera) would otherwise save inference tensors for backward
    plain = Material.preset("stones", size=16)
    with torch.inference_mode():
        render(Scene(material=plain, grid=6), cams)
    assert len(plain._prepared) == 0
    eye = cams.eye.clone().requires_grad_(True)
    grad_cams = Cameras(eye, cams.target, cams.up, cams.fov_y, cams.width, cams.height)
    render(Scene(material=plain, grid=6), grad_cams).rgb.sum().backward()
    assert eye.grad is not None and torch.isfinite(eye.grad).all()


def test_material_to_is_the_material_itself_where_nothing_changes():
    mat = Material.preset("stones", size=16)
    assert mat.to() is mat and mat.to(device="cpu", dtype=torch.float32) is mat
    m64 = mat.to(dtype=torch.float64)
    assert m64 is not mat and m64.dtype == torch.float64 and len(m64._prepared) == 0
    assert m64.to(dtype=torch.float64) is m64
    import copy
    import pickle
    render(Scene(material=mat, grid=4), Cameras.orbit(1, width=8, height=8))
    assert len(mat._prepared) == 3
    for other in (pickle.loads(pickle.dumps(mat)), copy.copy(mat), copy.deepcopy(mat)):
        assert len(other._prepared) == 0 and other._prepared is not mat._prepared
        assert torch.equal(other.albedo, mat.albedo) and other.given == mat.given and other.name == mat.name


def test_threads_rendering_one_material_share_what_it_keeps():
    """Four threads render one material at six grid sizes (more than it keeps: entries come and go
    while the others read): no error, and each image is the one a lone render gives."""
    import threading
    mat = Material.preset("stones", size=32)
    cams = Cameras.orbit(1, width=32, height=24)
    want = {g: render(Scene(material=_fresh(mat), grid=g), cams).rgb for g in range(6, 12)}
    errors = []

    def work(k):
        try:
            for i in range(12):
                g = 6 + (i + k) % 6
                assert torch.equal(render(Scene(material=mat, grid=g), cams).rgb, want[g]), g
        except Exception as e:  # (reported below: an exception in a thread does not fail the test)
            errors.append(repr(e))
    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []


def test_view_lights_light_each_view_as_a_scene_of_its_lights_does():
    """render(..., view_lights=...): each view with its own lights (two a view here, a point and a
    directional one, with self-shadowing) is the render of that view with those lights as
    scene.lights, bit for bit; views lit differently still share one call."""
    from dataclasses import replace

    from texrelief.scene import Shadows
    scene = Scene(material=Material.preset("stones", size=32), grid=12, shadows=Shadows(enabled=True, layers=8))
    cams = Cameras.orbit(3, elevation=40, distance=3.0, width=24, height=20)
    lit = [(Light(position=(1.0, 2.0, 0.5), color=(1.0, 0.8, 0.6)),
            Light(type="directional", direction=(0.3, -1.0, 0.2), color=(0.2, 0.2, 0.3))),
           (Light(position=(-1.5, 1.0, 0.0), color=(0.5, 1.0, 1.0)),
            Light(type="directional", direction=(-0.5, -1.0, 0.0), color=(0.3, 0.1, 0.0))),
           (Light(position=(0.0, 3.0, -2.0)), Light(type="directional", direction=(0.0, -1.0, 0.0)))]
    got = render(scene, cams, view_lights=lit, batch_size=2)  # (two chunks: each takes its views' lights)
    for i in range(3):
        alone = render(replace(scene, lights=lit[i]), cams[i:i + 1])
        for f in ("rgb", "depth", "normal", "uv", "albedo", "ao"):
            assert torch.equal(getattr(got, f)[i], getattr(alone, f)[0]), (i, f)
    assert not torch.equal(got.rgb[0], render(scene, cams[0:1]).rgb[0])  # (not the scene's own light)


def test_view_lights_are_checked_naming_the_view_and_the_light():
    from texrelief import TexreliefError
    scene = Scene(material=Material.neutral(), grid=2)
    cams = Cameras.orbit(2, width=8, height=6)
    point, sun = Light(), Light(type="directional")
    cases = [([(point,)], "view_lights must hold the lights of each of the 2 views, got 1"),
             ((point, point), r"view_lights\[0\]: expected a non-empty sequence of lights, got Light"),
             ([(point,), ()], r"view_lights\[1\]: expected a non-empty sequence of lights, got \(\)"),
             ([(point,), (sun,)], r"view_lights\[1\] has lights \['directional'\] but view_lights\[0\] has \['point'\]"),
             ([(point,), (point, point)], r"view_lights\[1\] has lights"),
             ([(point,), (Light(position=(0.0, float("nan"), 1.0)),)], r"view_lights\[1\]\[0\]\.position"),
             ([(point,), ("light",)], r"view_lights\[1\]\[0\]: expected a Light, got str")]
    for lights, msg in cases:
        with pytest.raises(TexreliefError, match=msg):
            render(scene, cams, view_lights=lights)


@pytest.mark.parametrize("normal", ["map", "geometry"])
def test_view_height_scales_displace_each_view_as_a_scene_of_its_scale_does(normal):
    """render(..., view_height_scales=...): each view displaced by its own height scale (0 among
    them) is the render of that view with that scale as scene.height_scale, bit for bit (every
    buffer; geometry normals from each view's own lattice), in chunks; estimate_memory counts one
    lattice a view."""
    from dataclasses import replace

    from texrelief.render import estimate_memory
    scene = Scene(material=Material.preset("stones", size=32), grid=14, normal=normal)
    cams = Cameras.orbit(4, elevation=35, distance=3.0, width=28, height=24)
    scales = [0.1, 0.35, 0.0, 0.2]
    got = render(scene, cams, view_height_scales=scales, batch_size=3)
    for i, s in enumerate(scales):
        alone = render(replace(scene, height_scale=s), cams[i:i + 1])
        for f in ("rgb", "mask", "depth", "position", "normal", "uv", "albedo", "ao"):
            assert torch.equal(getattr(got, f)[i], getattr(alone, f)[0]), (i, f)
    assert not torch.equal(got.depth[0], got.depth[1])  # (the scales do change the geometry)
    one, per_view = (estimate_memory(scene, cams, 4, lattices=k)["maps_and_grid"] for k in (None, 4))
    assert per_view - one == 3 * 15 * 15 * 4 * (4 if normal == "geometry" else 1)


@pytest.mark.parametrize("kind", ["offset", "offset_limited", "steep", "occlusion", "relief", "adaptive",
                                  "shadows", "soft_relief_shadows", "supersampled_trilinear"])
def test_view_height_scales_march_each_view_as_a_scene_of_its_scale_does(kind):
    """view_height_scales with parallax and self-shadowing: each view's parallax march and shadow
    march read its own scale (a 0 among them; the marches' working sets shrink as rays finish, and
    each ray's scale with them), and each view is its render with that scale as
    scene.height_scale, bit for bit, in chunks."""
    from dataclasses import replace

    from texrelief.scene import Light, Shadows
    # (low lights, whose shadow rays finish at different samples: the march's working set shrinks)
    kw = {"adaptive": {"parallax": Parallax(mode="occlusion", layers=16, min_layers=4)},
          "shadows": {"shadows": Shadows(enabled=True, layers=16, softness=0.0),
                      "lights": (Light(position=(2.0, 0.5, 0.8)),)},
          "soft_relief_shadows": {"parallax": Parallax(mode="relief", layers=16),
                                  "lights": (Light(position=(0.8, 0.5, 0.0)),),
                                  "shadows": Shadows(enabled=True, layers=16, softness=0.5)},
          # (4 samples a pixel: each view's sub-sample views with its scale; mip levels from uv derivatives)
          "supersampled_trilinear": {"parallax": Parallax(mode="occlusion", layers=16), "samples": 4,
                                     "filtering": "trilinear", "shadows": Shadows(enabled=True, layers=16),
                                     "lights": (Light(position=(0.8, 0.5, 0.0)),)},
          }.get(kind, {"parallax": Parallax(mode=kind, layers=16)})
    scene = Scene(material=Material.preset("stones", size=32), grid=10, **kw)
    cams = Cameras.orbit(4, elevation=30, distance=2.6, width=40, height=32)
    scales = [0.1, 0.35, 0.0, 0.2]
    got = render(scene, cams, view_height_scales=scales, batch_size=3)
    for i, s in enumerate(scales):
        alone = render(replace(scene, height_scale=s), cams[i:i + 1])
        for f in ("rgb", "mask", "depth", "position", "normal", "uv", "albedo", "ao", "coverage"):
            assert torch.equal(getattr(got, f)[i], getattr(alone, f)[0]), (i, f)
    assert not torch.equal(got.uv[0], got.uv[1]) if "parallax" in kw else not torch.equal(got.rgb[0], got.rgb[1])


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


def _spy_chunk_threads(monkeypatch) -> list:
    """The names of the threads that render render()'s chunks, call by call."""
    import threading
    mod = sys.modules["texrelief.render"]
    real, names = mod._chunk_into, []

    def spy(*a, **k):
        worker = threading.current_thread().name.startswith("texrelief-render")
        assert not worker or torch.get_num_threads() == 1  # (a chunk's thread runs one torch thread)
        names.append(threading.current_thread().name)
        return real(*a, **k)
    monkeypatch.setattr(mod, "_chunk_into", spy)
    return names


@pytest.mark.parametrize("kind", ["default", "gbuffer_and_two_samples", "per_view_parallax", "image_only",
                                  "per_view_maps"])
def test_chunks_in_threads_give_the_one_thread_render_bit_for_bit(kind, two_threads, monkeypatch):
    """Eager on 2 torch threads, a batch of 4 or more chunks renders them in 2 threads of one torch
    thread each: every buffer (and the G-buffer) is the one-thread render's bit for bit, progress
    comes in order, and torch's thread count is the caller's after."""
    from dataclasses import replace

    from texrelief.scene import Shadows
    scene = Scene(material=Material.preset("stones", size=32), grid=12)
    cams = Cameras.orbit(9, elevation=40, distance=2.8, width=30, height=22)
    kw = {"batch_size": 2}
    if kind == "gbuffer_and_two_samples":
        scene, kw = replace(scene, samples=2), {**kw, "keep_gbuffer": True}
    elif kind == "per_view_parallax":
        scene = replace(scene, displace=False, parallax=Parallax(mode="occlusion", layers=8),
                        shadows=Shadows(enabled=True, layers=8), lights=(Light(position=(1.5, 0.6, 0.4)),))
        kw = {**kw, "view_height_scales": [0.05 * (i % 4) for i in range(9)],
              "view_lights": [(Light(position=(1.0 + 0.1 * i, 0.6, 0.4)),) for i in range(9)]}
    elif kind == "image_only":
        kw = {**kw, "outputs": ()}
    elif kind == "per_view_maps":  # (a material of B maps: each chunk takes its views' slices)
        mats = [Material.preset(n, size=32) for n in ("stones", "bricks", "stones", "bricks")]
        maps = {k: torch.cat([getattr(m, k) for m in mats] * 2 + [getattr(mats[0], k)]) for k in
                ("albedo", "height", "normal", "ao")}
        scene = replace(scene, material=Material(**maps))
    names = _spy_chunk_threads(monkeypatch)
    calls = []
    got = render(scene, cams, progress=lambda d, t: calls.append((d, t)), **kw)
    assert len(names) == 5 and all(n.startswith("texrelief-render") for n in names), names
    assert calls == [(2, 9), (4, 9), (6, 9), (8, 9), (9, 9)] and torch.get_num_threads() == 2
    names.clear()
    torch.set_num_threads(1)
    one = render(scene, cams, **kw)
    assert names and not any(n.startswith("texrelief-render") for n in names)
    for f in ("rgb", "mask", "depth", "position", "normal", "uv", "albedo", "ao", "coverage"):
        a, b = getattr(got, f), getattr(one, f)
        assert (a is None) == (b is None) and (a is None or torch.equal(a, b)), f
    if kw.get("keep_gbuffer"):
        for k in ("mask", "depth", "position", "uv", "normal", "tri_id", "bary"):
            assert torch.equal(getattr(got.gbuffer, k), getattr(one.gbuffer, k)), k
    torch.set_num_threads(2)
    names.clear()
    for mode in (torch.inference_mode, torch.no_grad):  # (the caller's modes go to the chunk threads)
        with mode():
            again = render(scene, cams, **kw)
        assert torch.equal(again.rgb, one.rgb) and again.rgb.is_inference() == (mode is torch.inference_mode)
    assert len(names) == 10 and all(n.startswith("texrelief-render") for n in names)


def test_chunks_stay_in_the_calling_thread_for_gradients_small_batches_and_tight_budgets(two_threads, monkeypatch):
    """No chunk threads where autograd needs the graph (a map requiring grad), for a batch of fewer
    than 4 chunks, under CPU autocast, or where they would not fit the memory budget; an error in a chunk's thread
    reaches the caller, torch's thread count restored."""
    from texrelief.render import estimate_memory
    scene = Scene(material=Material.preset("stones", size=32), grid=8)
    cams = Cameras.orbit(8, elevation=40, distance=2.8, width=20, height=16)
    names = _spy_chunk_threads(monkeypatch)
    albedo = scene.material.albedo.clone().requires_grad_(True)
    from dataclasses import replace
    graded = replace(scene, material=replace(scene.material, albedo=albedo))
    render(graded, cams, batch_size=2).rgb.sum().backward()
    assert albedo.grad is not None and albedo.grad.abs().sum() > 0
    render(scene, cams, batch_size=3)  # 3 chunks
    with torch.autocast("cpu", dtype=torch.bfloat16):  # (the caller's own autocast state)
        render(scene, cams, batch_size=2)
    one = estimate_memory(scene, cams, 2)
    render(scene, cams, batch_size=2, max_memory=one["total"] + 1)  # room for one chunk in flight, not two
    assert names and not any(n.startswith("texrelief-render") for n in names)
    two = estimate_memory(scene, cams, 2, workers=2)
    assert two["chunk"] == 2 * one["chunk"] and two["total"] == one["total"] + one["chunk"]
    render(scene, cams, batch_size=2, max_memory=two["total"])
    assert any(n.startswith("texrelief-render") for n in names)
    mod = sys.modules["texrelief.render"]
    real = mod._render_samples

    def failing(scene_, prep, cams_, sl, *a, **k):
        if sl.start == 4:
            raise RuntimeError("chunk 4 failed")
        return real(scene_, prep, cams_, sl, *a, **k)
    monkeypatch.setattr(mod, "_render_samples", failing)
    with pytest.raises(RuntimeError, match="chunk 4 failed"):
        render(scene, cams, batch_size=2)
    assert torch.get_num_threads() == 2


def test_view_height_scales_are_checked_and_kept_to_unstreamed_grids():
    from dataclasses import replace

    from texrelief import TexreliefError
    scene = Scene(material=Material.preset("bricks", size=16), grid=4)
    cams = Cameras.orbit(2, width=8, height=6)
    for scales, msg in (([0.1], "view_height_scales must hold the height scale of each of the 2 views, got 1"),
                        (0.2, "view_height_scales must hold the height scale of each of the 2 views, got float"),
                        ([0.1, -0.1], r"view_height_scales\[1\]: expected a value in \[0"),
                        ([float("nan"), 0.1], r"view_height_scales\[0\]")):
        with pytest.raises(TexreliefError, match=msg):
            render(scene, cams, view_height_scales=scales)
    with pytest.raises(TexreliefError, match=r"this scene's 2 displaced grids of 4095 x 4095 would be 33554432 "
                                             r"\(a streamed grid\)"):  # (2 x 4096^2 heights)
        render(replace(scene, grid=4095), cams, view_height_scales=[0.1, 0.2])
    assert torch.equal(render(scene, cams, view_height_scales=torch.tensor([0.2, 0.2])).rgb, render(scene, cams).rgb)


@pytest.mark.parametrize("mode", ["none", "occlusion", "relief"])
def test_renders_under_deterministic_algorithms_as_without(device, mode):
    """``torch.use_deterministic_algorithms(True)``, as training scripts set it: every op of a render
    (parallax, self-shadowing, supersampling, mipmaps) has a deterministic form on ``device`` (torch
    raises for one that has none) and the images are those of a render without it."""
    from texrelief import Shadows
    cams = Cameras.orbit(3, width=40, height=32, device=device)
    scene = Scene(material=Material.preset("stones", size=64, device=device), grid=16, samples=2,
                  filtering="trilinear", parallax=Parallax(mode=mode, layers=8), shadows=Shadows(enabled=True))
    want = render(scene, cams)
    was, warn = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        got = render(scene, cams)
    finally:
        torch.use_deterministic_algorithms(was, warn_only=warn)
    for f in ("rgb", "mask", "depth", "normal", "uv"):
        assert torch.equal(getattr(got, f), getattr(want, f)), f
