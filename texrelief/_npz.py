"""The ``.npz`` member of a dataset sample: a zip of ``.npy`` files, written here byte by byte.

``zipfile`` deflates with the standard library's zlib, whose fastest level takes ~45 ms of a
core for a 256x256 sample's 2.4 MB of float buffers (about twice the sample's rendering, so
``texrelief generate`` was bound by it). ISA-L (the ``isal`` package, in the ``data`` and
``dev`` extras) writes the same format (raw deflate, as zip's method 8) ~10x faster, as small
(1.34 MB against 1.32 for those buffers); ``zipfile`` has no way to take data compressed
elsewhere, so the members are laid out here: a local header, the data, then the central
directory and its end record, with the fields ``zipfile.ZipFile.writestr`` gives a
:class:`zipfile.ZipInfo` of the same name and date (``tests/test_data.py`` compares the bytes
with ``zipfile``'s, both deflated by zlib and stored), but for the system that made the file,
always Unix (3) here (``zipfile`` writes 0 on Windows), so the bytes are the same everywhere.
Members or a file past 4 GiB, which need zip64 records, are left to ``zipfile``.
"""
from __future__ import annotations

import io
import struct
import zipfile
import zlib

from ._checks import TexreliefError

_LOCAL = struct.Struct("<4s2B4HL2L2H")  # (zipfile's structFileHeader)
_CENTRAL = struct.Struct("<4s4B4HL2L5H2L")  # (structCentralDir)
_END = struct.Struct("<4s4H2LH")  # (structEndArchive)
_VERSION = 20  # (zipfile's DEFAULT_VERSION: the version that made the file and the one needed to extract it)
_UNIX = 3
_ATTR = 0o600 << 16  # (rw------- for Unix in the external attributes, as writestr gives a file of bytes)
_LIMIT = (1 << 32) - 1  # past this, zip64 records
#: ISA-L's level: 1 gives zlib level 1's size on these buffers (0: ~35% larger, no faster; 2-3: no smaller)
ISAL_LEVEL = 1


def deflater():
    """The ``isal_zlib`` module (raw deflate and crc32 with zlib's API), or a TexreliefError naming the extra."""
    try:
        from isal import isal_zlib
    except ImportError:
        raise TexreliefError("a deflated npz needs the isal package (ISA-L's deflate): pip install "
                             "'texrelief[data]', or write the buffers stored (generate --uncompressed)") from None
    return isal_zlib


def _dos(date_time: tuple) -> tuple:
    y, mo, d, h, mi, s = date_time
    return h << 11 | mi << 5 | s // 2, (y - 1980) << 9 | mo << 5 | d


def npz_bytes(members, compress: bool, date_time=(1980, 1, 1, 0, 0, 0), deflate=None, level: int = ISAL_LEVEL) -> bytes:
    """A zip of ``members`` (``(name, bytes-like)`` pairs, ASCII names) -> its bytes, deflated
    (method 8, by ``deflate``: a module with zlib's ``compressobj``; default ISA-L at ``level``) or
    stored (method 0); every member dated ``date_time``."""
    members = [(name, memoryview(data).cast("B")) for name, data in members]
    if compress and deflate is None:
        deflate = deflater()
    crc32 = getattr(deflate, "crc32", zlib.crc32)
    dostime, dosdate = _dos(date_time)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    out, central = io.BytesIO(), []
    for name, data in members:
        fname = name.encode("ascii")
        if compress:
            c = deflate.compressobj(level, deflate.DEFLATED, -15)  # (raw deflate: zip's method 8)
            body = c.compress(data) + c.flush()
        else:
            body = data
        offset = out.tell()
        if len(data) >= _LIMIT or len(body) >= _LIMIT or offset + len(body) + 30 + len(fname) >= _LIMIT:
            return _by_zipfile(members, compress, date_time)
        crc = crc32(data) & 0xFFFFFFFF
        out.write(_LOCAL.pack(b"PK\x03\x04", _VERSION, 0, 0, method, dostime, dosdate, crc, len(body), len(data),
                              len(fname), 0))
        out.write(fname)
        out.write(body)
        central.append(_CENTRAL.pack(b"PK\x01\x02", _VERSION, _UNIX, _VERSION, 0, 0, method, dostime, dosdate, crc,
                                     len(body), len(data), len(fname), 0, 0, 0, 0, _ATTR, offset) + fname)
    start = out.tell()
    for c in central:
        out.write(c)
    size = out.tell() - start
    if out.tell() >= _LIMIT or len(central) >= 0xFFFF:
        return _by_zipfile(members, compress, date_time)
    out.write(_END.pack(b"PK\x05\x06", 0, 0, len(central), len(central), size, start, 0))
    return out.getvalue()


def _by_zipfile(members, compress: bool, date_time) -> bytes:
    """zipfile's zip (zip64 records where needed), deflated by the standard library's zlib at level 1."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members:
            z.writestr(zipfile.ZipInfo(name, date_time), bytes(data),
                       compress_type=zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED,
                       compresslevel=1 if compress else None)
    return buf.getvalue()
