"""Property and fuzz tests of the scene file (issue part 1).

- Random *valid* scenes (every normal and parallax mode, 1-8 layers, grids 1-8,
  images 1x1 to 24x24, random cameras, lights and Phong constants, presets and
  small map files) always render finite buffers, rgb in [0, 1], ``mask == (depth
  > 0)``, every other buffer 0 and rgb the background where nothing is drawn.
- Random *invalid* scenes (wrong types, out-of-range numbers, unknown keys, NaN /
  Infinity in the JSON, truncated JSON, random bytes) always give a
  :class:`texrelief.TexreliefError` naming the key (in-process) and, through the
  command, exit status 2 with one message on stderr: never a traceback, a hang
  or a partial output folder.

Everything is kept tiny (images <= 24x24, grids <= 8, 16x16 presets built once).
"""
from __future__ import annotations

import contextlib
import copy
import functools
import io
import json
import math
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

import imageio.v3 as iio
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import texrelief
from texrelief import Material, TexreliefError, load_scene, render
from texrelief.cli import main as cli_main

FUZZ = settings(derandomize=True, max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
MODES = ("none", "offset", "offset_limited", "steep", "occlusion", "relief")
NORMALS = ("flat", "geometry", "map")


@functools.lru_cache(maxsize=None)
def preset(name: str) -> Material:
    """The 16x16 preset, built once (building one takes ~0.5 s)."""
    return Material.preset(name, size=16)


@pytest.fixture(scope="module")
def maps_dir(tmp_path_factory):
    """A folder with tiny map files of assorted sizes and bit depths (scene files are written here too)."""
    d = tmp_path_factory.mktemp("fuzzmaps")
    rng = np.random.default_rng(1)
    iio.imwrite(d / "albedo.png", rng.integers(0, 256, (5, 7, 3), dtype=np.uint8))
    iio.imwrite(d / "height16.png", rng.integers(0, 65536, (6, 4), dtype=np.uint16), plugin="opencv")
    iio.imwrite(d / "normal.png", rng.integers(0, 256, (3, 5, 3), dtype=np.uint8))
    iio.imwrite(d / "ao.png", rng.integers(0, 256, (1, 1), dtype=np.uint8))
    iio.imwrite(d / "height_row.png", rng.integers(0, 256, (1, 9), dtype=np.uint8))
    return d


# ----------------------------------------------------------------------------- strategies

def fl(lo, hi):
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False)


def vec3(lo, hi):
    return st.lists(fl(lo, hi), min_size=3, max_size=3)


def _norm(v):
    return math.sqrt(sum(x * x for x in v))


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


@st.composite
def cameras(draw):
    """A camera that satisfies eye != target and up not parallel to the view (with a margin)."""
    c = {}
    if draw(st.booleans()):  # an orbit camera round a point near the origin: usually sees the surface
        el = math.radians(draw(fl(-89.0, 89.0)))
        az = math.radians(draw(fl(-180.0, 180.0)))
        dist = draw(fl(0.3, 5.0))
        target = draw(vec3(-0.5, 0.5))
        eye = [target[0] + dist * math.cos(el) * math.sin(az), target[1] + dist * math.sin(el),
               target[2] + dist * math.cos(el) * math.cos(az)]
        c["target"] = target
    else:
        eye = draw(vec3(-4.0, 4.0))
        if draw(st.booleans()):
            c["target"] = draw(vec3(-1.0, 1.0))
    c["eye"] = eye
    if draw(st.booleans()):
        c["up"] = draw(vec3(-1.0, 1.0))
    if draw(st.booleans()):
        c["fov_y"] = draw(st.one_of(fl(1.0, 170.0), st.sampled_from([0.5, 90.0, 179.0])))
    f = np.subtract(c.get("target", [0, 0, 0]), eye)
    up = c.get("up", [0, 1, 0])
    assume(_norm(f) > 1e-3 and _norm(up) > 1e-3)
    assume(_norm(_cross(list(f / _norm(f)), up)) > 1e-3 * _norm(up))
    return c


@st.composite
def lights(draw):
    kind = draw(st.sampled_from(["default", "light", "lights"]))
    if kind == "default":
        return {}
    if kind == "light":
        lt = {}
        if draw(st.booleans()):
            lt["position"] = draw(vec3(-3.0, 3.0))
        if draw(st.booleans()):
            lt["color"] = draw(vec3(0.0, 2.0))
        return {"light": lt}
    out = []
    for _ in range(draw(st.integers(1, 3))):
        lt = {"color": draw(vec3(0.0, 1.5))}
        if draw(st.booleans()):
            lt["type"] = "point"
            lt["position"] = draw(vec3(-3.0, 3.0))
        else:
            d = draw(vec3(-1.0, 1.0))
            assume(_norm(d) > 1e-3)
            lt.update(type="directional", direction=d)
        out.append(lt)
    return {"lights": out}


@st.composite
def materials(draw):
    """``(material dict or None, prebuilt Material or None)``: presets are built once and passed in."""
    kind = draw(st.sampled_from(["bricks", "stones", "neutral", "files"]))
    if kind in ("bricks", "stones"):
        return {"preset": kind, "size": 16}, preset(kind)
    if kind == "neutral":
        return None, None
    m = {}
    for key, files in (("albedo", ["albedo.png"]), ("height", ["height16.png", "height_row.png"]),
                       ("normal", ["normal.png"]), ("ao", ["ao.png"])):
        if draw(st.booleans()):
            m[key] = draw(st.sampled_from(files))
    if draw(st.booleans()):
        m["flip_green"] = draw(st.booleans())
    if draw(st.booleans()):
        m["derive"] = draw(st.lists(st.sampled_from(["normal", "ao"]), max_size=2, unique=True))
    return m, None


@st.composite
def valid_scenes(draw):
    """``(scene dict, prebuilt Material or None)`` of a valid scene file."""
    d = {}
    mat, prebuilt = draw(materials())
    if mat is not None:
        d["material"] = mat
    d["grid"] = draw(st.integers(1, 8))
    if draw(st.booleans()):
        d["height_scale"] = draw(st.one_of(st.just(0.0), fl(0.0, 2.0)))
    mode = draw(st.sampled_from(MODES))
    d["parallax"] = {"mode": mode, "layers": draw(st.integers(1, 8)), "discard": draw(st.booleans())}
    disp = draw(st.sampled_from(["absent", True, False] if mode == "none" else ["absent", False]))
    if disp != "absent":
        d["displace"] = disp
    d["normal"] = draw(st.sampled_from(NORMALS))
    if draw(st.booleans()):
        d["ao"] = draw(st.booleans())
    d.update(draw(lights()))
    if draw(st.booleans()):
        d["phong"] = {"ka": draw(fl(0.0, 2.0)), "kd": draw(fl(0.0, 2.0)), "ks": draw(fl(0.0, 2.0)),
                      "shininess": draw(st.one_of(st.sampled_from([0.0, 1.0, 10000.0]), fl(0.0, 512.0))),
                      "model": draw(st.sampled_from(["phong", "blinn"]))}
    if draw(st.booleans()):
        d["filtering"] = draw(st.sampled_from(["bilinear", "trilinear", "anisotropic"]))
    if draw(st.booleans()):
        d["shadows"] = {"enabled": draw(st.booleans()), "layers": draw(st.integers(1, 8)),
                        "softness": draw(st.one_of(st.just(0.0), fl(0.0, 4.0)))}
    d["cameras"] = draw(st.lists(cameras(), min_size=1, max_size=3))
    d["image"] = {"width": draw(st.integers(1, 24)), "height": draw(st.integers(1, 24)),
                  "background": draw(vec3(0.0, 1.0)), "samples": draw(st.sampled_from([1, 1, 2, 4]))}
    return d, prebuilt


# ----------------------------------------------------------------------------- checks

BUFFERS = ("rgb", "depth", "position", "normal", "uv", "albedo", "ao", "coverage")


def check_result(d: dict, cams, res) -> None:
    """The page's buffer contract, for any scene."""
    b, h, w = len(cams), cams.height, cams.width
    assert res.rgb.shape == (b, 3, h, w) and res.mask.shape == (b, h, w)
    for name in BUFFERS:
        t = getattr(res, name)
        assert torch.isfinite(t).all(), f"{name} holds NaN / Inf"
    for k, a in res.numpy_buffers().items():
        assert np.isfinite(a).all(), f"buffers.npz {k} holds NaN / Inf"
    assert res.rgb.min() >= 0 and res.rgb.max() <= 1
    m = res.mask
    assert torch.equal(m, res.depth > 0), "mask must be exactly depth > 0"
    off = ~m
    for name in ("depth", "ao"):
        assert (getattr(res, name)[off] == 0).all(), f"{name} not 0 where nothing is drawn"
    for name in ("position", "normal", "uv", "albedo"):
        assert (getattr(res, name).permute(0, 2, 3, 1)[off] == 0).all(), f"{name} not 0 where nothing is drawn"
    bg = torch.tensor(d.get("image", {}).get("background", [0, 0, 0]), dtype=res.rgb.dtype)
    assert torch.allclose(res.rgb.permute(0, 2, 3, 1)[off], bg.expand(int(off.sum()), 3), atol=1e-6), \
        "rgb must be the background where nothing is drawn"
    if not m.any():
        return
    assert (res.albedo.permute(0, 2, 3, 1)[m] >= 0).all() and (res.albedo.permute(0, 2, 3, 1)[m] <= 1).all()
    assert (res.ao[m] >= 0).all() and (res.ao[m] <= 1).all()
    assert (res.normal.permute(0, 2, 3, 1)[m].norm(dim=-1) <= 1 + 1e-4).all()
    if d.get("parallax", {}).get("mode", "none") != "none" and d["parallax"].get("discard", True):
        uv = res.uv.permute(0, 2, 3, 1)[m]
        assert (uv >= 0).all() and (uv <= 1).all(), "discard must drop every uv' outside [0, 1]^2"
    # depth is the distance along the viewing axis to the drawn point (linear, so also true of sample means)
    eye = cams.eye.to(res.depth.dtype)
    fwd = torch.nn.functional.normalize(cams.target.to(eye.dtype) - eye, dim=1)
    pos = res.position.permute(0, 2, 3, 1)
    z = ((pos - eye[:, None, None]) * fwd[:, None, None]).sum(-1)
    err = (z - res.depth)[m].abs()
    assert (err <= 1e-3 * (1 + res.depth[m])).all(), f"depth inconsistent with position: {float(err.max())}"


# ----------------------------------------------------------------------------- valid scenes

@FUZZ
@given(valid_scenes())
def test_random_valid_scene_renders_finite_consistent_buffers(maps_dir, case):
    d, prebuilt = case
    path = maps_dir / "scene.json"
    path.write_text(json.dumps(d))  # through the file: what a user writes
    scene, cams = load_scene(path, material=prebuilt)
    assert len(cams) == len(d["cameras"])
    check_result(d, cams, render(scene, cams))


def test_presets_in_a_scene_dict_are_the_presets_used_by_the_fuzz():
    scene, _ = texrelief.scene_from_dict({"material": {"preset": "bricks", "size": 16}, "grid": 1,
                                          "image": {"width": 1, "height": 1}})
    assert torch.equal(scene.material.height, preset("bricks").height)


def test_corner_valid_scene_one_pixel_one_quad_one_layer():
    d = {"grid": 1, "parallax": {"mode": "relief", "layers": 1}, "height_scale": 0.0,
         "cameras": [{"eye": [0, 3, 0], "up": [0, 0, -1], "fov_y": 0.5}], "image": {"width": 1, "height": 1}}
    scene, cams = texrelief.scene_from_dict(d, material=preset("stones"))
    res = render(scene, cams)
    check_result(d, cams, res)
    assert bool(res.mask.all())


# ----------------------------------------------------------------------------- invalid scenes

def _set(d, path, value):
    """Set ``d[path]`` (a tuple of keys / indices), creating dicts on the way."""
    cur = d
    for k in path[:-1]:
        if isinstance(k, str):
            cur = cur.setdefault(k, {})
        else:
            cur = cur[k]
    cur[path[-1]] = value
    return d


def _camera(d, value, i=0):
    d["cameras"][i] = value
    return d


BAD_VALUES = {  # key -> (path, bad values)
    "grid": (("grid",), ["8", 1.5, 0, -3, True, None, [8], 1 << 20, {}]),
    "height_scale": (("height_scale",), [-0.1, "0.2", None, True, [0.2]]),
    "displace": (("displace",), ["yes", 1, 0, [True]]),
    "normal": (("normal",), ["bump", 3, None, "MAP", ["map"]]),
    "ao": (("ao",), ["true", 1, None]),
    "parallax.mode": (("parallax", "mode"), ["pom", 2, None, "Relief"]),
    "parallax.layers": (("parallax", "layers"), [0, -1, 4097, 2.5, "8", None, True]),
    "parallax.discard": (("parallax", "discard"), ["no", 0, None]),
    "phong.ka": (("phong", "ka"), [-1, "0.2", None, [0.2], False]),
    "phong.kd": (("phong", "kd"), [-0.5, "x"]),
    "phong.ks": (("phong", "ks"), [-1e-9, {}]),
    "phong.shininess": (("phong", "shininess"), [-1, "256", None]),
    "phong.model": (("phong", "model"), ["gouraud", 1]),
    "image.width": (("image", "width"), [0, -1, 1.5, "16", 1 << 16, None, True]),
    "image.height": (("image", "height"), [0, 2.5, "8", False]),
    "image.background": (("image", "background"), [[1, 1], [0, 0, "0"], "black", 0, [0, 0, 0, 0], [True, 0, 0]]),
    "image.samples": (("image", "samples"), [0, 3, 5, 65, 2.5, "4"]),
    "light.position": (("light", "position"), [[0, 1], [0, 1, "2"], "up", 5, None]),
    "light.color": (("light", "color"), [[1, 1], "white", [1, None, 1]]),
    "cameras[0].eye": (("cameras", 0, "eye"), [[1, 2], [0, "1", 2], None, 3, [[0, 1, 2]]]),
    "cameras[0].target": (("cameras", 0, "target"), [[0, 0], "origin"]),
    "cameras[0].up": (("cameras", 0, "up"), [[0, 1], [0, 0, 0], "y"]),
    "cameras[0].fov_y": (("cameras", 0, "fov_y"), [0, 180, -5, 200, "45", None, True]),
    "filtering": (("filtering",), ["nearest", 1, None, ["bilinear"]]),
    "shadows.enabled": (("shadows", "enabled"), ["yes", 1, None]),
    "shadows.layers": (("shadows", "layers"), [0, 4097, 1.5, "4"]),
    "shadows.softness": (("shadows", "softness"), [-1, "1", None]),
}
UNKNOWN_KEYS = [((), "foo", "foo"), (("parallax",), "layer", "parallax.layer"), (("phong",), "Ka", "phong.Ka"),
                (("image",), "size", "image.size"), (("light",), "type", "light.type"),
                (("cameras", 0), "position", "cameras[0].position"), (("material",), "albedo_map", "material.albedo_map"),
                (("shadows",), "bias", "shadows.bias")]


def _base():
    """A valid scene dict touching every section (with one point light through ``light``)."""
    return {"grid": 2, "height_scale": 0.2, "normal": "map", "ao": True,
            "parallax": {"mode": "none", "layers": 4, "discard": True}, "light": {"position": [0, 2, 0], "color": [1, 1, 1]},
            "phong": {"ka": 0.2, "kd": 0.8, "ks": 0.6, "shininess": 16},
            "cameras": [{"eye": [0, 1.5, 2.0], "target": [0, 0, 0], "up": [0, 1, 0], "fov_y": 45}],
            "image": {"width": 4, "height": 3, "background": [0, 0, 0]}}


def _mutations():
    """``(id, mutate(d) -> d, text the message must hold)`` for each invalid scene."""
    out = []
    for key, (path, values) in BAD_VALUES.items():
        for v in values:
            out.append((f"{key}={v!r}", functools.partial(_set, path=path, value=v), key))
    for where, k, name in UNKNOWN_KEYS:
        def mut(d, where=where, k=k):
            cur = d
            for p in where:
                cur = cur.setdefault(p, {}) if isinstance(p, str) else cur[p]
            cur[k] = 1
            return d
        out.append((f"unknown {name}", mut, name))
    out += [
        ("cameras=[]", functools.partial(_set, path=("cameras",), value=[]), "cameras"),
        ("cameras={}", functools.partial(_set, path=("cameras",), value={}), "cameras"),
        ("cameras[0]=5", functools.partial(_camera, value=5), "cameras[0]"),
        ("default eye == target", functools.partial(_camera, value={"target": [0, 1.5, 2.0]}), "cameras[0]"),
        ("eye == target", functools.partial(_camera, value={"eye": [1, 1, 1], "target": [1, 1, 1]}), "cameras[0]"),
        ("up parallel", functools.partial(_camera, value={"eye": [0, 2, 0], "target": [0, 0, 0], "up": [0, 3, 0]}),
         "cameras[0].up"),
        ("displace + parallax", lambda d: d | {"displace": True, "parallax": {"mode": "steep"}}, "displace"),
        ("light and lights", lambda d: d | {"light": {}, "lights": [{"position": [0, 1, 0]}]}, "lights"),
        ("lights=[]", lambda d: _nolight(d) | {"lights": []}, "lights"),
        ("lights={}", lambda d: _nolight(d) | {"lights": {}}, "lights"),
        ("lights[0].type", lambda d: _nolight(d) | {"lights": [{"type": "spot"}]}, "lights[0].type"),
        ("directional no direction", lambda d: _nolight(d) | {"lights": [{"type": "directional"}]},
         "lights[0].direction"),
        ("directional zero", lambda d: _nolight(d) | {"lights": [{"type": "directional", "direction": [0, 0, 0]}]},
         "lights[0].direction"),
        ("directional with position",
         lambda d: _nolight(d) | {"lights": [{"type": "directional", "position": [0, 1, 0]}]}, "lights[0].position"),
        ("point with direction", lambda d: _nolight(d) | {"lights": [{"direction": [0, -1, 0]}]},
         "lights[0].direction"),
        ("lights[1] bad color",
         lambda d: _nolight(d) | {"lights": [{}, {"color": [1, 1, "1"]}]}, "lights[1].color"),
        ("material='bricks'", functools.partial(_set, path=("material",), value="bricks"), "material"),
        ("preset=5", functools.partial(_set, path=("material",), value={"preset": 5}), "material.preset"),
        ("preset unknown", functools.partial(_set, path=("material",), value={"preset": "marble"}), "material.preset"),
        ("preset + albedo", functools.partial(_set, path=("material",), value={"preset": "bricks", "albedo": "a.png"}),
         "material.albedo"),
        ("size without preset", functools.partial(_set, path=("material",), value={"size": 16}), "material.size"),
        ("preset size 4", functools.partial(_set, path=("material",), value={"preset": "bricks", "size": 4}),
         "material.size"),
        ("albedo=5", functools.partial(_set, path=("material",), value={"albedo": 5}), "material.albedo"),
        ("albedo=''", functools.partial(_set, path=("material",), value={"albedo": ""}), "material.albedo"),
        ("missing map", functools.partial(_set, path=("material",), value={"height": "no_such_map.png"}),
         "no_such_map.png"),
        ("derive='normal'", functools.partial(_set, path=("material",), value={"derive": "normal"}), "material.derive"),
        ("derive height", functools.partial(_set, path=("material",), value={"derive": ["height"]}), "material.derive"),
        ("flip_green='yes'", functools.partial(_set, path=("material",), value={"flip_green": "yes"}),
         "material.flip_green"),
        ("parallax=[]", functools.partial(_set, path=("parallax",), value=[]), "parallax"),
        ("phong='shiny'", functools.partial(_set, path=("phong",), value="shiny"), "phong"),
        ("image=256", functools.partial(_set, path=("image",), value=256), "image"),
        ("shadows=true", functools.partial(_set, path=("shadows",), value=True), "shadows"),
        ("light=[0,2,0]", functools.partial(_set, path=("light",), value=[0, 2, 0]), "light"),
    ]
    return out


def _nolight(d):
    d.pop("light", None)
    return d


MUTATIONS = _mutations()


@pytest.mark.parametrize("mutate,key", [pytest.param(m, k, id=i) for i, m, k in MUTATIONS])
def test_each_invalid_value_is_a_clear_error_naming_the_key(maps_dir, mutate, key):
    d = mutate(_base())
    with pytest.raises(TexreliefError) as e:
        texrelief.scene_from_dict(d, base_dir=str(maps_dir))
    assert key in str(e.value), f"message does not name {key!r}: {e.value}"


@pytest.mark.parametrize("top", [[], "scene", 5, None, True, [{"grid": 2}]])
def test_a_scene_that_is_not_an_object(top):
    with pytest.raises(TexreliefError, match="scene"):
        texrelief.scene_from_dict(top)


@FUZZ
@given(valid_scenes(), st.sampled_from(MUTATIONS))
def test_random_valid_scene_with_one_bad_key_is_a_clear_error(maps_dir, case, mutation):
    """Any valid scene broken in one place is refused, naming that place."""
    d, _ = case
    _, mutate, key = mutation
    d = copy.deepcopy(d)
    d.setdefault("parallax", {})["mode"] = "none"  # the mutations assume no conflicting parallax / displace
    d.pop("displace", None)
    if "light" in key:  # the mutations of light / lights set what they need
        d.pop("lights", None)
    d["material"] = {}  # the mutations of material replace it; others must not trip over a preset build
    d = mutate(d)
    with pytest.raises(TexreliefError) as e:
        texrelief.scene_from_dict(d, base_dir=str(maps_dir))
    assert key in str(e.value), f"message does not name {key!r}: {e.value}"


NONFINITE_KEYS = [("grid",), ("height_scale",), ("phong", "ka"), ("phong", "shininess"), ("parallax", "layers"),
                  ("shadows", "softness"),
                  ("image", "width"), ("cameras", 0, "eye", 1), ("cameras", 0, "fov_y"), ("light", "position", 0),
                  ("light", "color", 2), ("image", "background", 0)]


def _key_name(path) -> str:
    s = ""
    for p in path:
        s += f"[{p}]" if isinstance(p, int) else (f".{p}" if s else p)
    return s


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")], ids=["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("path", NONFINITE_KEYS, ids=_key_name)
def test_nonfinite_number_in_the_file_names_the_key(tmp_path, path, value):
    """``NaN`` / ``Infinity`` (json.dumps writes them with allow_nan) are refused naming the key, as any other
    bad number is (a scene file can be thousands of lines: "non-finite number" alone does not say where)."""
    d = _set(_base(), path, value)
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(d, allow_nan=True))
    assert "NaN" in p.read_text() or "Infinity" in p.read_text()
    with pytest.raises(TexreliefError) as e:
        load_scene(p)
    msg = str(e.value)
    assert str(p) in msg
    key = _key_name(path)
    assert key in msg or key.rsplit("[", 1)[0] in msg, f"message does not name {key!r}: {msg}"


@pytest.mark.parametrize("path", NONFINITE_KEYS, ids=_key_name)
def test_nonfinite_number_in_a_dict_names_the_key(path):
    d = _set(_base(), path, float("nan"))
    with pytest.raises(TexreliefError) as e:
        texrelief.scene_from_dict(d)
    key = _key_name(path)
    assert key in str(e.value) or key.rsplit("[", 1)[0] in str(e.value), str(e.value)


def test_huge_number_literal_is_a_clear_error(tmp_path):
    p = tmp_path / "scene.json"
    p.write_text('{"grid": 1e400}')  # Python's json reads it as inf
    with pytest.raises(TexreliefError, match="grid"):
        load_scene(p)
    p.write_text('{"grid": 1' + "0" * 5000 + "}")  # beyond Python's int-string digit limit
    with pytest.raises(TexreliefError, match=re.escape(str(p))):
        load_scene(p)


def test_deeply_nested_json_is_a_clear_error(tmp_path):
    """``[[[[...`` 100000 deep makes json raise RecursionError: it must become the usual SceneError."""
    p = tmp_path / "deep.json"
    for text in ("[" * 100_000, '{"a":' * 100_000, '{"cameras": ' + "[" * 100_000 + "]" * 100_000 + "}"):
        p.write_text(text)
        with pytest.raises(TexreliefError) as e:
            load_scene(p)
        assert str(p) in str(e.value)


# ----------------------------------------------------------------------------- the command (in-process)

def _cli(argv):
    """Run the command in-process: (exit status, stderr). An exception escaping here is a traceback."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli_main(argv)
    return rc, err.getvalue()


def _check_refused(scene_path, out, rc, err):
    assert rc == 2, err
    assert err.startswith("texrelief render: error: ") and str(scene_path) in err, err
    assert "Traceback" not in err
    assert not out.exists(), "a refused scene must leave no output folder"
    leftovers = [n for n in os.listdir(out.parent) if n.startswith(f".{out.name}.tmp-")]
    assert not leftovers, f"temporary output folders left behind: {leftovers}"


@FUZZ
@given(st.binary(max_size=300))
def test_random_bytes_scene_exits_2_with_a_message(tmp_path_factory, data):
    try:
        assume(not isinstance(json.loads(data.decode("utf-8")), dict))  # random bytes that happen to be a scene
    except (UnicodeDecodeError, ValueError, RecursionError):
        pass
    d = tmp_path_factory.mktemp("rb")
    p = d / "scene.json"
    p.write_bytes(data)
    out = d / "out"
    rc, err = _cli(["render", str(p), "--out", str(out)])
    _check_refused(p, out, rc, err)


@FUZZ
@given(valid_scenes(), st.data())
def test_truncated_scene_file_exits_2_with_a_message(tmp_path_factory, case, data):
    text = json.dumps(case[0], separators=(",", ":"))
    cut = data.draw(st.integers(0, len(text) - 1))
    d = tmp_path_factory.mktemp("tr")
    p = d / "scene.json"
    p.write_text(text[:cut])
    out = d / "out"
    rc, err = _cli(["render", str(p), "--out", str(out)])
    _check_refused(p, out, rc, err)
    assert "not valid JSON" in err


@FUZZ
@given(st.sampled_from(MUTATIONS))
def test_invalid_scene_file_exits_2_naming_the_key(tmp_path_factory, maps_dir, mutation):
    _, mutate, key = mutation
    d = tmp_path_factory.mktemp("bad")
    p = maps_dir / f"bad_{d.name}.json"  # beside the maps, so the map paths resolve
    p.write_text(json.dumps(mutate(_base())))
    out = d / "out"
    rc, err = _cli(["render", str(p), "--out", str(out)])
    _check_refused(p, out, rc, err)
    assert key in err


# ----------------------------------------------------------------------------- the command (subprocess)

def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "texrelief", *map(str, args)], capture_output=True, text=True,
                          timeout=120, cwd=cwd)


def _listing(folder):
    return {n: (folder / n).read_bytes() for n in sorted(os.listdir(folder))}


@pytest.mark.parametrize("kind", ["truncated", "random", "nan", "deep"])
def test_command_refuses_bad_scene_files_with_exit_2(tmp_path, kind):
    p = tmp_path / "scene.json"
    if kind == "truncated":
        p.write_text(json.dumps(_base())[:-7])
    elif kind == "random":
        p.write_bytes(np.random.default_rng(7).bytes(512))
    elif kind == "nan":
        p.write_text(json.dumps(_set(_base(), ("cameras", 0, "fov_y"), float("nan"))))
    else:
        p.write_text('{"cameras": ' + "[" * 50_000 + "]" * 50_000 + "}")
    out = tmp_path / "out"
    r = _run("render", p, "--out", out)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert f"texrelief render: error: {p}" in r.stderr
    if kind == "nan":
        assert "fov_y" in r.stderr
    assert not out.exists()
    assert os.listdir(tmp_path) == ["scene.json"]


def test_command_bad_scene_leaves_an_existing_output_folder_unchanged(tmp_path):
    good = tmp_path / "good.json"
    d = _base() | {"image": {"width": 5, "height": 4}, "cameras": [{"eye": [0, 1.5, 2]}, {"eye": [0, 3, 0.1]}]}
    good.write_text(json.dumps(d))
    out = tmp_path / "out"
    r = _run("render", good, "--out", out)
    assert r.returncode == 0, r.stderr
    z = np.load(out / "buffers.npz")
    assert all(np.isfinite(z[k]).all() for k in z.files)
    assert ((z["mask"] > 0) == (z["depth"] > 0)).all()
    before = _listing(out)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(_set(copy.deepcopy(d), ("image", "width"), 0)))
    r = _run("render", bad, "--out", out)
    assert r.returncode == 2 and "image.width" in r.stderr and "Traceback" not in r.stderr
    assert _listing(out) == before
    assert sorted(os.listdir(tmp_path)) == ["bad.json", "good.json", "out"]
