"""The figures' containers and images: panels, figures, the labelled side-by-side sheets, and
small copies for the README (used by :mod:`texrelief.figures`)."""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .cameras import Cameras
from .output import contact_sheet, to_uint8
from .render import RenderResult
from .scene import Scene, scene_to_dict


@dataclass
class Panel:
    """One rendered panel: its scene, cameras (one view), preset, and what was rendered.

    ``result`` is kept only with ``make_figures(keep_results=True)``.
    """

    key: str
    label: str
    scene: Scene
    cameras: Cameras
    preset: str
    json_file: str = ""
    seconds: float = 0.0
    result: RenderResult | None = None

    def scene_dict(self, texture_size: int | None = None) -> dict:
        mat = {"preset": self.preset}
        if texture_size is not None:
            mat["size"] = int(texture_size)
        return scene_to_dict(self.scene, self.cameras, material=mat)


@dataclass
class Figure:
    """One figure: its file, caption and panels (``cols`` panels per row)."""

    key: str
    number: str
    title: str
    caption: str
    panels: list
    cols: int = 2
    file: str = ""
    facts: dict = field(default_factory=dict)
    #: derived images shown after the panels, ``(label, (H, W, 3) float image)`` (no scene file)
    extras: list = field(default_factory=list)


@dataclass
class FigureSet:
    """What :func:`make_figures` wrote: the figures, the study, ``index.md``, the time taken."""

    out_dir: str
    figures: list
    study: object | None
    index: str
    seconds: float

    def figure(self, key: str) -> Figure:
        for f in self.figures:
            if f.key == key or f.number == key:
                return f
        raise KeyError(key)

    @property
    def files(self) -> list:
        out = [f.file for f in self.figures] + [p.json_file for f in self.figures for p in f.panels]
        if self.study is not None:
            out += ["parallax_error.png", "parallax_error.json"]
        return out + ["index.md"]



def rgb_image(result: RenderResult, i: int = 0) -> np.ndarray:
    return result.rgb[i].permute(1, 2, 0).detach().cpu().double().numpy()


def labelled(img: np.ndarray, label: str) -> np.ndarray:
    """The panel with its label written in the top-left corner (white on a dark band)."""
    from PIL import Image, ImageDraw, ImageFont
    im = Image.fromarray(to_uint8(img))
    d = ImageDraw.Draw(im)
    size = max(10, im.height // 24)
    try:
        font = ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    x0, y0, x1, y1 = d.textbbox((6, 4), label, font=font)
    d.rectangle((0, 0, x1 + 6, y1 + 4), fill=(0, 0, 0))
    d.text((6, 4), label, fill=(255, 255, 255), font=font)
    return np.asarray(im)


def compose(fig: Figure) -> np.ndarray:
    imgs = [labelled(rgb_image(p.result), p.label) for p in fig.panels]
    imgs += [labelled(img, label) for label, img in fig.extras]
    return contact_sheet(imgs, cols=min(fig.cols, len(imgs)), gap=4, background=255)


def write_docs_copies(fs: FigureSet, docs_dir, max_width: int = 800, colors: int = 256) -> list:
    """Small copies of the figures and the plot for the README: figures at most ``max_width`` wide,
    all as palette PNGs of ``colors`` colours. Returns the paths written."""
    from PIL import Image
    os.makedirs(docs_dir, exist_ok=True)
    names = [f.file for f in fs.figures] + (["parallax_error.png"] if fs.study is not None else [])
    out = []
    for n in names:
        with Image.open(os.path.join(fs.out_dir, n)) as im:
            im = im.convert("RGB")
            if im.width > max_width and n != "parallax_error.png":  # the plot keeps its size (line art)
                im = im.resize((max_width, max(1, round(im.height * max_width / im.width))), Image.LANCZOS)
            im = im.quantize(colors=colors, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
            p = os.path.join(docs_dir, n)
            im.save(p, optimize=True)
            out.append(p)
    return out
