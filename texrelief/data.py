"""Training data: labelled views drawn from a :class:`~texrelief.spec.Spec`, rendered on the fly.

The spec (:mod:`texrelief.spec`; its names are importable from here too) says what to
randomise. Sample ``i`` is drawn from a ``torch.Generator`` seeded by a hash of
``(spec.seed, i)`` only (:func:`draw`), so it is the same whichever worker, process or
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

:class:`RenderDataset` / :class:`RenderIterableDataset` serve them to a ``DataLoader``;
:func:`encode_sample` / :func:`decode_sample` turn a sample into the members of a
WebDataset tar (``.png``, ``.npz``, ``.json``) and back (see :mod:`texrelief.generate`).
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import operator
from dataclasses import dataclass, replace
from typing import Sequence

import numpy as np
import torch

from ._checks import TexreliefError, check_int, usable_device
from ._npz import npz_bytes
from .cameras import Cameras
from .grid import LAZY_VERTICES
from .materials import Material
from .render import render
from .scene import Light, Parallax, Scene, material_from_dict, parallax_to_dict, scene_to_dict
# the spec lives in texrelief.spec; its names stay importable from here
from .spec import (DEFAULT_SPEC, MAP_EXTENSIONS, MAP_KEYS, MAP_WORDS, MATERIAL_KEYS, SPEC_KEYS,  # noqa: F401
                   CameraRanges, LightRanges, Spec, as_spec, default_spec, load_spec, read_json, spec_from_dict,
                   spec_to_dict)

__all__ = ["DEFAULT_SPEC", "NPZ_ARRAYS", "CameraRanges", "LightRanges", "RenderDataset", "RenderIterableDataset",
           "SampleParams", "Spec", "as_spec", "collate", "decode_sample", "default_spec", "draw", "encode_sample",
           "load_material", "load_spec", "read_json", "render_samples", "sample_key", "sample_seed", "spec_from_dict",
           "spec_to_dict"]

_DRAWS = 32  # uniforms drawn per sample (17 used; the rest reserved so new parameters keep old samples)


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

    def batch_key(self, heights_per_view: bool = True) -> tuple:
        """Samples with equal keys share a :class:`Scene` but for their light and height scale, and
        render in one call (each view with its own, ``render``'s ``view_lights`` and
        ``view_height_scales``). A height scale of its own splits a sample off where its grid is
        displaced and ``heights_per_view`` is False (a streamed grid: no lattice a view; with
        parallax the grid is flat), and a scale of 0 (flat geometry) goes with the others of 0."""
        own = self.height_scale if self.parallax == "none" and not heights_per_view else self.height_scale == 0
        return (self.material, self.normal, self.parallax, self.width, self.height, own)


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
                 parallax=Parallax(mode=p.parallax, layers=spec.layers, discard=spec.discard,
                                   min_layers=spec.min_layers),
                 lights=(Light(position=p.light_position, color=p.light_color),), phong=spec.phong,
                 background=spec.background)


def make_cameras(params: Sequence[SampleParams], device=None, dtype=torch.float32) -> Cameras:
    """The cameras of samples of one image size, in order."""
    t = lambda name: torch.tensor([getattr(p, name) for p in params], dtype=torch.float64)  # noqa: E731
    return Cameras.spherical(t("azimuth"), t("elevation"), t("distance"), t("target"), t("fov_y"),
                             params[0].width, params[0].height, device=device, dtype=dtype)


def render_samples(spec: Spec, indices: Sequence[int], device=None, batch_size: int | None = None,
                   compile: bool = False) -> list:
    """Render samples ``indices`` -> a list of sample dicts (the module docstring), in order.

    The samples that share a scene but for their light and height scale (material, modes and size:
    :meth:`SampleParams.batch_key`), wherever they are in ``indices``, are rendered in one
    :func:`render` call, each view with its own light and height scale (``view_lights``,
    ``view_height_scales``), ``batch_size``
    views at a time (default: render's own chunks, as many views as fit its memory budget; on the
    CPU 16 samples of one scene rendered together take ~0.76x the time of 16 one at a time on one
    thread, ~0.52x on two); the list is in the order of ``indices``. Each sample is the one
    rendered alone, bit for bit. ``compile`` is render's (the samples then agree with eager ones
    to ~1e-4, not bit for bit).

    Example:
        >>> spec = spec_from_dict({"grid": 4, "image": {"width": 16, "height": 12}})
        >>> render_samples(spec, [0, 1])[1]["rgb"].shape
        torch.Size([3, 12, 16])
    """
    device = torch.device(device or "cpu")
    params = [draw(spec, i) for i in indices]
    # displaced lattices of one height scale a view: at most LAZY_VERTICES heights a call (parallax
    # renders the flat grid, its scales go to the marches: any number a call)
    per_call = LAZY_VERTICES // (spec.grid + 1) ** 2
    groups: dict = {}  # batch key -> positions in params, in order
    for k, p in enumerate(params):
        groups.setdefault(p.batch_key(per_call >= 1), []).append(k)
    out = [None] * len(params)
    for at_all in groups.values():
        flat = params[at_all[0]].parallax != "none"  # (parallax: displace is off, no lattice a view)
        heights = flat or per_call >= 1  # (else a call a height scale: the key holds it)
        step = len(at_all) if flat or not heights else per_call
        for c0 in range(0, len(at_all), step):
            at = at_all[c0:c0 + step]
            group = [params[k] for k in at]
            scenes = [make_scene(spec, p, device) for p in group]  # (each sample's own, for its record)
            cams = make_cameras(group, device)
            res = render(scenes[0], cams, batch_size=batch_size, outputs=SAMPLE_OUTPUTS, compile=compile,
                         view_lights=[sc.lights for sc in scenes],
                         view_height_scales=[p.height_scale for p in group] if heights else None)
            ks, es = cams.intrinsics(), cams.extrinsics()
            for b, (k, p) in enumerate(zip(at, group)):
                out[k] = _sample(spec, p, scenes[b], cams[b], res, b, ks[b], es[b])
            del res
    return out


#: the buffers besides rgb and mask that a sample holds (see :func:`_sample`)
SAMPLE_OUTPUTS = ("depth", "normal", "uv", "position")


def _sample(spec, p: SampleParams, scene, cam, res, b, k, e) -> dict:
    mat = spec.materials[p.material]
    params = {"key": sample_key(p.index), "index": p.index, "seed": spec.seed, "material": mat["name"],
              "normal": p.normal, "height_scale": p.height_scale,
              "parallax": parallax_to_dict(scene.parallax),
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

def _batch_size(batch_size, where: str) -> int | None:
    """A dataset's ``batch_size`` (views per render call): None or an integer >= 1."""
    return None if batch_size is None else check_int(batch_size, f"{where}: batch_size", lo=1)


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
        compile: render through ``torch.compile`` (each worker process compiles on its first
            samples; Inductor's disk cache makes the later ones quicker).

    Example:
        >>> ds = RenderDataset({"grid": 4, "image": {"width": 16, "height": 16}}, length=3)
        >>> len(ds), ds[2]["key"], ds[2]["depth"].shape
        (3, '000000002', torch.Size([16, 16]))
    """

    def __init__(self, spec=None, length: int = 1000, start: int = 0, device="cpu", batch_size: int | None = None,
                 compile: bool = False):
        self.spec = as_spec(spec)
        self.length = check_int(length, "RenderDataset(): length", lo=0)
        self.start = check_int(start, "RenderDataset(): start", lo=0)
        self.device = usable_device(device, "RenderDataset()")
        self.batch_size = _batch_size(batch_size, "RenderDataset()")
        self.compile = bool(compile)

    def __len__(self) -> int:
        return self.length

    def _index(self, i) -> int:
        try:
            if isinstance(i, bool):
                raise TypeError
            i = operator.index(i)  # ints, numpy and 0-d torch integers; not floats or bools
        except TypeError:
            raise TypeError(f"RenderDataset: an index must be an integer, got {type(i).__name__} {i!r}") from None
        if i < 0:
            i += self.length
        if not 0 <= i < self.length:
            raise IndexError(f"RenderDataset: index {i} out of range for {self.length} samples")
        return self.start + i

    def __getitem__(self, i) -> dict:
        return render_samples(self.spec, [self._index(i)], self.device, self.batch_size, self.compile)[0]

    def __getitems__(self, indices) -> list:
        return render_samples(self.spec, [self._index(i) for i in indices], self.device, self.batch_size,
                              self.compile)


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
                 rank: int = 0, world_size: int = 1, batch_size: int | None = None, compile: bool = False):
        self.spec = as_spec(spec)
        self.count = None if count is None else check_int(count, "RenderIterableDataset(): count", lo=0)
        self.start = check_int(start, "RenderIterableDataset(): start", lo=0)
        self.chunk = check_int(chunk, "RenderIterableDataset(): chunk", lo=1)
        self.world_size = check_int(world_size, "RenderIterableDataset(): world_size", lo=1)
        self.rank = check_int(rank, "RenderIterableDataset(): rank", lo=0, hi=self.world_size - 1)
        self.device = usable_device(device, "RenderIterableDataset()")
        self.batch_size = _batch_size(batch_size, "RenderIterableDataset()")
        self.compile = bool(compile)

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
                                      self.batch_size, self.compile)
            k += nw


def collate(samples: Sequence[dict]) -> dict:
    """DataLoader ``collate_fn``: tensors stacked (all samples of one image size), ``index`` a tensor,
    ``key``, ``material`` and ``params`` lists."""
    if not samples:
        raise TexreliefError("collate(): no samples")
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

    ``png``: 8-bit RGB (SCENE.md rounding); ``npz``: :data:`NPZ_ARRAYS` (deflated by ISA-L when
    ``compress``, the ``isal`` package of the ``data`` extra; stored otherwise);
    ``json``: ``sample["params"]``.
    """
    import cv2

    from .output import to_uint8
    rgb = to_uint8(sample["rgb"].permute(1, 2, 0).cpu().numpy())
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise TexreliefError(f"sample {sample['key']}: PNG encoding failed")
    members = []
    for name in NPZ_ARRAYS:
        t = sample[name].detach().cpu()
        a = (t.permute(1, 2, 0) if t.dim() == 3 else t).numpy()
        npy = io.BytesIO()
        np.lib.format.write_array(npy, np.ascontiguousarray(a), allow_pickle=False)
        members.append((name + ".npy", npy.getbuffer()))
    # deflated by ISA-L (~10x zlib's level 1, as small: see texrelief._npz), the zip laid out there
    npz = npz_bytes(members, compress, _ZIP_DATE)
    js = json.dumps(sample["params"], sort_keys=True, separators=(",", ":")).encode()
    return {"__key__": sample["key"], "png": png.tobytes(), "npz": npz, "json": js}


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
