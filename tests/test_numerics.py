"""Numerical edge cases (issue part 5): no NaN or Inf in any output buffer.

Grazing views (elevation 0 up to 1 degree), the eye exactly in the surface's plane (rolled, so that
pixel centres lie on the edge-on surface's line), the camera just above the surface
(and inside the relief), the camera below it, fov near 0 and near 180, height
scale 0 and very large, shininess 0, 1 and 10000 (Phong and Blinn): each case
renders with every parallax mode (discard on and off), with and without
displacement, and with every shading normal, and every buffer is scanned
(rgb, mask, depth, position, normal, uv, albedo, ao, coverage, the raw G-buffer
and the buffers.npz arrays). The material is built to be hostile: plateaus at
h = 0 and h = 1 with a cliff, black albedo texels, ao 0, and tangent normals
that lie in the surface, point under it, or are degenerate (rgb 0.5 -> 0).

Values a scene file may give that are far beyond any useful scene (height_scale
1e300, Phong constants or light colours of 1e30, a light at 1e300, ...) must be
refused with a message naming the key, or render finite images: never NaN or a
traceback.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import texrelief
from texrelief import Material, TexreliefError, render

MODES = ("none", "offset", "offset_limited", "steep", "occlusion", "relief")
NORMALS = ("flat", "geometry", "map")


def hostile_material() -> Material:
    h = torch.zeros(8, 8)
    h[:, 4:] = 1.0  # a cliff from 0 to 1 between two plateaus
    h[2, :] = torch.linspace(0, 1, 8)
    albedo = torch.ones(3, 5, 6)
    albedo[:, :2, :3] = 0.0  # black: 0 * a huge term must not give NaN
    albedo[1, 3, :] = 0.0
    normal = torch.tensor([[1.0, 0.5, 0.5], [0.0, 0.5, 0.5], [0.5, 1.0, 0.5], [0.5, 0.0, 0.5],  # in the surface
                           [0.5, 0.5, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.5],  # under it, degenerate
                           [0.5, 0.5, 1.0], [0.9, 0.1, 0.6], [0.5, 0.5, 1.0], [0.2, 0.8, 0.9],
                           [0.5, 0.5, 1.0], [1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.5, 0.5, 1.0]]).T.reshape(3, 4, 4)
    ao = torch.tensor([[0.0, 1.0, 0.5], [1.0, 0.0, 1.0], [0.2, 1.0, 0.0]])
    return Material.from_tensors(albedo=albedo, height=h, normal=normal, ao=ao, name="hostile")


MAT = hostile_material()


def elev(deg: float, dist: float = 2.0, az: float = 0.0, target=(0.0, 0.0, 0.0)) -> dict:
    e, a = math.radians(deg), math.radians(az)
    eye = [target[0] + dist * math.cos(e) * math.sin(a), target[1] + dist * math.sin(e),
           target[2] + dist * math.cos(e) * math.cos(a)]
    return {"eye": eye, "target": list(target)}


DOWN = {"eye": [0.0, 3.0, 0.0], "up": [0.0, 0.0, -1.0]}
UP_VIEW = {"eye": [0.0, -3.0, 0.0], "up": [0.0, 0.0, -1.0]}

CASES = {
    "grazing": [elev(0.0), elev(1e-6), elev(1e-3), elev(0.01, az=37.0), elev(0.1, az=90.0), elev(1.0, az=45.0),
                elev(0.0, 0.5, 180.0), elev(0.01, 6.0, 10.0)],
    "just_above": [{"eye": [0.1, 1e-6, 0.2], "target": [0.5, 0.0, -0.5]},
                   {"eye": [-0.3, 1e-3, 0.9], "target": [0.2, 0.0, -0.9]},
                   {"eye": [0.0, 0.0101, 0.0], "up": [0.0, 0.0, -1.0]},  # just beyond the near plane
                   {"eye": [0.2, 1e-4, 0.0], "up": [0.0, 0.0, -1.0]},  # the near plane cuts everything
                   {"eye": [0.3, 0.2 + 1e-6, 0.3], "target": [0.3, 0.0, 0.2]},  # just above the highest relief
                   {"eye": [0.3, 0.1, 0.3], "target": [0.3, 0.0, -0.5]},  # inside the relief
                   {"eye": [0.99, 1e-5, -0.99], "target": [1.5, 0.0, -1.5]}],  # over a corner, looking out
    "below": [{"eye": [0.0, -1.5, 2.0]}, UP_VIEW, {"eye": [0.2, -1e-5, 0.2], "target": [0.0, 0.0, -1.0]},
              {"eye": [0.0, -0.0101, 0.0], "up": [0.0, 0.0, 1.0]}, elev(-0.01, az=20.0), elev(-60.0, 1.0)],
    "on_surface": [{"eye": [0.0, 0.0, 0.0], "target": [1.0, 0.0, 0.0], "up": [0.0, 1.0, 1.0], "fov_y": 1e-6},
                   {"eye": [-0.5, 0.0, 0.2], "target": [0.5, 0.0, 0.2], "up": [0.0, 1.0, 0.5], "fov_y": 1e-4},
                   {"eye": [0.3, 0.0, 0.9], "target": [1.3, 0.0, 0.9], "up": [0.0, 1.0, -1.0], "fov_y": 45.0},
                   {"eye": [0.0, 0.0, 0.5], "target": [0.0, 0.0, -1.0]}, {"eye": [0.0, 0.0, 2.0]},
                   {"eye": [0.2, 0.0, 0.1], "target": [0.0, 0.0, -1.0], "up": [1.0, 1.0, 0.0], "fov_y": 90.0}],
    "fov_small": [{"eye": [0.0, 1.5, 2.0], "fov_y": f} for f in (1e-5, 1e-3, 0.01)]
                 + [dict(DOWN, fov_y=1e-4), dict(elev(0.5), fov_y=1e-3)],
    "fov_large": [{"eye": [0.0, 1.5, 2.0], "fov_y": f} for f in (179.0, 179.9, 179.99)]
                 + [{"eye": [0.0, 0.05, 0.0], "target": [0.0, 0.0, -1.0], "fov_y": 179.99}, dict(DOWN, fov_y=179.9),
                    {"eye": [0.0, 0.3, 0.0], "up": [0.0, 0.0, -1.0], "fov_y": 170.0}],
}
GENERAL = [{"eye": [0.0, 1.5, 2.0]}, DOWN, elev(1.0, az=30.0), {"eye": [0.5, -1.0, 1.0]}, elev(0.0, az=60.0)]


def scan(d, res, cams) -> None:
    """Every buffer finite; rgb in [0, 1]; mask == depth > 0; 0 / background where not drawn."""
    for f in ("rgb", "depth", "position", "normal", "uv", "albedo", "ao", "coverage"):
        t = getattr(res, f)
        assert torch.isfinite(t).all(), f"{f} holds NaN / Inf"
    gb = res.gbuffer  # (not kept with anti-aliasing)
    for f in ("depth", "position", "uv", "normal", "bary") if gb is not None else ():
        assert torch.isfinite(getattr(gb, f)).all(), f"gbuffer.{f} holds NaN / Inf"
    for k, a in res.numpy_buffers().items():
        assert np.isfinite(a).all(), f"buffers.npz {k} holds NaN / Inf"
    assert res.rgb.min() >= 0 and res.rgb.max() <= 1
    assert torch.equal(res.mask, res.depth > 0)
    off = ~res.mask
    for f in ("position", "normal", "uv", "albedo"):
        assert (getattr(res, f).permute(0, 2, 3, 1)[off] == 0).all(), f
    assert (res.depth[off] == 0).all() and (res.ao[off] == 0).all()
    bg = torch.tensor(d.get("image", {}).get("background", [0.0, 0.0, 0.0]), dtype=res.rgb.dtype)
    assert torch.allclose(res.rgb.permute(0, 2, 3, 1)[off], bg.expand(int(off.sum()), 3), atol=1e-6)
    if res.mask.any():
        assert (res.normal.permute(0, 2, 3, 1)[res.mask].norm(dim=-1) <= 1 + 1e-4).all()


def combos():
    """(displace, parallax) pairs: every mode, discard on and off, displacement on and off."""
    out = [(True, {"mode": "none"}), (False, {"mode": "none"})]
    for m in MODES[1:]:
        out += [(False, {"mode": m, "layers": 6, "discard": True}), (False, {"mode": m, "layers": 5, "discard": False})]
    return out


def render_all(cams, material=MAT, **over):
    """Render ``cams`` under every combination; returns the results keyed by (displace, mode, discard, normal)."""
    out = {}
    for displace, par in combos():
        for normal in NORMALS:
            d = {"grid": 6, "displace": displace, "normal": normal, "parallax": par, "cameras": cams,
                 "image": {"width": 12, "height": 9}} | over  # odd: a row of pixel centres on the horizon
            scene, c = texrelief.scene_from_dict(d, material=material)
            res = render(scene, c, keep_gbuffer=True)
            scan(d, res, c)
            out[(displace, par["mode"], par.get("discard", True), normal)] = (res, c)
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_edge_cameras_give_finite_buffers(case):
    render_all(CASES[case])


def test_grazing_views_with_antialiasing_and_float64():
    cams = CASES["grazing"][:4]
    for samples in (2, 4):
        d = {"grid": 4, "parallax": {"mode": "relief", "layers": 4, "discard": False}, "cameras": cams,
             "image": {"width": 9, "height": 7, "samples": samples}}
        scene, c = texrelief.scene_from_dict(d, material=MAT)
        scan(d, render(scene, c, keep_gbuffer=True), c)
    d = {"grid": 4, "normal": "geometry", "cameras": CASES["grazing"] + CASES["below"],
         "image": {"width": 9, "height": 7}}
    scene, c = texrelief.scene_from_dict(d, material=MAT.to(dtype=torch.float64), dtype=torch.float64)
    res = render(scene, c, keep_gbuffer=True)
    assert res.rgb.dtype == torch.float64
    scan(d, res, c)


def test_camera_below_sees_the_underside():
    """No back-face culling: from below the surface is drawn, with the flat normal still +y."""
    res, _ = render_all([UP_VIEW, {"eye": [0.0, -1.5, 2.0]}])[(False, "none", True, "flat")]
    assert res.mask.all(1).all(1).any() or res.mask.float().mean() > 0.3
    n = res.normal.permute(0, 2, 3, 1)[res.mask]
    torch.testing.assert_close(n, torch.tensor([0.0, 1.0, 0.0]).expand_as(n))


def test_fov_near_0_sees_only_the_surface_and_near_180_sees_all_of_it():
    small = render_all(CASES["fov_small"][:3])
    for (displace, mode, discard, _), (res, _) in small.items():
        if mode == "none" or not discard:
            assert res.mask.all(), (displace, mode)
    large = render_all(CASES["fov_large"][-1:])
    for (displace, mode, discard, _), (res, _) in large.items():
        m = res.mask[0]
        if mode == "none" and not displace:  # from 0.3 above with fov 170 the whole square is inside the image
            assert m.any() and not m[0].any() and not m[-1].any() and not m[:, 0].any() and not m[:, -1].any()


@pytest.mark.parametrize("hs", [0.0, 1e-6, 5.0, 100.0, 1e4, 1e6])
def test_height_scale_from_0_to_very_large(hs):
    results = render_all(GENERAL, height_scale=hs)
    if hs == 0.0:  # no relief at all: flat geometry, uv' == uv for every mode
        for (displace, mode, discard, normal), (res, c) in results.items():
            m = res.mask
            pos = res.position.permute(0, 2, 3, 1)[m]
            assert (pos[:, 1].abs() <= 1e-5).all()
            uv = res.uv.permute(0, 2, 3, 1)[m]
            torch.testing.assert_close(uv, torch.stack([(pos[:, 0] + 1) / 2, (1 - pos[:, 2]) / 2], -1),
                                       atol=1e-5, rtol=0)


@pytest.mark.parametrize("shininess", [0.0, 1e-3, 1.0, 10000.0, 1e5])
@pytest.mark.parametrize("model", ["phong", "blinn"])
def test_shininess_0_1_and_10000(shininess, model):
    mirror = [{"eye": [1.0, 2.0, 0.0], "target": [0.5, 0.0, 0.0]},  # reflects the light at (0, 2, 0) into the eye
              {"eye": [0.0, 1.5, 2.0]}, elev(0.5, az=10.0)]
    ph = {"ka": 0.1, "kd": 0.7, "ks": 1.0, "shininess": shininess, "model": model}
    results = render_all(mirror, phong=ph, grid=2)
    if shininess == 0.0:  # I_s = K_s = 1 everywhere: every drawn pixel is white
        res, _ = results[(True, "none", True, "map")]
        assert (res.rgb.permute(0, 2, 3, 1)[res.mask] == 1).all()


def test_preset_material_through_every_case():
    cams = [c for v in CASES.values() for c in v[:2]]
    render_all(cams, material=Material.preset("stones", size=16), grid=4)


# ----------------------------------------------------------------------------- absurd but finite numbers

ABSURD = [
    ("height_scale", {"height_scale": 1e10}), ("height_scale", {"height_scale": 1e30}),
    ("height_scale", {"height_scale": 3e38}), ("height_scale", {"height_scale": 1e300}),
    ("phong.ka", {"phong": {"ka": 1e300}}), ("phong.ka", {"phong": {"ka": 3e38, "kd": 3e38}}),
    ("phong.ks", {"phong": {"ks": 1e300}}), ("phong.shininess", {"phong": {"shininess": 1e300}}),
    ("light.color", {"light": {"color": [1e300, 1.0, 1.0]}}),
    ("light", {"phong": {"kd": 1e30}, "light": {"color": [1e30, 1e30, 1e30]}}),
    ("light.position", {"light": {"position": [1e300, 0.0, 0.0]}}),
    ("light.position", {"light": {"position": [1e30, 1e30, 0.0]}}),
    ("lights[0].direction", {"lights": [{"type": "directional", "direction": [1e300, -1.0, 0.0]}]}),
    ("lights[0].direction", {"lights": [{"type": "directional", "direction": [1e-300, -1e-300, 0.0]}]}),
    ("image.background", {"image": {"width": 12, "height": 10, "background": [5.0, -3.0, 0.5]}}),
    ("cameras[0]", {"cameras": [{"eye": [1e300, 1.0, 0.0]}]}),
    ("cameras[0]", {"cameras": [{"eye": [1e30, 1.0, 0.0]}]}),
    ("fov_y", {"cameras": [{"eye": [0.0, 1.0, 1.0], "fov_y": 179.9999999}]}),
    ("fov_y", {"cameras": [{"eye": [0.0, 1.0, 1.0], "fov_y": 1e-300}]}),
]


@pytest.mark.parametrize("key,over", ABSURD, ids=[f"{k}-{i}" for i, (k, _) in enumerate(ABSURD)])
def test_absurd_numbers_are_refused_naming_the_key_or_render_finite(key, over):
    cams = [{"eye": [0.0, 1.5, 2.0]}, DOWN, elev(1.0, az=30.0)]
    for displace, par in combos():
        d = {"grid": 3, "displace": displace, "parallax": par, "cameras": cams,
             "image": {"width": 12, "height": 10}} | over
        try:
            scene, c = texrelief.scene_from_dict(d, material=MAT)
        except TexreliefError as e:
            assert key.lower() in str(e).lower(), f"refused without naming {key!r}: {e}"
            return  # refused: fine, the same for every mode
        scan(d, render(scene, c, keep_gbuffer=True), c)


@pytest.mark.parametrize("filtering,hs,softness", [("trilinear", 0.2, 0.0), ("anisotropic", 1e4, 2.0)])
def test_mipmap_filtering_and_shadows_at_the_edges(filtering, hs, softness):
    """Grazing views make the uv derivatives of mip selection huge; shadow rays start on cliffs and below."""
    cams = (CASES["grazing"][:4] + CASES["below"][:2] + CASES["just_above"][:3] + CASES["fov_small"][:1]
            + CASES["fov_large"][:1])
    render_all(cams, filtering=filtering, height_scale=hs,
               shadows={"enabled": True, "layers": 3, "softness": softness})


@pytest.mark.parametrize("up", [[0.0, 1.0, 1.0], [0.0, 1.0, 0.5], [0.0, 1.0, -1.0], [0.0, 1.0, 1e-3]])
def test_eye_exactly_in_the_surface_plane_draws_nothing_at_the_eye(up):
    """With the eye in the plane y = 0 the flat surface is edge-on: a line across the (rolled) image. Pixel
    centres on that line must not be drawn at depth 0 with position = the eye (mask true, depth 0): OpenGL
    draws nothing for an edge-on triangle, and mask must stay exactly depth > 0."""
    for fov in (1e-6, 1e-4, 0.01, 1.0, 45.0):
        for eye in ([0.0, 0.0, 0.0], [-0.5, 0.0, 0.2], [0.3, 0.0, 0.9]):
            d = {"grid": 3, "height_scale": 0.0, "normal": "flat", "image": {"width": 6, "height": 5},
                 "cameras": [{"eye": eye, "target": [eye[0] + 1.0, 0.0, eye[2]], "up": up, "fov_y": fov}]}
            scene, cams = texrelief.scene_from_dict(d, material=MAT)
            res = render(scene, cams, keep_gbuffer=True)
            assert torch.equal(res.mask, res.depth > 0), (fov, eye, res.depth[res.mask].tolist())
            assert torch.equal(res.gbuffer.mask, res.gbuffer.depth > 0)
            scan(d, res, cams)


@pytest.mark.parametrize("softness", [0.0, 1e-300, 1e-40, 1e-30, 1e-6, 1.0, 1e6])
def test_shadow_softness_from_0_to_tiny_to_huge(softness):
    """A softness that is not 0 but is 0 once in float32 (below ~1e-38) must still give hard shadows,
    not 0 / 0 = NaN."""
    render_all([{"eye": [0.0, 1.5, 2.0]}, DOWN, elev(1.0, az=30.0)], grid=4,
               light={"position": [0.3, 0.05, 0.2]}, shadows={"enabled": True, "layers": 4, "softness": softness})


#: operations whose float32 (and half) precision torch lowers where a script asks it to (TF32 on
#: CUDA: ``torch.set_float32_matmul_precision("high")`` for matrix products, cudnn.allow_tf32 --
#: on by default -- for convolutions; bfloat16 on CPUs with oneDNN's reduced-precision modes)
_REDUCIBLE = {"mm", "bmm", "addmm", "addbmm", "baddbmm", "matmul", "mv", "addmv", "dot", "vdot", "linear",
              "einsum", "tensordot", "convolution", "_convolution", "conv1d", "conv2d", "conv3d",
              "cudnn_convolution", "mkldnn_convolution", "_slow_conv2d_forward", "slow_conv3d_forward"}


def test_no_float32_matrix_product_or_convolution_whose_precision_a_script_can_lower():
    """Materials (derived normal and AO maps), cameras, the grid's and a mesh's rasterization, and
    the shading of every parallax mode with shadows and supersampling: every operation traced, none
    a float32 (or half) matrix product or convolution, which torch runs in TF32 or bfloat16 once a
    script allows it (a training script's ``set_float32_matmul_precision("high")``), moving
    vertices and derived normals by ~1e-3. (In float64 they are exact to that precision anyway.)"""
    from torch.utils._python_dispatch import TorchDispatchMode

    from texrelief import Cameras, Parallax, Scene, Shadows
    from texrelief.raster import rasterize

    seen = []

    class Spy(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = func.overloadpacket.__name__
            if name in _REDUCIBLE:
                dts = {a.dtype for a in args if isinstance(a, torch.Tensor)}
                seen.append((name, sorted(str(d) for d in dts)))
            return func(*args, **(kwargs or {}))

    def lowered():
        return [(n, d) for n, d in seen if any(x in ("torch.float32", "torch.float16", "torch.bfloat16") for x in d)]
    # the spy sees a float32 matrix product (so that the assertions below can fail)
    with Spy():
        torch.ones(2, 3) @ torch.ones(3, 2)
    assert lowered() == [("mm", ["torch.float32"])]
    seen.clear()
    with Spy():
        stones = Material.preset("stones", size=64)  # (normal and AO maps derived from the heights)
        derived = Material.from_tensors(albedo=stones.albedo, height=stones.height).derive()
        cams = Cameras.orbit(2, width=24, height=20)
        for mode in ("none", "occlusion", "relief"):
            scene = Scene(material=derived, grid=8, parallax=Parallax(mode=mode, layers=8), samples=2,
                          shadows=Shadows(enabled=True))
            render(scene, cams)
        verts = torch.tensor([[-1.0, 0.0, -1.0], [1.0, 0.0, -1.0], [0.0, 0.3, 1.0]])
        rasterize(verts, torch.tensor([[0, 1, 2]]), cams)
        cams.full_matrix()
    assert lowered() == [], lowered()
