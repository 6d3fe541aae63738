"""Hostile image files (issue part 2).

Truncated and corrupt PNG / JPEG, zero-byte files, random bytes, huge declared
sizes (decompression bombs: refused above ``MAX_PIXELS`` from the header, before
any decoding), 1x1 and 1xN maps, non-square maps, 1/2/4/8/16-bit gray, palette
(with and without transparency), gray + alpha, 16-bit RGB(A), CMYK JPEG: each
one either loads with the values it holds or is refused with a
:class:`texrelief.MapError` naming the file. Every file is crafted here (numpy,
imageio, Pillow, zlib), a few bytes to a few hundred.
"""
from __future__ import annotations

import contextlib
import io
import json
import struct
import time
import warnings
import zlib

import numpy as np
import pytest
import torch

import imageio.v3 as iio
from PIL import Image

import texrelief
from texrelief import MapError, Material, read_image, render
from texrelief.cli import main as cli_main
from texrelief.materials import MAX_PIXELS


# ----------------------------------------------------------------------------- crafting files

def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bytes(arr, depth: int, ctype: int, plte=None, trns: bytes | None = None, ihdr_size=None) -> bytes:
    """A PNG written by hand: ``arr (H, W[, C])`` of samples (palette indices for ``ctype`` 3), any bit depth."""
    arr = np.asarray(arr)
    h, w = arr.shape[:2]
    rows = []
    for r in range(h):
        row = arr[r].reshape(-1)
        if depth < 8:
            bits = "".join(format(int(x), f"0{depth}b") for x in row)
            bits += "0" * (-len(bits) % 8)
            data = bytes(int(bits[i:i + 8], 2) for i in range(0, len(bits), 8))
        elif depth == 8:
            data = row.astype(np.uint8).tobytes()
        else:
            data = row.astype(">u2").tobytes()
        rows.append(b"\x00" + data)  # filter type 0
    iw, ih = ihdr_size or (w, h)
    out = b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", iw, ih, depth, ctype, 0, 0, 0))
    if plte is not None:
        out += _chunk(b"PLTE", bytes(np.asarray(plte, np.uint8).reshape(-1)))
    if trns is not None:
        out += _chunk(b"tRNS", trns)
    return out + _chunk(b"IDAT", zlib.compress(b"".join(rows))) + _chunk(b"IEND", b"")


def bomb_png(w: int, h: int, depth: int = 8, ctype: int = 0) -> bytes:
    """Only an IHDR declaring ``w x h`` and a tiny IDAT (a few hundred zero bytes)."""
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(b"\x00" * 256))
            + _chunk(b"IEND", b""))


def jpeg_bytes(arr, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", **kw)
    return buf.getvalue()


def jpeg_declaring(w: int, h: int) -> bytes:
    """A small valid JPEG whose SOF0 frame header is patched to declare ``w x h``."""
    b = bytearray(jpeg_bytes(np.full((8, 8, 3), 128, np.uint8)))
    i = b.find(b"\xff\xc0")
    struct.pack_into(">HH", b, i + 5, h, w)
    return bytes(b)


RNG = np.random.default_rng(3)
RGB8 = RNG.integers(0, 256, (6, 10, 3), dtype=np.uint8)  # non-square
_y, _x = np.mgrid[0:12, 0:20]
SMOOTH = np.stack([_x * 12, _y * 20, 255 - _x * 6 - _y * 8], -1).astype(np.uint8)  # JPEG-friendly gradient


def _png8(arr) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="PNG")
    return buf.getvalue()


# ----------------------------------------------------------------------------- refused files

def _corrupt(b: bytes, at: int, n: int = 24) -> bytes:
    bb = bytearray(b)
    bb[at:at + n] = np.random.default_rng(at).integers(0, 256, n, dtype=np.uint8).tobytes()
    return bytes(bb)


def _bad_crc(b: bytes) -> bytes:
    bb = bytearray(b)
    bb[29] ^= 0xFF  # the IHDR CRC
    return bytes(bb)


PNG = _png8(RGB8)
JPG = jpeg_bytes(RGB8, quality=90)
REFUSED = {
    "empty.png": b"",
    "empty.jpg": b"",
    "signature_only.png": PNG[:8],
    "half_ihdr.png": PNG[:20],
    "no_idat.png": PNG[:33],
    "truncated_half.png": PNG[:len(PNG) // 2],
    "truncated_last_byte.png": PNG[:-13],  # IEND cut off and the IDAT's CRC damaged
    "corrupt_idat.png": _corrupt(PNG, 45),
    "bad_ihdr_crc.png": _bad_crc(PNG),
    "zero_width.png": bomb_png(0, 4),
    "zero_height.png": bomb_png(4, 0),
    "bad_depth.png": bomb_png(4, 4, depth=3),
    "truncated_header.jpg": JPG[:10],
    "truncated_half.jpg": JPG[:len(JPG) // 2],
    "corrupt_header.jpg": JPG[:2] + _corrupt(JPG[2:], 0, 40),
    "soi_only.jpg": b"\xff\xd8",
    "random.png": np.random.default_rng(1).bytes(300),
    "random.jpg": np.random.default_rng(2).bytes(300),
    "random_png_signature.png": b"\x89PNG\r\n\x1a\n" + np.random.default_rng(4).bytes(300),
    "text.png": b"this is not an image\n",
    "scene.json.png": b'{"grid": 4}',
}


@pytest.mark.parametrize("name", sorted(REFUSED))
def test_broken_file_is_refused_naming_the_file(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(REFUSED[name])
    t = time.perf_counter()
    with pytest.raises(MapError) as e:
        read_image(p)
    assert str(p) in str(e.value)
    assert time.perf_counter() - t < 5
    q = tmp_path / ("height_" + name)  # through Material.load: the same error, naming that file
    q.write_bytes(REFUSED[name])
    with pytest.raises(MapError) as e:
        Material.load(albedo=None, height=str(q))
    assert str(q) in str(e.value)


def test_missing_file_and_folder_are_refused_naming_them(tmp_path):
    with pytest.raises(MapError, match="no such file") as e:
        read_image(tmp_path / "nope.png")
    assert str(tmp_path / "nope.png") in str(e.value)
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(MapError, match="folder") as e:
        read_image(tmp_path / "dir.png")
    assert str(tmp_path / "dir.png") in str(e.value)


@pytest.mark.parametrize("w,h", [(100_000, 100_000), (1 << 31, 1), (16385, 16384), (2 ** 32 - 1, 2 ** 32 - 1)])
def test_png_bomb_is_refused_from_its_header_naming_the_limit(tmp_path, w, h):
    p = tmp_path / "bomb.png"
    p.write_bytes(bomb_png(w, h, depth=16, ctype=6))
    t = time.perf_counter()
    with pytest.raises(MapError) as e:
        read_image(p)
    assert time.perf_counter() - t < 10  # a hang guard; "before decoding" is the memory check below
    msg = str(e.value)
    assert str(p) in msg and str(MAX_PIXELS) in msg and f"{w}x{h}" in msg
    _assert_refused_without_allocating(p)


@pytest.mark.parametrize("w,h", [(60_000, 60_000), (20_000, 20_000), (65_535, 65_535)])
def test_jpeg_bomb_is_refused_naming_the_file_and_the_limit(tmp_path, w, h):
    """Pillow's own DecompressionBombError (above 2 x its limit) and its warning (above 1 x) must not leak:
    one MapError naming the file and the documented limit, whatever the size."""
    p = tmp_path / "bomb.jpg"
    p.write_bytes(jpeg_declaring(w, h))
    t = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with pytest.raises(MapError) as e:
            read_image(p)
    assert not [w for w in caught if "DecompressionBomb" in w.category.__name__], \
        "Pillow's DecompressionBombWarning leaks (printed on the command's stderr)"
    assert time.perf_counter() - t < 10  # a hang guard; "before decoding" is the memory check below
    msg = str(e.value)
    assert str(p) in msg and str(MAX_PIXELS) in msg, msg
    _assert_refused_without_allocating(p)


def _assert_refused_without_allocating(p):
    """Refused before decoding: the smallest bomb here declares 1.2 GB of pixels (20000^2 8-bit RGB)."""
    outcome, grew_mib = _in_child(read_image, p)  # peak memory is per process: measure in a fresh fork
    assert outcome.startswith("MapError") and str(p) in outcome, outcome
    assert grew_mib < 256, f"refusing {p.name} raised peak memory by {grew_mib:.0f} MiB"


def test_bomb_through_the_command_is_exit_2_naming_the_file(tmp_path):
    (tmp_path / "h.png").write_bytes(bomb_png(100_000, 100_000))
    (tmp_path / "a.jpg").write_bytes(jpeg_declaring(60_000, 60_000))
    for mat in ({"height": "h.png"}, {"albedo": "a.jpg"}):
        p = tmp_path / "scene.json"
        p.write_text(json.dumps({"material": mat, "grid": 2, "image": {"width": 4, "height": 4}}))
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = cli_main(["render", str(p), "--out", str(tmp_path / "out")])
        assert rc == 2
        assert str(tmp_path / next(iter(mat.values()))) in err.getvalue() and "Traceback" not in err.getvalue()
        assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- files that load

def _write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def _tiny_render(**maps):
    """Material.load + a 6x5 render through every shading path: finite, in [0, 1]."""
    mat = Material.load(**{k: str(v) for k, v in maps.items()})
    for mode, normal in (("none", "geometry"), ("relief", "map")):
        scene, cams = texrelief.scene_from_dict(
            {"grid": 3, "normal": normal, "parallax": {"mode": mode, "layers": 4},
             "cameras": [{"eye": [0, 3, 0], "up": [0, 0, -1]}, {"eye": [1, 1, 1]}],
             "image": {"width": 6, "height": 5}}, material=mat)
        res = render(scene, cams)
        for f in ("rgb", "depth", "position", "normal", "uv", "albedo", "ao"):
            assert torch.isfinite(getattr(res, f)).all(), f
        assert res.rgb.min() >= 0 and res.rgb.max() <= 1 and res.mask.any()
    return mat


@pytest.mark.parametrize("depth", [1, 2, 4, 8, 16])
def test_gray_png_of_every_bit_depth_is_exact(tmp_path, depth):
    a = (np.arange(3 * 7).reshape(3, 7) * 37) % (1 << depth)
    p = _write(tmp_path, f"g{depth}.png", png_bytes(a, depth, 0))
    got = read_image(p)
    assert got.shape == (3, 7, 1) and got.dtype == np.float32
    np.testing.assert_allclose(got[..., 0], a / ((1 << depth) - 1), rtol=0, atol=1e-7)
    mat = _tiny_render(height=p, albedo=p)
    assert mat.height.shape == (1, 1, 3, 7) and mat.albedo.shape == (1, 3, 3, 7)
    assert torch.equal(mat.albedo[0, 0], mat.albedo[0, 2])  # gray broadcast to RGB


@pytest.mark.parametrize("depth", [1, 2, 4, 8])
def test_palette_png_gives_its_palette_colours(tmp_path, depth):
    n = 1 << depth
    pal = (np.arange(n * 3).reshape(n, 3) * 53 + 7) % 256
    a = (np.arange(4 * 5).reshape(4, 5) * 3) % n
    p = _write(tmp_path, f"p{depth}.png", png_bytes(a, depth, 3, plte=pal))
    got = read_image(p)
    assert got.shape[:2] == (4, 5) and got.shape[2] in (3, 4)
    np.testing.assert_array_equal(np.round(got[..., :3] * 255).astype(int), pal[a])
    mat = _tiny_render(albedo=p, normal=p)
    np.testing.assert_array_equal(np.round(mat.albedo[0].permute(1, 2, 0).numpy() * 255).astype(int), pal[a])


def test_palette_with_transparency_keeps_rgb_and_ignores_alpha(tmp_path):
    pal = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]])
    a = np.array([[0, 1, 2, 3], [3, 2, 1, 0]])
    p = _write(tmp_path, "pt.png", png_bytes(a, 8, 3, plte=pal, trns=bytes([255, 0, 128])))
    got = read_image(p)
    np.testing.assert_array_equal(np.round(got[..., :3] * 255).astype(int), pal[a])
    mat = _tiny_render(albedo=p)
    np.testing.assert_array_equal(np.round(mat.albedo[0].permute(1, 2, 0).numpy() * 255).astype(int), pal[a])
    # Pillow's own P + transparency PNG as well
    q = tmp_path / "pillow_pt.png"
    im = Image.fromarray(RGB8).convert("P", palette=Image.ADAPTIVE, colors=8)
    im.save(q, transparency=0)
    want = np.asarray(im.convert("RGB"))
    np.testing.assert_array_equal(np.round(read_image(q)[..., :3] * 255).astype(np.uint8), want)


@pytest.mark.parametrize("depth", [8, 16])
def test_gray_alpha_png_is_gray(tmp_path, depth):
    g = np.array([[0, 1000 % (1 << depth), (1 << depth) - 1], [7, 9, 3]])
    alpha = np.array([[(1 << depth) - 1, 0, 5], [1, 2, 3]])
    p = _write(tmp_path, f"la{depth}.png", png_bytes(np.stack([g, alpha], -1), depth, 4))
    got = read_image(p)
    mat = _tiny_render(albedo=p, height=p, ao=p)
    for t in (mat.height[0, 0], mat.ao[0, 0], mat.albedo[0, 0], mat.albedo[0, 1], mat.albedo[0, 2]):
        np.testing.assert_allclose(t.numpy(), g / ((1 << depth) - 1), rtol=0, atol=1e-7)
    assert got.shape[:2] == (2, 3)


def test_pillow_la_png(tmp_path):
    p = tmp_path / "la.png"
    Image.fromarray(RGB8[..., 0]).convert("LA").save(p)
    mat = _tiny_render(height=p)
    np.testing.assert_array_equal(np.round(mat.height[0, 0].numpy() * 255).astype(np.uint8), RGB8[..., 0])


@pytest.mark.parametrize("channels", [3, 4])
def test_16_bit_colour_png_keeps_16_bits(tmp_path, channels):
    a = np.random.default_rng(channels).integers(0, 65536, (5, 3, channels), dtype=np.uint16)
    a[0, 0, :3] = [1, 2, 65535]  # odd low bytes: any 8-bit cut would show
    p = tmp_path / f"c16_{channels}.png"
    iio.imwrite(p, a, plugin="opencv")
    got = read_image(p)
    assert got.shape == (5, 3, channels)
    np.testing.assert_array_equal(np.round(got.astype(np.float64) * 65535).astype(np.uint16), a)
    mat = _tiny_render(normal=p, albedo=p)
    np.testing.assert_array_equal(np.round(mat.normal[0].permute(1, 2, 0).double().numpy() * 65535).astype(np.uint16),
                                  a[..., :3])


def test_16_bit_rgb_with_trns_written_by_hand(tmp_path):
    a = np.array([[[1000, 2, 65535], [0, 3, 9]]], np.uint16)
    p = _write(tmp_path, "rgb16t.png", png_bytes(a, 16, 2, trns=struct.pack(">HHH", 0, 3, 9)))
    got = read_image(p)
    np.testing.assert_array_equal(np.round(got[..., :3].astype(np.float64) * 65535).astype(np.uint16), a)


def test_16_bit_gray_png_is_exact(tmp_path):
    a = np.array([[0, 1, 255, 256, 32767, 65534, 65535]], np.uint16)
    p = tmp_path / "g16.png"
    iio.imwrite(p, a, plugin="opencv")
    np.testing.assert_array_equal(np.round(read_image(p)[..., 0].astype(np.float64) * 65535).astype(np.uint16), a)
    _tiny_render(height=p, ao=p)


def test_cmyk_jpeg_is_read_as_rgb(tmp_path):
    p = tmp_path / "cmyk.jpg"
    Image.fromarray(SMOOTH).convert("CMYK").save(p, quality=95)
    assert Image.open(p).mode == "CMYK"
    got = read_image(p)
    assert got.shape == (12, 20, 3)
    assert np.abs(got * 255 - SMOOTH).max() < 24  # lossy, but the colours and not their inverses
    _tiny_render(albedo=p, normal=p)


def test_gray_and_rgb_jpeg(tmp_path):
    p = _write(tmp_path, "rgb.jpg", jpeg_bytes(SMOOTH, quality=95))
    got = read_image(p)
    assert got.shape == (12, 20, 3) and np.abs(got * 255 - SMOOTH).max() < 24
    np.testing.assert_array_equal(np.round(got * 255).astype(np.uint8), np.asarray(Image.open(p).convert("RGB")))
    q = _write(tmp_path, "gray.jpg", jpeg_bytes(SMOOTH[..., 1], quality=95))
    assert read_image(q).shape == (12, 20, 1)
    _tiny_render(albedo=p, height=q)


def test_corrupt_jpeg_scan_data_loads_or_is_refused(tmp_path):
    """libjpeg conceals damage inside the entropy-coded data; either outcome is fine, nothing else is."""
    jpg = jpeg_bytes(SMOOTH, quality=90)
    for at in (len(jpg) // 2, len(jpg) - 40):
        p = _write(tmp_path, f"c{at}.jpg", _corrupt(jpg, at, 16))
        try:
            got = read_image(p)
        except MapError as e:
            assert str(p) in str(e)
        else:
            assert got.shape == (12, 20, 3) and np.isfinite(got).all() and got.min() >= 0 and got.max() <= 1


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (2, 31)])
def test_tiny_and_thin_maps(tmp_path, shape):
    a = (np.arange(np.prod(shape)).reshape(shape) * 29 + 3) % 256
    p = _write(tmp_path, "m.png", png_bytes(a, 8, 0))
    got = read_image(p)
    np.testing.assert_array_equal(np.round(got[..., 0] * 255).astype(int), a)
    mat = _tiny_render(height=p, albedo=p, normal=p, ao=p)
    assert tuple(mat.height.shape[2:]) == shape


def test_one_pixel_map_is_constant_everywhere(tmp_path):
    p = _write(tmp_path, "one.png", png_bytes(np.array([[[10, 200, 30]]]), 8, 2))
    mat = Material.load(albedo=str(p))
    scene, cams = texrelief.scene_from_dict({"grid": 2, "normal": "flat", "ao": False,
                                             "phong": {"ka": 1.0, "kd": 0.0, "ks": 0.0},
                                             "cameras": [{"eye": [0.3, 1.0, 1.2]}],
                                             "image": {"width": 7, "height": 5}}, material=mat)
    res = render(scene, cams)
    m = res.mask
    assert m.any()
    rgb = res.rgb.permute(0, 2, 3, 1)[m]
    torch.testing.assert_close(rgb, torch.tensor([10, 200, 30], dtype=rgb.dtype).div(255).expand_as(rgb))


def test_other_formats_pillow_reads(tmp_path):
    for name, kw in (("a.bmp", {}), ("a.tiff", {}), ("a.gif", {}), ("a.webp", {"lossless": True})):
        p = tmp_path / name
        try:
            Image.fromarray(RGB8).save(p, **kw)
        except (OSError, KeyError):  # format not built into this Pillow
            continue
        got = read_image(p)
        assert got.shape[:2] == (6, 10) and np.isfinite(got).all() and got.min() >= 0 and got.max() <= 1
        if name != "a.gif":  # gif is palettised
            np.testing.assert_array_equal(np.round(got[..., :3] * 255).astype(np.uint8), RGB8)
    p = tmp_path / "g16.tiff"
    Image.fromarray(np.array([[0, 1, 65535]], np.uint16)).save(p)
    np.testing.assert_array_equal(np.round(read_image(p)[..., 0] * 65535).astype(int), [[0, 1, 65535]])


def test_pillow_written_png_variants(tmp_path):
    for mode in ("1", "L", "P", "RGB", "RGBA", "LA"):
        p = tmp_path / f"{mode}.png"
        im = Image.fromarray(RGB8)
        im = im.convert(mode) if mode != "P" else im.convert("P", palette=Image.ADAPTIVE, colors=16)
        im.save(p)
        got = read_image(p)
        want = np.asarray(im.convert("RGBA" if mode in ("RGBA", "LA") else ("L" if mode in ("1", "L") else "RGB")))
        if want.ndim == 2:
            want = want[..., None]
        assert got.shape[:2] == (6, 10)
        np.testing.assert_array_equal(np.round(got[..., :want.shape[2]] * 255).astype(np.uint8)[..., :1],
                                      want[..., :1])


# ----------------------------------------------------------------------------- fuzzed files

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

_SEEDS = {"png8": PNG, "png16": None, "jpg": JPG, "palette": None}


def _seed_files():
    out = dict(_SEEDS)
    buf = io.BytesIO()
    Image.fromarray(RGB8).convert("P", palette=Image.ADAPTIVE, colors=8).save(buf, format="PNG")
    out["palette"] = buf.getvalue()
    import cv2
    ok, enc = cv2.imencode(".png", (RGB8.astype(np.uint16) * 257)[..., ::-1])
    out["png16"] = enc.tobytes()
    return out


SEED_FILES = _seed_files()


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(sorted(SEED_FILES)), st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)),
                                                     min_size=1, max_size=6), st.integers(0, 10_000), st.booleans())
def test_damaged_image_loads_or_is_refused_naming_the_file(tmp_path_factory, kind, flips, cut, truncate):
    """Random byte changes (headers included) and truncations of valid files: a MapError naming the
    file, or an image of finite values in [0, 1]; never another exception, a hang or a crash."""
    data = bytearray(SEED_FILES[kind])
    for at, value in flips:
        data[at % len(data)] = value
    if truncate:
        data = data[:cut % len(data)]
    p = tmp_path_factory.mktemp("dmg") / ("map.jpg" if kind == "jpg" else "map.png")
    p.write_bytes(bytes(data))
    t = time.perf_counter()
    try:
        got = read_image(p)
    except MapError as e:
        assert str(p) in str(e)
    else:
        assert got.ndim == 3 and got.dtype == np.float32 and np.isfinite(got).all()
        assert got.min() >= 0 and got.max() <= 1
    assert time.perf_counter() - t < 5


@pytest.mark.parametrize("chunk", [b"PLTE", b"tEXt", b"zTXt", b"iCCP"])
def test_png_chunk_declaring_a_huge_length_is_refused_without_allocating_it(tmp_path, chunk):
    """A 100-byte PNG whose chunk before IDAT declares 1 GiB: OpenCV allocated (and zeroed) the declared
    length before finding the file too short (0xE7000018 bytes: 3.7 GiB and seconds, for 137 bytes)."""
    ihdr = struct.pack(">IIBBBBB", 4, 4, 8, 3 if chunk == b"PLTE" else 0, 0, 0, 0)
    data = (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + struct.pack(">I", 1 << 30) + chunk + b"\x00" * 12
            + _chunk(b"IDAT", zlib.compress(b"\x00" * 20)) + _chunk(b"IEND", b""))
    p = _write(tmp_path, "huge_chunk.png", data)
    t = time.perf_counter()
    outcome, grew_mib = _in_child(read_image, p)  # peak memory is per process: measure in a fresh fork
    assert outcome.startswith("MapError") and str(p) in outcome, outcome
    assert grew_mib < 256, f"reading a {len(data)}-byte file raised peak memory by {grew_mib:.0f} MiB"
    assert time.perf_counter() - t < 10  # a hang guard; the memory bound above is the check


def _in_child(fn, *args):
    """Run ``fn(*args)`` in a forked child: ("MapError: message" | "ok" | "Other: ...", peak MiB it added)."""
    import os
    import resource
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        try:
            os.close(r)
            rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            try:
                fn(*args)
                res = "ok"
            except MapError as e:
                res = f"MapError: {e}"
            except BaseException as e:  # noqa: BLE001 - reported to the parent
                res = f"{type(e).__name__}: {e}"
            grew = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
            os.write(w, json.dumps([res, grew]).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        out = f.read()
    os.waitpid(pid, 0)
    return tuple(json.loads(out.decode())) if out else ("child died", float("inf"))
