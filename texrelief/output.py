"""Writing results: 8-bit PNGs, ``buffers.npz``, contact sheets, atomic output folders."""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile

import numpy as np


def to_uint8(x) -> np.ndarray:
    """SCENE.md rounding: ``byte = floor(255 x + 0.5)`` after clamping to [0, 1]."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.floor(255.0 * x + 0.5).astype(np.uint8)


def write_png(path, image) -> None:
    """Write ``image (H, W, 3|1) or (H, W)`` float in [0, 1] (or uint8) as an 8-bit PNG."""
    import imageio.v3 as iio
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = to_uint8(a)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    iio.imwrite(path, a)


def contact_sheet(images, cols: int | None = None, gap: int = 4, background: int = 255) -> np.ndarray:
    """Tile ``images`` (each ``(H, W, 3)`` uint8 or float, same size) into one ``(H', W', 3)`` uint8 sheet."""
    imgs = [to_uint8(i) if np.asarray(i).dtype != np.uint8 else np.asarray(i) for i in images]
    if not imgs:
        raise ValueError("contact_sheet(): no images")
    imgs = [i if i.ndim == 3 else np.repeat(i[..., None], 3, 2) for i in imgs]
    h = max(i.shape[0] for i in imgs)
    w = max(i.shape[1] for i in imgs)
    n = len(imgs)
    cols = cols or int(np.ceil(np.sqrt(n)))
    rows = int(np.ceil(n / cols))
    sheet = np.full((rows * h + (rows + 1) * gap, cols * w + (cols + 1) * gap, 3), background, np.uint8)
    for k, im in enumerate(imgs):
        r, c = divmod(k, cols)
        y, x = gap + r * (h + gap), gap + c * (w + gap)
        sheet[y:y + im.shape[0], x:x + im.shape[1]] = im[..., :3]
    return sheet


def side_by_side(images, gap: int = 4) -> np.ndarray:
    """Panels in one row."""
    return contact_sheet(images, cols=len(images), gap=gap)


def write_result(out_dir, result, stem: str = "rgb", npz: bool = True, progress=None) -> list:
    """Write ``rgb_0000.png``... and ``buffers.npz`` of a :class:`RenderResult` into ``out_dir``
    (``progress``: optional callable ``progress(files_written, files)``, called after each file)."""
    files = []
    rgb = result.rgb.permute(0, 2, 3, 1).detach().to("cpu").double().numpy()
    total = rgb.shape[0] + int(npz)
    for i in range(rgb.shape[0]):
        p = os.path.join(out_dir, f"{stem}_{i:04d}.png")
        write_png(p, rgb[i])
        files.append(p)
        if progress is not None:
            progress(len(files), total)
    if npz:
        p = os.path.join(out_dir, "buffers.npz")
        np.savez(p, **result.numpy_buffers())
        files.append(p)
        if progress is not None:
            progress(len(files), total)
    return files


def make_out_folder(folder: str, out_dir: str, flag: str = "--out") -> None:
    """``os.makedirs(folder, exist_ok=True)`` for the output folder ``out_dir`` (the folder itself
    or its parent), with a :class:`~texrelief.TexreliefError` naming ``flag`` and ``out_dir``
    where ``out_dir`` is a file, or a folder on the way cannot be created."""
    from ._checks import TexreliefError
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise TexreliefError(f"{flag} {out_dir}: exists and is not a folder")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        raise TexreliefError(f"{flag} {out_dir}: cannot create the folder {e.filename or folder} "
                             f"({e.strerror or e})") from None


def _temporary_beside(out_dir: str, flag: str = "--out") -> str:
    """A new temporary folder beside the absolute path ``out_dir`` (its parents created), or a
    :class:`~texrelief.TexreliefError` naming ``flag`` and ``out_dir`` and why it cannot be
    written there."""
    from ._checks import TexreliefError
    parent = os.path.dirname(out_dir)
    make_out_folder(parent, out_dir, flag)
    if os.path.isdir(out_dir) and not os.access(out_dir, os.W_OK):
        raise TexreliefError(f"{flag} {out_dir}: the folder is not writable")
    try:
        return tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.tmp-", dir=parent)
    except OSError as e:
        raise TexreliefError(f"{flag} {out_dir}: cannot write in {parent} ({e.strerror or e})") from None


def check_out_dir(out_dir, flag: str = "--out") -> str:
    """The absolute path of ``out_dir``, once it is known that :func:`atomic_dir` can write
    there (a temporary folder beside it is made and removed); else a
    :class:`~texrelief.TexreliefError` naming it (after ``flag``, the option that gave it).
    For commands to call before long work."""
    out_dir = os.path.abspath(os.fspath(out_dir))
    os.rmdir(_temporary_beside(out_dir, flag))
    return out_dir


@contextlib.contextmanager
def atomic_dir(out_dir):
    """Yield a temporary folder beside ``out_dir``; on success its files move into ``out_dir``.

    Nothing half-written ever appears in ``out_dir``: on an error the temporary
    folder is removed and ``out_dir`` is left as it was. Files already in
    ``out_dir`` with other names are kept; those of the same name are replaced
    one by one, atomically.
    """
    out_dir = os.path.abspath(os.fspath(out_dir))
    tmp = _temporary_beside(out_dir)
    try:
        yield tmp
        if not os.path.exists(out_dir):
            os.rename(tmp, out_dir)
            return
        for root, _dirs, files in os.walk(tmp):
            rel = os.path.relpath(root, tmp)
            dst_root = os.path.normpath(os.path.join(out_dir, rel))
            os.makedirs(dst_root, exist_ok=True)
            for f in files:
                os.replace(os.path.join(root, f), os.path.join(dst_root, f))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
