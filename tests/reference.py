"""A slow, obviously correct reference renderer, in plain numpy float64.

Written from /work/shared/SCENE.md only (quoted below as "SCENE.md, <section>"),
with no code shared with texrelief: it imports neither texrelief nor torch.
Where SCENE.md is silent it does what an OpenGL 3.3 renderer would do.

Method: for every pixel centre, the primary ray is unprojected through the
inverse of the gluLookAt / gluPerspective matrices and intersected by brute
force with every triangle of the (displaced) grid (Moller-Trumbore). The
barycentrics of the nearest hit inside [near, far] interpolate the vertex
attributes; for a perspective camera these are exactly OpenGL's
perspective-correct barycentrics. The deferred part (parallax, map sampling,
shading normal, Phong) then runs on the hit points, one small function per
equation of SCENE.md.

Only meant for small cases (images up to ~48x48, grids up to ~16; larger ones
work, slowly).

Public functions:
    reference_render(settings, maps, camera, width, height) -> dict of buffers
    brute_force_heightfield_hit(height_map, height_scale, eye, point_on_base) -> uv
    write_failure_images(name, actual, expected) -> folder path
"""
from __future__ import annotations

import math
import os
import re
import tempfile

import numpy as np

# SCENE.md, "Camera": "perspective ... near 0.01, far 100".
NEAR = 0.01
FAR = 100.0

PARALLAX_MODES = ("none", "offset", "offset_limited", "steep", "occlusion", "relief")
NORMAL_MODES = ("flat", "geometry", "map")

# SCENE.md, "World and surface": the flat tangent frame, T x B = N.
T_AXIS = np.array([1.0, 0.0, 0.0])   # T = +x (increasing u)
B_AXIS = np.array([0.0, 0.0, -1.0])  # B = -z (increasing v)
N_AXIS = np.array([0.0, 1.0, 0.0])   # N = +y


# --------------------------------------------------------------------------
# Settings: the scene JSON of SCENE.md minus material / cameras / image size
# --------------------------------------------------------------------------

def resolve_settings(settings: dict | None) -> dict:
    """Fill in SCENE.md's defaults; refuse unknown keys and displace + parallax.

    Accepts the scene dict of SCENE.md ("Scene file"); "material" and
    "cameras" are ignored (pass maps and the camera separately), the
    background may be given as ``background`` or ``image.background``.
    """
    s = dict(settings or {})
    allowed = {"grid", "height_scale", "displace", "normal", "ao", "parallax", "light",
               "phong", "background", "image", "material", "cameras"}
    unknown = set(s) - allowed
    if unknown:
        raise ValueError(f"reference: unknown settings keys {sorted(unknown)}")
    parallax = {"mode": "none", "layers": 32, "discard": True}
    parallax.update(s.get("parallax", {}))
    light = {"position": [0.0, 2.0, 0.0], "color": [1.0, 1.0, 1.0]}
    light.update(s.get("light", {}))
    phong = {"ka": 0.2, "kd": 0.8, "ks": 0.6, "shininess": 256.0}
    phong.update(s.get("phong", {}))
    image = dict(s.get("image", {}))
    background = s.get("background", image.get("background", [0.0, 0.0, 0.0]))
    if parallax["mode"] not in PARALLAX_MODES:
        raise ValueError(f"reference: parallax.mode {parallax['mode']!r} not in {PARALLAX_MODES}")
    normal = s.get("normal", "map")
    if normal not in NORMAL_MODES:
        raise ValueError(f"reference: normal {normal!r} not in {NORMAL_MODES}")
    # SCENE.md, "Parallax mapping": "`displace` defaults to true when the
    # parallax mode is none and to false otherwise; a scene that asks for both
    # is an error."
    displace = s.get("displace", parallax["mode"] == "none")
    if displace and parallax["mode"] != "none":
        raise ValueError("reference: displace and parallax exclude each other")
    layers = int(parallax["layers"])
    if layers < 1:
        raise ValueError("reference: parallax.layers must be >= 1")
    return {
        "grid": int(s.get("grid", 100)),
        "height_scale": float(s.get("height_scale", 0.2)),
        "displace": bool(displace),
        "normal": normal,
        "ao": bool(s.get("ao", True)),
        "parallax_mode": parallax["mode"],
        "layers": layers,
        "discard": bool(parallax["discard"]),
        "light_position": np.asarray(light["position"], dtype=np.float64),
        "light_color": np.asarray(light["color"], dtype=np.float64),
        "ka": np.asarray(phong["ka"], dtype=np.float64),
        "kd": np.asarray(phong["kd"], dtype=np.float64),
        "ks": np.asarray(phong["ks"], dtype=np.float64),
        "shininess": float(phong["shininess"]),
        "background": np.asarray(background, dtype=np.float64),
        "image_size": (image.get("width"), image.get("height")),
    }


# --------------------------------------------------------------------------
# Maps and sampling (SCENE.md, "Images and maps")
# --------------------------------------------------------------------------

def _as_hwc(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"reference: map {name!r} must be (H, W) or (H, W, C), got {a.shape}")
    return a


def prepare_maps(maps: dict | None) -> dict:
    """(H, W, C) float64 maps with SCENE.md's channel rules and neutral values.

    SCENE.md: albedo RGB ("a gray map is broadcast to three channels"), height
    and ao one channel ("first channel of a colour file"), alpha ignored; "A
    map the scene does not give takes its neutral value: albedo 1, height 0,
    normal (0, 0, 1) in tangent space, ao 1" (normal (0,0,1) is encoded as
    (0.5, 0.5, 1)).
    """
    maps = dict(maps or {})
    unknown = set(maps) - {"albedo", "height", "normal", "ao", "flip_green"}
    if unknown:
        raise ValueError(f"reference: unknown map keys {sorted(unknown)}")
    out = {}
    albedo = maps.get("albedo")
    if albedo is None:
        out["albedo"] = np.ones((1, 1, 3))
    else:
        a = _as_hwc(albedo, "albedo")
        out["albedo"] = np.repeat(a[:, :, :1], 3, axis=2) if a.shape[2] < 3 else a[:, :, :3]
    for name, neutral in (("height", 0.0), ("ao", 1.0)):
        m = maps.get(name)
        out[name] = np.full((1, 1, 1), neutral) if m is None else _as_hwc(m, name)[:, :, :1]
    normal = maps.get("normal")
    if normal is None:
        out["normal"] = np.array([[[0.5, 0.5, 1.0]]])
    else:
        n = _as_hwc(normal, "normal")
        if n.shape[2] < 3:
            raise ValueError(f"reference: normal map needs 3 channels, got {n.shape}")
        out["normal"] = n[:, :, :3]
    out["flip_green"] = bool(maps.get("flip_green", False))
    return out


def sample_bilinear_repeat(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear GL_REPEAT sampling of an (H, W, C) map at uv (..., 2) -> (..., C).

    SCENE.md: "Image column j (of W) is at u = (j + 0.5) / W; image row i (of
    H) is at v = 1 - (i + 0.5) / H", "bilinear, wrap = repeat, texel centres as
    above". Solving for the continuous texel coordinates gives
    j = u W - 0.5 and i = (1 - v) H - 0.5; repeat wraps the integer texel
    indices modulo the size (what GL_REPEAT's fract(u) amounts to).
    """
    H, W, _ = img.shape
    x = uv[..., 0] * W - 0.5
    y = (1.0 - uv[..., 1]) * H - 0.5
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0)[..., None]
    fy = (y - y0)[..., None]
    j0 = np.mod(x0.astype(np.int64), W)
    j1 = np.mod(x0.astype(np.int64) + 1, W)
    i0 = np.mod(y0.astype(np.int64), H)
    i1 = np.mod(y0.astype(np.int64) + 1, H)
    # Written as lerps (a + f (b - a)) so that a constant map samples exactly to
    # its value, as texture hardware does: h = 1 then really is "highest".
    top = img[i0, j0] + fx * (img[i0, j1] - img[i0, j0])
    bottom = img[i1, j0] + fx * (img[i1, j1] - img[i1, j0])
    return top + fy * (bottom - top)


def uv_of_xz(x, z):
    """SCENE.md, "World and surface": u = (x + 1) / 2 and v = (1 - z) / 2."""
    return np.stack([(np.asarray(x) + 1.0) / 2.0, (1.0 - np.asarray(z)) / 2.0], axis=-1)


# --------------------------------------------------------------------------
# The grid (SCENE.md, "World and surface" and "Displacement")
# --------------------------------------------------------------------------

def grid_vertex_index(i, j, grid: int):
    """Index of the vertex at column i (x) and row j (z) of the lattice."""
    return j * (grid + 1) + i


def grid_triangles(grid: int) -> np.ndarray:
    """(2 grid^2, 3) vertex indices.

    SCENE.md: "Each quad [x0, x1] x [z0, z1] is split along its diagonal from
    (x1, z0) to (x0, z1)": triangles (x0z0, x1z0, x0z1) and (x1z0, x1z1, x0z1).
    """
    tris = []
    for j in range(grid):
        for i in range(grid):
            a = grid_vertex_index(i, j, grid)          # (x0, z0)
            b = grid_vertex_index(i + 1, j, grid)      # (x1, z0)
            c = grid_vertex_index(i, j + 1, grid)      # (x0, z1)
            d = grid_vertex_index(i + 1, j + 1, grid)  # (x1, z1)
            tris.append((a, b, c))
            tris.append((b, d, c))
    return np.array(tris, dtype=np.int64)


def grid_vertices(grid: int, height: np.ndarray, height_scale: float, displace: bool):
    """(V, 3) positions and (V, 2) uvs of the (displaced) lattice.

    SCENE.md: the square x, z in [-1, 1] at y = 0, (grid+1)^2 vertices;
    "Vertex (x, 0, z) moves to (x, s * h(u, v), z)", h bilinear with repeat
    ("a vertex on the border samples between the first and the last texel").
    """
    coords = np.linspace(-1.0, 1.0, grid + 1)
    z, x = np.meshgrid(coords, coords, indexing="ij")  # row j is z, column i is x
    x = x.reshape(-1)
    z = z.reshape(-1)
    uv = uv_of_xz(x, z)
    y = np.zeros_like(x)
    if displace:
        y = height_scale * sample_bilinear_repeat(height, uv)[:, 0]
    return np.stack([x, y, z], axis=1), uv


def vertex_normals(verts: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Per-vertex normals: the area-weighted sum of the incident face normals.

    SCENE.md, "Shading normal", `geometry`: "per-vertex normals of the
    displaced grid". Each face contributes its unnormalised cross product
    (length = twice its area), turned to point up (+y; a height field's face
    normals always have a y component of the same sign), then the sum is
    normalised.
    """
    v0, v1, v2 = verts[tris[:, 0]], verts[tris[:, 1]], verts[tris[:, 2]]
    face = np.cross(v1 - v0, v2 - v0)
    face *= np.sign(face[:, 1:2])
    acc = np.zeros_like(verts)
    for corner in range(3):
        np.add.at(acc, tris[:, corner], face)
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


# --------------------------------------------------------------------------
# Camera (SCENE.md, "Camera")
# --------------------------------------------------------------------------

def resolve_camera(camera: dict) -> dict:
    """eye, target, up (default (0, 1, 0)), fov_y (default 45 degrees)."""
    return {
        "eye": np.asarray(camera["eye"], dtype=np.float64),
        "target": np.asarray(camera.get("target", [0.0, 0.0, 0.0]), dtype=np.float64),
        "up": np.asarray(camera.get("up", [0.0, 1.0, 0.0]), dtype=np.float64),
        "fov_y": float(camera.get("fov_y", 45.0)),
    }


def look_at(eye, target, up) -> np.ndarray:
    """gluLookAt's 4x4 view matrix (world -> eye space, camera looks down -z)."""
    f = target - eye
    f = f / np.linalg.norm(f)
    s = np.cross(f, up)
    if np.linalg.norm(s) < 1e-12:
        raise ValueError("reference: camera up is parallel to the viewing direction")
    s = s / np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y_deg: float, aspect: float, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """gluPerspective's 4x4 projection matrix (OpenGL clip space, NDC z in [-1, 1])."""
    c = 1.0 / math.tan(math.radians(fov_y_deg) / 2.0)
    return np.array([
        [c / aspect, 0.0, 0.0, 0.0],
        [0.0, c, 0.0, 0.0],
        [0.0, 0.0, (far + near) / (near - far), 2.0 * far * near / (near - far)],
        [0.0, 0.0, -1.0, 0.0],
    ])


def pixel_ndc(width: int, height: int):
    """NDC of the pixel centres, each (H, W).

    SCENE.md: "NDC x = 2 (c + 0.5) / W - 1, NDC y = 1 - 2 (r + 0.5) / H. Row 0
    is the top of the image."
    """
    c = np.arange(width, dtype=np.float64)
    r = np.arange(height, dtype=np.float64)
    x = 2.0 * (c + 0.5) / width - 1.0
    y = 1.0 - 2.0 * (r + 0.5) / height
    return np.broadcast_to(x[None, :], (height, width)), np.broadcast_to(y[:, None], (height, width))


def primary_rays(cam: dict, width: int, height: int):
    """Ray segments from the near plane to the far plane, each (H*W, 3).

    The pixel centre is unprojected at NDC z = -1 (near) and z = +1 (far)
    through the inverse of projection @ view; a point at parameter t in [0, 1]
    of the segment has an eye-space depth in [near, far] (depth is affine
    along the segment), which is OpenGL's clipping against near and far.
    """
    view = look_at(cam["eye"], cam["target"], cam["up"])
    proj = perspective(cam["fov_y"], width / height)
    inv = np.linalg.inv(proj @ view)
    x, y = pixel_ndc(width, height)
    x, y = x.reshape(-1), y.reshape(-1)
    ones = np.ones_like(x)

    def unproject(z_ndc):
        h = np.stack([x, y, z_ndc * ones, ones], axis=1) @ inv.T
        return h[:, :3] / h[:, 3:4]

    near_pts = unproject(-1.0)
    far_pts = unproject(1.0)
    return near_pts, far_pts - near_pts


def view_axis(cam: dict) -> np.ndarray:
    """The unit viewing direction (target - eye), the eye's -z axis."""
    f = cam["target"] - cam["eye"]
    return f / np.linalg.norm(f)


# --------------------------------------------------------------------------
# Brute-force ray casting
# --------------------------------------------------------------------------

def intersect_triangles(orig, dirs, v0, v1, v2, max_pairs: int = 400_000):
    """Nearest Moller-Trumbore hit of each ray segment with any triangle.

    Args:
        orig, dirs: (R, 3) segment start and (end - start); hits with t in [0, 1].
        v0, v1, v2: (T, 3) triangle corners.
    Returns:
        t (R,) (inf where missed), tri (R,) index (-1 where missed), and the
        barycentric weights b1, b2 (R,) of v1 and v2 (v0 has 1 - b1 - b2).
    SCENE.md: "Depth test: nearest surface wins. No back-face culling." A hit
    exactly on an edge shared by two triangles is taken by either (both give
    the same interpolated attributes).
    """
    R = orig.shape[0]
    e1 = (v1 - v0)[None]
    e2 = (v2 - v0)[None]
    best_t = np.full(R, np.inf)
    best_tri = np.full(R, -1, dtype=np.int64)
    best_b1 = np.zeros(R)
    best_b2 = np.zeros(R)
    eps = 1e-10  # inclusive edges, so a pixel centre on an edge is not lost
    chunk = max(1, max_pairs // max(1, v0.shape[0]))
    for start in range(0, R, chunk):
        o = orig[start:start + chunk, None, :]
        d = dirs[start:start + chunk, None, :]
        p = np.cross(d, e2)
        det = np.sum(e1 * p, axis=-1)
        scale = np.linalg.norm(d, axis=-1) * np.linalg.norm(e1, axis=-1) * np.linalg.norm(e2, axis=-1)
        ok = np.abs(det) > 1e-12 * scale  # a ray in the triangle's plane misses it
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o - v0[None]
        b1 = np.sum(s * p, axis=-1) * inv
        q = np.cross(s, e1)
        b2 = np.sum(d * q, axis=-1) * inv
        t = np.sum(e2 * q, axis=-1) * inv
        hit = ok & (b1 >= -eps) & (b2 >= -eps) & (b1 + b2 <= 1 + eps) & (t >= 0) & (t <= 1)
        t = np.where(hit, t, np.inf)
        k = np.argmin(t, axis=1)
        rows = np.arange(t.shape[0])
        tk = t[rows, k]
        sl = slice(start, start + t.shape[0])
        found = np.isfinite(tk)
        best_t[sl] = tk
        best_tri[sl] = np.where(found, k, -1)
        best_b1[sl] = b1[rows, k]
        best_b2[sl] = b2[rows, k]
    return best_t, best_tri, best_b1, best_b2


def interpolate(values: np.ndarray, tris: np.ndarray, tri: np.ndarray, b1, b2) -> np.ndarray:
    """Barycentric interpolation of per-vertex values (V, C) at the hits."""
    b0 = 1.0 - b1 - b2
    return (b0[:, None] * values[tris[tri, 0]] + b1[:, None] * values[tris[tri, 1]]
            + b2[:, None] * values[tris[tri, 2]])


def normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --------------------------------------------------------------------------
# Parallax mapping (SCENE.md, "Parallax mapping")
# --------------------------------------------------------------------------

def tangent_view(v: np.ndarray) -> np.ndarray:
    """SCENE.md: "v_t = (v . T, v . B, v . N) (unit, v from p to the eye)"."""
    return np.stack([v @ T_AXIS, v @ B_AXIS, v @ N_AXIS], axis=-1)


def uv_shift_per_height(vt: np.ndarray) -> np.ndarray:
    """SCENE.md: a relief of world height H shifts uv by H * v_t.xy / (2 v_t.z)."""
    return vt[:, :2] / (2.0 * vt[:, 2:3])


def height_at(height: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """h(uv), the first channel of the height map, bilinear with repeat."""
    return sample_bilinear_repeat(height, uv)[..., 0]


def parallax_offset(uv, vt, s, height):
    """SCENE.md, `offset` (eq. 7): uv' = uv + s * h(uv) * v_t.xy / (2 v_t.z)."""
    return uv + (s * height_at(height, uv))[:, None] * uv_shift_per_height(vt)


def parallax_offset_limited(uv, vt, s, height):
    """SCENE.md, `offset_limited`: uv' = uv + s * h(uv) * v_t.xy / 2."""
    return uv + (s * height_at(height, uv))[:, None] * vt[:, :2] / 2.0


def parallax_layered(mode, uv, vt, s, height, layers):
    """SCENE.md, `steep` / `occlusion` / `relief`.

    "sample the ray at the heights H_k = s (1 - k / n), k = 0 .. n, at
    uv_k = uv + H_k v_t.xy / (2 v_t.z), and take the first k where
    H_k <= s h(uv_k) (a hit at k = 0 is kept as is; k = n, the base, always
    hits). `steep` returns uv_k; `occlusion` intersects the segment between
    samples k-1 and k linearly (the point where ray height minus surface
    height crosses zero); `relief` then runs 8 bisection steps between samples
    k-1 and k and returns the midpoint of the last interval."
    """
    n = layers
    shift = uv_shift_per_height(vt)

    def uv_at(H):  # the point of the view ray at world height H above the base
        return uv + H[:, None] * shift

    def ray_minus_surface(H):  # <= 0 where the ray is at or below the relief
        return H - s * height_at(height, uv_at(H))

    N = uv.shape[0]
    k_hit = np.full(N, n, dtype=np.int64)  # k = n always hits
    found = np.zeros(N, dtype=bool)
    for k in range(n + 1):
        H_k = np.full(N, s * (1.0 - k / n))
        hit = ~found & (ray_minus_surface(H_k) <= 0)
        k_hit[hit] = k
        found |= hit
    H_hit = s * (1.0 - k_hit / n)
    if mode == "steep":
        return uv_at(H_hit)
    first = k_hit == 0  # "a hit at k = 0 is kept as is"
    H_prev = s * (1.0 - np.maximum(k_hit - 1, 0) / n)  # above the relief (when k > 0)
    if mode == "occlusion":
        d_prev = ray_minus_surface(H_prev)  # > 0
        d_hit = ray_minus_surface(H_hit)    # <= 0
        denom = d_prev - d_hit
        w = np.where(first | (denom == 0), 0.0, d_prev / np.where(denom == 0, 1.0, denom))
        H_star = H_prev + w * (H_hit - H_prev)
        return np.where(first[:, None], uv_at(H_hit), uv_at(H_star))
    if mode == "relief":
        above, below = H_prev.copy(), H_hit.copy()
        for _ in range(8):
            mid = 0.5 * (above + below)
            hit = ray_minus_surface(mid) <= 0  # same hit test as the layer search
            below = np.where(hit, mid, below)
            above = np.where(hit, above, mid)
        H_star = 0.5 * (above + below)
        return np.where(first[:, None], uv_at(H_hit), uv_at(H_star))
    raise ValueError(f"reference: not a layered parallax mode: {mode!r}")


def apply_parallax(mode, uv, vt, s, height, layers):
    """uv' for every parallax mode of SCENE.md ("none" returns uv)."""
    if mode == "none":
        return uv
    if mode == "offset":
        return parallax_offset(uv, vt, s, height)
    if mode == "offset_limited":
        return parallax_offset_limited(uv, vt, s, height)
    return parallax_layered(mode, uv, vt, s, height, layers)


def inside_unit_square(uv: np.ndarray) -> np.ndarray:
    """SCENE.md, `discard`: "a pixel whose uv' leaves [0, 1]^2 is not drawn"."""
    return np.all((uv >= 0.0) & (uv <= 1.0), axis=-1)


# --------------------------------------------------------------------------
# Shading (SCENE.md, "Shading normal" and "Lighting")
# --------------------------------------------------------------------------

def decode_tangent_normal(rgb: np.ndarray, flip_green: bool) -> np.ndarray:
    """SCENE.md: "n_t = normalize(2 * rgb - 1)"; flip_green negates green
    (DirectX maps: 2 (1 - g) - 1 = -(2 g - 1))."""
    n = 2.0 * rgb - 1.0
    if flip_green:
        n = n * np.array([1.0, -1.0, 1.0])
    return normalize(n)


def tbn_to_world(nt: np.ndarray) -> np.ndarray:
    """SCENE.md, `map`: n = normalize(n_t.x T + n_t.y B + n_t.z N), flat frame."""
    return normalize(nt[:, 0:1] * T_AXIS + nt[:, 1:2] * B_AXIS + nt[:, 2:3] * N_AXIS)


def shading_normal(mode, geometry_normal, normal_rgb, flip_green):
    """SCENE.md, "Shading normal": flat, geometry or map."""
    if mode == "flat":  # "n = +y everywhere, even on displaced geometry"
        return np.broadcast_to(N_AXIS, geometry_normal.shape).copy()
    if mode == "geometry":  # interpolated vertex normals, renormalised
        return normalize(geometry_normal)
    return tbn_to_world(decode_tangent_normal(normal_rgb, flip_green))


def phong(p, n, eye, albedo, ao, cfg):
    """SCENE.md, "Lighting (Phong, report equations 1-4)", per point.

    u_L = normalize(light - p); v = normalize(eye - p); r = 2 (n . u_L) n - u_L
    I_a = K_a * ao; I_d = K_d * clamp(n . u_L, 0, 1);
    I_s = K_s * clamp(r . v, 0, 1) ^ e_s (not masked by n . u_L; e_s = 0 gives K_s);
    the light colour multiplies I_d and I_s;
    colour = clamp((I_a + I_d) * c + I_s, 0, 1).
    """
    u_l = normalize(cfg["light_position"] - p)
    v = normalize(eye - p)
    n_dot_l = np.sum(n * u_l, axis=-1, keepdims=True)
    r = 2.0 * n_dot_l * n - u_l
    r_dot_v = np.sum(r * v, axis=-1, keepdims=True)
    light = cfg["light_color"]
    i_a = cfg["ka"] * ao
    i_d = cfg["kd"] * np.clip(n_dot_l, 0.0, 1.0) * light
    i_s = cfg["ks"] * np.power(np.clip(r_dot_v, 0.0, 1.0), cfg["shininess"]) * light  # 0**0 == 1
    return np.clip((i_a + i_d) * albedo + i_s, 0.0, 1.0)


# --------------------------------------------------------------------------
# The whole render
# --------------------------------------------------------------------------

def reference_render(settings: dict, maps: dict, camera: dict, width: int, height: int) -> dict:
    """Render one view by brute-force ray casting.

    Args:
        settings: scene dict in SCENE.md's JSON format (grid, height_scale,
            displace, normal, ao, parallax{mode,layers,discard},
            light{position,color}, phong{ka,kd,ks,shininess}, background or
            image.background); missing keys take SCENE.md's defaults.
        maps: optional numpy maps in [0, 1]: 'albedo' (H,W,3|1), 'height'
            (H,W,>=1, first channel), 'normal' (H,W,3 encoded), 'ao' (H,W,1);
            optional 'flip_green' bool. Missing maps are neutral.
        camera: {eye, target, up=(0,1,0), fov_y=45}.
        width, height: image size in pixels.
    Returns:
        float64 buffers (bool for mask): rgb (H,W,3), mask (H,W), depth (H,W),
        position (H,W,3), normal (H,W,3), uv (H,W,2). Where nothing is drawn:
        mask False, rgb = background, every other buffer 0 (SCENE.md, "Buffers").
    """
    cfg = resolve_settings(settings)
    w_img, h_img = cfg["image_size"]
    if (w_img is not None and w_img != width) or (h_img is not None and h_img != height):
        raise ValueError(f"reference: settings.image says {w_img}x{h_img}, asked for {width}x{height}")
    m = prepare_maps(maps)
    cam = resolve_camera(camera)
    s = cfg["height_scale"]

    # Geometry: the (displaced) grid, its triangles and vertex normals.
    tris = grid_triangles(cfg["grid"])
    verts, vert_uv = grid_vertices(cfg["grid"], m["height"], s, cfg["displace"])
    vert_n = vertex_normals(verts, tris)

    # Rasterisation by ray casting: nearest hit per pixel centre.
    orig, dirs = primary_rays(cam, width, height)
    t, tri, b1, b2 = intersect_triangles(orig, dirs, verts[tris[:, 0]], verts[tris[:, 1]],
                                         verts[tris[:, 2]])
    drawn = tri >= 0
    idx = np.nonzero(drawn)[0]
    tri, b1, b2 = tri[idx], b1[idx], b2[idx]
    p = orig[idx] + t[idx, None] * dirs[idx]                  # the drawn mesh point
    uv = interpolate(vert_uv, tris, tri, b1, b2)               # perspective-correct uv
    geo_n = interpolate(vert_n, tris, tri, b1, b2)             # interpolated vertex normals
    depth = (p - cam["eye"]) @ view_axis(cam)                  # eye-space depth (-z_eye)

    # Parallax (on the flat base) and discard.
    mode = cfg["parallax_mode"]
    if mode != "none":
        vt = tangent_view(normalize(cam["eye"] - p))
        uv = apply_parallax(mode, uv, vt, s, m["height"], cfg["layers"])
        if cfg["discard"]:
            keep = inside_unit_square(uv)
            idx, p, uv, geo_n, depth = idx[keep], p[keep], uv[keep], geo_n[keep], depth[keep]

    # Maps at uv', shading normal, Phong.
    albedo = sample_bilinear_repeat(m["albedo"], uv)
    ao = sample_bilinear_repeat(m["ao"], uv) if cfg["ao"] else np.ones((uv.shape[0], 1))
    normal_rgb = sample_bilinear_repeat(m["normal"], uv)
    n = shading_normal(cfg["normal"], geo_n, normal_rgb, m["flip_green"])
    rgb = phong(p, n, cam["eye"], albedo, ao, cfg)

    # Buffers, background elsewhere.
    P = width * height
    out = {
        "rgb": np.broadcast_to(cfg["background"], (P, 3)).copy(),
        "mask": np.zeros(P, dtype=bool),
        "depth": np.zeros(P),
        "position": np.zeros((P, 3)),
        "normal": np.zeros((P, 3)),
        "uv": np.zeros((P, 2)),
    }
    out["rgb"][idx] = rgb
    out["mask"][idx] = True
    out["depth"][idx] = depth
    out["position"][idx] = p
    out["normal"][idx] = n
    out["uv"][idx] = uv
    return {k: v.reshape((height, width) + v.shape[1:]) for k, v in out.items()}


# --------------------------------------------------------------------------
# Truth for the parallax search: the exact hit with the continuous height field
# --------------------------------------------------------------------------

def brute_force_heightfield_hit(height_map, height_scale, eye, point_on_base,
                                steps: int = 20000, bisections: int = 60) -> np.ndarray:
    """uv of the first hit of the ray eye -> point_on_base with y = s h(u, v).

    The surface is the continuous bilinear (repeat) height field. The ray is
    parameterised by its height H above the base, from min(s, eye.y) (nothing
    lies above s) down to 0 at point_on_base, sampled densely (``steps``
    steps); the first sample at or below the surface is refined by bisection.
    Returns uv (2,), which may leave [0, 1]^2 (the field repeats).
    """
    h_img = _as_hwc(height_map, "height")[:, :, :1]
    s = float(height_scale)
    eye = np.asarray(eye, dtype=np.float64)
    base = np.asarray(point_on_base, dtype=np.float64)
    if eye[1] <= 0:
        raise ValueError("reference: the eye must be above the base plane")
    base_uv = uv_of_xz(base[0], base[2])
    eye_uv = uv_of_xz(eye[0], eye[2])
    # At height H the ray is at base + (H / eye.y) (eye - base); uv is affine in xz.
    duv_dH = (eye_uv - base_uv) / eye[1]

    def gap(H):  # ray height minus surface height
        H = np.asarray(H, dtype=np.float64)
        uv = base_uv + H[..., None] * duv_dH
        return H - s * sample_bilinear_repeat(h_img, uv)[..., 0]

    top = min(s, eye[1])
    Hs = top * (1.0 - np.arange(steps + 1) / steps)
    below = gap(Hs) <= 0
    k = int(np.argmax(below)) if below.any() else steps
    if k == 0:
        return base_uv + Hs[0] * duv_dH
    hi, lo = Hs[k - 1], Hs[k]  # gap(hi) > 0 >= gap(lo)
    for _ in range(bisections):
        mid = 0.5 * (hi + lo)
        if gap(mid) <= 0:
            lo = mid
        else:
            hi = mid
    return base_uv + 0.5 * (hi + lo) * duv_dH


# --------------------------------------------------------------------------
# Failure images
# --------------------------------------------------------------------------

def _to_display(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 3 and a.shape[0] in (1, 2, 3) and a.shape[-1] not in (1, 2, 3):
        a = np.moveaxis(a, 0, -1)  # accept CHW too
    if a.ndim == 2:
        a = a[:, :, None]
    if a.shape[2] == 1:
        a = np.repeat(a, 3, axis=2)
    elif a.shape[2] == 2:
        a = np.concatenate([a, np.zeros(a.shape[:2] + (1,))], axis=2)
    a = (a[:, :, :3] - lo) / (hi - lo) if hi > lo else a[:, :, :3] - lo
    a = np.nan_to_num(a, nan=1.0)
    return np.floor(255.0 * np.clip(a, 0.0, 1.0) + 0.5).astype(np.uint8)


def write_failure_images(name: str, actual, expected) -> str:
    """Save NAME_actual.png, NAME_expected.png, NAME_absdiff.png and
    NAME_absdiff_scaled.png (the difference stretched to its maximum) in
    tempfile.gettempdir()/texrelief-failures/ and return that folder.

    Arrays may be (H, W), (H, W, C) or (C, H, W) with C in 1..3. Values in
    [0, 1] are written as they are; otherwise actual and expected are
    stretched by their common min / max (named in NAME_range.txt).
    """
    import imageio.v2 as imageio

    folder = os.path.join(tempfile.gettempdir(), "texrelief-failures")
    os.makedirs(folder, exist_ok=True)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
    a = np.asarray(actual, dtype=np.float64)
    e = np.asarray(expected, dtype=np.float64)
    finite = np.concatenate([a[np.isfinite(a)].ravel(), e[np.isfinite(e)].ravel(), [0.0]])
    lo, hi = float(finite.min()), float(finite.max())
    if lo >= 0.0 and hi <= 1.0:
        lo, hi = 0.0, 1.0
    diff = np.abs(a - e)
    dmax = float(np.nanmax(diff)) if diff.size else 0.0
    imageio.imwrite(os.path.join(folder, f"{safe}_actual.png"), _to_display(a, lo, hi))
    imageio.imwrite(os.path.join(folder, f"{safe}_expected.png"), _to_display(e, lo, hi))
    imageio.imwrite(os.path.join(folder, f"{safe}_absdiff.png"), _to_display(diff, 0.0, max(1.0, hi - lo)))
    imageio.imwrite(os.path.join(folder, f"{safe}_absdiff_scaled.png"), _to_display(diff, 0.0, dmax))
    with open(os.path.join(folder, f"{safe}_range.txt"), "w") as f:
        f.write(f"display range [{lo}, {hi}], max abs diff {dmax}\n")
    return folder
