"""``texrelief figures``: the report, figure by figure, and its open question answered.

:func:`make_figures` re-creates each experiment of the report with the built-in
presets and writes, into one folder:

* one PNG per figure (side-by-side panels where the report compares settings),
* next to it, the scene file of every panel (``<figure>.<panel>.json``, material
  ``{"preset": NAME}``), so ``texrelief render FILE --out DIR`` re-renders it,
* ``parallax_error.png`` / ``parallax_error.json``: the parallax error study of
  :mod:`texrelief.study`, and
* ``index.md``: a caption line per figure, then the study's tables and what they show.

Figures (report numbering): 4 Phong halo; 5 displacement with a 100 and a 1000
grid (render times measured); 7 Phong alone vs normal mapping; 8 and 9 without vs
with the AO map (whole view, zoom on the darkest area); 11 no parallax vs
``offset``; 12 simple parallax at a grazing angle; 13 without vs with the
division by v_z; 14 without vs with discard; 15 (beyond the report) ``steep``,
``occlusion`` and ``relief`` next to the true displaced geometry. The containers and the
image composition are in :mod:`texrelief.panels`; the study and its text in :mod:`texrelief.study`.
"""
from __future__ import annotations

import copy
import json
import math
import os
import time

import numpy as np
import torch

from ._checks import TexreliefError
from .cameras import Cameras
from .materials import Material
from .output import atomic_dir, check_out_dir, write_png
from .panels import Figure, FigureSet, Panel, compose, rgb_image, write_docs_copies
from .render import RenderResult, render
from .scene import Parallax, Scene
from .study import describe_findings, describe_method

#: parallax height scale of figures 11-15 and of the study (world units; see texrelief.study)
PARALLAX_SCALE = 0.1
#: the grazing view of figures 12, 13 and 15: a camera 0.35 above the surface, about 2 units from where it
#: looks; its rays meet the surface at 6 (far end) to 30 degrees (bottom of the image)
GRAZING_EYE, GRAZING_TARGET, GRAZING_FOV = (0.83, 0.35, 1.6), (0.25, 0.0, 0.33), 40.0
#: where the zoom of figure 12 looks (mortar intersections), from the same eye
GRAZING_ZOOM_TARGET, GRAZING_ZOOM_FOV = (0.05, 0.0, -0.15), 14.0
#: the oblique view of figures 4, 7 and 8 (the specular reflection of the light is in the frame)
TOP_EYE = (0.0, 1.8, 1.6)
#: the side view of figure 5
SIDE_EYE, SIDE_TARGET = (2.2, 0.9, 0.9), (0.0, 0.05, 0.0)


# ----------------------------------------------------------------------------- helpers

def _render_synced(scene: Scene, cams: Cameras):
    t0 = time.perf_counter()
    res = render(scene, cams)
    if res.rgb.device.type == "cuda":
        torch.cuda.synchronize(res.rgb.device)
    return res, time.perf_counter() - t0


def _where(result: RenderResult) -> str:
    dev = result.rgb.device
    if dev.type == "cuda":
        return f"on {torch.cuda.get_device_name(dev)}"
    return f"on the CPU, {torch.get_num_threads()} thread{'s' if torch.get_num_threads() > 1 else ''}"


def time_renders(scenes, cams: Cameras, repeats: int = 5) -> list:
    """The best of ``repeats`` render times of each scene, after one warm-up render of each.

    The scenes are timed in turn, round after round, so that a burst of load from
    another process on a shared machine slows them alike; the minimum is the
    least disturbed run. Returns ``[(result, seconds), ...]``.
    """
    out = [list(_render_synced(sc, cams)) for sc in scenes]
    best = [math.inf] * len(scenes)
    for _ in range(repeats):
        for i, sc in enumerate(scenes):
            out[i][0], dt = _render_synced(sc, cams)
            best[i] = min(best[i], dt)
    return [(o[0], b) for o, b in zip(out, best)]


def _uv_error_vs_truth(par: RenderResult, truth: RenderResult, cams: Cameras, top: float, texture_size: int):
    """Mean uv error (texels) of a parallax render against the displaced truth, with the study's pixel rule."""
    from .study import entry_inside, uv_error_texels
    mask = truth.mask & par.mask & entry_inside(par, cams, top)
    e = uv_error_texels(par, truth, mask, texture_size)
    return float(e.mean()) if e.numel() else float("nan")


def _view_z(result: RenderResult, cams: Cameras) -> torch.Tensor:
    """v_z (the normal component of the unit vector to the eye) at the drawn pixels of a flat render."""
    v = torch.nn.functional.normalize(cams.eye.to(result.position.dtype)[:, :, None, None] - result.position, dim=1)
    return v[:, 1][result.mask]


def _most_darkened_point(without: RenderResult, with_ao: RenderResult, margin: float = 0.2) -> tuple:
    """World point (x, y, z) drawn at the centre of the image window that AO darkens most."""
    d = (without.rgb - with_ao.rgb).mean(1, keepdim=True)[:1].double().cpu()
    d = torch.where(with_ao.mask[:1, None].cpu(), d, torch.zeros_like(d))
    h, w = d.shape[-2:]
    k = max(3, min(h, w) // 8) | 1
    pooled = torch.nn.functional.avg_pool2d(d, k, stride=1, padding=k // 2, count_include_pad=False)[0, 0]
    i0, i1, j0, j1 = int(margin * h), int((1 - margin) * h), int(margin * w), int((1 - margin) * w)
    sub = pooled[i0:i1, j0:j1]
    i, j = divmod(int(torch.argmax(sub)), sub.shape[1])
    return tuple(float(x) for x in with_ao.position[0, :, i + i0, j + j0].cpu())


# ----------------------------------------------------------------------------- the figures

class _Maker:
    def __init__(self, size: int, fine_grid: int, texture_size: int | None, device, timing_repeats: int):
        self.size = int(size)
        self.fine_grid = int(fine_grid)
        self.texture_size = texture_size
        self.device = device
        self.repeats = timing_repeats
        self._materials = {}

    def material(self, name: str) -> Material:
        if name not in self._materials:
            self._materials[name] = Material.preset(name, size=self.texture_size, device=self.device)
        return self._materials[name]

    def texels(self, name: str) -> int:
        return int(self.material(name).height.shape[-1])

    def panel(self, key, label, preset, cams, **scene_kw) -> Panel:
        scene = Scene(material=self.material(preset), **scene_kw)
        res, dt = _render_synced(scene, cams)
        return Panel(key=key, label=label, scene=scene, cameras=cams, preset=preset, seconds=dt, result=res)

    def cams(self, eye, target=(0.0, 0.0, 0.0), fov_y=45.0, up=(0.0, 1.0, 0.0)) -> Cameras:
        return Cameras.look_at(eye, target, up, fov_y, self.size, self.size, device=self.device)

    # -- report Fig. 4
    def fig04(self) -> Figure:
        p = self.panel("phong", "Phong alone, flat normals", "stones", self.cams(TOP_EYE), grid=100,
                       displace=False, normal="flat", ao=False)
        return Figure("fig04_phong_halo", "4", "Phong alone: the specular halo",
                      "Phong alone on the flat stones texture (light at (0, 2, 0), K_a 0.2, K_d 0.8, K_s 0.6, "
                      "e_s 256, flat normals, no displacement): every normal points up, so the light is mirrored "
                      "as one round specular halo over the stones, as in the report.", [p], cols=1)

    # -- report Fig. 5
    def fig05(self) -> Figure:
        side = self.cams(SIDE_EYE, SIDE_TARGET, fov_y=38.0)
        # zoom on stone borders: a narrow view from the same eye
        zoom = self.cams(SIDE_EYE, (0.15, 0.08, 0.25), fov_y=12.0)
        kw = dict(height_scale=0.2, displace=True, normal="flat", ao=False)
        coarse = self.panel("grid100", "grid 100x100", "stones", side, grid=100, **kw)
        fine = self.panel(f"grid{self.fine_grid}", f"grid {self.fine_grid}x{self.fine_grid}", "stones", side,
                          grid=self.fine_grid, **kw)
        timed = time_renders([coarse.scene, fine.scene], side, self.repeats)
        (coarse.result, coarse.seconds), (fine.result, fine.seconds) = timed
        zc = self.panel("grid100_zoom", "grid 100, zoom on stone borders", "stones", zoom, grid=100, **kw)
        zf = self.panel(f"grid{self.fine_grid}_zoom", f"grid {self.fine_grid}, same zoom", "stones", zoom,
                        grid=self.fine_grid, **kw)
        a, b = coarse.result, fine.result
        both = a.mask & b.mask
        diff = (a.rgb - b.rgb).abs().amax(1)[both]
        frac = float((diff > 8 / 255).double().mean()) if diff.numel() else 0.0
        ratio = fine.seconds / max(coarse.seconds, 1e-9)
        facts = {"seconds_grid100": coarse.seconds, f"seconds_grid{self.fine_grid}": fine.seconds,
                 "slowdown": ratio, "pixels_differing": frac}
        cap = (f"Height-map displacement (scale 0.2) of the stones, flat normals, seen from the side. "
               f"Left: the report's 100x100 grid, rendered in {1000 * coarse.seconds:.0f} ms; right: "
               f"{self.fine_grid}x{self.fine_grid}, rendered in {1000 * fine.seconds:.0f} ms "
               f"({ratio:.1f}x slower; best of {self.repeats} renders at {self.size}x{self.size}, "
               f"{_where(coarse.result)}). Only {100 * frac:.1f}% of the pixels change by more than 8/255. The zooms "
               "(bottom) show why the report found the borders between stones no better: the finer grid smooths "
               "the saw-teeth of the 100-grid's cliffs, but the texture is a top view, so a cliff wall is still "
               "the few texels of the border stretched down it, and flat normals give it no shading.")
        return Figure("fig05_displacement_grids", "5", "Displacement: 100x100 vs a fine grid", cap,
                      [coarse, fine, zc, zf], cols=2, facts=facts)

    # -- report Fig. 7
    def fig07(self) -> Figure:
        c = self.cams(TOP_EYE)
        kw = dict(grid=100, height_scale=0.2, displace=True, ao=False)
        a = self.panel("phong", "Phong alone (flat normals)", "stones", c, normal="flat", **kw)
        b = self.panel("normal_map", "normal mapping", "stones", c, normal="map", **kw)
        return Figure("fig07_normal_mapping", "7", "Phong alone vs normal mapping",
                      "Left: Phong alone (flat normals) on the displaced stones; right: with the normal map (both "
                      "with the displacement, as in the report). The halo is gone: each stone catches the light on "
                      "its own top and its slopes turn away from it, so the stones look wet rather than lit by one "
                      "spotlight.", [a, b], cols=2)

    # -- report Fig. 8 and 9
    def fig08_09(self) -> list:
        kw = dict(grid=100, height_scale=0.2, displace=True, normal="map")
        c = self.cams(TOP_EYE)
        a = self.panel("no_ao", "without AO", "stones", c, ao=False, **kw)
        b = self.panel("ao", "with the AO map", "stones", c, ao=True, **kw)
        tgt = _most_darkened_point(a.result, b.result)
        d = np.array(TOP_EYE) - np.array(tgt)
        eye = tuple(float(x) for x in np.array(tgt) + d / np.linalg.norm(d) * 0.8)
        zc = self.cams(eye, tgt, fov_y=20.0)
        za = self.panel("no_ao_zoom", "without AO", "stones", zc, ao=False, **kw)
        zb = self.panel("ao_zoom", "with the AO map", "stones", zc, ao=True, **kw)

        def darkening(x, y):
            """Relative loss of brightness (1 - with / without) where ao < 0.5 and where ao >= 0.8."""
            d = (x.result.rgb - y.result.rgb).mean(1)
            w = x.result.rgb.mean(1).clamp(min=1e-3)
            out = {}
            for name, sel in (("occluded", y.result.ao < 0.5), ("open", y.result.ao >= 0.8)):
                sel = sel & y.result.mask
                out[name] = float((d[sel] / w[sel]).mean()) if sel.any() else 0.0
                out[name + "_fraction"] = float(sel.double().sum() / y.result.mask.double().sum())
            return out

        facts, zfacts = darkening(a, b), darkening(za, zb)
        cap8 = ("Without (left) and with (middle) the AO map, on the displaced, normal-mapped stones; right, their "
                "difference x5. The AO map only scales the ambient term (I_a = K_a ao), so a pixel loses exactly "
                "K_a (1 - ao) of its albedo, nothing where ao = 1. The gaps under and between the stones (ao < 0.5, "
                f"{100 * facts['occluded_fraction']:.0f}% of the pixels) lose {100 * facts['occluded']:.0f}% of "
                f"their brightness on average, the open stone tops (ao >= 0.8) {100 * facts['open']:.0f}%; the "
                "preset's AO is a little below 1 on most stone tops too, so the whole view darkens slightly.")
        cap9 = ("Zoom on the area of Fig. 8 that the AO map darkens most, without (left) and with (middle) AO, "
                "and their difference x5 (right): the shaded sides of the stones and the hollows between them, "
                f"fairly light without AO, get darker with it ({100 * zfacts['occluded']:.0f}% darker where "
                f"ao < 0.5, {100 * zfacts['open']:.0f}% where ao >= 0.8), as in the report's Fig. 9.")

        def diff(x, y):
            return ("difference x5", np.clip(5 * (rgb_image(x.result) - rgb_image(y.result)), 0, 1))
        return [Figure("fig08_ambient_occlusion", "8", "Without vs with the AO map", cap8, [a, b], cols=3,
                       facts=facts, extras=[diff(a, b)]),
                Figure("fig09_ambient_occlusion_zoom", "9", "AO, zoom on a dark area", cap9, [za, zb], cols=3,
                       facts=zfacts, extras=[diff(za, zb)])]

    # -- report Fig. 11
    def fig11(self) -> Figure:
        c = Cameras.spherical(15.0, 35.0, 2.6, fov_y=45.0, width=self.size, height=self.size, device=self.device)
        kw = dict(grid=100, height_scale=PARALLAX_SCALE, displace=False, normal="map", ao=False)
        a = self.panel("none", "no parallax", "bricks", c, parallax=Parallax("none"), **kw)
        b = self.panel("offset", "offset parallax", "bricks", c, parallax=Parallax("offset", discard=False), **kw)
        return Figure("fig11_parallax", "11", "No parallax vs offset parallax",
                      f"The bricks on the flat surface with Phong and the normal map (no AO, as in the report), "
                      f"without (left) and with (right) `offset` parallax mapping (eq. 7, scale {PARALLAX_SCALE}). "
                      "The geometry is the same flat square; only the texture lookups move, and the bricks now seem "
                      "to stand out of the mortar.", [a, b], cols=2)

    # -- report Fig. 12, 13 and beyond
    def grazing(self) -> list:
        c = self.cams(GRAZING_EYE, GRAZING_TARGET, fov_y=GRAZING_FOV)
        kw = dict(grid=100, height_scale=PARALLAX_SCALE, displace=False, normal="map", ao=False)
        lim = self.panel("offset_limited", "without the division by v_z", "bricks", c,
                         parallax=Parallax("offset_limited", discard=False), **kw)
        off = self.panel("offset", "with the division by v_z (eq. 7)", "bricks", c,
                         parallax=Parallax("offset", discard=False), **kw)
        # a zoom on mortar intersections of the same view
        zoom = self.cams(GRAZING_EYE, GRAZING_ZOOM_TARGET, fov_y=GRAZING_ZOOM_FOV)
        limz = self.panel("offset_limited_zoom", "zoom on intersections", "bricks", zoom,
                          parallax=Parallax("offset_limited", discard=False), **kw)
        march = [self.panel(m, m, "bricks", c, parallax=Parallax(m, discard=False), **kw)
                 for m in ("steep", "occlusion", "relief")]
        truth = self.panel("truth", f"true geometry (grid {self.fine_grid})", "bricks", c, grid=self.fine_grid,
                           height_scale=PARALLAX_SCALE, displace=True, normal="map", ao=False)
        top = PARALLAX_SCALE * float(self.material("bricks").height.max())
        tex = self.texels("bricks")
        err = {p.key: _uv_error_vs_truth(p.result, truth.result, c, top, tex) for p in [lim, off] + march}
        vz = _view_z(off.result, c)
        gain = (1.0 / float(vz.max()), 1.0 / float(vz.min())) if vz.numel() else (1.0, 1.0)
        f12 = Figure("fig12_grazing_leaks", "12", "Simple parallax at a grazing angle",
                     f"Simple parallax (without the division, as the report started) seen from a low camera, "
                     f"{GRAZING_EYE[1]:g} above the surface: its view rays meet the surface at "
                     f"{math.degrees(math.asin(1 / gain[1])):.0f} (far end) to "
                     f"{math.degrees(math.asin(1 / gain[0])):.0f} degrees (bottom). The relief is still suggested, but at the intersections of the mortar joints the "
                     f"texture \"leaks\" (right, zoom): joints break and smear along the view direction. A smaller "
                     f"scale reduces it, as the report says; the mean uv error against the true geometry is "
                     f"{err['offset_limited']:.0f} texels here.", [copy.copy(lim), limz], cols=2,
                     facts={"uv_error": err})
        f13 = Figure("fig13_vz_division", "13", "Without vs with the division by v_z",
                     "The same grazing view without (left) and with (right) the division by v_z. As the report "
                     "found, the leaks get much worse with the division: the shifts grow as 1/v_z (from "
                     f"{gain[0]:.1f}x at the bottom of this view to {gain[1]:.1f}x at the far end) while the "
                     "height is still read at the "
                     "unshifted uv, so wherever that height is wrong (near every joint) the lookup jumps far "
                     "away. Yet against the true geometry the division is the more accurate of the two on "
                     f"average: mean uv error {err['offset']:.0f} texels with it, {err['offset_limited']:.0f} "
                     "without (see the study below).", [copy.copy(lim), copy.copy(off)], cols=2,
                     facts={"uv_error": err, "vz_gain": gain})
        f15 = Figure("fig15_marching_vs_truth", "15", "Beyond the report: ray marching vs the true geometry",
                     f"The same grazing view with the ray-marching modes ({march[0].scene.parallax.layers} layers) "
                     f"and the true displaced geometry (grid {self.fine_grid}, same maps and shading). Mean uv "
                     f"error against the truth: steep {err['steep']:.1f}, occlusion {err['occlusion']:.1f}, relief "
                     f"{err['relief']:.1f} texels (offset {err['offset']:.0f}, offset_limited "
                     f"{err['offset_limited']:.0f}). Steep shows the layer steps; occlusion and relief are hard to "
                     f"tell from the geometry, except at the near border where the truth shows the front wall of "
                     f"the first bricks and the parallax wraps round (not compared).",
                     march + [truth], cols=2, facts={"uv_error": err})
        return [f12, f13, f15]

    # -- report Fig. 14
    def fig14(self) -> Figure:
        c = Cameras.spherical(40.0, 28.0, 1.6, target=(0.55, 0.0, 0.55), fov_y=45.0, width=self.size,
                              height=self.size, device=self.device)
        kw = dict(grid=100, height_scale=PARALLAX_SCALE, displace=False, normal="map", ao=False)
        a = self.panel("keep", "no discard", "bricks", c, parallax=Parallax("offset", discard=False), **kw)
        b = self.panel("discard", "discard uv' outside [0, 1]^2", "bricks", c,
                       parallax=Parallax("offset", discard=True), **kw)
        uv = a.result.uv
        out = a.result.mask & ~((uv >= 0) & (uv <= 1)).all(1)
        n = int(out.sum())
        return Figure("fig14_discard", "14", "Without vs with discard at the border",
                      f"`offset` parallax at a corner of the surface, without (left) and with (right) discarding the "
                      f"fragments whose shifted uv leaves the texture. Without, the border cuts through the bricks "
                      f"and the wrapped texture of the opposite side shows; with it, the {n} pixels whose uv' is "
                      f"outside [0, 1]^2 are not drawn, and the border follows the relief.", [a, b], cols=2,
                      facts={"discarded": n})


def _write_index(path, figures, st, seconds, size) -> None:
    from . import __version__
    out = ["# texrelief: the report, figure by figure", "",
           f"Generated by `texrelief figures` (texrelief {__version__}), {size}x{size} panels, in {seconds:.0f} s. "
           "Each panel's scene file is next to its figure: `texrelief render FILE.json --out DIR` re-renders it. "
           "Panels are listed left to right, top to bottom.", ""]
    for f in figures:
        links = ", ".join(f"[{p.key}]({p.json_file})" for p in f.panels)
        out += [f"## Fig. {f.number}: {f.title}", "", f"![Fig. {f.number}: {f.title}]({f.file})", "",
                f"**Fig. {f.number}.** {f.caption} Scenes: {links}.", ""]
    if st is not None:
        out += ["## The open question: does the division by v_z help at grazing angles?", "",
                "![parallax error against elevation](parallax_error.png)", "",
                "**Parallax error against view elevation**, one line per mode: mean uv error and its jump "
                "between neighbouring pixels (texels, log scale), and PSNR against the true displaced geometry "
                "(numbers in [parallax_error.json](parallax_error.json)).", "",
                describe_findings(st), "", "### How it is measured", "", describe_method(st), ""]
        for p in st.presets:
            out += [f"### {p}", "", "uv error mean / 90th percentile / jump (texels), PSNR:", "",
                    st.table_markdown(p), ""]
    with open(path, "w") as fh:
        fh.write("\n".join(out))


FIGURE_KEYS = ("4", "5", "7", "8", "9", "11", "12", "13", "14", "15")


def make_figures(out_dir, size: int = 384, fine_grid: int = 1000, texture_size: int | None = None,
                 study: bool = True, study_options: dict | None = None, device=None, timing_repeats: int = 5,
                 keep_results: bool = False, progress: bool = True, docs_dir=None) -> FigureSet:
    """Re-create the report's figures and the parallax error study into ``out_dir``.

    Args:
        out_dir: output folder (created; files appear atomically, see :func:`texrelief.output.atomic_dir`).
        size: panel side in pixels (256-512 is sensible).
        fine_grid: the fine grid of Fig. 5 and the truth of Fig. 13 / 15 (the report's 1000).
        texture_size: preset map size (default: the presets' 512).
        study: also run :func:`texrelief.study.parallax_study` and write ``parallax_error.png``.
        study_options: keyword arguments for the study (e.g. ``{"elevations": [10, 90], "size": 64}``).
        device: torch device for the renders.
        timing_repeats: renders of each grid timed for Fig. 5 (the best, after a warm-up).
        keep_results: keep every panel's :class:`RenderResult` in the returned panels.
        progress: tqdm progress bars on stderr.
        docs_dir: also write small copies of the figures and the plot there (see :func:`write_docs_copies`).

    Returns:
        A :class:`FigureSet`.

    Example:
        >>> fs = make_figures("figs", size=96, study=False, timing_repeats=1)  # doctest: +SKIP
        >>> [f.number for f in fs.figures]  # doctest: +SKIP
        ['4', '5', '7', '8', '9', '11', '12', '13', '14', '15']
    """
    if isinstance(size, bool) or not isinstance(size, int) or not 16 <= size <= 4096:
        raise TexreliefError(f"figures: size must be an integer in [16, 4096], got {size!r}")
    if isinstance(fine_grid, bool) or not isinstance(fine_grid, int) or fine_grid < 100:
        raise TexreliefError(f"figures: fine_grid must be an integer >= 100, got {fine_grid!r}")
    if timing_repeats < 1:
        raise TexreliefError(f"figures: timing_repeats must be >= 1, got {timing_repeats!r}")
    if study:
        try:
            import matplotlib  # noqa: F401 - the study's plot; checked before the renders, not after
        except ModuleNotFoundError:
            raise TexreliefError("figures: the parallax error plot needs matplotlib (pip install "
                                 "'texrelief[plots]'), or skip the study (study=False, --no-study)") from None
    check_out_dir(out_dir)  # (and docs_dir) writable: checked before the renders, not after
    if docs_dir is not None:
        check_out_dir(docs_dir, "--docs")
    t0 = time.perf_counter()
    mk = _Maker(size, fine_grid, texture_size, device, timing_repeats)
    steps = [mk.fig04, mk.fig05, mk.fig07, mk.fig08_09, mk.fig11, mk.grazing, mk.fig14]
    bar = None
    if progress:
        from ._progress import progress_bar
        bar = progress_bar(total=len(steps) + (1 if study else 0), desc="figures", unit="step")
    figs = []
    st = None
    try:
        for step in steps:
            made = step()
            figs += made if isinstance(made, list) else [made]
            if bar is not None:
                bar.update(1)
        if study:
            from .study import parallax_study
            opts = dict(study_options or {})
            opts.setdefault("device", device)
            opts.setdefault("progress", progress)
            st = parallax_study(**opts)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    order = {k: i for i, k in enumerate(FIGURE_KEYS)}
    figs.sort(key=lambda f: order[f.number])
    seconds = time.perf_counter() - t0
    out_dir = os.fspath(out_dir)
    with atomic_dir(out_dir) as tmp:
        for f in figs:
            f.file = f"{f.key}.png"
            write_png(os.path.join(tmp, f.file), compose(f))
            for p in f.panels:
                p.json_file = f"{f.key}.{p.key}.json"
                with open(os.path.join(tmp, p.json_file), "w") as fh:
                    json.dump(p.scene_dict(texture_size), fh, indent=2)
        if st is not None:
            st.plot(os.path.join(tmp, "parallax_error.png"))
            st.save_json(os.path.join(tmp, "parallax_error.json"))
        _write_index(os.path.join(tmp, "index.md"), figs, st, seconds, size)
    if not keep_results:
        for f in figs:
            for p in f.panels:
                p.result = None
    fs = FigureSet(out_dir=os.path.abspath(out_dir), figures=figs, study=st,
                   index=os.path.join(os.path.abspath(out_dir), "index.md"), seconds=seconds)
    if docs_dir is not None:
        write_docs_copies(fs, docs_dir)
    return fs


# ----------------------------------------------------------------------------- command line

def add_cli(subparsers) -> None:
    """Add ``texrelief figures`` to the ``texrelief`` command."""
    p = subparsers.add_parser(
        "figures", help="re-create the report's figures and the parallax error study",
        description="Re-create each experiment of the report with the built-in presets: one PNG per figure "
                    "(side-by-side panels where the report compares settings), the scene file of every panel next "
                    "to it (re-render with `texrelief render FILE --out DIR`), the parallax error study "
                    "(parallax_error.png / .json: every parallax mode against the true displaced geometry, for "
                    "elevations 5-90 degrees) and DIR/index.md with a caption per figure and what the numbers show.")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created; files replaced atomically)")
    p.add_argument("--size", type=int, default=384, metavar="N", help="panel side in pixels (default 384)")
    p.add_argument("--grid", type=int, default=1000, metavar="N",
                   help="fine grid of Fig. 5 and of the true geometry (default 1000)")
    p.add_argument("--texture-size", type=int, default=None, metavar="N",
                   help="side of the preset maps in texels (default 512; the study's uv errors are in these texels)")
    p.add_argument("--no-study", action="store_true", help="skip the parallax error study")
    p.add_argument("--study-size", type=int, default=256, metavar="N",
                   help="image width of the study's views (default 256)")
    p.add_argument("--elevations", default=None, metavar="LIST",
                   help="comma-separated study elevations in degrees (default 5,7.5,10,15,20,30,45,60,75,90)")
    p.add_argument("--docs", default=None, metavar="DIR", help="also write small copies of the figures into DIR")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--threads", type=int, default=None, metavar="N", help="CPU threads for torch")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    from .cli import _device
    if args.threads is not None and args.threads < 1:
        raise TexreliefError(f"--threads: expected a positive number, got {args.threads}")
    if not 16 <= args.size <= 4096:
        raise TexreliefError(f"--size: expected a panel size in [16, 4096] pixels, got {args.size}")
    if args.grid < 100:
        raise TexreliefError(f"--grid: expected at least 100 quads per side, got {args.grid}")
    if args.texture_size is not None and not 8 <= args.texture_size <= 8192:
        raise TexreliefError(f"--texture-size: expected a map size in [8, 8192] texels, got {args.texture_size}")
    if args.study_size < 8:
        raise TexreliefError(f"--study-size: expected at least 8 pixels, got {args.study_size}")
    opts = {"size": args.study_size, "grid": args.grid}
    if args.texture_size is not None:
        opts["texture_size"] = args.texture_size
    if args.elevations:
        try:
            opts["elevations"] = [float(x) for x in args.elevations.split(",") if x.strip()]
        except ValueError:
            raise TexreliefError(f"--elevations: expected comma-separated numbers, got {args.elevations!r}") from None
        if not opts["elevations"] or not all(0 < e <= 90 for e in opts["elevations"]):
            raise TexreliefError(f"--elevations: expected elevations in (0, 90] degrees, got {args.elevations!r}")
    device = _device(args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    fs = make_figures(args.out, size=args.size, fine_grid=args.grid, texture_size=args.texture_size,
                      study=not args.no_study, study_options=opts,
                      device=device, progress=not args.quiet, docs_dir=args.docs)
    print(f"wrote {len(fs.figures)} figures{' and the parallax study' if fs.study is not None else ''} to "
          f"{args.out} in {fs.seconds:.0f} s (see {os.path.join(args.out, 'index.md')})")
    return 0
