"""texrelief.render against the numpy ray-casting reference (tests/reference.py).

Both renderers follow SCENE.md; the reference was written from the page alone
and is itself checked against analytic truth in tests/test_reference.py. Each
scene is a small batch of 3 cameras (one front, two oblique), displaced grids
of 8-12 quads, maps of different, non-power-of-two sizes, every normal mode
and every parallax mode. The maps are rounded to float32 once and given to
both renderers, so the two see the same inputs.

On failure the actual / expected / difference images are written by
``reference.write_failure_images`` and the folder is named in the message.
"""
import math
import os
import sys

import numpy as np
import pytest
import torch

import texrelief

sys.path.insert(0, os.path.dirname(__file__))
import reference as ref  # noqa: E402

W, H = 40, 32  # not square, so that aspect mistakes show

CAMERAS = [
    {"eye": [0.0, 1.5, 2.0], "target": [0.0, 0.0, 0.0]},                         # SCENE.md's default
    {"eye": [1.7, 0.6, -1.2], "target": [0.1, 0.0, 0.1], "fov_y": 50},           # low, from behind
    {"eye": [-0.9, 2.2, 0.4], "target": [0.0, 0.0, 0.0], "up": [0, 0, -1], "fov_y": 40},  # steep, rolled
]


def _maps(seed, sizes, height_channels=1, flip_green=False):
    """Random maps in [0, 1] of the given (H, W) sizes, rounded to float32."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (h, w) in sizes.items():
        c = {"albedo": 3, "height": height_channels, "normal": 3, "ao": 1, "gray": 1}[name]
        a = rng.random((h, w, c))
        if name == "normal":  # keep tangent normals well away from the zero vector
            a = a * np.array([0.6, 0.6, 0.4]) + np.array([0.2, 0.2, 0.6])
        out["albedo" if name == "gray" else name] = a.astype(np.float32).astype(np.float64)
    if flip_green:
        out["flip_green"] = True
    return out


SCENES = {
    "displaced_map": (
        {"grid": 10, "normal": "map", "image": {"background": [0.1, 0.2, 0.3]}},
        _maps(1, {"albedo": (13, 17), "height": (9, 11), "normal": (12, 10), "ao": (7, 5)})),
    "displaced_geometry": (
        {"grid": 12, "normal": "geometry", "height_scale": 0.3,
         "light": {"position": [0.5, 1.5, 0.8], "color": [1.0, 0.8, 0.6]},
         "phong": {"ka": 0.3, "kd": 0.6, "ks": 0.4, "shininess": 32}},
        _maps(2, {"gray": (6, 9), "height": (5, 7)})),
    "displaced_flat_no_ao": (
        {"grid": 8, "normal": "flat", "ao": False, "height_scale": 0.25},
        _maps(3, {"albedo": (10, 10), "height": (11, 6), "ao": (3, 3)}, height_channels=3)),
    "offset": (
        {"grid": 8, "normal": "map", "parallax": {"mode": "offset"}},
        _maps(4, {"albedo": (15, 9), "height": (7, 7), "normal": (9, 13)}, flip_green=True)),
    "offset_limited_shininess0": (
        {"grid": 9, "normal": "map", "parallax": {"mode": "offset_limited", "discard": False},
         "phong": {"ks": 0.2, "shininess": 0}},
        _maps(5, {"albedo": (12, 7), "height": (10, 14), "normal": (6, 6), "ao": (9, 5)})),
    "steep_light_below": (
        # The light is below the surface: n . u_L < 0 everywhere, so only the
        # (unmasked) specular term lights the view from the -x side.
        {"grid": 8, "normal": "geometry", "parallax": {"mode": "steep", "layers": 16},
         "light": {"position": [2.5, -0.1, 0.3], "color": [1.0, 0.9, 0.8]},
         "phong": {"ks": 0.8, "shininess": 2}},
        _maps(6, {"albedo": (11, 11), "height": (6, 10)})),
    "occlusion": (
        {"grid": 10, "normal": "map", "height_scale": 0.15, "parallax": {"mode": "occlusion", "layers": 24},
         "light": {"position": [-1.0, 1.0, 1.0], "color": [0.9, 1.0, 0.7]}},
        _maps(7, {"albedo": (9, 12), "height": (12, 9), "normal": (10, 7), "ao": (5, 8)})),
    "relief": (
        {"grid": 11, "normal": "map", "parallax": {"mode": "relief", "discard": True}},
        _maps(8, {"albedo": (14, 10), "height": (13, 11), "normal": (7, 9)})),
}

# Per-buffer tolerances over the pixels both renderers draw, for the float32
# renderer (the reference is float64): absolute tolerances, met by 99.5% of
# the pixels, the mean error below a quarter of it. Measured (CPU): the 99.5th
# percentiles are at least 6x below each bound, the means 100x.
#  - depth: float32 eps (6e-8) times depths of ~3 times the conditioning of the
#    perspective division gives ~1e-5.
#  - position, uv: ~1e-6 from the rasterizer; relief's bisection in float32
#    moves uv' by up to ~4e-5 (1/250 of a texel of these maps).
#  - normal: geometry normals ~1e-6; map normals follow uv' times the normal
#    map's slope (~2 per texel) -> ~2e-4 where relief moves uv'.
# Not all pixels: steep's layer choice and the occlusion of one displaced ridge
# by another are discontinuous, so a pixel centre within float32 round-off of
# such a boundary may rightly pick the other side (a different value, not a
# small error); 0.5% of the pixels may do so.
TOLERANCES_F32 = {"depth": 1e-4, "position": 1e-4, "uv": 1e-4, "normal": 1e-3}
# In float64 the two renderers evaluate the same equations: measured max errors
# are ~1e-13 (normals 1e-12); 1e-9 leaves room for the conditioning of the
# parallax search and of the division by v_t.z at grazing angles.
TOLERANCES_F64 = {"depth": 1e-9, "position": 1e-9, "uv": 1e-9, "normal": 1e-9}
FRACTION = 0.995
MIN_PSNR = 40.0  # dB over the pixels both draw (SCENE.md colours are in [0, 1])


@pytest.fixture
def device(request):
    try:
        return torch.device(request.config.getoption("--device"))
    except ValueError:
        return torch.device("cpu")


_REFERENCE_CACHE = {}


def reference_views(name):
    """The reference buffers of every camera of scene ``name`` (computed once)."""
    if name not in _REFERENCE_CACHE:
        settings, maps = SCENES[name]
        _REFERENCE_CACHE[name] = [ref.reference_render(settings, maps, cam, W, H) for cam in CAMERAS]
    return _REFERENCE_CACHE[name]


def texrelief_render(settings, maps, cameras, width, height, device, dtype):
    """Render with texrelief; buffers as numpy, channels last, one dict per view."""
    tensors = {k: torch.from_numpy(v).permute(2, 0, 1) for k, v in maps.items() if k != "flip_green"}
    material = texrelief.Material.from_tensors(**tensors, flip_green=maps.get("flip_green", False),
                                               device=device, dtype=dtype)
    image = {"width": width, "height": height, **settings.get("image", {})}
    scene, cams = texrelief.scene_from_dict({**settings, "image": image, "cameras": cameras},
                                            material=material, device=device, dtype=dtype)
    res = texrelief.render(scene, cams)

    def hwc(t):
        t = t.detach().cpu().double()
        return (t.permute(0, 2, 3, 1) if t.dim() == 4 else t).numpy()

    out = {k: hwc(getattr(res, k)) for k in ("rgb", "depth", "position", "normal", "uv")}
    out["mask"] = res.mask.detach().cpu().numpy()
    return [{k: v[b] for k, v in out.items()} for b in range(len(cameras))]


def _fail(label, actual, expected, message):
    folder = ref.write_failure_images(label, actual, expected)
    pytest.fail(f"{label}: {message} (images in {folder})")


def compare_view(label, got, want, tolerances, background):
    """The checks of one view: mask, background, PSNR, per-buffer closeness."""
    agree = np.mean(got["mask"] == want["mask"])
    if agree < FRACTION:
        _fail(f"{label}_mask", got["mask"], want["mask"],
              f"masks agree on {agree:.2%} of the pixels (< {FRACTION:.1%}); "
              f"texrelief only: {int((got['mask'] & ~want['mask']).sum())}, "
              f"reference only: {int((~got['mask'] & want['mask']).sum())}")
    both = got["mask"] & want["mask"]
    assert both.sum() > 0.1 * both.size, f"{label}: too few pixels drawn to compare"
    off = ~got["mask"]
    if off.any():
        np.testing.assert_allclose(got["rgb"][off], np.broadcast_to(background, got["rgb"][off].shape), atol=1e-6,
                                   err_msg=f"{label}: rgb where nothing is drawn is not the background")
        for k in ("depth", "position", "normal", "uv"):
            assert np.all(got[k][off] == 0), f"{label}: {k} is not 0 where nothing is drawn"
    mse = np.mean((got["rgb"][both] - want["rgb"][both]) ** 2)
    psnr = math.inf if mse == 0 else 10 * math.log10(1.0 / mse)
    if psnr < MIN_PSNR:
        _fail(f"{label}_rgb", got["rgb"] * both[..., None], want["rgb"] * both[..., None],
              f"rgb PSNR {psnr:.1f} dB < {MIN_PSNR} dB over the pixels both draw")
    for k, tol in tolerances.items():
        err = np.abs(got[k] - want[k])
        err = err.max(-1) if err.ndim == 3 else err
        err = err[both]
        within = np.mean(err <= tol)
        # The mean is bounded too, so that many small errors cannot hide under the fraction.
        if within < FRACTION or err.mean() > tol / 4:
            mask3 = both if got[k].ndim == 2 else both[..., None]
            _fail(f"{label}_{k}", got[k] * mask3, want[k] * mask3,
                  f"{k}: {within:.2%} of the pixels within {tol:g} (need {FRACTION:.1%}), "
                  f"mean error {err.mean():.2e}, max {err.max():.2e}")


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("name", list(SCENES))
def test_render_matches_reference(name, dtype, device):
    settings, maps = SCENES[name]
    got = texrelief_render(settings, maps, CAMERAS, W, H, device, dtype)
    tolerances = TOLERANCES_F32 if dtype == torch.float32 else TOLERANCES_F64
    background = settings.get("image", {}).get("background", [0.0, 0.0, 0.0])
    for b, want in enumerate(reference_views(name)):
        compare_view(f"{name}_{str(dtype)[6:]}_cam{b}", got[b], want, tolerances, background)


@pytest.mark.parametrize("displace", [False, True])
@pytest.mark.parametrize("size", [(32, 32), (40, 32), (33, 33)])
def test_no_holes_on_shared_edges(size, displace, device):
    """Looking straight down, rows of pixel centres lie exactly on the quads'
    diagonals (the line x + z = 0 through the eye's foot). OpenGL draws each such
    pixel exactly once; the reference (inclusive edges) draws it; so must texrelief:
    the masks must be equal, not 99.5% equal."""
    width, height = size
    cam = {"eye": [0, 3, 0], "target": [0, 0, 0], "up": [0, 0, -1]}
    maps = _maps(9, {"height": (9, 11)})
    settings = {"grid": 10, "displace": displace}
    got = texrelief_render(settings, maps, [cam], width, height, device, torch.float32)[0]
    want = ref.reference_render(settings, maps, cam, width, height)
    holes = want["mask"] & ~got["mask"]
    extra = got["mask"] & ~want["mask"]
    if holes.any() or extra.any():
        _fail(f"holes_{width}x{height}_displace{displace}", got["mask"], want["mask"],
              f"{int(holes.sum())} pixels not drawn by texrelief (e.g. {np.argwhere(holes)[:4].tolist()}), "
              f"{int(extra.sum())} drawn by texrelief only")
