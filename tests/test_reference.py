"""Tests of the reference renderer (tests/reference.py) against analytic truth.

The reference is what the fast renderer is checked against, so it is itself
checked here against answers worked out by hand from SCENE.md: cameras whose
pixel centres land on texel centres, analytic ray-plane intersections, a
displaced ramp, constant maps, and Phong evaluated with scalar math.
"""
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import reference as ref  # noqa: E402

# tan(fov/2) = 1/3: seen from (0, 3, 0) the square [-1, 1]^2 exactly fills a
# square image, so pixel (r, c) of an N x N image sees texel (r, c) of an N x N map.
FOV_FILL = math.degrees(2 * math.atan(1 / 3))
TOP = {"eye": [0, 3, 0], "target": [0, 0, 0], "up": [0, 0, -1], "fov_y": FOV_FILL}
UNLIT = {"phong": {"ka": 1.0, "kd": 0.0, "ks": 0.0}}  # rgb = albedo * ao
EXACT = 1e-12  # float64 round-off only


def analytic_camera_rays(camera, width, height):
    """Unit-depth ray directions (H, W, 3) from the look-at frame and tan(fov/2).

    Written without matrices: dir = f + x_ndc aspect tan(fov/2) s + y_ndc tan(fov/2) u,
    so that a point eye + t dir has eye-space depth t.
    """
    eye, target = np.array(camera["eye"], float), np.array(camera["target"], float)
    up = np.array(camera.get("up", [0, 1, 0]), float)
    f = (target - eye) / np.linalg.norm(target - eye)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    tan = math.tan(math.radians(camera.get("fov_y", 45.0)) / 2)
    c = np.arange(width) + 0.5
    r = np.arange(height) + 0.5
    x = (2 * c / width - 1)[None, :, None]
    y = (1 - 2 * r / height)[:, None, None]
    return f + x * (width / height) * tan * s + y * tan * u


def analytic_plane_hits(camera, width, height):
    """Hits of the pixel rays with y = 0 inside the square: (mask, p, depth)."""
    eye = np.array(camera["eye"], float)
    d = analytic_camera_rays(camera, width, height)
    t = -eye[1] / d[..., 1]
    p = eye + t[..., None] * d
    mask = (t > 0) & (np.abs(p[..., 0]) <= 1) & (np.abs(p[..., 2]) <= 1)
    return mask, p, t


def assert_background(res, background=(0, 0, 0)):
    off = ~res["mask"]
    np.testing.assert_array_equal(res["rgb"][off], np.broadcast_to(background, res["rgb"][off].shape))
    for k in ("depth", "position", "normal", "uv"):
        assert np.all(res[k][off] == 0), k


# ---------------------------------------------------------------- images, uv, sampling

def test_top_down_reproduces_albedo():
    rng = np.random.default_rng(1)
    n = 12
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    checker = ((i + j) % 2)[..., None].astype(float)
    albedo = checker * rng.random(3) + (1 - checker) * rng.random((n, n, 3)) * 0.5
    res = ref.reference_render({"grid": 4, **UNLIT}, {"albedo": albedo}, TOP, n, n)
    assert res["mask"].all()
    np.testing.assert_allclose(res["rgb"], albedo, atol=EXACT)
    # uv of pixel (r, c) is the texel centre ((c + .5) / n, 1 - (r + .5) / n).
    np.testing.assert_allclose(res["uv"][..., 0], (j + 0.5) / n, atol=EXACT)
    np.testing.assert_allclose(res["uv"][..., 1], 1 - (i + 0.5) / n, atol=EXACT)
    np.testing.assert_allclose(res["depth"], 3.0, atol=EXACT)
    np.testing.assert_allclose(res["position"][..., 0], 2 * (j + 0.5) / n - 1, atol=EXACT)
    np.testing.assert_allclose(res["position"][..., 1], 0.0, atol=EXACT)
    np.testing.assert_allclose(res["position"][..., 2], 2 * (i + 0.5) / n - 1, atol=EXACT)
    np.testing.assert_allclose(res["normal"], np.broadcast_to([0, 1, 0], (n, n, 3)), atol=EXACT)


def test_top_down_wide_image_and_background():
    # A 16 x 8 image with the same vertical field: the square fills columns 4..11,
    # each of which sees one texel column of an 8 x 8 map; the rest is background.
    rng = np.random.default_rng(2)
    albedo = rng.random((8, 8, 3))
    bg = [0.1, 0.2, 0.3]
    res = ref.reference_render({"grid": 3, "background": bg, **UNLIT}, {"albedo": albedo}, TOP, 16, 8)
    cols = np.zeros(16, bool)
    cols[4:12] = True
    np.testing.assert_array_equal(res["mask"], np.broadcast_to(cols, (8, 16)))
    np.testing.assert_allclose(res["rgb"][:, 4:12], albedo, atol=EXACT)
    assert_background(res, bg)


def test_bilinear_repeat_by_hand():
    # A 2 x 2 map seen as 4 x 4: pixel column c samples texel x = c / 2 - 0.25, so the
    # weight of texel column 0 is .75, .75, .25, .25 (columns 0 and 3 wrap round to
    # the far texel: GL_REPEAT); rows alike.
    m = np.array([[[0.1], [0.9]], [[0.4], [0.6]]])
    w0 = np.array([0.75, 0.75, 0.25, 0.25])
    expected = np.empty((4, 4))
    for r in range(4):
        for c in range(4):
            expected[r, c] = (w0[r] * w0[c] * m[0, 0, 0] + w0[r] * (1 - w0[c]) * m[0, 1, 0]
                              + (1 - w0[r]) * w0[c] * m[1, 0, 0]
                              + (1 - w0[r]) * (1 - w0[c]) * m[1, 1, 0])
    res = ref.reference_render({"grid": 2, **UNLIT}, {"albedo": m}, TOP, 4, 4)
    np.testing.assert_allclose(res["rgb"], np.repeat(expected[..., None], 3, axis=2), atol=EXACT)


def test_sampler_texel_centres_and_wrap():
    rng = np.random.default_rng(3)
    img = rng.random((5, 7, 2))
    i, j = np.meshgrid(np.arange(5), np.arange(7), indexing="ij")
    uv = np.stack([(j + 0.5) / 7, 1 - (i + 0.5) / 5], axis=-1)
    np.testing.assert_allclose(ref.sample_bilinear_repeat(img, uv), img, atol=EXACT)
    np.testing.assert_allclose(ref.sample_bilinear_repeat(img, uv + [3, -2]), img, atol=1e-10)
    # u = 0 lies halfway between the last and the first texel column.
    edge = ref.sample_bilinear_repeat(img, np.array([[0.0, 1 - 2.5 / 5]]))
    np.testing.assert_allclose(edge[0], 0.5 * (img[2, 0] + img[2, 6]), atol=EXACT)


# ---------------------------------------------------------------- camera, flat plane

@pytest.mark.parametrize("camera", [
    {"eye": [0.7, 1.2, 1.9], "target": [0.1, 0.0, -0.2], "fov_y": 60},
    {"eye": [-1.5, 0.6, 0.4], "target": [0.2, 0.1, 0.0], "up": [0.1, 1, 0.2], "fov_y": 35},
    {"eye": [0.3, -1.5, 1.0], "target": [0.0, 0.0, 0.0]},  # from below: no culling
])
def test_flat_plane_matches_analytic_ray_plane(camera):
    W, H = 20, 14
    res = ref.reference_render({"grid": 5}, {}, camera, W, H)
    mask, p, t = analytic_plane_hits(camera, W, H)
    assert mask.sum() > 30
    np.testing.assert_array_equal(res["mask"], mask)
    np.testing.assert_allclose(res["position"][mask], p[mask], atol=1e-10)
    np.testing.assert_allclose(res["depth"][mask], t[mask], atol=1e-10)
    uv = np.stack([(p[..., 0] + 1) / 2, (1 - p[..., 2]) / 2], axis=-1)
    np.testing.assert_allclose(res["uv"][mask], uv[mask], atol=1e-10)
    np.testing.assert_allclose(res["normal"][mask], np.broadcast_to([0, 1, 0], p[mask].shape), atol=EXACT)
    assert_background(res)


def test_far_plane_clips():
    cam = {"eye": [0, 150, 0], "target": [0, 0, 0], "up": [0, 0, -1], "fov_y": 1}  # 99 tan(.5 deg) < 1
    assert not ref.reference_render({"grid": 2}, {}, cam, 6, 6)["mask"].any()
    cam["eye"] = [0, 99, 0]
    assert ref.reference_render({"grid": 2}, {}, cam, 6, 6)["mask"].all()


# ---------------------------------------------------------------- grid and displacement

def test_diagonal_split():
    # grid 2 with only the centre vertex raised (a 4 x 4 map whose middle 2 x 2 is 1:
    # the border vertices sample the outer ring, with repeat). A vertical ray at each
    # quad centre lands on the quad's diagonal (x1, z0)-(x0, z1): height 0 where the
    # diagonal misses the centre vertex, s / 2 where it ends there.
    h = np.zeros((4, 4, 1))
    h[1:3, 1:3] = 1
    s = 0.3
    verts, _ = ref.grid_vertices(2, h, s, True)
    np.testing.assert_allclose(verts[:, 1], [0, 0, 0, 0, s, 0, 0, 0, 0], atol=EXACT)
    tris = ref.grid_triangles(2)
    for q in range(4):
        a, b = tris[2 * q], tris[2 * q + 1]
        i, j = q % 2, q // 2
        diag = {ref.grid_vertex_index(i + 1, j, 2), ref.grid_vertex_index(i, j + 1, 2)}
        assert diag <= set(a) and diag <= set(b)
    xz = np.array([[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.5, 0.5]])
    orig = np.stack([xz[:, 0], np.full(4, 5.0), xz[:, 1]], axis=1)
    dirs = np.tile([0.0, -10.0, 0.0], (4, 1))
    t, tri, _, _ = ref.intersect_triangles(orig, dirs, verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]])
    np.testing.assert_allclose(5.0 - 10.0 * t, [0, s / 2, s / 2, 0], atol=1e-12)


def ramp_height(width=16):
    # Texel column j holds (j + .5) / W, so h(u) = u between the first and last texel
    # centres; a border vertex (u = 0 or 1) samples the average of both ends: 0.5.
    return np.tile(((np.arange(width) + 0.5) / width)[None, :, None], (4, 1, 1))


def test_displaced_vertices_ramp_and_border_wrap():
    g, s = 8, 0.3
    verts, uv = ref.grid_vertices(g, ramp_height(), s, True)
    border = (uv[:, 0] == 0) | (uv[:, 0] == 1)
    np.testing.assert_allclose(verts[~border, 1], s * uv[~border, 0], atol=EXACT)
    np.testing.assert_allclose(verts[border, 1], s * 0.5, atol=EXACT)
    np.testing.assert_allclose(ref.grid_vertices(g, ramp_height(), s, False)[0][:, 1], 0)


@pytest.mark.parametrize("camera", [
    {"eye": [0.2, 0.9, 3.0], "target": [0.0, 0.1, 0.0]},   # from the front
    # from the low side, steeply enough (ray slope > 0.45, the downslope of the
    # x = -1 border quads) that the raised border column hides no interior point
    {"eye": [-2.5, 2.0, 0.3], "target": [0.0, 0.0, 0.0]},
])
def test_displaced_ramp_analytic_height(camera):
    g, s, W, H = 8, 0.3, 40, 40
    res = ref.reference_render({"grid": g, "height_scale": s, "normal": "geometry"},
                               {"height": ramp_height()}, camera, W, H)
    eye = np.array(camera["eye"], float)
    d = analytic_camera_rays(camera, W, H)
    # Away from the border quads the surface is the plane y = s (x + 1) / 2.
    t = (s * (eye[0] + 1) / 2 - eye[1]) / (d[..., 1] - s * d[..., 0] / 2)
    p = eye + t[..., None] * d
    interior = (np.abs(p[..., 0]) < 1 - 2 / g - 1e-6) & (np.abs(p[..., 2]) <= 1 - 1e-6)
    assert interior.sum() > 100
    assert res["mask"][interior].all()
    np.testing.assert_allclose(res["position"][interior], p[interior], atol=1e-9)
    np.testing.assert_allclose(res["depth"][interior], t[interior], atol=1e-9)
    # Vertex normals there (vertices with only in-plane faces) are the plane's normal.
    inner = interior & (np.abs(p[..., 0]) < 1 - 4 / g - 1e-6)
    n = np.array([-s / 2, 1, 0]) / math.hypot(s / 2, 1)
    np.testing.assert_allclose(res["normal"][inner], np.broadcast_to(n, res["normal"][inner].shape), atol=1e-9)


def test_vertex_normals_area_weighted():
    # One raised vertex on grid 2: every vertex normal is the normalised sum of the
    # up-turned cross products of its faces (written out here face by face); the
    # raised one is +y, its six faces being symmetric under a half turn.
    h = np.zeros((4, 4, 1))
    h[1:3, 1:3] = 1
    verts, _ = ref.grid_vertices(2, h, 0.5, True)
    tris = ref.grid_triangles(2)
    normals = ref.vertex_normals(verts, tris)
    for v in range(9):
        acc = np.zeros(3)
        for a, b, c in tris:
            if v in (a, b, c):
                cr = np.cross(verts[b] - verts[a], verts[c] - verts[a])
                acc += cr if cr[1] > 0 else -cr
        np.testing.assert_allclose(normals[v], acc / np.linalg.norm(acc), atol=EXACT)
    np.testing.assert_allclose(normals[4], [0, 1, 0], atol=EXACT)


# ---------------------------------------------------------------- shading normal, ao

@pytest.mark.parametrize("flip_green", [False, True])
@pytest.mark.parametrize("displace", [False, True])
def test_constant_normal_map_tbn(flip_green, displace):
    rng = np.random.default_rng(4)
    nmap = np.tile([0.8, 0.3, 0.7], (3, 5, 1))  # n_t = normalize(.6, -.4, .4)
    maps = {"normal": nmap, "flip_green": flip_green, "height": rng.random((6, 6, 1))}
    cam = {"eye": [0.4, 1.6, 1.8], "target": [0, 0, 0]}
    res = ref.reference_render({"grid": 6, "displace": displace, "normal": "map"}, maps, cam, 16, 16)
    # world = n_t.x T + n_t.y B + n_t.z N with T = +x, B = -z, N = +y.
    g = 0.4 if flip_green else -0.4
    expected = np.array([0.6, 0.4, -g]) / np.linalg.norm([0.6, 0.4, 0.4])
    m = res["mask"]
    np.testing.assert_allclose(res["normal"][m], np.broadcast_to(expected, res["normal"][m].shape), atol=EXACT)


def test_neutral_normal_map_equals_none_and_flat_mode():
    rng = np.random.default_rng(5)
    maps = {"height": rng.random((7, 5, 1)), "albedo": rng.random((4, 9, 3))}
    cam = {"eye": [0.4, 1.6, 1.8], "target": [0, 0, 0]}
    a = ref.reference_render({"grid": 6}, maps, cam, 12, 12)
    b = ref.reference_render({"grid": 6}, {**maps, "normal": np.tile([0.5, 0.5, 1.0], (3, 3, 1))}, cam, 12, 12)
    c = ref.reference_render({"grid": 6, "normal": "flat"}, maps, cam, 12, 12)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], atol=EXACT)
        np.testing.assert_allclose(a[k], c[k], atol=EXACT)
    geo = ref.reference_render({"grid": 6, "normal": "geometry"}, maps, cam, 12, 12)
    assert np.abs(geo["normal"] - a["normal"]).max() > 0.05  # the displaced surface tilts


def test_ao_map_and_switch():
    rng = np.random.default_rng(6)
    albedo, ao = rng.random((12, 12, 3)), rng.random((12, 12, 1))
    on = ref.reference_render({"grid": 2, **UNLIT}, {"albedo": albedo, "ao": ao}, TOP, 12, 12)
    np.testing.assert_allclose(on["rgb"], albedo * ao, atol=EXACT)
    off = ref.reference_render({"grid": 2, "ao": False, **UNLIT}, {"albedo": albedo, "ao": ao}, TOP, 12, 12)
    np.testing.assert_allclose(off["rgb"], albedo, atol=EXACT)


# ---------------------------------------------------------------- Phong by hand

def phong_by_hand(p, n, eye, light, color, ka, kd, ks, e, c, ao):
    def sub(a, b): return [a[i] - b[i] for i in range(3)]
    def dot(a, b): return sum(a[i] * b[i] for i in range(3))
    def unit(a): return [x / math.sqrt(dot(a, a)) for x in a]
    ul, v = unit(sub(light, p)), unit(sub(eye, p))
    ndl = dot(n, ul)
    r = [2 * ndl * n[i] - ul[i] for i in range(3)]
    i_a = ka * ao
    i_d = kd * min(max(ndl, 0.0), 1.0)
    i_s = ks * min(max(dot(r, v), 0.0), 1.0) ** e
    return [min(max((i_a + i_d * color[i]) * c[i] + i_s * color[i], 0.0), 1.0) for i in range(3)]


@pytest.mark.parametrize("light,phong", [
    ([0.3, 1.0, -0.2], {"ka": 0.1, "kd": 0.7, "ks": 0.5, "shininess": 4}),
    ([3.0, -0.05, 0.0], {"ka": 0.1, "kd": 0.7, "ks": 0.5, "shininess": 1}),  # light below: I_s unmasked
    ([0.0, 2.0, 0.0], {}),                                                   # the defaults
    ([0.2, 0.5, 0.1], {"ka": 1.5, "kd": 0.9, "ks": 0.9, "shininess": 2}),     # clamped
])
def test_phong_by_hand(light, phong):
    n = 12
    color = [1.0, 0.5, 0.25]
    albedo = np.tile([0.6, 0.5, 0.4], (3, 3, 1))
    ao = np.full((2, 2, 1), 0.8)
    res = ref.reference_render({"grid": 2, "light": {"position": light, "color": color}, "phong": phong},
                               {"albedo": albedo, "ao": ao}, TOP, n, n)
    k = {"ka": 0.2, "kd": 0.8, "ks": 0.6, "shininess": 256, **phong}
    lit_somewhere = False
    for r, c in [(3, 8), (6, 6), (0, 11), (11, 2)]:
        # Top-down, the pixel centre is at x = 2 (c + .5) / n - 1, z = 2 (r + .5) / n - 1.
        p = [2 * (c + 0.5) / n - 1, 0.0, 2 * (r + 0.5) / n - 1]
        want = phong_by_hand(p, [0, 1, 0], [0, 3, 0], light, color, k["ka"], k["kd"], k["ks"],
                             k["shininess"], [0.6, 0.5, 0.4], 0.8)
        np.testing.assert_allclose(res["rgb"][r, c], want, atol=1e-12)
        lit_somewhere |= max(want) > 0.1
    assert lit_somewhere
    if light[1] < 0:  # n . u_L < 0 everywhere, yet the highlight is there
        assert res["rgb"][6, 9].max() > 0.1 * 0.8 * 0.6 + 0.01


def test_shininess_zero_gives_ks():
    res = ref.reference_render({"grid": 2, "phong": {"ka": 0, "kd": 0, "ks": 0.3, "shininess": 0},
                                "light": {"position": [5, -1, 0], "color": [1, 0.5, 0.2]}},
                               {"albedo": np.zeros((2, 2, 3))}, TOP, 6, 6)
    np.testing.assert_allclose(res["rgb"], np.broadcast_to([0.3, 0.15, 0.06], (6, 6, 3)), atol=EXACT)


# ---------------------------------------------------------------- parallax

PARALLAX = ["offset", "offset_limited", "steep", "occlusion", "relief"]


@pytest.mark.parametrize("mode", PARALLAX)
def test_parallax_vanishes_looking_straight_down(mode):
    rng = np.random.default_rng(7)
    maps = {"height": rng.random((9, 11, 1))}
    settings = {"grid": 2, "parallax": {"mode": mode, "layers": 16, "discard": False}}
    # The centre pixel of an odd image looks straight down: v_t.xy = 0.
    res = ref.reference_render(settings, maps, {**TOP, "fov_y": 45}, 9, 9)
    np.testing.assert_allclose(res["uv"][4, 4], [0.5, 0.5], atol=EXACT)
    # From far (inside far = 100) with a narrow field every ray is nearly vertical:
    # |v_t.xy / v_t.z| <= sqrt(2) / 90, so |uv' - uv| <= 0.2 * sqrt(2) / 180.
    far = {"eye": [0, 90, 0], "target": [0, 0, 0], "up": [0, 0, -1],
           "fov_y": math.degrees(2 * math.atan(1 / 90))}
    res = ref.reference_render(settings, maps, far, 8, 8)
    assert res["mask"].all()
    base = ref.uv_of_xz(res["position"][..., 0], res["position"][..., 2])
    assert np.abs(res["uv"] - base).max() <= 0.2 * math.sqrt(2) / 180


@pytest.mark.parametrize("mode", PARALLAX)
def test_parallax_constant_height_analytic(mode):
    c, s, n = 0.37, 0.25, 10
    cam = {"eye": [0.8, 1.1, 1.6], "target": [0, 0, 0], "fov_y": 50}
    settings = {"grid": 3, "height_scale": s, "parallax": {"mode": mode, "layers": n, "discard": False}}
    res = ref.reference_render(settings, {"height": np.full((3, 3, 1), c)}, cam, 16, 12)
    m = res["mask"]
    mask, p, _ = analytic_plane_hits(cam, 16, 12)
    np.testing.assert_array_equal(m, mask)
    v = np.array(cam["eye"]) - p[m]
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    vt = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)  # (v.T, v.B, v.N)
    uv = np.stack([(p[m][:, 0] + 1) / 2, (1 - p[m][:, 2]) / 2], axis=1)
    shift = vt[:, :2] / (2 * vt[:, 2:])
    tol = 1e-10
    if mode == "offset_limited":
        want = uv + s * c * vt[:, :2] / 2
    elif mode == "steep":
        # first k with s (1 - k / n) <= s c: k = 7 (n (1 - c) = 6.3), H = 0.3 s.
        want = uv + 0.3 * s * shift
    else:
        want = uv + s * c * shift  # offset, and the exact crossing of a flat relief
        if mode == "relief":
            tol = (s / n) / 2 ** 9 * np.abs(shift).max() + 1e-12  # half the last interval
    np.testing.assert_allclose(res["uv"][m], want, atol=tol)


def test_relief_lands_within_a_texel_of_the_exact_hit():
    size = 32
    y, x = np.meshgrid((np.arange(size) + 0.5) / size, (np.arange(size) + 0.5) / size, indexing="ij")
    bump = np.exp(-((x - 0.5) ** 2 + (y - 0.55) ** 2) / (2 * 0.15 ** 2))[..., None]
    cam = {"eye": [1.2, 1.0, 1.5], "target": [0, 0, 0]}
    s = 0.2
    res = ref.reference_render({"grid": 2, "height_scale": s, "parallax": {"mode": "relief", "discard": False}},
                               {"height": bump}, cam, 14, 14)
    m = res["mask"]
    errs = []
    for pos, uv in zip(res["position"][m][::2], res["uv"][m][::2]):
        truth = ref.brute_force_heightfield_hit(bump, s, cam["eye"], pos, steps=4000)
        errs.append(np.abs(uv - truth).max())
    assert max(errs) < 1 / size  # within a texel
    assert np.median(errs) < 0.05 / size


def test_brute_force_hit_analytic():
    eye, base = [0.9, 1.3, 1.1], [-0.3, 0.0, 0.2]
    buv = np.array([(base[0] + 1) / 2, (1 - base[2]) / 2])
    euv = np.array([(eye[0] + 1) / 2, (1 - eye[2]) / 2])
    d = (euv - buv) / eye[1]  # uv per unit height along the ray
    s = 0.3
    got = ref.brute_force_heightfield_hit(np.full((4, 4, 1), 0.6), s, eye, base)
    np.testing.assert_allclose(got, buv + 0.6 * s * d, atol=1e-12)
    # A ramp h = u (interior): H = s (u0 + H d_u) gives H = s u0 / (1 - s d_u).
    got = ref.brute_force_heightfield_hit(ramp_height(64), s, eye, base)
    H = s * buv[0] / (1 - s * d[0])
    np.testing.assert_allclose(got, buv + H * d, atol=1e-12)


@pytest.mark.parametrize("mode", ["offset", "relief"])
def test_discard_removes_exactly_the_pixels_leaving_the_square(mode):
    s = 0.4
    cam = {"eye": [0.9, 0.8, 1.4], "target": [0, 0, 0], "fov_y": 55}
    maps = {"height": np.ones((2, 3, 1)), "albedo": np.full((2, 2, 3), 0.7)}
    settings = {"grid": 2, "height_scale": s, "background": [0.2, 0.3, 0.4],
                "parallax": {"mode": mode, "layers": 8, "discard": True}}
    res = ref.reference_render(settings, maps, cam, 24, 18)
    base_mask, p, _ = analytic_plane_hits(cam, 24, 18)
    v = np.array(cam["eye"]) - p
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    # h = 1: every mode returns uv + s v_t.xy / (2 v_t.z) (a hit at the top layer).
    u2 = (p[..., 0] + 1) / 2 + s * v[..., 0] / (2 * v[..., 1])
    v2 = (1 - p[..., 2]) / 2 + s * -v[..., 2] / (2 * v[..., 1])
    inside = (u2 >= 0) & (u2 <= 1) & (v2 >= 0) & (v2 <= 1)
    expected = base_mask & inside
    assert 10 < expected.sum() < base_mask.sum()
    np.testing.assert_array_equal(res["mask"], expected)
    np.testing.assert_allclose(res["uv"][expected], np.stack([u2, v2], -1)[expected], atol=1e-10)
    assert_background(res, [0.2, 0.3, 0.4])
    kept = ref.reference_render({**settings, "parallax": {"mode": mode, "layers": 8, "discard": False}},
                                maps, cam, 24, 18)
    np.testing.assert_array_equal(kept["mask"], base_mask)


def test_flat_height_gives_no_parallax():
    cam = {"eye": [0.8, 1.1, 1.6], "target": [0, 0, 0]}
    plain = ref.reference_render({"grid": 3, "displace": False}, {}, cam, 10, 10)
    for mode in PARALLAX:
        res = ref.reference_render({"grid": 3, "parallax": {"mode": mode}}, {"height": np.zeros((3, 3))}, cam, 10, 10)
        # relief returns the midpoint of its last bisection interval, which for a
        # flat relief is [0, s / n / 2^8] above the base: uv' is off by at most
        # (s / n / 2^9) |v_t.xy / (2 v_t.z)| (< 0.2 / 32 / 512 * 3 here), a 1e-4 px
        # shift that the shading then sees as ~1e-5.
        tol = 0.2 / 32 / 2 ** 9 * 3 if mode == "relief" else EXACT
        for k in plain:
            np.testing.assert_allclose(res[k], plain[k], atol=tol, err_msg=f"{mode} {k}")


# ---------------------------------------------------------------- settings and helpers

def test_settings_defaults_and_errors():
    assert ref.resolve_settings({})["displace"] is True
    assert ref.resolve_settings({"parallax": {"mode": "steep"}})["displace"] is False
    with pytest.raises(ValueError, match="exclude"):
        ref.resolve_settings({"displace": True, "parallax": {"mode": "offset"}})
    with pytest.raises(ValueError, match="unknown"):
        ref.resolve_settings({"gird": 3})
    with pytest.raises(ValueError, match="parallax.mode"):
        ref.resolve_settings({"parallax": {"mode": "pom"}})


def test_write_failure_images():
    a = np.random.default_rng(8).random((5, 6, 3))
    folder = ref.write_failure_images("unit test/rgb", a, a * 0.5)
    for suffix in ("actual", "expected", "absdiff", "absdiff_scaled"):
        assert os.path.isfile(os.path.join(folder, f"unit_test_rgb_{suffix}.png"))
    ref.write_failure_images("depth", np.full((4, 4), 3.0), np.full((4, 4), 2.5))
