"""Materials: the four maps of SCENE.md, loaded from files or made by presets.

A :class:`Material` holds each map as a float tensor in [0, 1], layout
``(M, C, H, W)`` (M = 1 for a shared material, or one per view), row 0 at the
top of the image, exactly as the file shows it (SCENE.md, "Images and maps"):

- ``albedo``: ``(M, 3, Ha, Wa)`` RGB colour ``c``.
- ``height``: ``(M, 1, Hh, Wh)`` height ``h``, 1 is highest.
- ``normal``: ``(M, 3, Hn, Wn)`` tangent-space normal *encoded* as in the file
  (``n_t = normalize(2 * rgb - 1)``, OpenGL convention: green = increasing v).
- ``ao``: ``(M, 1, Ho, Wo)`` ambient occlusion, 1 fully open.

Maps may all have different sizes. A map the scene does not give takes its
neutral value (a 1x1 map): albedo 1, height 0, normal (0, 0, 1), ao 1.
"""
from __future__ import annotations

import os
import struct
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np
import torch

from ._checks import MapError, TexreliefError

MAP_NAMES = ("albedo", "height", "normal", "ao")
#: values a material keeps of what renders prepared from it (see :meth:`Material._cached`): its
#: padded height map, its packed textures (for up to two filterings or sets of maps) and a heightfield
PREPARED_KEPT = 4
_PREPARED_LOCK = threading.Lock()
MAP_CHANNELS = {"albedo": 3, "height": 1, "normal": 3, "ao": 1}
#: Neutral value of each map (SCENE.md): as stored in the file, in [0, 1].
NEUTRAL = {"albedo": (1.0, 1.0, 1.0), "height": (0.0,), "normal": (0.5, 0.5, 1.0), "ao": (1.0,)}
#: Images above this many pixels are refused before decoding (decompression bombs).
MAX_PIXELS = 16384 * 16384


def neutral_map(name: str, device=None, dtype=torch.float32) -> torch.Tensor:
    """The 1x1 neutral map ``(1, C, 1, 1)`` of ``name``."""
    return torch.tensor(NEUTRAL[name], device=device, dtype=dtype).view(1, -1, 1, 1)


@dataclass(frozen=True)
class Material:
    """The maps of a surface (see the module docstring for shapes and ranges).

    Attributes:
        albedo: ``(M, 3, Ha, Wa)`` float in [0, 1].
        height: ``(M, 1, Hh, Wh)`` float in [0, 1].
        normal: ``(M, 3, Hn, Wn)`` float in [0, 1], encoded tangent normal.
        ao: ``(M, 1, Ho, Wo)`` float in [0, 1].
        name: a label (preset name or file stem), one per batch element joined by ','.
        flip_green: the normal map is DirectX convention (green = image down).
        given: names of the maps that came from a file or preset (not neutral).

    Example:
        >>> m = Material.neutral()
        >>> m.albedo.shape
        torch.Size([1, 3, 1, 1])
    """

    albedo: torch.Tensor
    height: torch.Tensor
    normal: torch.Tensor
    ao: torch.Tensor
    name: str = "neutral"
    flip_green: bool = False
    given: tuple = field(default=())
    #: what renders prepared from the maps (padded textures, mip chains, the heightfield), for the
    #: next render of this material (see :meth:`_cached`); not a field of the material's value
    _prepared: OrderedDict = field(default_factory=OrderedDict, init=False, repr=False, compare=False)

    def __post_init__(self):
        m = None
        for n in MAP_NAMES:
            t = getattr(self, n)
            if not isinstance(t, torch.Tensor) or t.dim() != 4 or t.shape[1] != MAP_CHANNELS[n]:
                got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                raise TexreliefError(f"Material.{n}: expected a tensor (M, {MAP_CHANNELS[n]}, H, W), got {got}")
            if t.shape[2] < 1 or t.shape[3] < 1:
                raise TexreliefError(f"Material.{n}: empty map {tuple(t.shape)}")
            if t.shape[0] != 1:
                if m is not None and m != t.shape[0]:
                    raise TexreliefError(f"Material.{n}: has {t.shape[0]} elements but another map has {m} "
                                         "(expected 1 or the same count)")
                m = t.shape[0]

    @property
    def batch_size(self) -> int:
        """M: 1 when shared by every view."""
        return max(getattr(self, n).shape[0] for n in MAP_NAMES)

    def __len__(self) -> int:
        return self.batch_size

    @property
    def device(self) -> torch.device:
        return self.albedo.device

    @property
    def dtype(self) -> torch.dtype:
        return self.albedo.dtype

    def to(self, device=None, dtype=None) -> "Material":
        """A copy on ``device`` / in ``dtype``; the material itself where every map is already
        there (as ``torch.Tensor.to``), so that what a render prepared from it is kept."""
        want = None if device is None else torch.device(device)
        if want is not None and want.type == "cuda" and want.index is None and torch.cuda.is_available():
            want = torch.device("cuda", torch.cuda.current_device())
        if all((want is None or t.device == want) and (dtype is None or t.dtype == dtype)
               for t in (getattr(self, n) for n in MAP_NAMES)):
            return self
        return replace(self, **{n: getattr(self, n).to(device=device, dtype=dtype) for n in MAP_NAMES})

    def __getstate__(self) -> dict:  # (pickles and copies carry the maps, not what was prepared from them)
        return {**self.__dict__, "_prepared": OrderedDict()}

    def __setstate__(self, state: dict) -> None:
        for k, v in state.items():
            object.__setattr__(self, k, v)

    def _cached(self, key: tuple, names, build):
        """``build()``, kept for the next call with ``key`` as long as the maps ``names`` are
        unchanged: an in-place change through torch bumps a tensor's version, and the next call
        builds again (a write behind torch's back, through a numpy view of a map, is not seen).
        Nothing is kept where a map requires grad (autograd needs the graph of each render) or
        was made under ``torch.inference_mode`` (such tensors keep no version), nothing is
        stored while inference mode is on (its tensors could not take part in a later render's
        autograd), and nothing for a value that ``build`` returns as None. The latest
        :data:`PREPARED_KEPT` values are kept."""
        maps = [getattr(self, n) for n in names]
        if any(t.requires_grad or t.is_inference() for t in maps):  # (inference tensors have no version)
            return build()
        versions = tuple(t._version for t in maps)
        with _PREPARED_LOCK:  # (renders of one material in several threads)
            hit = self._prepared.get(key)
            if hit is not None and hit[0] == versions:
                self._prepared.move_to_end(key)
                return hit[1]
        value = build()
        # (made under inference_mode, its tensors could not be saved for a later render's backward)
        if value is not None and not torch.is_inference_mode_enabled():
            with _PREPARED_LOCK:
                self._prepared[key] = (versions, value)
                while len(self._prepared) > PREPARED_KEPT:
                    self._prepared.popitem(last=False)
        return value

    def tangent_normals(self) -> torch.Tensor:
        """Decoded tangent normals ``(M, 3, Hn, Wn)``, unit length, OpenGL convention."""
        n = self.normal * 2 - 1
        if self.flip_green:
            n = n * torch.tensor([1.0, -1.0, 1.0], device=n.device, dtype=n.dtype).view(1, 3, 1, 1)
        return torch.nn.functional.normalize(n, dim=1, eps=1e-12)

    def derive(self, names=("normal", "ao"), height_scale: float = 0.2) -> "Material":
        """Derive the maps ``names`` (``normal``, ``ao``) from the height map where not given.

        Uses :func:`texrelief.maps.normal_from_height` (Sobel gradients scaled by the
        2-unit world size and ``height_scale``) and :func:`texrelief.maps.ao_from_height`
        (horizon-based). Maps that came from a file or preset are kept.
        """
        from .maps import ao_from_height, normal_from_height
        bad = [n for n in names if n not in ("normal", "ao")]
        if bad:
            raise TexreliefError(f"material.derive: can derive normal and ao, not {bad[0]!r}")
        out = {}
        if "normal" in names and "normal" not in self.given:
            out["normal"] = normal_from_height(self.height, height_scale, flip_green=self.flip_green)
        if "ao" in names and "ao" not in self.given:
            out["ao"] = ao_from_height(self.height, height_scale)
        if not out:
            return self
        return replace(self, **out, given=tuple(self.given) + tuple(out))

    @staticmethod
    def neutral(device=None, dtype=torch.float32) -> "Material":
        """The material whose every map is neutral."""
        return Material(**{n: neutral_map(n, device, dtype) for n in MAP_NAMES})

    @staticmethod
    def from_tensors(albedo=None, height=None, normal=None, ao=None, name="tensors",
                     flip_green=False, device=None, dtype=torch.float32) -> "Material":
        """Build a material from tensors; a missing map is neutral.

        Each tensor (or array) may be ``(H, W)``, ``(C, H, W)`` or ``(M, C, H, W)``; an
        albedo with one channel is broadcast to RGB, a height / ao with more
        than one keeps its first channel. Float values are used as they are (SCENE.md:
        maps hold [0, 1]); uint8 and uint16 ones are scaled to [0, 1] as image files are
        (``x / 255``, ``x / 65535``), so a decoded image gives what :meth:`load` of its
        file does. Other integer or bool maps are refused (their scale is unknown).
        """
        maps, given = {}, []
        for n, t in (("albedo", albedo), ("height", height), ("normal", normal), ("ao", ao)):
            if t is None:
                maps[n] = neutral_map(n, device, dtype)
                continue
            t = _map_values(t, n)
            dev = device if device is not None else t.device
            maps[n] = _to_channels(t.to(device=dev, dtype=dtype), n)
            given.append(n)
        return Material(**maps, name=name, flip_green=flip_green, given=tuple(given))

    @staticmethod
    def load(albedo=None, height=None, normal=None, ao=None, flip_green=False,
             device=None, dtype=torch.float32, name=None) -> "Material":
        """Load maps from image files (PNG, JPEG; 8/16-bit; gray, RGB, RGBA)."""
        tensors = {n: (None if p is None else torch.from_numpy(read_image(p)).permute(2, 0, 1))
                   for n, p in (("albedo", albedo), ("height", height), ("normal", normal), ("ao", ao))}
        if name is None:
            first = next((p for p in (albedo, height, normal, ao) if p is not None), None)
            name = os.path.splitext(os.path.basename(str(first)))[0] if first else "neutral"
        return Material.from_tensors(**tensors, name=name, flip_green=flip_green, device=device, dtype=dtype)

    @staticmethod
    def preset(name: str, size: int | None = None, device=None, dtype=torch.float32) -> "Material":
        """A built-in procedural material (see :mod:`texrelief.presets`)."""
        from .presets import preset
        return preset(name, size=size, device=device, dtype=dtype)


#: integer dtypes of decoded images and the value of their white
_IMAGE_SCALES = {torch.uint8: 255.0, torch.uint16: 65535.0}


def _map_values(t, name: str) -> torch.Tensor:
    """A map given as a tensor or array, as floats: uint8 / uint16 scaled to [0, 1] like
    :func:`read_image` (in float32), floats unchanged; anything else refused naming the map."""
    if isinstance(t, (str, bytes, os.PathLike)):
        raise TexreliefError(f"Material.{name}: expected a tensor or array, got the path {t!r} "
                             "(Material.load reads image files)")
    try:
        t = torch.as_tensor(t)
    except (TypeError, ValueError, RuntimeError) as e:
        raise TexreliefError(f"Material.{name}: expected a tensor or array, got {type(t).__name__} ({e})") from None
    scale = _IMAGE_SCALES.get(t.dtype)
    if scale is not None:
        return t.to(torch.float32) / scale
    if not t.dtype.is_floating_point:
        raise TexreliefError(f"Material.{name}: a map of {t.dtype} has no known scale: give floats in [0, 1], "
                             "or uint8 (0-255) or uint16 (0-65535) values")
    return t


def _to_channels(t: torch.Tensor, name: str) -> torch.Tensor:
    """(H, W) | (C, H, W) | (M, C, H, W) -> (M, C_name, H, W)."""
    if t.dim() == 2:
        t = t[None, None]
    elif t.dim() == 3:
        t = t[None]
    elif t.dim() != 4:
        raise TexreliefError(f"Material.{name}: expected (H, W), (C, H, W) or (M, C, H, W), got {tuple(t.shape)}")
    if t.shape[-1] < 1 or t.shape[-2] < 1:
        raise TexreliefError(f"Material.{name}: empty map {tuple(t.shape)}")
    c = t.shape[1]
    want = MAP_CHANNELS[name]
    if want == 1:
        t = t[:, :1]
    else:  # albedo / normal: gray broadcast to RGB, alpha ignored
        if c == 1 or c == 2:
            t = t[:, :1].expand(-1, 3, -1, -1)
        else:
            t = t[:, :3]
    if not torch.isfinite(t).all():
        raise TexreliefError(f"Material.{name}: map holds non-finite values")
    return t.contiguous()


def stack(materials: Sequence[Material]) -> Material:
    """One batched material, element i = ``materials[i]`` (maps resized to the largest
    of each kind is *not* done: the maps of one kind must have the same size)."""
    if not materials:
        raise TexreliefError("stack(): no materials given")
    out = {}
    for n in MAP_NAMES:
        ts = [getattr(m, n) for m in materials]
        shapes = {tuple(t.shape[1:]) for t in ts}
        if len(shapes) > 1:
            hw = max(t.shape[2] for t in ts), max(t.shape[3] for t in ts)
            ts = [t if tuple(t.shape[2:]) == hw else
                  torch.nn.functional.interpolate(t, size=hw, mode="bilinear", align_corners=False) for t in ts]
        out[n] = torch.cat([t.expand(max(1, t.shape[0]), -1, -1, -1) for t in ts], 0)
    flips = {m.flip_green for m in materials}
    if len(flips) > 1:
        raise TexreliefError("stack(): materials mix flip_green true and false")
    given = tuple(sorted(set().union(*[set(m.given) for m in materials])))
    return Material(**out, name=",".join(m.name for m in materials), flip_green=flips.pop(), given=given)


# ----------------------------------------------------------------------------- image files

def _png_header(path: str, head: bytes):
    """(width, height, bit depth, colour type) from a PNG's IHDR, or raise MapError."""
    if len(head) < 33 or head[12:16] != b"IHDR":
        raise MapError(f"{path}: truncated or corrupt PNG (no IHDR chunk)")
    w, h, depth, ctype = struct.unpack(">IIBB", head[16:26])
    return w, h, depth, ctype


def _png_check_chunks(path: str) -> None:
    """Refuse a PNG whose chunks (up to the first IDAT) declare more bytes than the file holds.

    OpenCV allocates an ancillary chunk's declared length before reading it: a 137-byte file whose
    PLTE or tEXt chunk declares 0xE7000018 bytes made it allocate (and zero) 3.7 GiB.
    """
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        pos = 8
        while pos + 8 <= size:
            f.seek(pos)
            n, kind = struct.unpack(">I4s", f.read(8))
            if n > 0x7FFFFFFF or pos + 12 + n > size:
                raise MapError(f"{path}: truncated or corrupt PNG (chunk {kind.decode('latin-1')!r} declares "
                               f"{n} bytes, the file has {max(0, size - pos - 12)} left)")
            if kind in (b"IDAT", b"IEND"):
                return
            pos += 12 + n


def read_image(path) -> np.ndarray:
    """Read an image file as float32 ``(H, W, C)`` in [0, 1], keeping 16 bits.

    PNGs are decoded by imageio's OpenCV plugin with ``IMREAD_UNCHANGED`` (Pillow
    cuts 16-bit colour PNGs to 8 bits); other formats by imageio's default
    plugin. No colour-space conversion is applied. Raises :class:`MapError`
    naming the file when it is missing, empty, unreadable, or larger than
    :data:`MAX_PIXELS`.
    """
    import imageio.v3 as iio

    path = os.fspath(path)
    if not os.path.exists(path):
        raise MapError(f"{path}: no such file")
    if os.path.isdir(path):
        raise MapError(f"{path}: is a folder, not an image")
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except OSError as e:
        raise MapError(f"{path}: cannot be read ({e.strerror})") from None
    if not head:
        raise MapError(f"{path}: empty file (0 bytes)")
    try:
        if head.startswith(b"\x89PNG\r\n\x1a\n"):
            w, h, _, _ = _png_header(path, head)
            if w * h > MAX_PIXELS:
                raise MapError(f"{path}: {w}x{h} pixels is above the limit of {MAX_PIXELS} pixels")
            _png_check_chunks(path)
            import cv2
            arr = iio.imread(path, plugin="opencv", flags=cv2.IMREAD_UNCHANGED)
            if arr is None:
                raise MapError(f"{path}: corrupt PNG")
        else:
            from PIL import Image
            old_limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, MAX_PIXELS  # Pillow's is process-wide
            try:  # Pillow checks the declared size in open(): warns above MAX_PIXELS, raises above twice it
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", Image.DecompressionBombWarning)
                    im = Image.open(path)
            except Image.DecompressionBombError:
                raise MapError(f"{path}: declared size is above the limit of {MAX_PIXELS} pixels "
                               "(decompression bomb?)") from None
            finally:
                Image.MAX_IMAGE_PIXELS = old_limit
            with im:
                if im.width * im.height > MAX_PIXELS:
                    raise MapError(f"{path}: {im.width}x{im.height} pixels is above the limit of {MAX_PIXELS} pixels")
                if im.mode in ("CMYK", "YCbCr", "LAB", "HSV"):
                    im = im.convert("RGB")
                elif im.mode == "P":
                    im = im.convert("RGBA")
                im.load()
                arr = np.asarray(im)
    except MapError:
        raise
    except Exception as e:  # noqa: BLE001 - every decoder failure is a bad file
        raise MapError(f"{path}: cannot decode image ({type(e).__name__}: {e})") from None
    arr = np.asarray(arr)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[0] == 0 or arr.shape[1] == 0 or arr.shape[2] == 0:
        raise MapError(f"{path}: empty image of shape {arr.shape}")
    if arr.dtype == np.uint8:
        out = arr.astype(np.float32) / 255.0
    elif arr.dtype == np.uint16:
        out = arr.astype(np.float32) / 65535.0
    elif arr.dtype == bool:
        out = arr.astype(np.float32)
    elif np.issubdtype(arr.dtype, np.floating):
        out = arr.astype(np.float32)
    else:
        info = np.iinfo(arr.dtype)
        out = (arr.astype(np.float64) / info.max).astype(np.float32)
    if not np.isfinite(out).all():
        raise MapError(f"{path}: image holds non-finite values")
    return np.clip(out, 0.0, 1.0)
