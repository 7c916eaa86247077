"""Headless OpenGL renderer (moderngl over EGL): depth, object coordinates, triangle ids,
barycentrics, visible/amodal masks and shaded RGB for several objects in one camera.

Conventions: pose model-to-camera ``x_cam = R @ x_model + t`` (mm); OpenCV pinhole camera
``K`` with pixel centres at integer coordinates, image row 0 at the top, camera z forward.
Every output array is indexed ``[row v, column u]`` and samples the pixel centre ``(u, v)``.

How it renders (why it is exact and fast on a CPU rasteriser):

- One EGL context per process, created lazily; the pid is checked on every use, so a
  :class:`Renderer` made (not yet used) in a parent works in forked workers, re-uploading its
  models into the worker's context. After the parent has rendered, a forked child gets a
  clear error on Mesa llvmpipe (it would hang): use ``spawn`` workers then.
- Each model is uploaded once (:meth:`Renderer.add_model`) as an unindexed buffer of its
  face corners (float32 xyz, face after face).
- The projection maps OpenCV pixel ``(u, v)`` to GL window ``(u + 0.5, v + 0.5)``, without a
  y-flip, so the framebuffer read back row by row is the image as is. That mirror turns the
  winding around; back faces are culled with ``front_face='cw'`` (optional).
- Pass 1 rasterises visibility only: every instance is drawn with the depth test and writes
  ``(face id + 1, instance + 1)`` per pixel, a trivial fragment shader. The face id is a flat
  varying derived from ``gl_VertexID`` of unindexed face corners (``gl_PrimitiveID`` would
  route every triangle through llvmpipe's slow primitive assembler).
- Pass 2 (a full-screen triangle, scissored to the instances' screen box) resolves each
  covered pixel: the ray through the pixel centre is intersected with the face found there
  (Moller-Trumbore on the face corners, fetched from a texture by face id), which gives the
  barycentrics, the model point (``xyz`` = barycentric-weighted corners, so it re-projects
  onto its pixel centre), the camera depth and the Lambert shading. Where a ray misses its
  face by a hair (GL snaps vertices to 1/256 px, so slivers cover centres just outside
  them), the face point whose projection is nearest to the pixel centre is taken. A heavy
  fragment shader in pass 1 would run once per tiny triangle on llvmpipe; this way the
  per-pixel work runs once per pixel. :func:`intersect_faces` and :func:`snap_to_faces`
  are the float64 numpy reference of that shader (used by the tests).
- Both passes clear, draw and resolve only the screen box of the instances' bounding spheres,
  and only that box of the requested outputs is read back (the rest of each output is
  background): a small object in a large image costs little.
- For more than one instance, with masks requested, each instance whose box meets another
  instance's box is also drawn and resolved alone (depth only): amodal masks and
  per-instance depth. An instance whose box meets no other renders alone exactly as in the
  scene, so its amodal mask and depth are taken from the scene pass.
- Only the outputs of the requested ``modes`` are computed. Framebuffers are kept per size.
- Speed (100k triangles, llvmpipe, see BENCHMARKS.md): pass 1 costs about 5-6 ms of CPU for the
  geometry (single-threaded in llvmpipe) plus rasterisation; the resolve about 0.1-0.2 us per
  covered pixel (shading included).

IMPORTANT: ``roma`` (it pulls in triton/LLVM) must be imported before a GL context exists;
importing it afterwards segfaults against Mesa llvmpipe. This module imports it first.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import roma  # noqa: F401  (must be imported before the GL context is created; see docstring)

ALL_MODES = ("depth", "xyz", "tri", "mask", "rgb")
_MAX_INSTANCES = 1 << 16
_MAX_FACES = 1 << 24  # face ids travel as exact integers in float32

# --------------------------------------------------------------------------------------
# Worker processes that render (each its own context; this process's stays out of them)

_WORKERS_DIED = (
    "a worker process that renders died while starting or running ({cause}). The usual cause: a script "
    "that calls symnet at its top level; the worker processes import the main module again (Python's "
    "forkserver and spawn start methods), so put the call under `if __name__ == \"__main__\":`")


def fresh_process_context():
    """The multiprocessing context of rendering workers: ``forkserver`` where the platform has
    it, else ``spawn``. Neither copies the calling process, which may hold a GL context (Mesa
    llvmpipe cannot render in a forked copy). The fork server is a fresh interpreter that imports
    symnet's data and synth modules once per process, so every pool after the first starts in
    well under a second, where spawned workers import torch again (3-10 s a pool on 2 cores)."""
    import multiprocessing as mp

    if "forkserver" in mp.get_all_start_methods():
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["symnet.data", "symnet.synth"])
        return ctx
    return mp.get_context("spawn")


def map_in_fresh_processes(fn: Callable, items: Sequence, workers: int, initializer: Callable | None = None,
                           initargs: tuple = ()) -> Iterator:
    """``fn(item)`` for each of ``items``, in order, computed by ``workers`` processes of
    :func:`fresh_process_context` (``initializer(*initargs)`` runs once in each); a generator.

    A worker that dies raises RuntimeError saying why that usually happens, where
    ``multiprocessing.Pool`` would replace it forever and hang. Errors raised by ``fn`` reach the
    caller as they are.
    """
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    pool = ProcessPoolExecutor(max(1, int(workers)), mp_context=fresh_process_context(),
                               initializer=initializer, initargs=initargs)
    try:
        yield from pool.map(fn, items)
    except BrokenProcessPool as e:
        raise RuntimeError(_WORKERS_DIED.format(cause=e)) from None
    finally:  # after an error (or a caller that stops early) the items not started are dropped
        pool.shutdown(wait=True, cancel_futures=True)


# --------------------------------------------------------------------------------------
# Context (one per process)

_CTX = None
_CTX_PID: int | None = None
_CTX_GEN = 0  # bumped whenever a new context is made; renderers compare it to re-upload
_CTX_RENDERER = ""


def get_context():
    """The process's moderngl EGL context (created on first use, again after a fork).

    Mesa llvmpipe cannot render in a process forked after its parent created a context (its
    rasteriser threads do not survive ``fork``; rendering would hang): that case raises a
    RuntimeError saying so. Renderers in DataLoader workers are safe with the ``spawn`` start
    method, or with ``fork`` when the parent never rendered.
    """
    global _CTX, _CTX_PID, _CTX_GEN, _CTX_RENDERER
    if _CTX is None or _CTX_PID != os.getpid():
        if _CTX is not None and "llvmpipe" in _CTX_RENDERER.lower():
            raise RuntimeError(
                f"process {os.getpid()} was forked from {_CTX_PID} after that process created an "
                "OpenGL context; Mesa llvmpipe cannot render in a forked child (it would hang). "
                "Use the 'spawn' start method (e.g. DataLoader(multiprocessing_context='spawn')) "
                "or create renderers only in the child processes")
        import moderngl

        try:
            _CTX = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # missing libEGL / no device: say what to install
            raise RuntimeError(
                "could not create a headless OpenGL context via EGL "
                f"({e}); install libegl1 and libgl1-mesa-dri (Mesa) or an NVIDIA driver"
            ) from None
        _CTX_PID = os.getpid()
        _CTX_RENDERER = str(_CTX.info.get("GL_RENDERER", ""))
        _CTX_GEN += 1
    return _CTX


_TEX_W = 4096  # data textures are (rows, 4096) texels; texel i at (i % 4096, i / 4096)

_VERTEX_SHADER = """
#version 330
uniform mat4 u_mvp;        // clip = P [R|t] x
in vec3 in_pos;            // model frame, mm; face corners one after the other (no index buffer)
flat out float v_tri;      // face index + 1: vertex i is corner i % 3 of face i / 3
void main() {
    v_tri = float(gl_VertexID / 3 + 1);
    gl_Position = u_mvp * vec4(in_pos, 1.0);
}
"""

# The face id travels as a flat varying, not gl_PrimitiveID: a fragment shader reading
# gl_PrimitiveID sends every triangle through llvmpipe's primitive assembler (measured twice
# the pass-1 time on a 100k-triangle model).
_FRAGMENT_SHADER = """
#version 330
uniform float u_inst;      // instance index + 1
flat in float v_tri;
out vec2 out_tri_inst;     // (face index + 1, instance index + 1), exact integers in float32
void main() { out_tri_inst = vec2(v_tri, u_inst); }
"""

_FULLSCREEN_VERTEX_SHADER = """
#version 330
void main() {  // one triangle covering the viewport
    vec2 p = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2);
    gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
"""

# Per pixel: the ray through the pixel centre intersected with the face that pass 1 found
# there (Moller-Trumbore); where the ray misses that face by a hair (vertex snapping, slivers),
# the face point whose projection is nearest to the pixel centre. Then Lambert shading.
_RESOLVE_SHADER = """
#version 330
uniform sampler2D u_vis;       // RG32F (face + 1, instance + 1) from pass 1
uniform sampler2D u_corners;   // RGBA32F face corners of every model, model frame (mm)
uniform sampler2D u_cnormals;  // RGBA32F vertex normal at each face corner
uniform sampler2D u_ccolors;   // RGBA32F vertex colour at each face corner
uniform sampler2D u_inst;      // RGBA32F, 5 texels per instance row: [R|t] rows, colour, face offset
uniform mat3 u_K;
uniform mat3 u_Kinv;
uniform float u_ambient;
uniform float u_cos_crease;
uniform int u_n_lights;
uniform vec3 u_lights[8];
layout(location = 0) out float out_depth;  // one target per output, so each reads back as is
layout(location = 1) out vec4 out_xyz;
layout(location = 2) out vec4 out_bary_tri;
layout(location = 3) out vec4 out_rgb;

vec4 fetch(sampler2D s, int i) { return texelFetch(s, ivec2(i & 4095, i >> 12), 0); }

// nearest point of segment p->q to x: (parameter, squared distance)
vec2 seg(vec2 p, vec2 q, vec2 x) {
    vec2 d = q - p;
    float s = clamp(dot(x - p, d) / max(dot(d, d), 1e-30), 0.0, 1.0);
    vec2 e = p + s * d - x;
    return vec2(s, dot(e, e));
}

void main() {
    ivec2 pix = ivec2(gl_FragCoord.xy);
    vec2 vis = texelFetch(u_vis, pix, 0).xy;
    if (vis.y < 0.5) {  // background: zeros (written, so the targets need no clear)
        out_depth = 0.0;
        out_xyz = vec4(0.0);
        out_bary_tri = vec4(0.0);
        out_rgb = vec4(0.0);
        return;
    }
    int tri = int(vis.x) - 1;
    int inst = int(vis.y) - 1;
    vec4 r0 = texelFetch(u_inst, ivec2(0, inst), 0);
    vec4 r1 = texelFetch(u_inst, ivec2(1, inst), 0);
    vec4 r2 = texelFetch(u_inst, ivec2(2, inst), 0);
    vec4 col = texelFetch(u_inst, ivec2(3, inst), 0);
    int face = int(texelFetch(u_inst, ivec2(4, inst), 0).x) + tri;
    mat3 R = transpose(mat3(r0.xyz, r1.xyz, r2.xyz));  // rows r0, r1, r2
    vec3 t = vec3(r0.w, r1.w, r2.w);
    vec3 a = fetch(u_corners, 3 * face).xyz;
    vec3 b = fetch(u_corners, 3 * face + 1).xyz;
    vec3 c = fetch(u_corners, 3 * face + 2).xyz;
    vec2 uv = gl_FragCoord.xy - 0.5;  // OpenCV pixel: GL window (u + 0.5, v + 0.5)
    mat3 Rt = transpose(R);
    vec3 dir = Rt * (u_Kinv * vec3(uv, 1.0));
    vec3 o = -(Rt * t);
    vec3 e1 = b - a, e2 = c - a;
    vec3 p = cross(dir, e2);
    float inv_det = 1.0 / dot(e1, p);
    vec3 s = o - a;
    float bu = dot(s, p) * inv_det;
    float bv = dot(dir, cross(s, e1)) * inv_det;
    vec3 bary = vec3(1.0 - bu - bv, bu, bv);
    if (!(min(bary.x, min(bary.y, bary.z)) >= 0.0)) {  // missed (or NaN): nearest edge point
        vec3 ca = R * a + t, cb = R * b + t, cc = R * c + t;
        vec3 pa = u_K * ca, pb = u_K * cb, pc = u_K * cc;
        vec2 A = pa.xy / pa.z, B = pb.xy / pb.z, C = pc.xy / pc.z;
        vec2 sab = seg(A, B, uv), sbc = seg(B, C, uv), sca = seg(C, A, uv);
        vec3 lam = vec3(1.0 - sab.x, sab.x, 0.0);
        float best = sab.y;
        if (sbc.y < best) { lam = vec3(0.0, 1.0 - sbc.x, sbc.x); best = sbc.y; }
        if (sca.y < best) { lam = vec3(sca.x, 0.0, 1.0 - sca.x); }
        vec3 bq = lam / vec3(ca.z, cb.z, cc.z);  // screen-space -> perspective-correct
        bary = bq / (bq.x + bq.y + bq.z);
    }
    vec3 x = bary.x * a + bary.y * b + bary.z * c;
    vec3 x_cam = R * x + t;
    out_depth = x_cam.z;
    out_xyz = vec4(x, 0.0);
    out_bary_tri = vec4(bary, float(tri + 1));
#ifdef DEPTH_ONLY
    out_rgb = vec4(0.0);
#else
    vec3 nf = normalize(cross(e1, e2));
    vec3 nv = bary.x * fetch(u_cnormals, 3 * face).xyz + bary.y * fetch(u_cnormals, 3 * face + 1).xyz
            + bary.z * fetch(u_cnormals, 3 * face + 2).xyz;
    nv = normalize(nv);
    vec3 n = R * (dot(nv, nf) >= u_cos_crease ? nv : nf);
    if (dot(n, x_cam) > 0.0) n = -n;  // two-sided: the normal faces the camera
    float diffuse = 0.0;
    for (int i = 0; i < 8; ++i)  // constant bound: unrolled, constant indices (a dynamic loop is slow on llvmpipe)
        if (i < u_n_lights) diffuse += max(dot(n, u_lights[i]), 0.0);
    diffuse /= float(max(u_n_lights, 1));
    vec3 base = col.w > 0.5 ? (bary.x * fetch(u_ccolors, 3 * face).xyz + bary.y * fetch(u_ccolors, 3 * face + 1).xyz
                               + bary.z * fetch(u_ccolors, 3 * face + 2).xyz) : col.xyz;
    out_rgb = vec4(clamp(base * (u_ambient + (1.0 - u_ambient) * diffuse), 0.0, 1.0), 1.0);
#endif
}
"""


# --------------------------------------------------------------------------------------
# Geometry helpers


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """(4, 4) float64 GL projection for an OpenCV camera, applied to camera-frame points (mm).

    Maps pixel ``(u, v) = (K @ x)[:2] / z`` to NDC ``((2u + 1) / W - 1, (2v + 1) / H - 1)``,
    i.e. GL window coordinates ``(u + 0.5, v + 0.5)``: the GL sample at a pixel centre is the
    OpenCV pixel with integer coordinates, and GL row 0 (read back first) is image row 0.
    Camera z in ``[near, far]`` maps to NDC depth ``[-1, 1]``; clip w = camera z.
    """
    K = np.asarray(K, dtype=np.float64)
    fx, s, cx = K[0]
    _, fy, cy = K[1]
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / width
    P[0, 1] = 2.0 * s / width
    P[0, 2] = (2.0 * cx + 1.0) / width - 1.0
    P[1, 1] = 2.0 * fy / height
    P[1, 2] = (2.0 * cy + 1.0) / height - 1.0
    P[2, 2] = (far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = 1.0
    return P


def pixel_rays(u: np.ndarray, v: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(P, 3) float64 camera-frame ray directions ``K^-1 (u, v, 1)`` of pixel centres (u, v)."""
    uv1 = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64)
    return uv1 @ np.linalg.inv(np.asarray(K, np.float64)).T


def intersect_faces(corners: np.ndarray, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Barycentrics (P, 3) float64 of rays ``origin + s * dirs`` (P, 3) with triangles
    ``corners`` (P, 3, 3) (Moller-Trumbore, all in one frame); NaN rows for rays parallel to
    their face. Values outside [0, 1] mean the ray misses the face (see :func:`snap_to_faces`).
    """
    a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
    e1, e2 = b - a, c - a
    p = _cross(dirs, e2)
    det = np.einsum("pd,pd->p", e1, p)
    s = origin - a
    q = _cross(s, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        bu = np.einsum("pd,pd->p", s, p) * inv
        bv = np.einsum("pd,pd->p", dirs, q) * inv
    return np.stack([1.0 - bu - bv, bu, bv], axis=1)


def snap_to_faces(corners_cam: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Barycentrics (P, 3) float64 of the point of each face whose projection is nearest to
    pixel ``uv`` (P, 2); ``corners_cam`` (P, 3, 3) camera frame, mm.

    Used where the rasteriser put a pixel centre on a face that its ray misses (GL snaps
    vertices to 1/256 px, so sliver and grazing faces cover centres a hair outside them): the
    image-space closest point (within that snapping distance of the pixel centre) lifted to
    perspective-correct barycentrics, so the point is on the face and re-projects to < 0.01 px.
    """
    z = corners_cam[..., 2]  # (P, 3)
    pix = (corners_cam @ np.asarray(K, np.float64).T)[..., :2] / z[..., None]  # (P, 3, 2)
    best_d = np.full(len(uv), np.inf)
    lam = np.zeros((len(uv), 3))
    # inside: the screen-space barycentrics are all >= 0
    e1, e2 = pix[:, 1] - pix[:, 0], pix[:, 2] - pix[:, 0]
    r = uv - pix[:, 0]
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        l1 = (r[:, 0] * e2[:, 1] - r[:, 1] * e2[:, 0]) / det
        l2 = (e1[:, 0] * r[:, 1] - e1[:, 1] * r[:, 0]) / det
    inside = (l1 >= 0) & (l2 >= 0) & (l1 + l2 <= 1) & np.isfinite(l1) & np.isfinite(l2)
    lam[inside] = np.stack([1 - l1 - l2, l1, l2], axis=1)[inside]
    best_d[inside] = 0.0
    for i, j in ((0, 1), (1, 2), (2, 0)):  # else the nearest point on an edge
        d = pix[:, j] - pix[:, i]
        s = np.clip(np.einsum("pd,pd->p", uv - pix[:, i], d) / np.maximum(np.einsum("pd,pd->p", d, d), 1e-300), 0, 1)
        dist = np.linalg.norm(pix[:, i] + s[:, None] * d - uv, axis=1)
        better = dist < best_d
        lam[better] = 0.0
        lam[better, i] = 1.0 - s[better]
        lam[better, j] = s[better]
        best_d[better] = dist[better]
    b = lam / z  # screen-space -> perspective-correct
    return b / b.sum(axis=1, keepdims=True)


def _cross(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (P, 3) arrays (faster than np.cross for many short rows)."""
    return np.stack([x[:, 1] * y[:, 2] - x[:, 2] * y[:, 1],
                     x[:, 2] * y[:, 0] - x[:, 0] * y[:, 2],
                     x[:, 0] * y[:, 1] - x[:, 1] * y[:, 0]], axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N, 3) float32 unit area-weighted vertex normals, model frame (zero for unused vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]  # (M, 3, 3)
    fn_area = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # length = 2 * area
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn_area)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
    return vn.astype(np.float32)


# --------------------------------------------------------------------------------------
# Output


@dataclass
class RenderOutput:
    """What :meth:`Renderer.render` returns; fields of modes not requested are None.

    depth_mm (H, W) float32: camera z (mm) of the nearest surface, 0 = background ("depth").
    inst_index (H, W) int16: index into ``instances`` of the visible one, -1 = background ("mask").
    visib_masks (n, H, W) bool: visible pixels of each instance (occlusion included) ("mask").
    amodal_masks (n, H, W) bool: full silhouette of each instance rendered alone ("mask").
    inst_depth_mm (n, H, W) float32: camera z of each instance rendered alone, 0 outside ("mask").
    xyz (H, W, 3) float32: model-frame point (mm) of the visible surface, 0 outside ("xyz").
    tri_id (H, W) int32: face index (in that instance's model) of the visible surface, -1 ("tri").
    bary (H, W, 3) float32: barycentric weights of the pixel centre in that face, 0 ("tri").
    rgb (H, W, 3) uint8: Lambert + ambient shaded colour, black background ("rgb").
    """

    depth_mm: np.ndarray | None = None
    inst_index: np.ndarray | None = None
    visib_masks: np.ndarray | None = None
    amodal_masks: np.ndarray | None = None
    inst_depth_mm: np.ndarray | None = None
    xyz: np.ndarray | None = None
    tri_id: np.ndarray | None = None
    bary: np.ndarray | None = None
    rgb: np.ndarray | None = None


@dataclass
class _Model:
    vertices: np.ndarray  # (N, 3) float32, mm
    faces: np.ndarray  # (M, 3) int64
    colors: np.ndarray | None  # (N, 3) uint8
    radius: float  # max |x| over vertices (mm): bounding sphere about the origin
    gen: int = -1  # context generation the GL objects below belong to
    vao: object = None
    vbo: object = None  # (3 M, 3) float32 face corners, face after face


class Renderer:
    """Headless renderer for several models; one EGL context per process (shared).

    ``width``, ``height``: default image size (pixels); :meth:`render` may override them per
    call (framebuffers are kept per size, at most ``max_fbos``). ``cull_back_faces``: skip
    faces seen from behind (needs consistently outward-wound meshes, as BOP models are;
    measured identical to no culling on all 30 T-LESS models, and faster).
    """

    def __init__(self, width: int, height: int, *, cull_back_faces: bool = True, max_fbos: int = 4):
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.cull_back_faces = bool(cull_back_faces)
        self.max_fbos = int(max_fbos)
        self._models: dict[int, _Model] = {}
        self._gen = -1
        self._prog = None
        self._tables_gen = -1
        self._tables: dict = {}
        self._fbos: OrderedDict[tuple[int, int], dict] = OrderedDict()
        self._inst_tex = None  # instance data texture, reused (grown when a render has more)

    # ---- models ------------------------------------------------------------------------

    def add_model(self, key: int, vertices: np.ndarray, faces: np.ndarray,
                  colors: np.ndarray | None = None) -> None:
        """Register a mesh (uploaded on first use): vertices (N, 3) mm model frame, faces
        (M, 3) int, colors (N, 3) uint8 per vertex or None. Re-adding a key replaces it."""
        v = np.ascontiguousarray(vertices, dtype=np.float32)
        f = np.ascontiguousarray(faces, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
            raise ValueError(f"model {key}: vertices must be (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
            raise ValueError(f"model {key}: faces must be (M, 3), got {f.shape}")
        if f.min() < 0 or f.max() >= len(v):
            raise ValueError(f"model {key}: face indices must be in [0, {len(v)}), got [{f.min()}, {f.max()}]")
        if len(f) >= _MAX_FACES:
            raise ValueError(f"model {key}: at most {_MAX_FACES - 1} faces, got {len(f)}")
        if colors is not None:
            colors = np.asarray(colors)[:, :3].astype(np.uint8)
            if colors.shape != (len(v), 3):
                raise ValueError(f"model {key}: colors must be (N, 3) for N={len(v)}, got {colors.shape}")
        if key in self._models:
            self._release(self._models[key])
        radius = float(np.linalg.norm(v.astype(np.float64), axis=1).max())
        self._models[key] = _Model(v, f, colors, radius)
        self._tables_gen = -1  # the corner tables must be rebuilt

    def has_model(self, key: int) -> bool:
        return key in self._models

    def _upload(self, ctx, m: _Model) -> None:
        # unindexed corners: the vertex shader derives the face id from gl_VertexID
        m.vbo = ctx.buffer(m.vertices[m.faces.reshape(-1)].tobytes())
        m.vao = ctx.vertex_array(self._prog, [(m.vbo, "3f", "in_pos")])
        m.gen = _CTX_GEN

    def _release(self, m: _Model) -> None:
        if m.gen == _CTX_GEN and _CTX_PID == os.getpid():
            for r in (m.vao, m.vbo):
                if r is not None:
                    r.release()
        m.gen = -1

    def _ensure_context(self):
        ctx = get_context()
        if self._gen != _CTX_GEN:  # new process or first use: program and buffers anew
            self._prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
            depth_src = _RESOLVE_SHADER.replace("#version 330\n", "#version 330\n#define DEPTH_ONLY\n", 1)
            self._resolve_progs = {}
            for depth_only, src in ((False, _RESOLVE_SHADER), (True, depth_src)):
                prog = ctx.program(vertex_shader=_FULLSCREEN_VERTEX_SHADER, fragment_shader=src)
                for name, unit in (("u_vis", 0), ("u_corners", 1), ("u_cnormals", 2), ("u_ccolors", 3), ("u_inst", 4)):
                    if name in prog:
                        prog[name].value = unit
                self._resolve_progs[depth_only] = (prog, ctx.vertex_array(prog, []))
            self._fbos.clear()
            self._inst_tex = None
            self._tables_gen = -1
            self._gen = _CTX_GEN
        return ctx

    def _ensure_tables(self, ctx, shading: bool) -> None:
        """Face-corner textures of all models (one face after the other, in key order) and each
        model's first face in them; the corner-normal and corner-colour textures only once a
        shaded (RGB) render needs them."""
        if self._tables_gen != _CTX_GEN:
            for tex in self._tables.get("tex", []):
                if tex is not None:
                    tex.release()
            offsets, n = {}, 0
            for k in sorted(self._models):
                offsets[k] = n
                n += len(self._models[k].faces)
            if 3 * n > _TEX_W * 16384:
                raise ValueError(f"too many faces in one renderer ({n}); at most {_TEX_W * 16384 // 3}")
            corners = [self._models[k].vertices[self._models[k].faces.reshape(-1)] for k in sorted(self._models)]
            self._tables = {"offsets": offsets, "tex": [_data_texture(ctx, corners), None, None]}
            self._tables_gen = _CTX_GEN
        if shading and self._tables["tex"][1] is None:
            normals, colors = [], []
            for k in sorted(self._models):
                m = self._models[k]
                idx = m.faces.reshape(-1)
                normals.append(vertex_normals(m.vertices, m.faces)[idx])
                colors.append(np.full((len(idx), 3), 0.7, np.float32) if m.colors is None
                              else m.colors[idx].astype(np.float32) / 255.0)
            self._tables["tex"][1:] = [_data_texture(ctx, normals), _data_texture(ctx, colors)]

    def _framebuffer(self, ctx, width: int, height: int) -> dict:
        key = (width, height)
        if key in self._fbos:
            self._fbos.move_to_end(key)
            return self._fbos[key]
        size = (width, height)
        vis = ctx.texture(size, 2, dtype="f4")
        vis.filter = (ctx.NEAREST, ctx.NEAREST)
        depth = ctx.depth_renderbuffer(size)
        att = [ctx.renderbuffer(size, 1, dtype="f4"), ctx.renderbuffer(size, 4, dtype="f4"),
               ctx.renderbuffer(size, 4, dtype="f4"), ctx.renderbuffer(size, 4, dtype="f1")]
        fb = {"vis_tex": vis, "vis": ctx.framebuffer(color_attachments=[vis], depth_attachment=depth),
              "out": ctx.framebuffer(color_attachments=att), "res": [vis, depth, *att]}
        self._fbos[key] = fb
        while len(self._fbos) > self.max_fbos:
            _, old = self._fbos.popitem(last=False)
            old["vis"].release()
            old["out"].release()
            for r in old["res"]:
                r.release()
        return fb

    # ---- rendering ---------------------------------------------------------------------

    def render(self, instances: Sequence[tuple[int, np.ndarray, np.ndarray]], K: np.ndarray, *,
               width: int | None = None, height: int | None = None,
               modes: Sequence[str] = ALL_MODES, light_dirs: np.ndarray | None = None,
               obj_colors: Sequence | None = None, ambient: float = 0.3,
               crease_deg: float = 40.0) -> RenderOutput:
        """Render instances ``(model key, R (3,3), t_mm (3,))`` seen by camera ``K`` (3, 3).
        (Long: argument checks, then one GL pass whose uniforms, framebuffer and read-back must
        stay in this order on the one context.)

        ``modes``: any of "depth", "xyz", "tri", "mask", "rgb" (only those are computed).
        ``light_dirs``: (L, 3) directions in the camera frame from the surface towards each
        light (default: one light at the camera, ``[0, 0, -1]``); the diffuse term is the
        mean over lights. ``obj_colors``: one RGB in [0, 1] per instance (or None per
        instance) overriding the model's vertex colours; default: vertex colours, else grey
        0.7. ``ambient``: ambient fraction, ``colour * (ambient + (1 - ambient) * diffuse)``.
        ``crease_deg``: shading uses the interpolated vertex normal where it is within this
        angle of the face normal, else the face normal (sharp edges stay sharp).
        """
        width = self.width if width is None else int(width)
        height = self.height if height is None else int(height)
        modes = set(modes)
        unknown = modes - set(ALL_MODES)
        if unknown:
            raise ValueError(f"unknown render modes {sorted(unknown)}; expected some of {ALL_MODES}")
        n = len(instances)
        if n > _MAX_INSTANCES:
            raise ValueError(f"at most {_MAX_INSTANCES} instances per render, got {n}")
        if obj_colors is not None and len(obj_colors) != n:
            raise ValueError(f"obj_colors: expected {n} colours (one per instance), got {len(obj_colors)}")
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be 3x3, got {K.shape}")
        poses = []
        for key, R, t in instances:
            if key not in self._models:
                raise KeyError(f"model key {key} was not added to the renderer (add_model)")
            poses.append((key, np.asarray(R, np.float64).reshape(3, 3), np.asarray(t, np.float64).reshape(3)))

        ctx = self._ensure_context()
        for key, _, _ in poses:
            if self._models[key].gen != _CTX_GEN:
                self._upload(ctx, self._models[key])
        self._ensure_tables(ctx, shading="rgb" in modes)
        fb = self._framebuffer(ctx, width, height)
        near, far = _near_far([(t, self._models[k].radius) for k, _, t in poses])
        P = projection_matrix(K, width, height, near, far)
        inst_tex = self._instance_texture(ctx, poses, obj_colors)
        for prog, _ in self._resolve_progs.values():
            prog["u_K"].write(K.T.astype("f4").tobytes())
            prog["u_Kinv"].write(np.linalg.inv(K).T.astype("f4").tobytes())
        rp = self._resolve_progs[False][0]
        lights = np.array([[0.0, 0.0, -1.0]]) if light_dirs is None else np.asarray(light_dirs, np.float64).reshape(-1, 3)
        if not 1 <= len(lights) <= 8:
            raise ValueError(f"light_dirs: 1 to 8 directions, got {len(lights)}")
        lights = lights / np.maximum(np.linalg.norm(lights, axis=1, keepdims=True), 1e-12)
        rp["u_lights"].write(np.vstack([lights, np.zeros((8 - len(lights), 3))]).astype("f4").tobytes())
        rp["u_n_lights"].value = len(lights)
        rp["u_ambient"].value = float(ambient)
        rp["u_cos_crease"].value = float(np.cos(np.deg2rad(crease_deg)))

        # pass 1 (visible face and instance) and pass 2 (resolve) for the whole scene, both
        # only inside the instances' screen box: nothing outside it is cleared, drawn or read
        # back (the outputs there are background), so a small object costs little
        boxes = [_screen_box(K, t, self._models[k].radius, width, height) for k, _, t in poses]
        box = _union_box(boxes, width, height)
        self._draw(fb, poses, range(n), P, box)
        self._resolve(ctx, fb, inst_tex, "rgb" not in modes, box)
        win = _window(box)
        out = RenderOutput()
        out_fbo = fb["out"]
        if "mask" in modes or "tri" in modes:
            ti = _read(fb["vis"], 0, 2, "f4", box)
            inst_win = ti[..., 1].astype(np.int16) - np.int16(1)
        if "depth" in modes or "mask" in modes:
            depth = _read_image(out_fbo, 0, 1, np.zeros((height, width), np.float32), box)
            if "depth" in modes:
                out.depth_mm = depth
        if "xyz" in modes:
            out.xyz = _read_image(out_fbo, 1, 3, np.zeros((height, width, 3), np.float32), box)
        if "tri" in modes:
            out.bary = _read_image(out_fbo, 2, 3, np.zeros((height, width, 3), np.float32), box)
            out.tri_id = np.full((height, width), -1, np.int32)
            out.tri_id[win] = ti[..., 0]  # face + 1, exact integers; 0 on background
            out.tri_id[win] -= 1
        if "rgb" in modes:
            out.rgb = _read_image(out_fbo, 3, 3, np.zeros((height, width, 3), np.uint8), box)
        if "mask" in modes:
            out.inst_index = np.full((height, width), -1, np.int16)
            out.inst_index[win] = inst_win
            out.visib_masks = np.zeros((n, height, width), bool)
            out.visib_masks[(slice(None), *win)] = inst_win[None] == np.arange(n, dtype=np.int16)[:, None, None]
            if n == 1:
                out.inst_depth_mm = depth[None]
            else:
                out.inst_depth_mm = np.zeros((n, height, width), np.float32)
                full = [_clip_box(b, width, height) for b in boxes]
                for i in range(n):
                    # Alone, instance i renders as in the scene wherever no other instance's
                    # box reaches (the same faces win the depth test there): take those pixels
                    # from the scene pass and draw it alone (depth only) just over the box of
                    # its overlaps with the other instances' boxes (none: no second draw).
                    wi = _window(full[i])
                    inner = (slice(wi[0].start - win[0].start, wi[0].stop - win[0].start),
                             slice(wi[1].start - win[1].start, wi[1].stop - win[1].start))
                    out.inst_depth_mm[(i, *wi)] = np.where(inst_win[inner] == i, depth[wi], 0)
                    overlap = _overlap_box(full, i)
                    if overlap is not None:
                        self._draw(fb, poses, [i], P, overlap)
                        self._resolve(ctx, fb, inst_tex, True, overlap)
                        _read_image(out_fbo, 0, 1, out.inst_depth_mm[i], overlap)
            out.amodal_masks = out.inst_depth_mm > 0
        return out

    def _instance_texture(self, ctx, poses, obj_colors):
        """(n, 5) RGBA32F texels per instance: [R | t] rows, (colour, use vertex colours), first face."""
        data = np.zeros((max(len(poses), 1), 5, 4), np.float32)
        offsets = self._tables["offsets"]
        for i, (key, R, t) in enumerate(poses):
            data[i, :3, :3] = R
            data[i, :3, 3] = t
            col = None if obj_colors is None else obj_colors[i]
            if col is None and self._models[key].colors is not None:
                data[i, 3, 3] = 1.0
            else:
                data[i, 3, :3] = np.full(3, 0.7) if col is None else np.asarray(col, np.float64).reshape(3)
            data[i, 4, 0] = offsets[key]
        tex = self._inst_tex
        if tex is None or tex.height < len(data):
            if tex is not None:
                tex.release()
            tex = ctx.texture((5, 1 << (len(data) - 1).bit_length()), 4, dtype="f4")
            tex.filter = (ctx.NEAREST, ctx.NEAREST)
            self._inst_tex = tex
        tex.write(data.tobytes(), viewport=(0, 0, 5, len(data)))
        return tex

    def _resolve(self, ctx, fb, inst_tex, depth_only: bool, box: tuple[int, int, int, int]) -> None:
        """Pass 2: the resolve shader over the pixels of ``box`` (x, y, w, h). It writes every
        pixel of the box (zeros on background), so the targets need no clear."""
        if box[2] <= 0 or box[3] <= 0:
            return
        ctx.disable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        fb["out"].use()
        fb["vis_tex"].use(0)
        for unit, tex in enumerate(self._tables["tex"], start=1):
            if tex is not None:
                tex.use(unit)
        inst_tex.use(4)
        prog, vao = self._resolve_progs[depth_only]
        ctx.scissor = box  # only where the instances can be: most of a frame is background
        vao.render(mode=ctx.TRIANGLES, vertices=3)
        ctx.scissor = None

    def _draw(self, fb, poses, which, P: np.ndarray, box: tuple[int, int, int, int]) -> None:
        """Pass 1: the instances ``which`` with the depth test into the (face, instance) target,
        cleared and drawn inside ``box`` (x, y, w, h) only."""
        if box[2] <= 0 or box[3] <= 0:
            return
        ctx = get_context()
        ctx.enable(ctx.DEPTH_TEST)
        if self.cull_back_faces:
            ctx.enable(ctx.CULL_FACE)
            ctx.front_face = "cw"  # the y-mirror of the projection flips the winding
            ctx.cull_face = "back"
        else:
            ctx.disable(ctx.CULL_FACE)
        fbo = fb["vis"]
        fbo.use()
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=box)
        ctx.scissor = box
        for i in which:
            key, R, t = poses[i]
            mv = np.eye(4)
            mv[:3, :3] = R
            mv[:3, 3] = t
            self._prog["u_mvp"].write((P @ mv).T.astype("f4").tobytes())  # GL is column-major
            self._prog["u_inst"].value = float(i + 1)
            self._models[key].vao.render()
        ctx.scissor = None


def _data_texture(ctx, arrays: list[np.ndarray]):
    """RGBA32F texture of the rows of ``arrays`` (each (k, 3)), texel i at (i % 4096, i // 4096)."""
    a = np.vstack(arrays) if arrays else np.zeros((1, 3), np.float32)
    rows = max(1, -(-len(a) // _TEX_W))
    data = np.zeros((rows * _TEX_W, 4), np.float32)  # RGBA: RGB32F is a slow path in llvmpipe
    data[: len(a), :3] = a
    tex = ctx.texture((_TEX_W, rows), 4, data.tobytes(), dtype="f4")
    tex.filter = (ctx.NEAREST, ctx.NEAREST)
    return tex


def _read(fbo, attachment: int, comps: int, dtype: str, box: tuple[int, int, int, int]) -> np.ndarray:
    """(h, w, comps) float32 or uint8 pixels of ``box`` (x, y, w, h) of one colour attachment
    (framebuffer row 0 = image row 0)."""
    buf = np.empty((box[3], box[2], comps), np.float32 if dtype == "f4" else np.uint8)
    if buf.size:
        fbo.read_into(buf, viewport=box, components=comps, attachment=attachment, dtype=dtype)
    return buf


def _read_image(fbo, attachment: int, comps: int, image: np.ndarray, box: tuple[int, int, int, int]) -> np.ndarray:
    """``image`` (H, W[, comps]) float32 or uint8 with the pixels of ``box`` (x, y, w, h) of one
    colour attachment read into it (straight into its rows when the box spans them)."""
    dtype = "f4" if image.dtype == np.float32 else "f1"
    x, y, w, h = box
    if w <= 0 or h <= 0:
        return image
    if x == 0 and w == image.shape[1]:
        fbo.read_into(image[y:y + h], viewport=box, components=comps, attachment=attachment, dtype=dtype)
    else:
        image[y:y + h, x:x + w] = _read(fbo, attachment, comps, dtype, box).reshape(image[y:y + h, x:x + w].shape)
    return image


def _window(box: tuple[int, int, int, int]) -> tuple[slice, slice]:
    """(rows, columns) slices of the image array covered by ``box`` (x, y, w, h)."""
    x, y, w, h = box
    return slice(y, y + h), slice(x, x + w)


def _clip_box(box: tuple[int, int, int, int] | None, width: int, height: int) -> tuple[int, int, int, int]:
    """``box``, or the whole image for None."""
    return (0, 0, width, height) if box is None else box


def _overlap_box(boxes: list, i: int) -> tuple[int, int, int, int] | None:
    """Box (x, y, w, h) holding every overlap of box ``i`` with another of ``boxes``; None when
    box ``i`` meets no other."""
    x, y, w, h = boxes[i]
    lo, hi = [], []
    for j, (xj, yj, wj, hj) in enumerate(boxes):
        x0, y0, x1, y1 = max(x, xj), max(y, yj), min(x + w, xj + wj), min(y + h, yj + hj)
        if j != i and x0 < x1 and y0 < y1:
            lo.append((x0, y0))
            hi.append((x1, y1))
    if not lo:
        return None
    x0, y0 = np.min(lo, axis=0)
    x1, y1 = np.max(hi, axis=0)
    return int(x0), int(y0), int(x1 - x0), int(y1 - y0)


def _screen_box(K: np.ndarray, t: np.ndarray, radius: float, width: int, height: int) -> tuple[int, int, int, int] | None:
    """Pixel box (x, y, w, h) holding the projection of the sphere (t, radius) (camera frame,
    mm): the projected corners of its bounding cube, one pixel of margin; None when the sphere
    reaches behind the camera (then the whole image)."""
    corners = t + radius * np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
    if corners[:, 2].min() <= 1e-6:
        return None
    uv = corners @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    x0 = int(np.clip(np.floor(uv[:, 0].min()) - 1, 0, width))
    y0 = int(np.clip(np.floor(uv[:, 1].min()) - 1, 0, height))
    x1 = int(np.clip(np.ceil(uv[:, 0].max()) + 2, 0, width))
    y1 = int(np.clip(np.ceil(uv[:, 1].max()) + 2, 0, height))
    return x0, y0, x1 - x0, y1 - y0


def _union_box(boxes: list, width: int, height: int) -> tuple[int, int, int, int]:
    """Box (x, y, w, h) holding all ``boxes``; the whole image when one is None (or none given)."""
    if not boxes or any(b is None for b in boxes):
        return 0, 0, width, height
    x0 = min(b[0] for b in boxes)
    y0 = min(b[1] for b in boxes)
    x1 = max(b[0] + b[2] for b in boxes)
    y1 = max(b[1] + b[3] for b in boxes)
    return x0, y0, x1 - x0, y1 - y0


def _near_far(spheres: list[tuple[np.ndarray, float]]) -> tuple[float, float]:
    """Near/far planes (mm) enclosing every instance's bounding sphere (near >= 1 mm)."""
    if not spheres:
        return 1.0, 10.0
    z_lo = min(float(t[2]) - r for t, r in spheres)
    z_hi = max(float(t[2]) + r for t, r in spheres)
    far = max(z_hi * 1.01 + 1.0, 2.0)
    near = min(max(z_lo * 0.99, 1.0), far * 0.5)
    return near, far


# --------------------------------------------------------------------------------------
# One-object depth (e.g. for VSD)

_DEPTH_RENDERER: Renderer | None = None
_DEPTH_KEYS: OrderedDict[bytes, int] = OrderedDict()
_DEPTH_CACHE_SIZE = 32


def render_depth(vertices: np.ndarray, faces: np.ndarray, R: np.ndarray, t_mm: np.ndarray,
                 K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32 camera z (mm) of one object at pose ``(R, t_mm)``; 0 = background.

    Models are uploaded once and recognised by a hash of their arrays (the last 32 kept).
    """
    global _DEPTH_RENDERER
    if _DEPTH_RENDERER is None:
        _DEPTH_RENDERER = Renderer(width, height)
    v = np.ascontiguousarray(vertices, dtype=np.float32)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    digest = hashlib.blake2b(v.tobytes() + b"|" + f.tobytes(), digest_size=16).digest()
    if digest in _DEPTH_KEYS:
        _DEPTH_KEYS.move_to_end(digest)
        key = _DEPTH_KEYS[digest]
    else:
        key = max(_DEPTH_KEYS.values(), default=-1) + 1
        _DEPTH_RENDERER.add_model(key, v, f)
        _DEPTH_KEYS[digest] = key
        while len(_DEPTH_KEYS) > _DEPTH_CACHE_SIZE:
            _, old = _DEPTH_KEYS.popitem(last=False)
            _DEPTH_RENDERER._release(_DEPTH_RENDERER._models.pop(old))
    out = _DEPTH_RENDERER.render([(key, R, t_mm)], K, width=width, height=height, modes=("depth",))
    return out.depth_mm
