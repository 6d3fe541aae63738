"""An independent OpenGL 3.3 implementation of SCENE.md (headless, moderngl + EGL).

Used as a benchmark peer (``benchmarks/test_peers.py``) and by the optional
agreement test (``tests/test_opengl_agreement.py``). Nothing in the GL code path
uses texrelief: :class:`GLRenderer` takes plain numpy maps and a settings dict;
:func:`from_texrelief` only converts a :class:`texrelief.Scene` and
:class:`texrelief.Cameras` into those.

What it does (SCENE.md):

- the (grid+1)^2 vertex grid on [-1, 1]^2, each quad [x0, x1] x [z0, z1] split from
  (x1, z0) to (x0, z1); uv = ((x + 1) / 2, (1 - z) / 2);
- displacement in the vertex shader, ``textureLod(height, uv, 0)`` with GL_REPEAT /
  GL_LINEAR and no mipmaps; the maps are uploaded as 32-bit float textures with their
  rows flipped, so that uv (u, v) samples image column u W - 0.5, row (1 - v) H - 0.5;
- per-vertex normals of the displaced grid (area-weighted sum of the incident face
  normals) computed on the CPU in numpy from the same bilinear, repeat-wrapped heights;
- gluLookAt + gluPerspective(fov_y, W / H, 0.01, 100), depth test GL_LESS on a 32-bit
  float (or 24-bit) depth buffer, no culling, pixel centres at (c + 0.5, r + 0.5);
- the fragment shader does the page's parallax modes (with discard), shading normal
  modes, AO and Phong exactly as written there.

Outputs (channels-last float32 numpy, row 0 at the top, as ``buffers.npz``): ``rgb``
(before 8-bit quantisation), ``mask``, ``depth`` (eye-space distance along the view
axis), ``position``, ``normal``, ``uv``.

Environment: set ``LP_NUM_THREADS`` before the first context is made to choose
llvmpipe's thread count.
"""
from __future__ import annotations

import ctypes
import ctypes.util

import numpy as np

NEAR = 0.01
FAR = 100.0
PARALLAX_MODES = ("none", "offset", "offset_limited", "steep", "occlusion", "relief")
NORMAL_MODES = ("flat", "geometry", "map")

VERTEX_SHADER = """
#version 330
in vec2 in_xz;
in vec3 in_normal;
uniform mat4 u_view;
uniform mat4 u_proj;
uniform sampler2D u_height;
uniform float u_scale;
uniform bool u_displace;
out vec3 v_pos;
out vec2 v_uv;
out vec3 v_normal;
void main() {
    vec2 uv = vec2((in_xz.x + 1.0) * 0.5, (1.0 - in_xz.y) * 0.5);
    float y = u_displace ? u_scale * textureLod(u_height, uv, 0.0).r : 0.0;
    vec3 p = vec3(in_xz.x, y, in_xz.y);
    v_pos = p;
    v_uv = uv;
    v_normal = in_normal;
    gl_Position = u_proj * (u_view * vec4(p, 1.0));
}
"""

FRAGMENT_SHADER = """
#version 330
in vec3 v_pos;
in vec2 v_uv;
in vec3 v_normal;
uniform mat4 u_view;
uniform vec3 u_eye;
uniform sampler2D u_albedo;
uniform sampler2D u_height;
uniform sampler2D u_normal_map;
uniform sampler2D u_ao;
uniform float u_scale;
uniform int u_parallax;   // 0 none, 1 offset, 2 offset_limited, 3 steep, 4 occlusion, 5 relief
uniform int u_layers;
uniform bool u_discard;
uniform int u_normal_mode; // 0 flat, 1 geometry, 2 map
uniform bool u_flip_green;
uniform bool u_use_ao;
uniform vec3 u_light_pos;
uniform vec3 u_light_color;
uniform float u_ka;
uniform float u_kd;
uniform float u_ks;
uniform float u_shininess;
layout(location = 0) out vec4 o_rgb;
layout(location = 1) out vec4 o_pos_depth;
layout(location = 2) out vec4 o_normal;
layout(location = 3) out vec4 o_uv;

float hs(vec2 uv) { return u_scale * textureLod(u_height, uv, 0.0).r; }

vec2 parallax_uv(vec2 uv, vec3 vt) {
    if (u_parallax == 1) return uv + hs(uv) * vt.xy / (2.0 * vt.z);
    if (u_parallax == 2) return uv + hs(uv) * vt.xy / 2.0;
    vec2 d = vt.xy / (2.0 * vt.z);
    float n = float(u_layers);
    float H_prev = 0.0, h_prev = 0.0;
    float H = u_scale, h = 0.0;
    int k;
    for (k = 0; k <= u_layers; ++k) {
        H = u_scale * (1.0 - float(k) / n);
        h = hs(uv + H * d);
        if (H <= h || k == u_layers) break;
        H_prev = H;
        h_prev = h;
    }
    if (k == 0 || u_parallax == 3) return uv + H * d;
    if (u_parallax == 4) {
        float a = H_prev - h_prev;   // > 0: the ray above the surface
        float b = H - h;             // <= 0: at or below
        float t = a / (a - b);
        vec2 uv_prev = uv + H_prev * d;
        vec2 uv_k = uv + H * d;
        return uv_prev + t * (uv_k - uv_prev);
    }
    // relief: 8 bisection steps between samples k-1 (above) and k (below)
    float lo = H_prev, hi = H;
    for (int i = 0; i < 8; ++i) {
        float mid = 0.5 * (lo + hi);
        if (mid <= hs(uv + mid * d)) hi = mid; else lo = mid;
    }
    return uv + 0.5 * (lo + hi) * d;
}

void main() {
    vec3 p = v_pos;
    vec3 v = normalize(u_eye - p);
    vec2 uv = v_uv;
    if (u_parallax != 0) {
        vec3 vt = vec3(v.x, -v.z, v.y);   // (v.T, v.B, v.N), T = +x, B = -z, N = +y
        uv = parallax_uv(uv, vt);
        if (u_discard && (uv.x < 0.0 || uv.x > 1.0 || uv.y < 0.0 || uv.y > 1.0)) discard;
    }
    vec3 c = textureLod(u_albedo, uv, 0.0).rgb;
    float ao = u_use_ao ? textureLod(u_ao, uv, 0.0).r : 1.0;
    vec3 n;
    if (u_normal_mode == 0) {
        n = vec3(0.0, 1.0, 0.0);
    } else if (u_normal_mode == 1) {
        n = normalize(v_normal);
    } else {
        vec3 nt = normalize(2.0 * textureLod(u_normal_map, uv, 0.0).rgb - 1.0);
        if (u_flip_green) nt.y = -nt.y;
        // n_t.x T + n_t.y B + n_t.z N with T = +x, B = -z, N = +y
        n = normalize(vec3(nt.x, nt.z, -nt.y));
    }
    vec3 uL = normalize(u_light_pos - p);
    float ndl = dot(n, uL);
    vec3 r = 2.0 * ndl * n - uL;
    float Ia = u_ka * ao;
    float Id = u_kd * clamp(ndl, 0.0, 1.0);
    float rv = clamp(dot(r, v), 0.0, 1.0);
    float Is = u_shininess == 0.0 ? u_ks : u_ks * pow(rv, u_shininess);
    vec3 col = clamp((Ia + Id * u_light_color) * c + Is * u_light_color, 0.0, 1.0);
    float depth = -(u_view * vec4(p, 1.0)).z;
    o_rgb = vec4(col, 1.0);
    o_pos_depth = vec4(p, depth);
    o_normal = vec4(n, 0.0);
    o_uv = vec4(uv, 0.0, 0.0);
}
"""


# ---------------------------------------------------------------------------- numpy helpers
def look_at(eye, target, up) -> np.ndarray:
    """gluLookAt: world-to-eye 4x4 (float64)."""
    eye, target, up = (np.asarray(a, np.float64) for a in (eye, target, up))
    f = target - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y_deg: float, aspect: float, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """gluPerspective (float64)."""
    f = 1.0 / np.tan(np.deg2rad(fov_y_deg) / 2.0)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2.0 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


def sample_bilinear_repeat(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """GL_LINEAR + GL_REPEAT sampling of ``img`` (H, W[, C]), row 0 at the top, at (u, v)."""
    img = np.asarray(img, np.float64)
    h, w = img.shape[:2]
    x = np.asarray(u, np.float64) * w - 0.5
    y = (1.0 - np.asarray(v, np.float64)) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0 = x0.astype(np.int64)
    y0 = y0.astype(np.int64)
    xa, xb = x0 % w, (x0 + 1) % w
    ya, yb = y0 % h, (y0 + 1) % h
    if img.ndim == 3:
        fx, fy = fx[..., None], fy[..., None]
    top = img[ya, xa] * (1 - fx) + img[ya, xb] * fx
    bot = img[yb, xa] * (1 - fx) + img[yb, xb] * fx
    return top * (1 - fy) + bot * fy


def grid_mesh(grid: int):
    """Vertex x, z ((grid+1)^2, 2) float64 (vertex (i, j) at x = -1 + 2 i / grid, z = -1 + 2 j / grid,
    index i + (grid + 1) j) and triangles (2 grid^2, 3): quad [x0, x1] x [z0, z1] split from (x1, z0)
    to (x0, z1), wound so that cross(p1 - p0, p2 - p0) points to +y."""
    n = grid + 1
    t = np.linspace(-1.0, 1.0, n)
    z, x = np.meshgrid(t, t, indexing="ij")
    xz = np.stack([x.ravel(), z.ravel()], 1)
    i, j = np.meshgrid(np.arange(grid), np.arange(grid), indexing="xy")
    a = (i + n * j).ravel()          # (x0, z0)
    b = a + 1                        # (x1, z0)
    c = a + n                        # (x0, z1)
    d = c + 1                        # (x1, z1)
    # triangles (a, c, b) and (b, c, d): both contain the diagonal b-c; counter-clockwise seen from +y
    tris = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)], 0)
    return xz, tris


def vertex_normals(xz: np.ndarray, y: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """Per-vertex normals: the normalised sum of the incident faces' cross products (area weighted)."""
    p = np.stack([xz[:, 0], y, xz[:, 1]], 1)
    p0, p1, p2 = p[tris[:, 0]], p[tris[:, 1]], p[tris[:, 2]]
    fn = np.cross(p1 - p0, p2 - p0)
    acc = np.zeros_like(p)
    for k in range(3):
        np.add.at(acc, tris[:, k], fn)
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


def _gl_lib():
    for name in ("libOpenGL.so.0", "libGL.so.1", ctypes.util.find_library("OpenGL"), ctypes.util.find_library("GL")):
        if name:
            try:
                return ctypes.CDLL(name)
            except OSError:
                pass
    return None


def create_context():
    """A headless moderngl context on EGL (Mesa llvmpipe on a machine without a GPU)."""
    import moderngl
    return moderngl.create_standalone_context(backend="egl", require=330)


# ---------------------------------------------------------------------------- the renderer
DEFAULTS = {"grid": 100, "height_scale": 0.2, "displace": True, "normal": "map", "ao": True,
            "parallax": "none", "layers": 32, "discard": True, "light_position": (0.0, 2.0, 0.0),
            "light_color": (1.0, 1.0, 1.0), "ka": 0.2, "kd": 0.8, "ks": 0.6, "shininess": 256.0,
            "background": (0.0, 0.0, 0.0), "flip_green": False}


class GLRenderer:
    """Renders SCENE.md scenes at ``width`` x ``height`` with OpenGL (one view per draw).

    ``depth_bits`` 32 (a GL_DEPTH_COMPONENT32F depth buffer) or 24.

    Example::

        r = GLRenderer(256, 256)
        out = r.render(maps, settings, views)   # views: [(eye, target, up, fov_y), ...]
        out["rgb"].shape                       # (B, 256, 256, 3)
    """

    def __init__(self, width: int, height: int, ctx=None, depth_bits: int = 32):
        self.width, self.height = int(width), int(height)
        self.ctx = ctx if ctx is not None else create_context()
        ctx = self.ctx
        self.prog = ctx.program(vertex_shader=VERTEX_SHADER, fragment_shader=FRAGMENT_SHADER)
        size = (self.width, self.height)
        self.colors = [ctx.renderbuffer(size, 4, dtype="f4") for _ in range(4)]
        self.depth = ctx.depth_renderbuffer(size)
        self.depth_bits = 24
        if depth_bits == 32:
            self.depth_bits = self._make_depth32()
        self.fbo = ctx.framebuffer(color_attachments=self.colors, depth_attachment=self.depth)
        self._mesh_key = None
        self._maps_key = None
        self.textures = {}
        self.vao = None

    def _make_depth32(self) -> int:
        """Re-store the depth renderbuffer as GL_DEPTH_COMPONENT32F (moderngl only makes 24-bit ones)."""
        gl = _gl_lib()
        if gl is None:
            return 24
        GL_RENDERBUFFER, GL_DEPTH_COMPONENT32F, GL_RENDERBUFFER_DEPTH_SIZE = 0x8D41, 0x8CAC, 0x8D54
        gl.glBindRenderbuffer(GL_RENDERBUFFER, self.depth.glo)
        gl.glRenderbufferStorage(GL_RENDERBUFFER, GL_DEPTH_COMPONENT32F, self.width, self.height)
        bits = ctypes.c_int(0)
        gl.glGetRenderbufferParameteriv(GL_RENDERBUFFER, GL_RENDERBUFFER_DEPTH_SIZE, ctypes.byref(bits))
        gl.glBindRenderbuffer(GL_RENDERBUFFER, 0)
        return int(bits.value)

    # -- uploads
    def _texture(self, img: np.ndarray):
        """A float texture of ``img`` (H, W[, C]) in [0, 1], row 0 at the top: the rows are flipped,
        since GL's t = 0 is the first row uploaded. GL_LINEAR, GL_REPEAT, no mipmaps."""
        img = np.asarray(img, np.float32)
        if img.ndim == 2:
            img = img[..., None]
        h, w, c = img.shape
        data = np.ascontiguousarray(img[::-1])
        tex = self.ctx.texture((w, h), c, data.tobytes(), dtype="f4")
        import moderngl
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = True
        tex.repeat_y = True
        return tex

    def set_scene(self, maps: dict, settings: dict):
        """Upload ``maps`` (albedo (H, W, 3), height (H, W), normal (H, W, 3) encoded, ao (H, W);
        float in [0, 1], row 0 at the top; a missing map is neutral) and build the grid."""
        s = dict(DEFAULTS, **settings)
        if s["parallax"] not in PARALLAX_MODES:
            raise ValueError(f"parallax mode {s['parallax']!r}")
        if s["normal"] not in NORMAL_MODES:
            raise ValueError(f"normal mode {s['normal']!r}")
        neutral = {"albedo": np.ones((1, 1, 3)), "height": np.zeros((1, 1)),
                   "normal": np.array([[[0.5, 0.5, 1.0]]]), "ao": np.ones((1, 1))}
        maps = {k: (np.asarray(maps[k], np.float64) if maps.get(k) is not None else neutral[k]) for k in neutral}
        for k in ("height", "ao"):
            if maps[k].ndim == 3:
                maps[k] = maps[k][..., 0]
        if maps["albedo"].ndim == 2:
            maps["albedo"] = np.repeat(maps["albedo"][..., None], 3, 2)
        maps["albedo"] = maps["albedo"][..., :3]
        maps["normal"] = maps["normal"][..., :3]
        displace = bool(s["displace"]) and s["parallax"] == "none"
        for t in self.textures.values():
            t.release()
        self.textures = {k: self._texture(v) for k, v in maps.items()}

        xz, tris = grid_mesh(int(s["grid"]))
        if displace:
            uv_u, uv_v = (xz[:, 0] + 1) / 2, (1 - xz[:, 1]) / 2
            y = s["height_scale"] * sample_bilinear_repeat(maps["height"], uv_u, uv_v)
        else:
            y = np.zeros(len(xz))
        nrm = vertex_normals(xz, y, tris)
        verts = np.concatenate([xz, nrm], 1).astype("f4")
        if self.vao is not None:
            self.vao.release()
            self.vbo.release()
            self.ibo.release()
        self.vbo = self.ctx.buffer(verts.tobytes())
        self.ibo = self.ctx.buffer(tris.astype("u4").tobytes())
        self.vao = self.ctx.vertex_array(self.prog, [(self.vbo, "2f 3f", "in_xz", "in_normal")],
                                         index_buffer=self.ibo, index_element_size=4)
        self.settings = s
        self.displace = displace
        u = self.prog
        units = {"u_albedo": 0, "u_height": 1, "u_normal_map": 2, "u_ao": 3}
        for name, unit in units.items():
            if name in u:
                u[name].value = unit
        self._set("u_scale", float(s["height_scale"]))
        self._set("u_displace", displace)
        self._set("u_parallax", PARALLAX_MODES.index(s["parallax"]))
        self._set("u_layers", int(s["layers"]))
        self._set("u_discard", bool(s["discard"]))
        self._set("u_normal_mode", NORMAL_MODES.index(s["normal"]))
        self._set("u_flip_green", bool(s["flip_green"]))
        self._set("u_use_ao", bool(s["ao"]))
        self._set("u_light_pos", tuple(float(a) for a in s["light_position"]))
        self._set("u_light_color", tuple(float(a) for a in s["light_color"]))
        for k in ("ka", "kd", "ks", "shininess"):
            self._set(f"u_{k}", float(s[k]))

    def _set(self, name, value):
        if name in self.prog:
            self.prog[name].value = value

    # -- drawing
    def draw(self, eye, target, up, fov_y):
        """Draw one view into the framebuffer (no readback)."""
        import moderngl
        ctx = self.ctx
        self.fbo.use()
        ctx.viewport = (0, 0, self.width, self.height)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
        ctx.depth_func = "<"
        bg = self.settings["background"]
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        view = look_at(eye, target, up)
        proj = perspective(float(fov_y), self.width / self.height)
        self.prog["u_view"].write(view.T.astype("f4").tobytes())
        if "u_proj" in self.prog:
            self.prog["u_proj"].write(proj.T.astype("f4").tobytes())
        self._set("u_eye", tuple(float(a) for a in eye))
        for unit, k in enumerate(("albedo", "height", "normal", "ao")):
            self.textures[k].use(unit)
        self.vao.render(moderngl.TRIANGLES)
        self._bg = bg

    def read(self, what=("rgb", "mask", "depth", "position", "normal", "uv")) -> dict:
        """Read the drawn view back: channels-last float32, row 0 at the top."""
        h, w = self.height, self.width
        out = {}

        def att(i):
            a = np.frombuffer(self.fbo.read(attachment=i, components=4, dtype="f4"), np.float32)
            return a.reshape(h, w, 4)[::-1]
        c0 = att(0)
        mask = c0[..., 3] > 0.5
        if "rgb" in what:
            rgb = c0[..., :3].copy()
            rgb[~mask] = np.asarray(self._bg, np.float32)
            out["rgb"] = rgb
        if "mask" in what:
            out["mask"] = mask
        if "depth" in what or "position" in what:
            c1 = att(1)
            if "depth" in what:
                out["depth"] = np.ascontiguousarray(c1[..., 3])
            if "position" in what:
                out["position"] = np.ascontiguousarray(c1[..., :3])
        if "normal" in what:
            out["normal"] = np.ascontiguousarray(att(2)[..., :3])
        if "uv" in what:
            out["uv"] = np.ascontiguousarray(att(3)[..., :2])
        return out

    def render(self, maps: dict | None, settings: dict | None, views,
               what=("rgb", "mask", "depth", "position", "normal", "uv")) -> dict:
        """Render ``views`` [(eye, target, up, fov_y), ...]; ``maps`` / ``settings`` None keep the
        uploaded scene. Returns stacked (B, H, W[, C]) arrays."""
        if maps is not None or settings is not None:
            self.set_scene(maps or {}, settings or {})
        outs = []
        for eye, target, up, fov in views:
            self.draw(eye, target, up, fov)
            outs.append(self.read(what))
        return {k: np.stack([o[k] for o in outs]) for k in outs[0]}

    def draw_views(self, views, read: bool = False) -> list:
        """Draw ``views`` [(eye, target, up, fov_y), ...] one after another, reading every buffer
        back after each when ``read`` (their :meth:`read` dicts, else nothing), then wait for the
        context: the peers benchmarks' timed body."""
        outs = []
        for eye, target, up, fov in views:
            self.draw(eye, target, up, fov)
            if read:
                outs.append(self.read())
        self.finish()
        return outs

    def finish(self):
        self.ctx.finish()

    def release(self):
        for t in self.textures.values():
            t.release()
        for o in (self.vao, getattr(self, "vbo", None), getattr(self, "ibo", None), self.fbo, self.depth,
                  *self.colors, self.prog):
            if o is not None:
                o.release()


# ---------------------------------------------------------------------------- texrelief adapter
def from_texrelief(scene, cameras, index: int = 0):
    """(maps, settings, views) for :meth:`GLRenderer.render` from a texrelief Scene / Cameras
    (material element ``index``)."""
    mat = scene.material

    def hwc(t):
        t = t[index if t.shape[0] > 1 else 0].detach().to("cpu").double().numpy()
        return np.transpose(t, (1, 2, 0))
    maps = {"albedo": hwc(mat.albedo), "height": hwc(mat.height)[..., 0], "normal": hwc(mat.normal),
            "ao": hwc(mat.ao)[..., 0]}
    if len(scene.lights) != 1 or scene.lights[0].type != "point":
        raise ValueError("gl_reference: one point light only (SCENE.md)")
    if scene.phong.model != "phong" or scene.samples != 1 or scene.filtering != "bilinear" or scene.shadows.enabled:
        raise ValueError("gl_reference: SCENE.md features only (phong, 1 sample, bilinear, no shadows)")
    lt = scene.lights[0]
    settings = {"grid": scene.grid, "height_scale": float(scene.height_scale), "displace": bool(scene.displaced),
                "normal": scene.normal, "ao": bool(scene.ao), "parallax": scene.parallax.mode,
                "layers": int(scene.parallax.layers), "discard": bool(scene.parallax.discard),
                "light_position": tuple(lt.position), "light_color": tuple(lt.color),
                "ka": scene.phong.ka, "kd": scene.phong.kd, "ks": scene.phong.ks,
                "shininess": scene.phong.shininess, "background": tuple(scene.background),
                "flip_green": bool(mat.flip_green)}
    views = [(cameras.eye[i].double().tolist(), cameras.target[i].double().tolist(),
              cameras.up[i].double().tolist(), float(cameras.fov_y[i])) for i in range(len(cameras))]
    return maps, settings, views


def texrelief_buffers(result) -> dict:
    """texrelief RenderResult -> the same dict layout (channels-last numpy, bool mask)."""
    b = result.numpy_buffers()
    b["mask"] = result.mask.cpu().numpy()
    return b


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)
