"""The randomisation spec of a dataset: what :mod:`texrelief.data` draws per sample, and its JSON form.

A :class:`Spec` says what to randomise: the camera on an orbit (:class:`CameraRanges`), a point light
(:class:`LightRanges`), the material (presets, map files, folders of maps), the height scale, the shading
normal, the parallax mode and the image size; everything else is fixed as in a scene file (SCENE.md).
:func:`spec_from_dict` / :func:`load_spec` read and check the JSON form (errors name the key and the
file), :func:`spec_to_dict` writes it, and :data:`DEFAULT_SPEC` is the built-in spec of
``texrelief generate``.

Example:
    >>> spec = spec_from_dict({"camera": {"elevation": [30, 60]}, "image": {"width": 64, "height": 48}})
    >>> spec.camera.elevation, spec.sizes, spec_from_dict(spec_to_dict(spec)) == spec
    ((30.0, 60.0), ((64, 48),), True)
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from typing import Any

from ._checks import (SceneError, TexreliefError, check_bool, check_choice, check_int, check_keys, check_range, check_vec,
                      read_json)
from .materials import Material
from .parallax import MODES as PARALLAX_MODES
from .scene import Phong, scene_from_dict
from .shading import NORMAL_MODES

__all__ = ["DEFAULT_SPEC", "CameraRanges", "LightRanges", "Spec", "as_spec", "default_spec", "load_spec", "read_json",
           "spec_from_dict", "spec_to_dict"]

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
        grid, ao, phong, layers, min_layers, discard, background: fixed, as in a scene file
            (``min_layers`` None: every pixel marches ``layers``).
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
    min_layers: int | None = None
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
    p = check_keys(d.get("parallax", {}), "parallax", ("mode", "layers", "discard", "min_layers"))
    im = check_keys(d.get("image", {}), "image", ("width", "height", "sizes", "background"))
    # the fixed settings are those of a scene file: let the scene reader check them
    fixed = {k: d[k] for k in ("grid", "ao", "phong") if k in d}
    fixed["parallax"] = {k: p[k] for k in ("layers", "discard", "min_layers") if k in p}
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
                layers=base.parallax.layers, min_layers=base.parallax.min_layers, discard=base.parallax.discard,
                camera=camera, light=light,
                phong=base.phong, sizes=sizes, background=base.background)


def spec_to_dict(spec: Spec) -> dict:
    """The JSON form of ``spec`` (``spec_from_dict(spec_to_dict(s)) == s``), as the manifest records it."""
    c, lt, ph = spec.camera, spec.light, spec.phong
    return {"seed": spec.seed, "materials": [dict(m) for m in spec.materials], "grid": spec.grid,
            "height_scale": list(spec.height_scale), "normal": list(spec.normal), "ao": spec.ao,
            "parallax": {"mode": list(spec.parallax), "layers": spec.layers, "discard": spec.discard,
                         **({} if spec.min_layers is None else {"min_layers": spec.min_layers})},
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

