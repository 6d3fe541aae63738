"""Training data: a randomisation spec and torch datasets that render labelled views on the fly.

A :class:`Spec` says what to randomise: the camera on an orbit (azimuth,
elevation, distance, field of view, look-at jitter), a point light (azimuth,
elevation, distance, colour), the material (presets, map files, folders of
maps), the height scale, the shading normal, the parallax mode and the image
size. Sample ``i`` is drawn from a ``torch.Generator`` seeded by a hash of
``(spec.seed, i)`` only, so it is the same whichever worker, process or
machine renders it, and in whatever order.

A sample is a dict (tensors channels-first, float32, on the render device):

- ``rgb (3, H, W)`` in [0, 1], ``mask (H, W)`` bool, ``depth (H, W)``,
  ``normal (3, H, W)`` world shading normal, ``uv (2, H, W)``,
  ``position (3, H, W)`` world point: the SCENE.md buffers, 0 where not drawn.
- ``K (3, 3)`` OpenCV intrinsics, ``extrinsics (3, 4)`` world-to-camera
  ``[R | t]`` (see :meth:`Cameras.intrinsics`), ``light_position (3,)``,
  ``light_color (3,)``.
- ``key`` (``"000000012"``), ``index``, ``material`` (its name) and
  ``params``: every drawn parameter plus ``scene``, a SCENE.md scene file that
  ``texrelief render`` turns into the same image.

:func:`encode_sample` / :func:`decode_sample` turn a sample into the members of
a WebDataset tar (``.png``, ``.npz``, ``.json``) and back (see
:mod:`texrelief.generate`).
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import zipfile
from dataclasses import dataclass, field, replace
from typing import Any, Sequence

import numpy as np
import torch

from ._checks import SceneError, TexreliefError, check_bool, check_choice, check_int, check_keys, check_range, check_vec
from .cameras import Cameras
from .materials import Material
from .parallax import MODES as PARALLAX_MODES
from .render import render
from .scene import Light, Parallax, Phong, Scene, material_from_dict, scene_from_dict, scene_to_dict
from .shading import NORMAL_MODES

__all__ = ["DEFAULT_SPEC", "RenderDataset", "RenderIterableDataset", "SampleParams", "Spec", "collate",
           "decode_sample", "default_spec", "draw", "encode_sample", "load_spec", "render_samples", "sample_key",
           "sample_seed", "spec_from_dict", "spec_to_dict"]

SPEC_KEYS = ("seed", "materials", "grid", "height_scale", "normal", "ao", "parallax", "camera", "light", "phong",
             "image")
MAP_KEYS = ("albedo", "height", "normal", "ao")
MATERIAL_KEYS = ("name", "preset", "size", "folder", "flip_green") + MAP_KEYS
#: image files a material folder may hold
MAP_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
#: file-name words (lower case) that say which map a file of a material folder is
MAP_WORDS = {"albedo": {"albedo", "basecolor", "color", "colour", "diffuse", "diff", "col"},
             "height": {"height", "displacement", "disp", "heightmap", "bump"},
             "normal": {"normal", "normalgl", "nor", "nrm", "norm", "normaldx"},
             "ao": {"ao", "ambientocclusion", "occlusion"}}
_DRAWS = 32  # uniforms drawn per sample (17 used; the rest reserved so new parameters keep old samples)


@dataclass(frozen=True)
class CameraRanges:
    """Camera ranges, each ``(low, high)`` drawn uniformly: ``azimuth`` (degrees, 0 on +z towards +x),
    ``elevation`` (degrees above the surface), ``distance`` (world units from the target), ``fov_y``
    (degrees); the target is (x, 0, z) with x, z uniform in [-``jitter``, ``jitter``]."""

    azimuth: tuple = (0.0, 360.0)
    elevation: tuple = (25.0, 75.0)
    distance: tuple = (2.2, 3.5)
    fov_y: tuple = (35.0, 55.0)
    jitter: float = 0.2


@dataclass(frozen=True)
class LightRanges:
    """Point-light ranges around the origin, as for the camera; ``color`` is ``(low RGB, high RGB)``,
    each channel drawn uniformly."""

    azimuth: tuple = (0.0, 360.0)
    elevation: tuple = (20.0, 90.0)
    distance: tuple = (1.5, 4.0)
    color: tuple = ((0.7, 0.7, 0.7), (1.0, 1.0, 1.0))


@dataclass(frozen=True)
class Spec:
    """What a dataset randomises (``(low, high)`` ranges drawn uniformly, tuples of choices drawn with
    equal chance) and what it keeps fixed; its JSON form is :func:`spec_to_dict`'s.

    ``Spec()`` is the built-in spec of ``texrelief generate`` (:data:`DEFAULT_SPEC`): both presets,
    orbit views, random lights.

    Attributes:
        materials: material dicts (scene-file form with a ``name``; paths absolute), one drawn per sample.
        seed: the dataset seed; sample i depends on ``(seed, i)`` only.
        grid, ao, phong, layers, discard, background: fixed, as in a scene file.
        height_scale: range of the world height of h = 1.
        normal: shading normal modes to choose from.
        parallax: parallax modes to choose from.
        camera, light: :class:`CameraRanges`, :class:`LightRanges`.
        sizes: ``(width, height)`` image sizes to choose from.
    """

    materials: tuple = ({"name": "stones", "preset": "stones"}, {"name": "bricks", "preset": "bricks"})
    seed: int = 0
    grid: int = 100
    height_scale: tuple = (0.1, 0.3)
    normal: tuple = ("map",)
    ao: bool = True
    parallax: tuple = ("none",)
    layers: int = 32
    discard: bool = True
    camera: CameraRanges = field(default_factory=CameraRanges)
    light: LightRanges = field(default_factory=LightRanges)
    phong: Phong = field(default_factory=Phong)
    sizes: tuple = ((256, 256),)
    background: tuple = (0.0, 0.0, 0.0)


# ----------------------------------------------------------------------------- the spec file

def default_spec() -> Spec:
    """The built-in spec, ``Spec()`` (:data:`DEFAULT_SPEC`)."""
    return Spec()


def read_json(path, what: str = "scene file") -> Any:
    """A JSON file's value; errors (:class:`SceneError`) name the file and say what is wrong."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise SceneError(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a folder, not a {what}") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot be read ({e.strerror})") from None
    try:
        return json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not a JSON {what} (not UTF-8 text at byte {e.start})") from None
    except json.JSONDecodeError as e:
        raise SceneError(f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except ValueError as e:
        raise SceneError(f"{path}: {e}") from None


def _reject_constant(name):
    raise ValueError(f"non-finite number {name} is not allowed")


def load_spec(path) -> Spec:
    """Read a spec file (JSON, :data:`DEFAULT_SPEC`'s form); paths in it are relative to the file."""
    path = os.fspath(path)
    d = read_json(path, "spec file")
    try:
        return spec_from_dict(d, base_dir=os.path.dirname(os.path.abspath(path)))
    except TexreliefError as e:
        raise type(e)(f"{path}: {e}") from None


def spec_from_dict(d: Any, base_dir=None) -> Spec:
    """Validate a spec dict (every key optional, the defaults those of :class:`Spec`) -> :class:`Spec`.

    A range is a number (fixed) or ``[low, high]``; a choice is a value or a list of values.

    Example:
        >>> spec = spec_from_dict({"camera": {"elevation": 45}, "image": {"width": 32, "height": 24}})
        >>> spec.camera.elevation, spec.sizes
        ((45.0, 45.0), ((32, 24),))
    """
    check_keys(d, "", SPEC_KEYS)
    base_dir = base_dir or os.getcwd()
    D = Spec()  # the defaults
    seed = check_int(d.get("seed", D.seed), "seed", lo=0, hi=(1 << 63) - 1)
    mats = d.get("materials", list(D.materials))
    if not isinstance(mats, list) or not mats:
        raise SceneError(f"materials: expected a non-empty list of materials, got {mats!r}")
    materials = tuple(m for i, x in enumerate(mats) for m in _materials(x, f"materials[{i}]", base_dir))
    p = check_keys(d.get("parallax", {}), "parallax", ("mode", "layers", "discard"))
    im = check_keys(d.get("image", {}), "image", ("width", "height", "sizes", "background"))
    # the fixed settings are those of a scene file: let the scene reader check them
    fixed = {k: d[k] for k in ("grid", "ao", "phong") if k in d}
    fixed["parallax"] = {k: p[k] for k in ("layers", "discard") if k in p}
    fixed["image"] = {k: im[k] for k in ("background",) if k in im}
    base, _ = scene_from_dict(fixed, material=Material.neutral())
    if "sizes" in im:
        if "width" in im or "height" in im:
            raise SceneError("image.sizes: give either image.sizes or image.width / image.height")
        if not isinstance(im["sizes"], list) or not im["sizes"]:
            raise SceneError(f"image.sizes: expected a non-empty list of [width, height], got {im['sizes']!r}")
        sizes = tuple(_size(s, f"image.sizes[{i}]") for i, s in enumerate(im["sizes"]))
    else:
        sizes = (_size([im.get("width", D.sizes[0][0]), im.get("height", D.sizes[0][1])], "image"),)
    c = check_keys(d.get("camera", {}), "camera", ("azimuth", "elevation", "distance", "fov_y", "jitter"))
    dc = D.camera
    camera = CameraRanges(azimuth=_span(c.get("azimuth", dc.azimuth), "camera.azimuth"),
                          elevation=_span(c.get("elevation", dc.elevation), "camera.elevation", -90, 90),
                          distance=_span(c.get("distance", dc.distance), "camera.distance", 0, lo_open=True),
                          fov_y=_span(c.get("fov_y", dc.fov_y), "camera.fov_y", 0, 180, True, True),
                          jitter=check_range(c.get("jitter", dc.jitter), "camera.jitter", 0))
    lt = check_keys(d.get("light", {}), "light", ("azimuth", "elevation", "distance", "color"))
    dl = D.light
    light = LightRanges(azimuth=_span(lt.get("azimuth", dl.azimuth), "light.azimuth"),
                        elevation=_span(lt.get("elevation", dl.elevation), "light.elevation", -90, 90),
                        distance=_span(lt.get("distance", dl.distance), "light.distance", 0, lo_open=True),
                        color=_color_span(lt.get("color", [list(x) for x in dl.color]), "light.color"))
    return Spec(materials=materials, seed=seed, grid=base.grid,
                height_scale=_span(d.get("height_scale", D.height_scale), "height_scale", 0),
                normal=_choices(d.get("normal", list(D.normal)), "normal", NORMAL_MODES), ao=base.ao,
                parallax=_choices(p.get("mode", list(D.parallax)), "parallax.mode", PARALLAX_MODES),
                layers=base.parallax.layers, discard=base.parallax.discard, camera=camera, light=light,
                phong=base.phong, sizes=sizes, background=base.background)


def spec_to_dict(spec: Spec) -> dict:
    """The JSON form of ``spec`` (``spec_from_dict(spec_to_dict(s)) == s``), as the manifest records it."""
    c, lt, ph = spec.camera, spec.light, spec.phong
    return {"seed": spec.seed, "materials": [dict(m) for m in spec.materials], "grid": spec.grid,
            "height_scale": list(spec.height_scale), "normal": list(spec.normal), "ao": spec.ao,
            "parallax": {"mode": list(spec.parallax), "layers": spec.layers, "discard": spec.discard},
            "camera": {"azimuth": list(c.azimuth), "elevation": list(c.elevation), "distance": list(c.distance),
                       "fov_y": list(c.fov_y), "jitter": c.jitter},
            "light": {"azimuth": list(lt.azimuth), "elevation": list(lt.elevation), "distance": list(lt.distance),
                      "color": [list(lt.color[0]), list(lt.color[1])]},
            "phong": {"ka": ph.ka, "kd": ph.kd, "ks": ph.ks, "shininess": ph.shininess, "model": ph.model},
            "image": {"sizes": [list(s) for s in spec.sizes], "background": list(spec.background)}}


#: the built-in spec of ``texrelief generate`` with no SPEC file, in its JSON form: ``spec_to_dict(Spec())``
DEFAULT_SPEC = spec_to_dict(Spec())


def _span(v, where, lo=None, hi=None, lo_open=False, hi_open=False) -> tuple:
    """A range: a number (fixed) or [low, high] -> (low, high)."""
    if isinstance(v, (list, tuple)):
        if len(v) != 2:
            raise SceneError(f"{where}: expected a number or a range [low, high], got {v!r}")
        a, b = (check_range(x, f"{where}[{i}]", lo, hi, lo_open, hi_open) for i, x in enumerate(v))
        if a > b:
            raise SceneError(f"{where}: low {v[0]!r} is above high {v[1]!r}")
        return (a, b)
    x = check_range(v, where, lo, hi, lo_open, hi_open)
    return (x, x)


def _color_span(v, where) -> tuple:
    """A colour [r, g, b] (fixed) or a range [[r, g, b], [r, g, b]], components >= 0."""
    ranged = isinstance(v, list) and len(v) == 2 and all(isinstance(x, list) for x in v)
    ends = [check_vec(x, f"{where}[{i}]") for i, x in enumerate(v)] if ranged else [check_vec(v, where)] * 2
    for e in ends:
        if min(e) < 0:
            raise SceneError(f"{where}: colour components must be >= 0, got {v!r}")
    if any(a > b for a, b in zip(*ends)):
        raise SceneError(f"{where}: low {v[0]!r} is above high {v[1]!r} in some channel")
    return (ends[0], ends[1])


def _choices(v, where, allowed) -> tuple:
    if isinstance(v, str):
        return (check_choice(v, where, allowed),)
    if not isinstance(v, list) or not v:
        raise SceneError(f"{where}: expected one of {', '.join(allowed)} or a non-empty list of them, got {v!r}")
    return tuple(check_choice(x, f"{where}[{i}]", allowed) for i, x in enumerate(v))


def _size(v, where) -> tuple:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise SceneError(f"{where}: expected [width, height], got {v!r}")
    return (check_int(v[0], f"{where}.width" if where == "image" else f"{where}[0]", lo=1, hi=1 << 15),
            check_int(v[1], f"{where}.height" if where == "image" else f"{where}[1]", lo=1, hi=1 << 15))


def _materials(m, where, base_dir) -> list:
    """One spec ``materials`` entry -> normalised material dicts (a folder of folders gives several)."""
    check_keys(m, where, MATERIAL_KEYS)
    name = m.get("name")
    if name is not None and (not isinstance(name, str) or not name):
        raise SceneError(f"{where}.name: expected a non-empty string, got {name!r}")
    flip = check_bool(m.get("flip_green", False), f"{where}.flip_green")
    kinds = [k for k in ("preset", "folder") if k in m] + (["maps"] if any(k in m for k in MAP_KEYS) else [])
    if len(kinds) != 1:
        raise SceneError(f"{where}: expected exactly one of preset, folder or map files "
                         f"({', '.join(MAP_KEYS)}), got {kinds or 'none'}")
    if "size" in m and kinds[0] != "preset":
        raise SceneError(f"{where}.size: only allowed with {where}.preset")
    if kinds[0] == "preset":
        from .presets import PRESETS
        if "flip_green" in m:
            raise SceneError(f"{where}.flip_green: not allowed with {where}.preset")
        out = {"name": name or check_choice(m["preset"], f"{where}.preset", PRESETS),
               "preset": check_choice(m["preset"], f"{where}.preset", PRESETS)}
        if "size" in m:
            out["size"] = check_int(m["size"], f"{where}.size", lo=8, hi=8192)
        return [out]
    if kinds[0] == "maps":
        paths = {}
        for k in MAP_KEYS:
            if k in m:
                if not isinstance(m[k], str) or not m[k]:
                    raise SceneError(f"{where}.{k}: expected an image file path, got {m[k]!r}")
                paths[k] = os.path.abspath(os.path.join(base_dir, m[k]))
                if not os.path.isfile(paths[k]):
                    raise SceneError(f"{where}.{k}: {paths[k]}: no such file")
        first = next(iter(paths.values()))
        return [{"name": name or os.path.splitext(os.path.basename(first))[0], **paths, "flip_green": flip}]
    folder = m["folder"]
    if not isinstance(folder, str) or not folder:
        raise SceneError(f"{where}.folder: expected a folder path, got {folder!r}")
    folder = os.path.abspath(os.path.join(base_dir, folder))
    if not os.path.isdir(folder):
        raise SceneError(f"{where}.folder: {folder}: no such folder")
    name = name or os.path.basename(folder)
    maps = _folder_maps(folder, f"{where}.folder", flip)
    if maps:
        return [{"name": name, **maps}]
    out = []
    for sub in sorted(os.listdir(folder)):
        p = os.path.join(folder, sub)
        if os.path.isdir(p) and not sub.startswith("."):
            maps = _folder_maps(p, f"{where}.folder", flip)
            if maps:
                out.append({"name": f"{name}/{sub}", **maps})
    if not out:
        raise SceneError(f"{where}.folder: {folder}: holds no maps (image files named like albedo, height, normal, "
                         "ao) and no sub-folders of them")
    return out


def _folder_maps(folder, where, flip_green) -> dict:
    """The map files of one folder, by the words of their names (``rock_Color.png``, ``height.png``),
    plus ``flip_green`` (true also when the only normal map is a DirectX one, ``*_NormalDX.png``); {} if none."""
    found: dict = {}
    for f in sorted(os.listdir(folder)):
        stem, ext = os.path.splitext(f)
        if ext.lower() not in MAP_EXTENSIONS or not os.path.isfile(os.path.join(folder, f)):
            continue
        words = set(re.split(r"[^a-z0-9]+", stem.lower()))
        for kind, names in MAP_WORDS.items():
            if words & names:
                dx = kind == "normal" and ("dx" in words or "normaldx" in words)
                slot = "normal_dx" if dx else kind
                if slot in found:
                    raise SceneError(f"{where}: {folder}: both {os.path.basename(found[slot])} and {f} look like "
                                     f"the {kind} map (name one of them in the spec's map keys instead)")
                found[slot] = os.path.join(folder, f)
                break
    if "normal_dx" in found:  # an OpenGL normal map wins over a DirectX one
        dxp = found.pop("normal_dx")
        if "normal" not in found:
            found["normal"], flip_green = dxp, True
    if not found:
        return {}
    return {**{k: found[k] for k in MAP_KEYS if k in found}, "flip_green": flip_green}


# ----------------------------------------------------------------------------- per-sample parameters

def sample_seed(seed: int, index: int) -> int:
    """The generator seed of sample ``index`` (a 63-bit hash of ``(seed, index)``, stable everywhere)."""
    h = hashlib.blake2b(f"texrelief-sample:{int(seed)}:{int(index)}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") & ((1 << 63) - 1)


def sample_key(index: int) -> str:
    """The WebDataset key of sample ``index``: ``"000000012"``."""
    return f"{int(index):09d}"


@dataclass(frozen=True)
class SampleParams:
    """The drawn parameters of one sample (angles in degrees, lengths in world units)."""

    index: int
    material: int          # index into spec.materials
    normal: str
    parallax: str
    width: int
    height: int
    height_scale: float
    azimuth: float
    elevation: float
    distance: float
    fov_y: float
    target: tuple
    light_azimuth: float
    light_elevation: float
    light_distance: float
    light_position: tuple
    light_color: tuple

    def scene_key(self) -> tuple:
        """Samples with equal keys share a :class:`Scene` and render in one call."""
        return (self.material, self.normal, self.parallax, self.width, self.height, self.height_scale,
                self.light_position, self.light_color)


def draw(spec: Spec, index: int) -> SampleParams:
    """Sample ``index``'s parameters, from a generator seeded by :func:`sample_seed` alone."""
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or index < 0:
        raise TexreliefError(f"draw(): index must be a non-negative integer, got {index!r}")
    g = torch.Generator().manual_seed(sample_seed(spec.seed, int(index)))
    u = torch.rand(_DRAWS, generator=g, dtype=torch.float64).tolist()

    def pick(choices, x):
        return choices[min(int(x * len(choices)), len(choices) - 1)]

    def span(r, x):
        return r[0] + (r[1] - r[0]) * x

    c, lt = spec.camera, spec.light
    w, h = pick(spec.sizes, u[3])
    laz, lel, ld = span(lt.azimuth, u[11]), span(lt.elevation, u[12]), span(lt.distance, u[13])
    a, e = math.radians(laz), math.radians(lel)
    lpos = (ld * math.cos(e) * math.sin(a), ld * math.sin(e), ld * math.cos(e) * math.cos(a))
    color = tuple(span((lt.color[0][k], lt.color[1][k]), u[14 + k]) for k in range(3))
    return SampleParams(index=int(index), material=pick(range(len(spec.materials)), u[0]),
                        normal=pick(spec.normal, u[2]), parallax=pick(spec.parallax, u[1]), width=w, height=h,
                        height_scale=span(spec.height_scale, u[4]), azimuth=span(c.azimuth, u[5]),
                        elevation=span(c.elevation, u[6]), distance=span(c.distance, u[7]),
                        fov_y=span(c.fov_y, u[8]),
                        target=((2 * u[9] - 1) * c.jitter, 0.0, (2 * u[10] - 1) * c.jitter),
                        light_azimuth=laz, light_elevation=lel, light_distance=ld, light_position=lpos,
                        light_color=color)


# ----------------------------------------------------------------------------- rendering

_MATERIALS: dict = {}  # per process: (material dict, device, dtype) -> Material


def load_material(m: dict, device=None, dtype=torch.float32) -> Material:
    """A spec material dict -> :class:`Material`, loaded or generated once per process."""
    key = (json.dumps(m, sort_keys=True), str(torch.device(device or "cpu")), dtype)
    if key not in _MATERIALS:
        d = {k: v for k, v in m.items() if k != "name"}
        _MATERIALS[key] = replace(material_from_dict(d, "/", device=device, dtype=dtype), name=m["name"])
    return _MATERIALS[key]


def make_scene(spec: Spec, p: SampleParams, device=None, dtype=torch.float32) -> Scene:
    """The :class:`Scene` of sample ``p``."""
    return Scene(material=load_material(spec.materials[p.material], device, dtype), grid=spec.grid,
                 height_scale=p.height_scale, normal=p.normal, ao=spec.ao,
                 parallax=Parallax(mode=p.parallax, layers=spec.layers, discard=spec.discard),
                 lights=(Light(position=p.light_position, color=p.light_color),), phong=spec.phong,
                 background=spec.background)


def make_cameras(params: Sequence[SampleParams], device=None, dtype=torch.float32) -> Cameras:
    """The cameras of samples of one image size, in order."""
    t = lambda name: torch.tensor([getattr(p, name) for p in params], dtype=torch.float64)  # noqa: E731
    return Cameras.spherical(t("azimuth"), t("elevation"), t("distance"), t("target"), t("fov_y"),
                             params[0].width, params[0].height, device=device, dtype=dtype)


def render_samples(spec: Spec, indices: Sequence[int], device=None, batch_size: int | None = None) -> list:
    """Render samples ``indices`` -> a list of sample dicts (the module docstring), in order.

    Consecutive samples that share a scene (material, modes, size, height scale and light) are
    rendered in one :func:`render` call of ``batch_size`` views at once (default: 1 on the CPU,
    where it is the fastest per view, and render's own default elsewhere).

    Example:
        >>> spec = spec_from_dict({"grid": 4, "image": {"width": 16, "height": 12}})
        >>> render_samples(spec, [0, 1])[1]["rgb"].shape
        torch.Size([3, 12, 16])
    """
    device = torch.device(device or "cpu")
    if batch_size is None and device.type == "cpu":
        batch_size = 1
    params = [draw(spec, i) for i in indices]
    out = []
    i = 0
    while i < len(params):
        j = i + 1
        while j < len(params) and params[j].scene_key() == params[i].scene_key():
            j += 1
        group = params[i:j]
        scene = make_scene(spec, group[0], device)
        cams = make_cameras(group, device)
        res = render(scene, cams, batch_size=batch_size)
        ks, es = cams.intrinsics(), cams.extrinsics()
        for b, p in enumerate(group):
            out.append(_sample(spec, p, scene, cams[b], res, b, ks[b], es[b]))
        i = j
    return out


def _sample(spec, p: SampleParams, scene, cam, res, b, k, e) -> dict:
    mat = spec.materials[p.material]
    params = {"key": sample_key(p.index), "index": p.index, "seed": spec.seed, "material": mat["name"],
              "normal": p.normal, "height_scale": p.height_scale,
              "parallax": {"mode": p.parallax, "layers": spec.layers, "discard": spec.discard},
              "image": {"width": p.width, "height": p.height},
              "camera": {"azimuth": p.azimuth, "elevation": p.elevation, "distance": p.distance, "fov_y": p.fov_y,
                         "target": list(p.target), "eye": cam.eye[0].tolist(), "up": cam.up[0].tolist()},
              "light": {"azimuth": p.light_azimuth, "elevation": p.light_elevation, "distance": p.light_distance,
                        "position": list(p.light_position), "color": list(p.light_color)},
              "K": k.tolist(), "extrinsics": e.tolist(),
              "scene": scene_to_dict(scene, cam, material={k_: v for k_, v in mat.items() if k_ != "name"})}
    f32 = dict(dtype=torch.float32)
    return {"key": params["key"], "index": p.index, "material": mat["name"],
            "rgb": res.rgb[b].to(**f32), "mask": res.mask[b], "depth": res.depth[b].to(**f32),
            "normal": res.normal[b].to(**f32), "uv": res.uv[b].to(**f32), "position": res.position[b].to(**f32),
            "K": k.to(**f32), "extrinsics": e.to(**f32),
            "light_position": torch.tensor(p.light_position, **f32, device=k.device),
            "light_color": torch.tensor(p.light_color, **f32, device=k.device), "params": params}


# ----------------------------------------------------------------------------- datasets

class RenderDataset(torch.utils.data.Dataset):
    """Map-style dataset: item ``i`` is sample ``start + i`` of ``spec``, rendered when asked for.

    Works with ``DataLoader(..., num_workers=N, collate_fn=collate)``; a batch of indices is
    rendered together (``__getitems__``).

    Args:
        spec: a :class:`Spec`, a spec dict or a spec file path (default: :data:`DEFAULT_SPEC`).
        length: number of samples.
        start: index of the first sample.
        device: render device (keep ``cpu`` with worker processes).
        batch_size: views per :func:`render` call (see :func:`render_samples`).

    Example:
        >>> ds = RenderDataset({"grid": 4, "image": {"width": 16, "height": 16}}, length=3)
        >>> len(ds), ds[2]["key"], ds[2]["depth"].shape
        (3, '000000002', torch.Size([16, 16]))
    """

    def __init__(self, spec=None, length: int = 1000, start: int = 0, device="cpu", batch_size: int | None = None):
        self.spec = as_spec(spec)
        self.length = check_int(length, "RenderDataset(): length", lo=0)
        self.start = check_int(start, "RenderDataset(): start", lo=0)
        self.device = device
        self.batch_size = batch_size

    def __len__(self) -> int:
        return self.length

    def _index(self, i) -> int:
        i = int(i)
        if i < 0:
            i += self.length
        if not 0 <= i < self.length:
            raise IndexError(f"RenderDataset: index {i} out of range for {self.length} samples")
        return self.start + i

    def __getitem__(self, i) -> dict:
        return render_samples(self.spec, [self._index(i)], self.device, self.batch_size)[0]

    def __getitems__(self, indices) -> list:
        return render_samples(self.spec, [self._index(i) for i in indices], self.device, self.batch_size)


class RenderIterableDataset(torch.utils.data.IterableDataset):
    """Iterable dataset: samples ``start, start + 1, ...`` (``count`` of them, or endlessly when None).

    The indices are cut into chunks of ``chunk`` consecutive samples; chunk c belongs to
    ``rank = c % world_size`` (pass the distributed rank to give each process its own part), and a
    rank's chunks are dealt in turn to the ``DataLoader`` workers. Every sample is rendered once by
    exactly one worker of one rank, and is the same as :class:`RenderDataset` gives for its index.

    Example:
        >>> ds = RenderIterableDataset({"grid": 4, "image": {"width": 8, "height": 8}}, count=5, rank=1, world_size=2)
        >>> [s["index"] for s in ds], len(ds)
        ([1, 3], 2)
    """

    def __init__(self, spec=None, count: int | None = None, start: int = 0, device="cpu", chunk: int = 1,
                 rank: int = 0, world_size: int = 1, batch_size: int | None = None):
        self.spec = as_spec(spec)
        self.count = None if count is None else check_int(count, "RenderIterableDataset(): count", lo=0)
        self.start = check_int(start, "RenderIterableDataset(): start", lo=0)
        self.chunk = check_int(chunk, "RenderIterableDataset(): chunk", lo=1)
        self.world_size = check_int(world_size, "RenderIterableDataset(): world_size", lo=1)
        self.rank = check_int(rank, "RenderIterableDataset(): rank", lo=0, hi=self.world_size - 1)
        self.device = device
        self.batch_size = batch_size

    def __len__(self) -> int:
        if self.count is None:
            raise TypeError("RenderIterableDataset: endless (count=None) has no length")
        n_chunks = -(-self.count // self.chunk)
        mine = len(range(self.rank, n_chunks, self.world_size))
        short = self.chunk * n_chunks - self.count  # the last chunk is short by this much
        return mine * self.chunk - (short if mine and (n_chunks - 1) % self.world_size == self.rank else 0)

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        k = wid  # this worker's turn among the rank's chunks
        while True:
            c = self.rank + k * self.world_size
            lo = c * self.chunk
            if self.count is not None and lo >= self.count:
                return
            hi = lo + self.chunk if self.count is None else min(lo + self.chunk, self.count)
            yield from render_samples(self.spec, range(self.start + lo, self.start + hi), self.device,
                                      self.batch_size)
            k += nw


def as_spec(spec) -> Spec:
    """A :class:`Spec` from a Spec, a dict, a spec file path, or None (the default)."""
    if spec is None:
        return default_spec()
    if isinstance(spec, Spec):
        return spec
    if isinstance(spec, dict):
        return spec_from_dict(spec)
    if isinstance(spec, (str, os.PathLike)):
        return load_spec(spec)
    raise TexreliefError(f"spec: expected a Spec, a dict or a spec file path, got {type(spec).__name__}")


def collate(samples: Sequence[dict]) -> dict:
    """DataLoader ``collate_fn``: tensors stacked (all samples of one image size), ``index`` a tensor,
    ``key``, ``material`` and ``params`` lists."""
    out = {}
    for k in samples[0]:
        vals = [s[k] for s in samples]
        if isinstance(vals[0], torch.Tensor):
            out[k] = torch.stack(vals)
        elif k == "index":
            out[k] = torch.tensor(vals)
        else:
            out[k] = vals
    return out


# ----------------------------------------------------------------------------- tar members

#: float buffers of the ``.npz`` member, float32 channels-last (``mask`` bool), as ``buffers.npz`` per view
NPZ_ARRAYS = ("mask", "depth", "normal", "uv", "position", "K", "extrinsics")
PNG_COMPRESSION = 3  # zlib level of the rgb PNG: level 3 is half the time of 6 for 2 % more bytes
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)  # fixed, so the same sample gives the same bytes


def encode_sample(sample: dict, compress: bool = True) -> dict:
    """A sample -> WebDataset members ``{"__key__", "png", "npz", "json"}`` (bytes, the same every run).

    ``png``: 8-bit RGB (SCENE.md rounding); ``npz``: :data:`NPZ_ARRAYS` (deflated when ``compress``);
    ``json``: ``sample["params"]``.
    """
    import cv2

    from .output import to_uint8
    rgb = to_uint8(sample["rgb"].permute(1, 2, 0).cpu().numpy())
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise TexreliefError(f"sample {sample['key']}: PNG encoding failed")
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name in NPZ_ARRAYS:
            t = sample[name].detach().cpu()
            a = (t.permute(1, 2, 0) if t.dim() == 3 else t).numpy()
            npy = io.BytesIO()
            np.lib.format.write_array(npy, np.ascontiguousarray(a), allow_pickle=False)
            z.writestr(zipfile.ZipInfo(name + ".npy", _ZIP_DATE), npy.getvalue(),
                       compress_type=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED,
                       compresslevel=1 if compress else None)
    js = json.dumps(sample["params"], sort_keys=True, separators=(",", ":")).encode()
    return {"__key__": sample["key"], "png": png.tobytes(), "npz": buf.getvalue(), "json": js}


def decode_sample(raw: dict) -> dict:
    """WebDataset members (raw bytes, as ``webdataset.WebDataset(urls)`` yields them) -> a sample dict.

    The same keys as :func:`render_samples` gives, on the CPU; ``rgb`` is the PNG's 8-bit values / 255.
    """
    import cv2
    png = raw["png"]
    if isinstance(png, (bytes, bytearray, memoryview)):
        png = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    png = np.asarray(png)
    rgb = png.astype(np.float32) / 255.0 if png.dtype == np.uint8 else png.astype(np.float32)
    npz = raw["npz"]
    if isinstance(npz, (bytes, bytearray, memoryview)):
        npz = np.load(io.BytesIO(bytes(npz)), allow_pickle=False)
    params = raw["json"]
    if isinstance(params, (bytes, bytearray, memoryview, str)):
        params = json.loads(bytes(params) if not isinstance(params, str) else params)

    def chw(a):
        t = torch.from_numpy(np.ascontiguousarray(a))
        return t.permute(2, 0, 1).contiguous() if t.dim() == 3 else t

    out = {"key": params["key"], "index": params["index"], "material": params["material"],
           "rgb": chw(rgb)}
    out.update({k: chw(npz[k]) for k in NPZ_ARRAYS})
    out["light_position"] = torch.tensor(params["light"]["position"], dtype=torch.float32)
    out["light_color"] = torch.tensor(params["light"]["color"], dtype=torch.float32)
    out["params"] = params
    return out
