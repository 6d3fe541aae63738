"""texrelief.render against an independent OpenGL 3.3 renderer (benchmarks/gl_reference.py).

This is the check the customer runs with their own OpenGL implementation of
SCENE.md: on every scene the masks agree on >= 99.5% of the pixels and, over the
pixels both draw, rgb PSNR >= 40 dB. Skipped where moderngl or a headless EGL
context (e.g. Mesa llvmpipe) is not available, as on CI.

Scenes: every normal mode, every parallax mode, displaced grids of 100 and 30,
random smooth maps of non-power-of-two, different sizes (albedo 37x53, height
64x48, normal 50x50, ao 29x31), the stones preset, three cameras each (two
oblique, one low and rolled), 128x96 images.

Known, expected differences (not texrelief errors): the GL rasterizer snaps vertices
to 1/256 pixel (llvmpipe; GPUs do the same), so on displaced grids a pixel centre
lying within about 1/256 pixel of a silhouette edge can be covered by the other
surface (a few pixels per 10^4, PSNR ~50-60 dB); on flat scenes agreement is ~90-110 dB.
"""
import os
import sys

import numpy as np
import pytest
import torch

import texrelief as T

moderngl = pytest.importorskip("moderngl", exc_type=ImportError)
pytestmark = pytest.mark.slow
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import gl_reference as G  # noqa: E402

W, H = 128, 96
MASK_AGREEMENT = 0.995
PSNR_DB = 40.0

CAMERAS = [
    {"eye": (1.8, 1.3, 2.1), "target": (0.2, 0.0, -0.1), "up": (0, 1, 0), "fov_y": 50.0},    # oblique
    {"eye": (-2.4, 0.9, -1.1), "target": (0.0, 0.05, 0.1), "up": (0, 1, 0), "fov_y": 42.0},  # low, from behind
    {"eye": (0.6, 2.6, 0.9), "target": (0.0, 0.0, 0.0), "up": (0.3, 0, -1), "fov_y": 38.0},  # steep, rolled
]


def cameras(width=W, height=H):
    return T.Cameras.look_at([c["eye"] for c in CAMERAS], [c["target"] for c in CAMERAS],
                             [c["up"] for c in CAMERAS], [c["fov_y"] for c in CAMERAS], width, height)


def smooth_noise(rng, h, w, c, sigma):
    """Periodic smooth noise (h, w, c) in [0, 1]: white noise low-passed by a Gaussian of
    ``sigma`` texels in the Fourier domain, then stretched to [0, 1] per channel."""
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    g = np.exp(-2 * (np.pi * sigma) ** 2 * (fx ** 2 + fy ** 2))
    out = np.empty((h, w, c))
    for k in range(c):
        n = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((h, w))) * g))
        out[..., k] = (n - n.min()) / (n.max() - n.min())
    return out


def random_material(seed=0, flip_green=False):
    rng = np.random.default_rng(seed)
    albedo = 0.15 + 0.85 * smooth_noise(rng, 37, 53, 3, 2.0)
    height = smooth_noise(rng, 64, 48, 1, 3.0)[..., 0]
    g = smooth_noise(rng, 50, 50, 2, 2.5) - 0.5
    n = np.concatenate([1.2 * g, np.ones((50, 50, 1))], 2)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    normal = (n + 1) / 2
    ao = 0.3 + 0.7 * smooth_noise(rng, 29, 31, 1, 2.0)[..., 0]

    def t(a):
        a = np.asarray(a, np.float32)
        return torch.from_numpy(a[None] if a.ndim == 2 else np.transpose(a, (2, 0, 1)).copy())
    return T.Material.from_tensors(albedo=t(albedo), height=t(height), normal=t(normal), ao=t(ao),
                                   name=f"random{seed}", flip_green=flip_green)


def scene(name):
    """The scenes of the check, by name."""
    rnd = random_material(1)
    P = T.Parallax
    scenes = {
        "displaced100-map-ao": lambda: T.Scene(material=rnd, grid=100),
        "displaced30-map-ao": lambda: T.Scene(material=rnd, grid=30),
        "displaced100-geometry": lambda: T.Scene(material=rnd, grid=100, normal="geometry"),
        "displaced30-geometry-noao": lambda: T.Scene(material=rnd, grid=30, normal="geometry", ao=False),
        "displaced100-flat": lambda: T.Scene(material=rnd, grid=100, normal="flat"),
        "displaced30-map-flipgreen-s0.35": lambda: T.Scene(material=random_material(2, flip_green=True), grid=30,
                                                             height_scale=0.35),
        "flat-map-colored-light-e16": lambda: T.Scene(
            material=rnd, displace=False, lights=(T.Light(position=(0.7, 1.6, -0.4), color=(1.0, 0.8, 0.6)),),
            phong=T.Phong(ka=0.15, kd=0.7, ks=0.5, shininess=16.0)),
        "flat-geometry-shininess0": lambda: T.Scene(material=rnd, displace=False, normal="geometry",
                                                    phong=T.Phong(ks=0.1, shininess=0.0)),
        "offset": lambda: T.Scene(material=rnd, parallax=P(mode="offset")),
        "offset_limited": lambda: T.Scene(material=rnd, parallax=P(mode="offset_limited")),
        "steep-16": lambda: T.Scene(material=rnd, parallax=P(mode="steep", layers=16)),
        "occlusion-32": lambda: T.Scene(material=rnd, parallax=P(mode="occlusion", layers=32)),
        "relief-32": lambda: T.Scene(material=rnd, parallax=P(mode="relief", layers=32)),
        "relief-8-nodiscard-s0.3": lambda: T.Scene(material=rnd, height_scale=0.3,
                                                   parallax=P(mode="relief", layers=8, discard=False)),
        "occlusion-flat-normal": lambda: T.Scene(material=rnd, normal="flat", parallax=P(mode="occlusion", layers=24)),
        "stones-default": lambda: T.Scene(material=T.Material.preset("stones")),
        "stones-relief": lambda: T.Scene(material=T.Material.preset("stones"), parallax=P(mode="relief")),
    }
    return scenes[name]()


SCENES = ["displaced100-map-ao", "displaced30-map-ao", "displaced100-geometry", "displaced30-geometry-noao",
          "displaced100-flat", "displaced30-map-flipgreen-s0.35", "flat-map-colored-light-e16",
          "flat-geometry-shininess0", "offset", "offset_limited", "steep-16", "occlusion-32", "relief-32",
          "relief-8-nodiscard-s0.3", "occlusion-flat-normal", "stones-default", "stones-relief"]


@pytest.fixture(scope="module")
def gl():
    try:
        r = G.GLRenderer(W, H)
    except Exception as e:  # no EGL / no GL 3.3 here
        pytest.skip(f"no headless OpenGL 3.3 context: {type(e).__name__}: {e}")
    yield r
    r.release()


def agreement(gl_out: dict, tr_out: dict) -> dict:
    """The customer's numbers: mask agreement, and over pixels both draw rgb PSNR and max error."""
    both = gl_out["mask"] & tr_out["mask"]
    a, b = gl_out["rgb"][both].astype(np.float64), tr_out["rgb"][both].astype(np.float64)
    return {"mask_agreement": float((gl_out["mask"] == tr_out["mask"]).mean()), "drawn": int(both.sum()),
            "psnr": G.psnr(a, b), "max_abs": float(np.abs(a - b).max()) if a.size else 0.0}


@pytest.mark.parametrize("name", SCENES)
def test_agrees_with_opengl(gl, name):
    sc = scene(name)
    cams = cameras()
    maps, settings, views = G.from_texrelief(sc, cams)
    ours = G.texrelief_buffers(T.render(sc, cams))
    theirs = gl.render(maps, settings, views)
    m = agreement(theirs, ours)
    print(f"\n{name}: mask agreement {100 * m['mask_agreement']:.3f}%  PSNR {m['psnr']:.2f} dB  "
          f"max |drgb| {m['max_abs']:.4f}  ({m['drawn']} pixels)")
    assert m["drawn"] > 0.1 * len(cams) * W * H, f"{name}: too little drawn to compare"
    assert m["mask_agreement"] >= MASK_AGREEMENT, f"{name}: masks agree on {100 * m['mask_agreement']:.3f}% only"
    assert m["psnr"] >= PSNR_DB, f"{name}: rgb PSNR {m['psnr']:.2f} dB over the pixels both draw"
