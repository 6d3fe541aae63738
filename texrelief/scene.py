"""Scene settings (dataclasses with the SCENE.md defaults) and the JSON scene file.

:func:`load_scene` / :func:`scene_from_dict` read the page's scene file and
validate every key: an error names the key (``cameras[1].fov_y``) or the file,
and says what was expected and what was got.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import torch

from ._checks import (SceneError, TexreliefError, check_bool, check_choice, check_int, check_keys, check_range,
                      check_vec, read_json)
from .cameras import Cameras
from .materials import Material
from .parallax import MODES as PARALLAX_MODES
from .shading import NORMAL_MODES

PHONG_MODELS = ("phong", "blinn")
FILTERS = ("bilinear", "trilinear", "anisotropic")
#: Largest magnitude of a scene number (height_scale, Phong constants, positions, directions, colours):
#: far beyond any useful scene (the square is 2 wide, the far plane at 100), small enough that products
#: of two of them stay finite in float32 (1e300 became inf and then NaN: 0 * inf).
MAX_MAGNITUDE = 1e6
#: Shortest accepted directional-light direction (shorter ones vanish in float32).
MIN_DIRECTION = 1e-6
LIGHT_TYPES = ("point", "directional")


@dataclass(frozen=True)
class Phong:
    """Phong constants (report eq. 1-4): ``ka`` ambient, ``kd`` diffuse, ``ks`` specular,
    ``shininess`` e_s (0 gives I_s = K_s), ``model`` ``phong`` (r . v) or ``blinn`` (n . h)."""

    ka: float = 0.2
    kd: float = 0.8
    ks: float = 0.6
    shininess: float = 256.0
    model: str = "phong"


@dataclass(frozen=True)
class Light:
    """A light of colour ``color`` (multiplies I_d and I_s). ``type`` ``point`` uses
    ``position``; ``directional`` uses ``direction`` (the way the light travels)."""

    position: tuple = (0.0, 2.0, 0.0)
    color: tuple = (1.0, 1.0, 1.0)
    type: str = "point"
    direction: tuple = (0.0, -1.0, 0.0)

    def as_shading(self):
        return (self.type, self.position if self.type == "point" else self.direction, self.color)


def check_lights(lights, name: str) -> None:
    """Check a non-empty sequence of :class:`Light` (``SceneError`` naming ``name[i].field``)."""
    if isinstance(lights, (str, bytes)) or not hasattr(lights, "__len__") or not lights:
        raise SceneError(f"{name}: expected a non-empty sequence of lights, got {lights!r}")
    for i, lt in enumerate(lights):
        if not isinstance(lt, Light):
            raise SceneError(f"{name}[{i}]: expected a Light, got {type(lt).__name__}")
        check_choice(lt.type, f"{name}[{i}].type", LIGHT_TYPES)
        check_vec(list(lt.color), f"{name}[{i}].color", lo=-MAX_MAGNITUDE, hi=MAX_MAGNITUDE)
        check_vec(list(lt.position), f"{name}[{i}].position", lo=-MAX_MAGNITUDE, hi=MAX_MAGNITUDE)
        d = check_vec(list(lt.direction), f"{name}[{i}].direction", lo=-MAX_MAGNITUDE, hi=MAX_MAGNITUDE)
        if lt.type == "directional":
            _check_direction(d, f"{name}[{i}].direction")


@dataclass(frozen=True)
class Parallax:
    """``mode`` one of none, offset, offset_limited, steep, occlusion, relief; ``layers``
    the ray samples of the marching modes; ``discard`` drops pixels whose uv' leaves [0, 1]^2.

    ``min_layers`` (beyond SCENE.md, None by default: every pixel marches ``layers``): the
    layer count adapts to the view angle as in Tatarchuk's POM, ``n = round(layers +
    (min_layers - layers) |v_t.z|)`` -- ``min_layers`` seen from straight above, ``layers`` at
    grazing angles -- in fixed-count masked iterations that stop once every pixel has hit.
    """

    mode: str = "none"
    layers: int = 32
    discard: bool = True
    min_layers: int | None = None


@dataclass(frozen=True)
class Shadows:
    """Self-shadowing of the relief by the lights (beyond SCENE.md; off by default): a march
    through the height field toward each light, ``layers`` steps at grazing light (fewer when
    the light is high), ``softness`` 0 for hard shadows (see :mod:`texrelief.shadows`)."""

    enabled: bool = False
    layers: int = 32
    softness: float = 1.0


@dataclass(frozen=True)
class Scene:
    """Everything of a render but the cameras (SCENE.md).

    Attributes:
        material: the maps (neutral by default).
        grid: quads per side of the surface (default 100).
        height_scale: world height of h = 1 (default 0.2).
        displace: move the grid by the height map; None = the page's default
            (true without parallax, false with it). Both together is an error.
        normal: shading normal mode, flat / geometry / map.
        ao: multiply the ambient term by the AO map.
        parallax: :class:`Parallax` settings.
        lights: one or more :class:`Light` (default one point light at (0, 2, 0)).
        phong: :class:`Phong` constants.
        background: RGB where nothing is drawn.
        samples: samples per pixel (anti-aliasing; 1 = one sample at the pixel centre, the page's).
        filtering: map filtering, ``bilinear`` (the page's), ``trilinear`` (mipmaps) or ``anisotropic``.
        shadows: :class:`Shadows` settings (off by default).
    """

    material: Material = field(default_factory=Material.neutral)
    grid: int = 100
    height_scale: float = 0.2
    displace: bool | None = None
    normal: str = "map"
    ao: bool = True
    parallax: Parallax = field(default_factory=Parallax)
    lights: tuple = (Light(),)
    phong: Phong = field(default_factory=Phong)
    background: tuple = (0.0, 0.0, 0.0)
    samples: int = 1
    filtering: str = "bilinear"
    shadows: Shadows = field(default_factory=Shadows)

    def __post_init__(self):
        check_int(self.grid, "grid", lo=1, hi=1 << 15)
        check_range(self.height_scale, "height_scale", 0, MAX_MAGNITUDE)
        check_choice(self.normal, "normal", NORMAL_MODES)
        check_choice(self.parallax.mode, "parallax.mode", PARALLAX_MODES)
        check_int(self.parallax.layers, "parallax.layers", lo=1, hi=4096)
        if self.parallax.min_layers is not None:
            check_int(self.parallax.min_layers, "parallax.min_layers", lo=1, hi=self.parallax.layers)
        if self.displace and self.parallax.mode != "none":
            raise SceneError(f"displace: true cannot be combined with parallax.mode '{self.parallax.mode}' "
                             "(parallax works on the flat surface; set displace to false or parallax.mode to none)")
        check_range(self.phong.ka, "phong.ka", 0, MAX_MAGNITUDE)
        check_range(self.phong.kd, "phong.kd", 0, MAX_MAGNITUDE)
        check_range(self.phong.ks, "phong.ks", 0, MAX_MAGNITUDE)
        check_range(self.phong.shininess, "phong.shininess", 0, MAX_MAGNITUDE)
        check_choice(self.phong.model, "phong.model", PHONG_MODELS)
        check_lights(self.lights, "lights")
        check_vec(list(self.background), "image.background", lo=0, hi=1)
        check_samples(self.samples)
        check_choice(self.filtering, "filtering", FILTERS)
        check_int(self.shadows.layers, "shadows.layers", lo=1, hi=4096)
        check_range(self.shadows.softness, "shadows.softness", 0, MAX_MAGNITUDE)

    @property
    def displaced(self) -> bool:
        """Whether the geometry is displaced (the page's default resolved)."""
        return (self.parallax.mode == "none") if self.displace is None else bool(self.displace)


# ----------------------------------------------------------------------------- scene file

TOP_KEYS = ("material", "grid", "height_scale", "displace", "normal", "ao", "parallax", "light", "lights",
            "phong", "cameras", "image", "filtering", "shadows")
MATERIAL_KEYS = ("albedo", "height", "normal", "ao", "flip_green", "preset", "size", "derive")
CAMERA_KEYS = ("eye", "target", "up", "fov_y")
IMAGE_KEYS = ("width", "height", "background", "samples")


def check_samples(v) -> int:
    """``image.samples``: 1, 2 or a perfect square up to 64 (see :func:`texrelief.render.sample_offsets`)."""
    v = check_int(v, "image.samples", lo=1, hi=64)
    if v != 2 and int(round(v ** 0.5)) ** 2 != v:
        raise SceneError(f"image.samples: expected 1, 2 or a perfect square (4, 9, 16, ...), got {v}")
    return v


def load_scene(path, device=None, dtype=torch.float32, material: Material | None = None):
    """Read a SCENE.md scene file -> ``(Scene, Cameras)``; errors name the file and key."""
    path = os.fspath(path)
    d = read_json(path, "scene file")
    try:
        return scene_from_dict(d, base_dir=os.path.dirname(os.path.abspath(path)), device=device, dtype=dtype,
                               material=material)
    except TexreliefError as e:
        raise type(e)(f"{path}: {e}") from None


def scene_from_dict(d: Any, base_dir=None, device=None, dtype=torch.float32, material: Material | None = None):
    """Build ``(Scene, Cameras)`` from a scene dict in the page's format.

    ``material`` (a :class:`Material`) replaces the dict's ``material`` key.

    Example:
        >>> scene, cams = scene_from_dict({"grid": 4, "image": {"width": 8, "height": 6}})
        >>> scene.grid, len(cams), (cams.width, cams.height)
        (4, 1, (8, 6))
    """
    check_keys(d, "", TOP_KEYS)
    base_dir = base_dir or os.getcwd()
    grid = check_int(d.get("grid", 100), "grid", lo=1, hi=1 << 15)
    height_scale = check_range(d.get("height_scale", 0.2), "height_scale", 0, MAX_MAGNITUDE)
    if material is None:
        material = material_from_dict(d.get("material", {}), base_dir, device, dtype, height_scale)
    displace = d.get("displace", None)
    if displace is not None:
        displace = check_bool(displace, "displace")
    normal = check_choice(d.get("normal", "map"), "normal", NORMAL_MODES)
    ao = check_bool(d.get("ao", True), "ao")
    p = check_keys(d.get("parallax", {}), "parallax", ("mode", "layers", "discard", "min_layers"))
    layers = check_int(p.get("layers", 32), "parallax.layers", lo=1, hi=4096)
    min_layers = p.get("min_layers")
    parallax = Parallax(mode=check_choice(p.get("mode", "none"), "parallax.mode", PARALLAX_MODES),
                        layers=layers, discard=check_bool(p.get("discard", True), "parallax.discard"),
                        min_layers=None if min_layers is None else
                        check_int(min_layers, "parallax.min_layers", lo=1, hi=layers))
    if "light" in d and "lights" in d:
        raise SceneError("light and lights: give one or the other (lights replaces light)")
    if "lights" in d:
        if not isinstance(d["lights"], list) or not d["lights"]:
            raise SceneError(f"lights: expected a non-empty list of lights, got {d['lights']!r}")
        lights = tuple(_light(x, f"lights[{i}]", allow_type=True) for i, x in enumerate(d["lights"]))
    else:
        lights = (_light(d.get("light", {}), "light", allow_type=False),)
    ph = check_keys(d.get("phong", {}), "phong", ("ka", "kd", "ks", "shininess", "model"))
    phong = Phong(ka=check_range(ph.get("ka", 0.2), "phong.ka", 0, MAX_MAGNITUDE),
                  kd=check_range(ph.get("kd", 0.8), "phong.kd", 0, MAX_MAGNITUDE),
                  ks=check_range(ph.get("ks", 0.6), "phong.ks", 0, MAX_MAGNITUDE),
                  shininess=check_range(ph.get("shininess", 256), "phong.shininess", 0, MAX_MAGNITUDE),
                  model=check_choice(ph.get("model", "phong"), "phong.model", PHONG_MODELS))
    im = check_keys(d.get("image", {}), "image", IMAGE_KEYS)
    width = check_int(im.get("width", 256), "image.width", lo=1, hi=1 << 15)
    height = check_int(im.get("height", 256), "image.height", lo=1, hi=1 << 15)
    background = check_vec(im.get("background", [0, 0, 0]), "image.background", lo=0, hi=1)
    samples = check_samples(im.get("samples", 1))
    filtering = check_choice(d.get("filtering", "bilinear"), "filtering", FILTERS)
    sh = check_keys(d.get("shadows", {}), "shadows", ("enabled", "layers", "softness"))
    shadows = Shadows(enabled=check_bool(sh.get("enabled", False), "shadows.enabled"),
                      layers=check_int(sh.get("layers", 32), "shadows.layers", lo=1, hi=4096),
                      softness=check_range(sh.get("softness", 1.0), "shadows.softness", 0, MAX_MAGNITUDE))
    scene = Scene(material=material, grid=grid, height_scale=height_scale, displace=displace, normal=normal, ao=ao,
                  parallax=parallax, lights=lights, phong=phong, background=background, samples=samples,
                  filtering=filtering, shadows=shadows)
    cams = d.get("cameras", [{"eye": [0, 1.5, 2.0]}])
    if not isinstance(cams, list) or not cams:
        raise SceneError(f"cameras: expected a non-empty list of cameras, got {cams!r}")
    eyes, targets, ups, fovs = [], [], [], []
    for i, c in enumerate(cams):
        where = f"cameras[{i}]"
        check_keys(c, where, CAMERA_KEYS)
        eyes.append(_vec(c.get("eye", [0, 1.5, 2.0]), f"{where}.eye"))  # every key optional (SCENE.md)
        targets.append(_vec(c.get("target", [0, 0, 0]), f"{where}.target"))
        ups.append(_vec(c.get("up", [0, 1, 0]), f"{where}.up"))
        fovs.append(check_range(c.get("fov_y", 45), f"{where}.fov_y", 0, 180, lo_open=True, hi_open=True))
        _check_view(eyes[-1], targets[-1], ups[-1], where)
    try:  # what is valid in float64 may not be after rounding to dtype (fov_y 179.9999999 -> 180 in float32)
        cameras = Cameras.look_at(eyes, targets, ups, fovs, width, height, device=device, dtype=dtype)
    except TexreliefError as e:
        raise SceneError(f"cameras: {e} (in {str(dtype).replace('torch.', '')})") from None
    if material.batch_size not in (1, len(cameras)):
        raise SceneError(f"material has {material.batch_size} elements but cameras has {len(cameras)} views "
                         f"(expected 1 or {len(cameras)})")
    return scene, cameras


def _vec(value, where):
    """A point, direction or colour of the scene: 3 finite numbers of magnitude at most MAX_MAGNITUDE."""
    return check_vec(value, where, lo=-MAX_MAGNITUDE, hi=MAX_MAGNITUDE)


def _check_direction(d, where):
    if sum(x * x for x in d) ** 0.5 < MIN_DIRECTION:
        raise SceneError(f"{where}: must not be zero (length below {MIN_DIRECTION}), got {list(d)}")


def _check_view(eye, target, up, where):
    f = [t - e for t, e in zip(target, eye)]
    fl = sum(x * x for x in f) ** 0.5
    if fl <= 1e-12:
        raise SceneError(f"{where}: eye {list(eye)} equals target {list(target)}")
    cr = [f[1] * up[2] - f[2] * up[1], f[2] * up[0] - f[0] * up[2], f[0] * up[1] - f[1] * up[0]]
    ul = sum(x * x for x in up) ** 0.5
    if ul <= 1e-12 or sum(x * x for x in cr) ** 0.5 <= 1e-9 * fl * ul:
        raise SceneError(f"{where}.up: {list(up)} is parallel to the view direction {f} (or zero)")


def _light(x, where, allow_type):
    keys = ("type", "position", "direction", "color") if allow_type else ("position", "color")
    check_keys(x, where, keys)
    kind = check_choice(x.get("type", "point"), f"{where}.type", LIGHT_TYPES)
    color = _vec(x.get("color", [1, 1, 1]), f"{where}.color")
    if kind == "point":
        if "direction" in x:
            raise SceneError(f"{where}.direction: a point light takes a position, not a direction")
        return Light(position=_vec(x.get("position", [0, 2, 0]), f"{where}.position"), color=color)
    if "position" in x:
        raise SceneError(f"{where}.position: a directional light takes a direction, not a position")
    if "direction" not in x:
        raise SceneError(f"{where}.direction: missing (a directional light needs its direction)")
    dvec = _vec(x["direction"], f"{where}.direction")
    _check_direction(dvec, f"{where}.direction")
    return Light(type="directional", direction=dvec, color=color)


def material_from_dict(m: Any, base_dir, device=None, dtype=torch.float32, height_scale: float = 0.2) -> Material:
    """The ``material`` key: map paths (relative to ``base_dir``) or ``{"preset": NAME}``;
    ``derive`` (a list of ``normal``, ``ao``) derives those maps from the height map when not given."""
    check_keys(m, "material", MATERIAL_KEYS)
    derive = m.get("derive", [])
    if not isinstance(derive, list) or any(x not in ("normal", "ao") for x in derive):
        raise SceneError(f"material.derive: expected a list of 'normal' and/or 'ao', got {derive!r}")
    if derive:
        rest = {k: v for k, v in m.items() if k != "derive"}
        return material_from_dict(rest, base_dir, device, dtype, height_scale).derive(derive, height_scale)
    if "preset" in m:
        extra = [k for k in m if k not in ("preset", "size")]
        if extra:
            raise SceneError(f"material.{extra[0]}: not allowed with material.preset")
        if not isinstance(m["preset"], str):
            raise SceneError(f"material.preset: expected a preset name, got {m['preset']!r}")
        size = check_int(m["size"], "material.size", lo=8, hi=8192) if "size" in m else None
        from .presets import PRESETS
        check_choice(m["preset"], "material.preset", PRESETS)
        return Material.preset(m["preset"], size=size, device=device, dtype=dtype)
    if "size" in m:
        raise SceneError("material.size: only allowed with material.preset")
    paths = {}
    for k in ("albedo", "height", "normal", "ao"):
        if k in m:
            if not isinstance(m[k], str) or not m[k]:
                raise SceneError(f"material.{k}: expected an image file path, got {m[k]!r}")
            paths[k] = os.path.join(base_dir, m[k])
    flip = check_bool(m.get("flip_green", False), "material.flip_green")
    return Material.load(**paths, flip_green=flip, device=device, dtype=dtype)


def parallax_to_dict(p: Parallax) -> dict:
    """The scene-file form of ``p`` (``min_layers`` only when set)."""
    return {"mode": p.mode, "layers": p.layers, "discard": p.discard,
            **({} if p.min_layers is None else {"min_layers": p.min_layers})}


def scene_to_dict(scene: Scene, cameras: Cameras, material: dict | None = None) -> dict:
    """A scene-file dict that re-renders ``scene`` with ``cameras`` (``material`` as given)."""
    d: dict = {}
    if material is not None:
        d["material"] = material
    d.update({"grid": scene.grid, "height_scale": float(scene.height_scale), "displace": scene.displaced,
              "normal": scene.normal, "ao": scene.ao,
              "parallax": parallax_to_dict(scene.parallax)})
    if len(scene.lights) == 1 and scene.lights[0].type == "point":
        d["light"] = {"position": [float(x) for x in scene.lights[0].position],
                      "color": [float(x) for x in scene.lights[0].color]}
    else:
        d["lights"] = [({"type": "point", "position": list(lt.position)} if lt.type == "point" else
                        {"type": "directional", "direction": list(lt.direction)}) | {"color": list(lt.color)}
                       for lt in scene.lights]
    d["phong"] = {"ka": float(scene.phong.ka), "kd": float(scene.phong.kd), "ks": float(scene.phong.ks),
                  "shininess": float(scene.phong.shininess)}
    if scene.phong.model != "phong":
        d["phong"]["model"] = scene.phong.model
    if scene.filtering != "bilinear":
        d["filtering"] = scene.filtering
    if scene.shadows.enabled:
        d["shadows"] = {"enabled": True, "layers": scene.shadows.layers, "softness": float(scene.shadows.softness)}
    d["cameras"] = [cameras.to_dict(i) for i in range(len(cameras))]
    d["image"] = {"width": cameras.width, "height": cameras.height, "background": list(scene.background)}
    if scene.samples != 1:
        d["image"]["samples"] = scene.samples
    return d
