"""Batched pinhole cameras (SCENE.md, "Camera").

A :class:`Cameras` holds B look-at views sharing one image size: ``eye``,
``target``, ``up`` ``(B, 3)`` and ``fov_y`` ``(B,)`` in degrees. It gives the
OpenGL view and projection matrices (near 0.01, far 100, aspect W / H), the
pixel-centre rays, and OpenCV-style labels for ML use: intrinsics ``K`` and
world-to-camera extrinsics (x right, y down, z forward; pixel (c, r) centre at
(c, r)).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, fields

import torch

from ._checks import TexreliefError
from ._compile import constant

NEAR = 0.01
FAR = 100.0


def pixel_centre_ndc(cols: torch.Tensor, rows: torch.Tensor, w: int, h: int, dtype, dx: float = 0.0,
                     dy: float = 0.0):
    """NDC of pixel sample points (SCENE.md): x = 2 (c + 0.5 + dx) / W - 1, y = 1 - 2 (r + 0.5 + dy) / H.

    The rasterizer tests every candidate through this one expression, so a pixel's value is
    bit-identical whichever path tests it (a condition of watertightness).
    """
    c = functools.partial(constant, dtype=dtype)  # (eager, cached 0-d tensors: see _compile.constant)
    return (cols.to(dtype) + c(0.5 + dx)) * c(2.0 / w) - c(1), c(1) - (rows.to(dtype) + c(0.5 + dy)) * c(2.0 / h)


@dataclass(frozen=True)
class Cameras:
    """B look-at cameras with a shared image size.

    Attributes:
        eye: ``(B, 3)`` camera positions, world units.
        target: ``(B, 3)`` points looked at.
        up: ``(B, 3)`` up hints (not parallel to ``target - eye``).
        fov_y: ``(B,)`` vertical field of view, degrees in (0, 180).
        width: image width W in pixels.
        height: image height H in pixels.

    Example:
        >>> cams = Cameras.orbit(8, elevation=30.0, distance=2.5)
        >>> len(cams), cams.view_matrix().shape
        (8, torch.Size([8, 4, 4]))
    """

    eye: torch.Tensor
    target: torch.Tensor
    up: torch.Tensor
    fov_y: torch.Tensor
    width: int = 256
    height: int = 256
    #: where each pixel is sampled, in pixels from its centre (x right, y down); (0, 0) per SCENE.md.
    #: Anti-aliasing renders several offsets and averages them.
    pixel_offset: tuple = (0.0, 0.0)

    def __post_init__(self):
        self._check()

    def _check(self) -> None:
        """Refuse (:class:`~texrelief.TexreliefError`, naming the field and the view) what no camera can be."""
        for n in ("eye", "target", "up"):
            t = getattr(self, n)
            if not isinstance(t, torch.Tensor) or t.dim() != 2 or t.shape[1] != 3:
                raise TexreliefError(f"Cameras.{n}: expected a (B, 3) tensor, got "
                                     f"{tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__}")
        if self.fov_y.dim() != 1:
            raise TexreliefError(f"Cameras.fov_y: expected a (B,) tensor, got {tuple(self.fov_y.shape)}")
        counts = {n: getattr(self, n).shape[0] for n in ("eye", "target", "up", "fov_y")}
        if len(set(counts.values())) != 1:
            raise TexreliefError("Cameras: eye, target, up and fov_y must have the same count, got "
                                 + ", ".join(f"{k} {v}" for k, v in counts.items()))
        if counts["eye"] < 1:
            raise TexreliefError("Cameras: no views")
        for n in ("width", "height"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise TexreliefError(f"Cameras.{n}: expected a positive integer, got {v!r}")
        for n in ("eye", "target", "up", "fov_y"):
            if not torch.isfinite(getattr(self, n)).all():
                raise TexreliefError(f"Cameras.{n}: holds non-finite values")
        fov = self.fov_y
        bad = (fov <= 0) | (fov >= 180)
        if bad.any():
            i = int(bad.nonzero()[0])
            raise TexreliefError(f"Cameras.fov_y[{i}]: expected a value in (0, 180) degrees, got {float(fov[i])}")
        fwd = self.target - self.eye
        flen = fwd.norm(dim=1)
        if (flen <= 1e-12).any():
            i = int((flen <= 1e-12).nonzero()[0])
            raise TexreliefError(f"Cameras[{i}]: eye equals target {self.eye[i].tolist()}")
        upn = self.up.norm(dim=1)
        cross = torch.linalg.cross(fwd / flen[:, None], self.up, dim=1).norm(dim=1)
        bad = cross <= 1e-9 * torch.clamp(upn, min=1e-30)
        bad = bad | (upn <= 1e-12)
        if bad.any():
            i = int(bad.nonzero()[0])
            raise TexreliefError(f"Cameras[{i}]: up {self.up[i].tolist()} is parallel to the view direction "
                                 f"{fwd[i].tolist()} (or zero)")

    # ------------------------------------------------------------------ construction
    @staticmethod
    def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_y=45.0, width=256, height=256,
                device=None, dtype=torch.float32) -> "Cameras":
        """Cameras from eyes ``(3,)`` or ``(B, 3)``; the other arguments broadcast (1 or B)."""
        def t3(x, name):
            x = torch.as_tensor(x, dtype=dtype, device=device)
            if x.dim() == 1:
                x = x[None]
            if x.dim() != 2 or x.shape[1] != 3:
                raise TexreliefError(f"Cameras.look_at(): {name} must be (3,) or (B, 3), got {tuple(x.shape)}")
            return x
        eye, target, up = t3(eye, "eye"), t3(target, "target"), t3(up, "up")
        fov = torch.as_tensor(fov_y, dtype=dtype, device=device).reshape(-1)
        counts = {"eye": eye.shape[0], "target": target.shape[0], "up": up.shape[0], "fov_y": fov.shape[0]}
        b = max(counts.values())
        for k, v in counts.items():
            if v not in (1, b):
                raise TexreliefError(f"Cameras.look_at(): {k} has {v} views but another argument has {b} "
                                     f"(expected 1 or {b})")
        return Cameras(eye.expand(b, 3).contiguous(), target.expand(b, 3).contiguous(),
                       up.expand(b, 3).contiguous(), fov.expand(b).contiguous(), int(width), int(height))

    @staticmethod
    def orbit(n: int, elevation=30.0, distance=2.5, azimuth0=0.0, target=(0.0, 0.0, 0.0), fov_y=45.0,
              width=256, height=256, device=None, dtype=torch.float32) -> "Cameras":
        """``n`` views evenly spaced in azimuth (degrees, from +z towards +x) on a circle.

        ``elevation`` (degrees above the surface) and ``distance`` may be scalars
        or ``(n,)``.
        """
        if n < 1:
            raise TexreliefError(f"Cameras.orbit(): n must be >= 1, got {n}")
        az = torch.as_tensor(azimuth0, dtype=torch.float64) + torch.arange(n, dtype=torch.float64) * (360.0 / n)
        return Cameras.spherical(az, elevation, distance, target, fov_y, width, height, device, dtype)

    @staticmethod
    def spherical(azimuth, elevation, distance, target=(0.0, 0.0, 0.0), fov_y=45.0, width=256, height=256,
                  device=None, dtype=torch.float32, up=(0.0, 1.0, 0.0)) -> "Cameras":
        """Views at (azimuth, elevation, distance) around ``target`` (degrees; azimuth 0 on +z)."""
        az = torch.as_tensor(azimuth, dtype=torch.float64).reshape(-1)
        el = torch.as_tensor(elevation, dtype=torch.float64).reshape(-1)
        d = torch.as_tensor(distance, dtype=torch.float64).reshape(-1)
        b = max(az.numel(), el.numel(), d.numel())
        az, el, d = az.expand(b), el.expand(b), d.expand(b)
        a, e = torch.deg2rad(az), torch.deg2rad(el)
        offs = torch.stack([torch.cos(e) * torch.sin(a), torch.sin(e), torch.cos(e) * torch.cos(a)], 1) * d[:, None]
        tgt = torch.as_tensor(target, dtype=torch.float64).reshape(-1, 3).expand(b, 3)
        eye = tgt + offs
        up_t = torch.as_tensor(up, dtype=torch.float64).reshape(-1, 3).expand(b, 3).clone()
        top = torch.linalg.cross(offs / offs.norm(dim=1, keepdim=True), up_t, dim=1).norm(dim=1) < 1e-9
        if top.any():  # straight above: use the azimuth direction as up
            up_t[top] = torch.stack([-torch.sin(a[top]), torch.zeros_like(a[top]), -torch.cos(a[top])], 1)
        return Cameras.look_at(eye.to(dtype), tgt.to(dtype), up_t.to(dtype), fov_y, width, height, device, dtype)

    @staticmethod
    def random(n: int, generator: torch.Generator | None = None, azimuth=(0.0, 360.0), elevation=(20.0, 80.0),
               distance=(2.0, 3.5), fov_y=(35.0, 55.0), jitter=0.2, width=256, height=256,
               device=None, dtype=torch.float32) -> "Cameras":
        """``n`` views drawn uniformly from the given (low, high) ranges, the target
        jittered by up to ``jitter`` in x and z. Reproducible through ``generator``."""
        def u(rng):
            lo, hi = rng
            return lo + (hi - lo) * torch.rand(n, generator=generator, dtype=torch.float64)
        az, el, d, fov = u(azimuth), u(elevation), u(distance), u(fov_y)
        tj = (torch.rand(n, 2, generator=generator, dtype=torch.float64) * 2 - 1) * jitter
        tgt = torch.stack([tj[:, 0], torch.zeros(n, dtype=torch.float64), tj[:, 1]], 1)
        a, e = torch.deg2rad(az), torch.deg2rad(el)
        offs = torch.stack([torch.cos(e) * torch.sin(a), torch.sin(e), torch.cos(e) * torch.cos(a)], 1) * d[:, None]
        return Cameras.look_at((tgt + offs).to(dtype), tgt.to(dtype), (0.0, 1.0, 0.0), fov.to(dtype),
                               width, height, device, dtype)

    # ------------------------------------------------------------------ batch protocol
    def __iter__(self):
        """The views one by one, each a Cameras of one."""
        return (self[i] for i in range(len(self)))

    def __len__(self) -> int:
        return self.eye.shape[0]

    def __getitem__(self, idx) -> "Cameras":
        """The views ``idx`` (an int: that view alone, as a Cameras of one; a slice, a list or a
        tensor of indices). An int outside ``[-B, B)`` raises IndexError, which ends iteration."""
        if isinstance(idx, int) and not isinstance(idx, bool):
            n = len(self)
            if not -n <= idx < n:
                raise IndexError(f"Cameras: view {idx} out of range for {n} views")
            idx = idx % n
            idx = slice(idx, idx + 1)
        return self._derived(eye=self.eye[idx], target=self.target[idx], up=self.up[idx], fov_y=self.fov_y[idx])

    @property
    def device(self) -> torch.device:
        return self.eye.device

    @property
    def dtype(self) -> torch.dtype:
        return self.eye.dtype

    def to(self, device=None, dtype=None) -> "Cameras":
        """The views on ``device`` in ``dtype`` (None: as they are); itself where nothing changes.
        Checked again where the dtype changes (rounding can make a value infinite, or an up
        vector parallel to its view)."""
        moved = tuple(getattr(self, n).to(device=device, dtype=dtype) for n in ("eye", "target", "up", "fov_y"))
        if all(m is getattr(self, n) for m, n in zip(moved, ("eye", "target", "up", "fov_y"))):
            return self
        if moved[0].dtype != self.dtype:
            return Cameras(*moved, self.width, self.height, self.pixel_offset)
        return self._derived(eye=moved[0], target=moved[1], up=moved[2], fov_y=moved[3])

    def with_size(self, width: int, height: int) -> "Cameras":
        return Cameras(self.eye, self.target, self.up, self.fov_y, width, height, self.pixel_offset)

    def with_pixel_offset(self, dx: float, dy: float) -> "Cameras":
        """The same views sampling each pixel at ``(dx, dy)`` pixels from its centre."""
        return self._derived(pixel_offset=(float(dx), float(dy)))

    def _derived(self, **changes) -> "Cameras":
        """A copy with ``changes``: some of its views, the same values on another device, another
        pixel offset. Valid where this one is, so not checked again: the checks are ~25 tensor
        ops, ~180 us, and a render derived its cameras 2 (one view) to 9 (16 views) times (it now
        checks the cameras it is given once, see ``render()``). Only an empty selection is refused."""
        out = object.__new__(Cameras)
        for f in fields(self):
            object.__setattr__(out, f.name, changes.get(f.name, getattr(self, f.name)))
        if out.eye.shape[0] < 1:
            raise TexreliefError("Cameras: no views")
        return out

    # ------------------------------------------------------------------ matrices
    def basis(self):
        """Right, true-up and backward unit axes of each camera ``(B, 3)`` (gluLookAt)."""
        f = torch.nn.functional.normalize(self.target - self.eye, dim=1)
        s = torch.nn.functional.normalize(torch.linalg.cross(f, self.up, dim=1), dim=1)
        u = torch.linalg.cross(s, f, dim=1)
        return s, u, -f

    def view_matrix(self) -> torch.Tensor:
        """World-to-eye ``(B, 4, 4)``, OpenGL (camera looks down -z, y up)."""
        s, u, b = self.basis()
        r = torch.stack([s, u, b], 1)  # (B, 3, 3)
        m = torch.zeros(len(self), 4, 4, dtype=self.dtype, device=self.device)
        m[:, :3, :3] = r
        m[:, :3, 3] = -(r * self.eye[:, None, :]).sum(-1)  # (see full_matrix: no matmul)
        m[:, 3, 3] = 1
        return m

    def projection_matrix(self) -> torch.Tensor:
        """``(B, 4, 4)`` gluPerspective(fov_y, W / H, 0.01, 100)."""
        f = 1.0 / torch.tan(torch.deg2rad(self.fov_y) / 2)
        aspect = self.width / self.height
        m = torch.zeros(len(self), 4, 4, dtype=self.dtype, device=self.device)
        m[:, 0, 0] = f / aspect
        m[:, 1, 1] = f
        m[:, 2, 2] = (FAR + NEAR) / (NEAR - FAR)
        m[:, 2, 3] = 2 * FAR * NEAR / (NEAR - FAR)
        m[:, 3, 2] = -1
        dx, dy = self.pixel_offset
        if dx or dy:  # shift the image so that pixel centres sample (c + 0.5 + dx, r + 0.5 + dy)
            m[:, 0, 2] += 2 * dx / self.width
            m[:, 1, 2] -= 2 * dy / self.height
        return m

    def full_matrix(self) -> torch.Tensor:
        """World to clip ``(B, 4, 4)`` = projection @ view.

        Multiplied out elementwise, not by a matrix product: torch computes float32 matrix products
        in TF32 (10 bits of mantissa) on CUDA, or in bfloat16 on some CPUs, once a script asks for
        it (``torch.set_float32_matmul_precision("high")``, common in training code), which would
        move every vertex by ~1e-3 of the image."""
        p, v = self.projection_matrix(), self.view_matrix()
        return (p[:, :, :, None] * v[:, None, :, :]).sum(2)

    def intrinsics(self) -> torch.Tensor:
        """OpenCV pinhole ``K`` ``(B, 3, 3)`` in pixels (pixel (c, r) centre at (c, r))."""
        fy = self.height / (2 * torch.tan(torch.deg2rad(self.fov_y) / 2))
        k = torch.zeros(len(self), 3, 3, dtype=self.dtype, device=self.device)
        k[:, 0, 0] = fy
        k[:, 1, 1] = fy
        k[:, 0, 2] = (self.width - 1) / 2
        k[:, 1, 2] = (self.height - 1) / 2
        k[:, 2, 2] = 1
        return k

    def extrinsics(self) -> torch.Tensor:
        """OpenCV world-to-camera ``[R | t]`` ``(B, 3, 4)`` (x right, y down, z forward)."""
        v = self.view_matrix()
        flip = torch.tensor([1.0, -1.0, -1.0], dtype=self.dtype, device=self.device).view(1, 3, 1)
        return v[:, :3, :] * flip

    def pixel_ndc(self, device=None, dtype=None):
        """NDC of the pixel centres: ``x (W,)`` and ``y (H,)`` (SCENE.md)."""
        device = device or self.device
        return pixel_centre_ndc(torch.arange(self.width, device=device), torch.arange(self.height, device=device),
                                self.width, self.height, dtype or self.dtype)

    def to_dict(self, i: int) -> dict:
        """View ``i`` as a scene-file camera entry."""
        return {"eye": self.eye[i].tolist(), "target": self.target[i].tolist(), "up": self.up[i].tolist(),
                "fov_y": float(self.fov_y[i])}


