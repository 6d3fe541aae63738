"""The parallax error study: every parallax mode against the true displaced geometry.

The report (section 6) expected the division by ``v_z`` of its eq. 7 to reduce
the "leaking" of simple parallax mapping at grazing angles, found it made the
images worse, and could not tell whether its algorithm or the theory was at
fault. :func:`parallax_study` answers with measurements.

For each preset and view elevation it renders

* the **truth**: the same relief as real geometry, the height map displacing a
  fine grid (``grid`` quads per side, default 1000), and
* each parallax **mode** on the flat surface (no discard, so no pixel is
  dropped because its uv' is wrong),

with the same maps, the same shading normal (``normal = "map"``: the normal is
the same function of uv in both), the AO map, and a directional light (so the
lighting of a point depends on its uv and its view vector only, not on where the
point is). For the truth the uv buffer at a pixel is the uv where the view ray
meets the relief; for a parallax mode it is the mode's uv'. Per pixel,

* **uv error** (texels) = ``|uv' - uv_true| * texture_size``, and
* **image error**: the PSNR of the parallax image against the truth
  (:func:`kornia.metrics.psnr`, one MSE pooled over the compared pixels),

both over the pixels both renders cover, restricted to those whose view ray
enters the relief slab (height ``height_scale * max h``) through its top inside
the square: the truth is a single tile with open sides, while parallax mapping
treats the relief as if it went on beyond the border, so a ray that would enter
the relief through a side (where the truth has no wall) is not compared.

The cameras are far (distance 8) with a narrow field of view, so every pixel of
a view sees the surface at nearly the nominal elevation (within about 1 degree);
the image height shrinks with the elevation so that the square fills the frame.

Example:
    >>> r = parallax_study(elevations=[30], size=32, grid=100, presets=["bricks"], texture_size=64)
    >>> r.columns
    ['none', 'offset', 'offset_limited', 'steep', 'occlusion', 'relief']
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field

import torch

from ._checks import TexreliefError
from .cameras import Cameras
from .materials import Material
from .render import RenderResult, render
from .scene import Light, Parallax, Scene

MODES = ("offset", "offset_limited", "steep", "occlusion", "relief")
DEFAULT_ELEVATIONS = (5.0, 7.5, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 75.0, 90.0)
DEFAULT_PRESETS = ("bricks", "stones")
#: relief height of the study (world units; the square is 2 wide). At the SCENE.md default 0.2 a
#: ray at 5 degrees enters the relief 2.2 units before it reaches the base, more than the square.
STUDY_HEIGHT_SCALE = 0.1
#: the light of the study: directional, so shading depends on uv and the view vector only
STUDY_LIGHT = Light(type="directional", direction=(-0.3, -1.0, -0.4))
CAMERA_DISTANCE = 8.0
#: half the width of the ground strip framed horizontally (world units)
HALF_WIDTH = 1.1
MODE_STYLE = {"none": ("0.55", "-."), "offset": ("tab:red", "-"), "offset_limited": ("tab:orange", "--"),
              "steep": ("tab:green", "-"), "occlusion": ("tab:blue", "-"), "relief": ("tab:purple", ":")}


def study_cameras(elevation: float, size: int = 256, height_scale: float = STUDY_HEIGHT_SCALE,
                  azimuth: float = 0.0, distance: float = CAMERA_DISTANCE, device=None,
                  dtype=torch.float32) -> Cameras:
    """The study's view at ``elevation`` degrees: ``size`` pixels wide, as tall as the square needs.

    The camera is ``distance`` from the origin and frames a strip ``2 * HALF_WIDTH`` wide; the image
    height follows the square's foreshortened depth (plus the relief), at least 8 rows.
    """
    e = math.radians(float(elevation))
    fov_x = 2 * math.atan(HALF_WIDTH / distance)
    extent = 2 * math.sin(e) + 2 * height_scale * math.cos(e) + 0.1
    h = max(8, int(round(size * min(1.0, extent / (2 * HALF_WIDTH)))))
    fov_y = 2 * math.degrees(math.atan(math.tan(fov_x / 2) * h / size))
    return Cameras.spherical(azimuth, float(elevation), distance, fov_y=fov_y, width=int(size), height=h,
                             device=device, dtype=dtype)


def truth_scene(material: Material, grid: int = 1000, height_scale: float = STUDY_HEIGHT_SCALE,
                light: Light = STUDY_LIGHT) -> Scene:
    """The ground truth: the relief as displaced geometry, normal and AO maps, ``light``."""
    return Scene(material=material, grid=grid, height_scale=height_scale, displace=True, normal="map", ao=True,
                 lights=(light,))


def parallax_scene(material: Material, mode: str, height_scale: float = STUDY_HEIGHT_SCALE, layers: int = 32,
                   light: Light = STUDY_LIGHT, discard: bool = False) -> Scene:
    """The flat surface with parallax ``mode`` (no discard by default), same maps and light as the truth."""
    return Scene(material=material, grid=1, height_scale=height_scale, displace=False, normal="map", ao=True,
                 parallax=Parallax(mode=mode, layers=layers, discard=discard), lights=(light,))


def entry_inside(result: RenderResult, cameras: Cameras, top: float) -> torch.Tensor:
    """``(B, H, W)`` bool: the pixel's ray meets the plane y = ``top`` inside the square.

    ``result`` is a render of the flat surface (its ``position`` is the base point ``p``
    on y = 0). Where this holds, the ray enters the relief slab from above, over
    the surface, so the displaced grid's first hit is the one parallax mapping models.
    """
    p = result.position.permute(0, 2, 3, 1)
    eye = cameras.eye.to(p.dtype)[:, None, None, :]
    t = top / eye[..., 1:2]
    q = p + (eye - p) * t
    return result.mask & (q[..., 0].abs() <= 1) & (q[..., 2].abs() <= 1)


def uv_error_texels(a: RenderResult, b: RenderResult, mask: torch.Tensor, texture_size: int) -> torch.Tensor:
    """``|uv_a - uv_b| * texture_size`` at the pixels of ``mask`` -> ``(N,)``."""
    d = (a.uv - b.uv).permute(0, 2, 3, 1)[mask]
    return d.norm(dim=-1) * float(texture_size)


def error_jump_texels(a: RenderResult, b: RenderResult, mask: torch.Tensor, texture_size: int) -> torch.Tensor:
    """Jumps of the uv error between neighbouring pixels, ``(N,)`` texels.

    For every pair of horizontally or vertically adjacent pixels both in ``mask``,
    ``|e(p) - e(q)|`` with ``e = (uv_a - uv_b) * texture_size``. A uv' that is off
    by a smooth amount (a shifted or flattened but coherent texture) has small
    jumps; one that tears the texture apart -- the "leaking" streaks -- has large ones.
    """
    e = (a.uv - b.uv).permute(0, 2, 3, 1) * float(texture_size)
    h = mask[:, :, 1:] & mask[:, :, :-1]
    v = mask[:, 1:, :] & mask[:, :-1, :]
    dx = (e[:, :, 1:] - e[:, :, :-1]).norm(dim=-1)[h]
    dy = (e[:, 1:, :] - e[:, :-1, :]).norm(dim=-1)[v]
    return torch.cat([dx, dy])


def masked_psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    """PSNR (dB, kornia) of image ``a`` against ``b`` (each ``(B, 3, H, W)``) over the pixels of
    ``mask`` ``(B, H, W)``: one MSE pooled over those pixels and channels (nan if none)."""
    import kornia
    x = a.permute(0, 2, 3, 1)[mask]
    y = b.permute(0, 2, 3, 1)[mask]
    if x.numel() == 0:
        return float("nan")
    return float(kornia.metrics.psnr(x.double(), y.double(), 1.0))


def ideal_parallax_rgb(scene: Scene, cameras: Cameras, flat: RenderResult, uv_true: torch.Tensor) -> torch.Tensor:
    """What a perfect parallax mode would draw: the flat render's base points shaded with the true uv.

    Returns ``(B, 3, H, W)``. Its PSNR against the truth is the part of the image
    error that is not uv error. With the study's directional light it is none: the
    base point and the true point lie on the same view ray, so they have the same
    view vector, and everything else of the shading is a function of uv (the
    study records it as ``psnr_ideal`` to show this; it is float rounding, > 250 dB).
    """
    from .sampling import prepare, sample
    from .shading import decode_normal, phong, shading_normal
    mat = scene.material.to(device=flat.rgb.device, dtype=flat.rgb.dtype)
    uv = uv_true.permute(0, 2, 3, 1)
    albedo = sample(prepare(mat.albedo), uv)
    tn = decode_normal(sample(prepare(mat.normal), uv), mat.flip_green)
    ao = sample(prepare(mat.ao), uv)
    pos = flat.position.permute(0, 2, 3, 1)
    n = shading_normal("map", None, tn)
    ph = scene.phong
    rgb = phong(pos, n, albedo, cameras.eye.to(pos.dtype), [lt.as_shading() for lt in scene.lights],
                ph.ka, ph.kd, ph.ks, ph.shininess, ao=ao, model=ph.model)
    return rgb.permute(0, 3, 1, 2)


@dataclass
class StudyResult:
    """The numbers of :func:`parallax_study`.

    ``uv_mean[preset][mode]``, ``uv_median``, ``uv_p90`` (texels), ``uv_jump``
    (texels, see :func:`error_jump_texels`) and ``psnr`` (dB) are lists over
    ``elevations``; ``pixels[preset]`` is the number of
    compared pixels at each elevation (the same for every mode);
    ``psnr_ideal[preset]`` the PSNR a perfect parallax would reach (see
    :func:`ideal_parallax_rgb`). ``nan`` where no pixel is compared. With
    ``baseline`` (``"none"``) the dicts also hold the flat texture without
    parallax, as a reference (it is not in ``modes``).
    """

    elevations: list
    presets: list
    modes: list
    size: int
    grid: int
    texture_size: int
    height_scale: float
    layers: int
    dtype: str
    baseline: str | None = "none"
    uv_mean: dict = field(default_factory=dict)
    uv_median: dict = field(default_factory=dict)
    uv_p90: dict = field(default_factory=dict)
    uv_jump: dict = field(default_factory=dict)
    psnr: dict = field(default_factory=dict)
    psnr_ideal: dict = field(default_factory=dict)
    pixels: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def columns(self) -> list:
        """The baseline (if any) then the modes: every key of the per-preset dicts."""
        return ([self.baseline] if self.baseline else []) + list(self.modes)

    def value(self, metric: str, preset: str, mode: str, elevation: float) -> float:
        """One number, e.g. ``value("uv_mean", "bricks", "relief", 10)``."""
        i = [float(e) for e in self.elevations].index(float(elevation))
        return getattr(self, metric)[preset][mode][i]

    def to_dict(self) -> dict:
        return asdict(self)

    def save_json(self, path) -> None:
        with open(path, "w") as f:
            json.dump(_finite(self.to_dict()), f, indent=1)

    def table_markdown(self, preset: str) -> str:
        """A markdown table, one row per elevation; per mode ``mean / p90 / jump`` uv error (texels)
        and PSNR (dB)."""
        head = "| elev. | pixels | " + " | ".join(f"`{m}` uv mean / p90 / jump, PSNR" for m in self.columns) + " |"
        sep = "|---:|---:|" + "---:|" * len(self.columns)
        rows = [head, sep]
        for i, e in enumerate(self.elevations):
            cells = [f"{self.uv_mean[preset][m][i]:.2f} / {self.uv_p90[preset][m][i]:.1f} / "
                     f"{self.uv_jump[preset][m][i]:.2f}, {self.psnr[preset][m][i]:.1f} dB" for m in self.columns]
            rows.append(f"| {e:g}° | {self.pixels[preset][i]} | " + " | ".join(cells) + " |")
        return "\n".join(rows)

    def plot(self, path, dpi: int = 110) -> None:
        """Write the error-against-elevation plot: per preset, the mean uv error and its mean jump
        between neighbouring pixels (texels, log scale) and the PSNR, one line per mode."""
        import matplotlib
        matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        n = len(self.presets)
        fig, axes = plt.subplots(n, 3, figsize=(13.5, 3.6 * n), squeeze=False)
        el = self.elevations
        for r, p in enumerate(self.presets):
            for c, (metric, title) in enumerate((("uv_mean", "mean uv error (texels)"),
                                                 ("uv_jump", "uv-error jump between neighbours (texels)"),
                                                 ("psnr", "PSNR against the truth (dB)"))):
                ax = axes[r][c]
                for m in self.columns:
                    color, ls = MODE_STYLE.get(m, (None, "-"))
                    ys = getattr(self, metric)[p][m]
                    if metric != "psnr":
                        ys = [max(y, 1e-3) if y == y else y for y in ys]
                    ax.plot(el, ys, ls, color=color, marker="o", ms=3.5, lw=1.6, label=m)
                if metric != "psnr":
                    ax.set_yscale("log")
                    ax.axhline(1.0, color="0.6", lw=0.8, ls=":")
                ax.set_title(f"{p}: {title}", fontsize=10)
                ax.set_xlabel("view elevation (degrees)")
                ax.grid(True, which="major", alpha=0.3)
                ax.set_xlim(0, 92)
        handles, labels = axes[0][0].get_legend_handles_labels()
        labels = [lb + (" (no parallax)" if lb == "none" else "") for lb in labels]
        fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=9, frameon=False)
        fig.suptitle(f"Parallax modes against the displaced geometry (grid {self.grid}, texture "
                     f"{self.texture_size}, height scale {self.height_scale}, {self.layers} layers)", fontsize=11)
        fig.tight_layout(rect=(0, 0.05, 1, 1))
        fig.savefig(path, dpi=dpi)
        plt.close(fig)


def describe_findings(st: StudyResult) -> str:
    """What the study's numbers show, written from the numbers."""
    def v(metric, p, m, e):
        return st.value(metric, p, m, e)
    low = min(st.elevations)
    e10 = 10.0 if 10.0 in st.elevations else low
    pre = st.presets[0]
    lines = []
    has = set(st.modes)
    if {"offset", "offset_limited"} <= has:
        better = [e for e in st.elevations for p in st.presets
                  if v("uv_mean", p, "offset", e) <= v("uv_mean", p, "offset_limited", e) + 1e-9]
        n_all = len(st.elevations) * len(st.presets)
        rough = [e for e in st.elevations for p in st.presets
                 if v("uv_jump", p, "offset", e) > v("uv_jump", p, "offset_limited", e)]
        ratios = [v("uv_jump", p, "offset", e) / v("uv_jump", p, "offset_limited", e)
                  for e in st.elevations for p in st.presets if e < 30]
        ratio_txt = f"; below 30° by {min(ratios):.1f}x to {max(ratios):.1f}x" if ratios else ""
        psnrs = [v("psnr", pre, m, e) for m in ("offset", "offset_limited") for e in st.elevations if e < 80]
        lines.append(
            f"**The division by v_z is right, and it is also what makes the leaks worse.** With the division "
            f"(`offset`) the mean uv error against the true geometry is smaller than without it (`offset_limited`) "
            f"in {len(better)} of the {n_all} (preset, elevation) cases: on {pre} at {e10:g}° it is "
            f"{v('uv_mean', pre, 'offset', e10):.0f} texels against {v('uv_mean', pre, 'offset_limited', e10):.0f}, "
            f"at {low:g}° {v('uv_mean', pre, 'offset', low):.0f} against "
            f"{v('uv_mean', pre, 'offset_limited', low):.0f}, and its PSNR is "
            f"{v('psnr', pre, 'offset', e10):.1f} dB against {v('psnr', pre, 'offset_limited', e10):.1f} dB. The "
            f"theory is not at fault: a relief of height H seen at elevation e meets the base H / tan e away, and "
            f"only the division gives that distance. But the error of `offset` is concentrated, not spread: "
            f"its 90th percentile is {v('uv_p90', pre, 'offset', e10):.0f} texels for a median of "
            f"{v('uv_median', pre, 'offset', e10):.0f}, and the error jumps by "
            f"{v('uv_jump', pre, 'offset', e10):.1f} texels on average from one pixel to the next, against "
            f"{v('uv_jump', pre, 'offset_limited', e10):.1f} without the division (larger with it in {len(rough)} "
            f"of the {n_all} cases{ratio_txt}). Those jumps are the leaks the report saw.")
        if psnrs:
            lines[-1] += (f" PSNR is a blunter measure: on {pre} both variants stay between {min(psnrs):.0f} and "
                          f"{max(psnrs):.0f} dB up to {max(e for e in st.elevations if e < 80):g}°: much of the "
                          f"squared error comes from the minority of pixels whose lookup lands on the wrong "
                          f"material (a joint instead of a brick or a stone, or the reverse), and both variants "
                          f"have those.")
        lines.append(
            "Why: eq. 7 reads the height at the *unshifted* uv, the point where the ray meets the base plane, not "
            "where it meets the relief. On a plateau that is the right height and the division gives the exact "
            "shift; next to a height step (every mortar joint, every stone border) it is the height of the wrong "
            "place, and the error of the shift is s Δh / (2 tan e) in uv: it grows as 1/v_z, and it switches on and "
            "off from pixel to pixel as the unshifted uv crosses the step. Without the division the shift is "
            "bounded by s h / 2 whatever the angle (the \"offset limiting\" of Welsh 2004): every pixel is shifted "
            "too little, by a smoothly varying amount, so the texture looks flatter but stays in one piece. So "
            "neither the report's algorithm nor the theory needs to be at fault: a correct eq. 7 (texrelief's) "
            "leaks in the same way, and what the report expected of the division, fewer artefacts, is what offset "
            "limiting is for, and what the division gives up. Neither variant is usable at grazing angles: both "
            "errors grow roughly as 1 / tan e as the view gets lower.")
    if {"relief", "steep", "occlusion"} <= has:
        step = st.texture_size * st.height_scale / st.layers / (2 * math.tan(math.radians(e10)))
        step_low = st.texture_size * st.height_scale / st.layers / (2 * math.tan(math.radians(low)))
        lines.append(
            f"Ray marching fixes it: `steep`, `occlusion` and `relief` follow the view ray through the height "
            f"field until it goes below the surface, so they read the height where the ray really is. At "
            f"{e10:g}° on {pre} the mean uv error is {v('uv_mean', pre, 'steep', e10):.1f} (steep: one of its "
            f"{st.layers} layers is {step:.1f} texels of shift there), {v('uv_mean', pre, 'occlusion', e10):.2f} "
            f"(occlusion) and {v('uv_mean', pre, 'relief', e10):.2f} texels (relief), for a PSNR of "
            f"{v('psnr', pre, 'relief', e10):.1f} dB with relief against {v('psnr', pre, 'offset', e10):.1f} dB "
            f"with offset. At {low:g}° relief is at {v('uv_mean', pre, 'relief', low):.1f} texels on average "
            f"(median {v('uv_median', pre, 'relief', low):.2f}): a layer is {step_low:.0f} texels there, and a few "
            f"rays step over a thin feature.")
    if 90.0 in st.elevations:
        worst = max(v("uv_mean", p, m, 90.0) for p in st.presets for m in st.modes)
        lines.append(f"Seen from above (90°) every mode agrees with the truth: the largest mean uv error is "
                     f"{worst:.2f} texel.")
    return "\n\n".join(lines)


def describe_method(st: StudyResult) -> str:
    """How the study measures, written from its settings (for ``index.md``)."""
    return (f"For each preset ({', '.join(st.presets)}, {st.texture_size}x{st.texture_size} maps) and each view "
            f"elevation, every parallax mode on the flat surface is compared with the ground truth: the same "
            f"relief as real geometry, the height map displacing a {st.grid}x{st.grid} grid, with the same normal "
            f"map (so the shading normal is the same function of uv in both), the AO map and a directional light "
            f"(so a pixel's shading depends only on its uv: the true point and the base point are on the same view "
            f"ray, hence have the same view vector). Height scale {st.height_scale} (the SCENE.md default 0.2 "
            f"would make a 5° ray enter the relief more than the square's width before the base), "
            f"{st.layers} layers, no discard, {st.dtype}. The camera is far away (8 units, narrow field of view, "
            f"{st.size} pixels wide) so all of a view sees the surface at about the same elevation. Compared: the "
            f"pixels both renders cover whose view ray enters the relief through its top inside the square (the "
            f"truth is one tile with open sides). *uv error* = |uv' − uv_true| × {st.texture_size} (texels); "
            f"*jump* = mean |Δ(uv error)| between neighbouring pixels (texels; 0 for an error that is a smooth "
            f"shift, large for a torn texture); PSNR by `kornia.metrics.psnr` over those pixels. `none` is the "
            f"flat texture without parallax, for reference. Time: {st.seconds:.0f} s.")


def _finite(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def parallax_study(elevations=DEFAULT_ELEVATIONS, presets=DEFAULT_PRESETS, modes=MODES, size: int = 256,
                   grid: int = 1000, texture_size: int = 512, height_scale: float = STUDY_HEIGHT_SCALE,
                   layers: int = 32, dtype=torch.float64, device=None, progress: bool = False,
                   baseline: bool = True) -> StudyResult:
    """Measure every parallax mode against the displaced geometry (see the module docstring).

    Args:
        elevations: view elevations in degrees (0 < e <= 90).
        presets: built-in materials to study.
        modes: parallax modes to compare.
        size: image width in pixels (the height follows the elevation).
        grid: quads per side of the displaced truth (the issue's "fine grid", 1000).
        texture_size: side of the preset maps; uv errors are given in its texels.
        height_scale: world height of h = 1, for the truth and the parallax alike.
        layers: ray samples of steep / occlusion / relief.
        dtype: compute precision (float64 by default: a float32 z-buffer of a fine grid seen
            from far away leaves a few pixel-sized holes, which would count as truth errors).
        device: torch device (default CPU).
        progress: show a tqdm bar.
        baseline: also measure the flat texture without parallax (mode ``none``), as a reference.

    Returns:
        A :class:`StudyResult`.

    Example (small, a few seconds):
        >>> r = parallax_study(elevations=[10, 90], size=64, grid=300, presets=["bricks"])  # doctest: +SKIP
        >>> r.value("uv_mean", "bricks", "relief", 10) < r.value("uv_mean", "bricks", "offset", 10)  # doctest: +SKIP
        True
    """
    from .presets import PRESETS
    from .parallax import MODES as ALL_MODES
    elevations = [float(e) for e in elevations]
    if not elevations:
        raise TexreliefError("parallax_study(): no elevations")
    for e in elevations:
        if not (0 < e <= 90):
            raise TexreliefError(f"parallax_study(): elevation {e} is not in (0, 90] degrees")
    presets = list(presets)
    for p in presets:
        if p not in PRESETS:
            raise TexreliefError(f"parallax_study(): unknown preset {p!r} (expected one of {', '.join(PRESETS)})")
    modes = list(modes)
    for m in modes:
        if m not in ALL_MODES or m == "none":
            raise TexreliefError(f"parallax_study(): unknown parallax mode {m!r} "
                                 f"(expected some of {', '.join(MODES)})")
    res = StudyResult(elevations=elevations, presets=presets, modes=modes, size=int(size), grid=int(grid),
                      texture_size=int(texture_size), height_scale=float(height_scale), layers=int(layers),
                      dtype=str(dtype).replace("torch.", ""), baseline="none" if baseline else None)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from ._progress import progress_bar
        bar = progress_bar(total=len(presets) * len(elevations), desc="parallax study", unit="view", leave=False)
    try:
        for p in presets:
            mat = Material.preset(p, size=texture_size, device=device, dtype=dtype)
            top = height_scale * float(mat.height.max())
            for k in ("uv_mean", "uv_median", "uv_p90", "uv_jump", "psnr"):
                getattr(res, k)[p] = {m: [] for m in res.columns}
            res.psnr_ideal[p], res.pixels[p] = [], []
            tscene = truth_scene(mat, grid, height_scale)
            for e in elevations:
                if bar is not None:
                    bar.set_postfix_str(f"{p} {e:g} deg")
                cams = study_cameras(e, size, height_scale, device=device, dtype=dtype)
                truth = render(tscene, cams)
                both = None
                for m in res.columns:
                    par = render(parallax_scene(mat, m, height_scale, layers), cams)
                    if both is None:
                        both = truth.mask & entry_inside(par, cams, top)
                        res.pixels[p].append(int(both.sum()))
                        ideal = ideal_parallax_rgb(tscene, cams, par, truth.uv)
                        res.psnr_ideal[p].append(masked_psnr(ideal, truth.rgb, both))
                    mask = both & par.mask
                    err = uv_error_texels(par, truth, mask, texture_size)
                    if err.numel():
                        q = torch.quantile(err.double(), torch.tensor([0.5, 0.9], dtype=torch.float64,
                                                                      device=err.device))
                        res.uv_mean[p][m].append(float(err.mean()))
                        res.uv_median[p][m].append(float(q[0]))
                        res.uv_p90[p][m].append(float(q[1]))
                        jump = error_jump_texels(par, truth, mask, texture_size)
                        res.uv_jump[p][m].append(float(jump.mean()) if jump.numel() else float("nan"))
                    else:
                        for k in ("uv_mean", "uv_median", "uv_p90", "uv_jump"):
                            getattr(res, k)[p][m].append(float("nan"))
                    res.psnr[p][m].append(masked_psnr(par.rgb, truth.rgb, mask))
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    res.seconds = time.perf_counter() - t0
    return res
