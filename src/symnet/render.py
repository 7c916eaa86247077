"""Headless OpenGL renderer (moderngl over EGL): depth, object coordinates, triangle ids,
barycentrics, visible/amodal masks and shaded RGB for several objects in one camera.

Conventions: pose model-to-camera ``x_cam = R @ x_model + t`` (mm); OpenCV pinhole camera
``K`` with pixel centres at integer coordinates, image row 0 at the top, camera z forward.
Every output array is indexed ``[row v, column u]`` and samples the pixel centre ``(u, v)``.

How it renders (why it is exact and fast on a CPU rasteriser):

- One EGL context per process, created lazily and re-created after ``fork`` (the pid is
  checked on every use); a :class:`Renderer` re-uploads its models into a new context.
- Each model is uploaded once (:meth:`Renderer.add_model`) as indexed vertex/face buffers.
- The projection maps OpenCV pixel ``(u, v)`` to GL window ``(u + 0.5, v + 0.5)``, without a
  y-flip, so the framebuffer read back row by row is the image as is. That mirror turns the
  winding around; back faces are culled with ``front_face='cw'`` (optional).
- The GPU only rasterises visibility: a scene pass draws every instance with the depth test
  and writes ``(face id + 1, instance + 1)`` per pixel (``gl_PrimitiveID``); for more than
  one instance, each instance is also drawn alone (amodal mask). Everything else is resolved
  per covered pixel in float64 numpy: the ray through the pixel centre is intersected with
  the face found there (Moller-Trumbore), which gives the barycentrics, the model point
  (``xyz`` = barycentric-weighted corners, so it re-projects onto its pixel centre), camera
  depth, and the Lambert shading. A heavy fragment shader would run once per tiny triangle
  on llvmpipe; this keeps the GL part at the cost of plain rasterisation.
- Only the outputs of the requested ``modes`` are computed. Framebuffers are kept per size.

IMPORTANT: ``roma`` (it pulls in triton/LLVM) must be imported before a GL context exists;
importing it afterwards segfaults against Mesa llvmpipe. This module imports it first.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import roma  # noqa: F401  (must be imported before the GL context is created; see docstring)

ALL_MODES = ("depth", "xyz", "tri", "mask", "rgb")
_MAX_INSTANCES = 1 << 16
_MAX_FACES = 1 << 24  # face ids travel as exact integers in float32

# --------------------------------------------------------------------------------------
# Context (one per process)

_CTX = None
_CTX_PID: int | None = None
_CTX_GEN = 0  # bumped whenever a new context is made; renderers compare it to re-upload


def get_context():
    """The process's moderngl EGL context (created on first use, again after a fork)."""
    global _CTX, _CTX_PID, _CTX_GEN
    if _CTX is None or _CTX_PID != os.getpid():
        import moderngl

        try:
            _CTX = moderngl.create_standalone_context(backend="egl")
        except Exception as e:  # missing libEGL / no device: say what to install
            raise RuntimeError(
                "could not create a headless OpenGL context via EGL "
                f"({e}); install libegl1 and libgl1-mesa-dri (Mesa) or an NVIDIA driver"
            ) from None
        _CTX_PID = os.getpid()
        _CTX_GEN += 1
    return _CTX


_VERTEX_SHADER = """
#version 330
uniform mat4 u_mvp;        // clip = P [R|t] x
in vec3 in_pos;            // model frame, mm
void main() { gl_Position = u_mvp * vec4(in_pos, 1.0); }
"""

_FRAGMENT_SHADER = """
#version 330
uniform float u_inst;      // instance index + 1
out vec2 out_tri_inst;     // (face index + 1, instance index + 1), exact integers in float32
void main() { out_tri_inst = vec2(float(gl_PrimitiveID + 1), u_inst); }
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
    corners: np.ndarray  # (M, 3, 3) float64 face corners (mm)
    normals: np.ndarray | None = None  # (N, 3) float64 vertex normals, made on first RGB render
    gen: int = -1  # context generation the GL objects below belong to
    vao: object = None
    vbo: object = None
    ibo: object = None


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
        self._fbos: OrderedDict[tuple[int, int], dict] = OrderedDict()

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
        v64 = v.astype(np.float64)
        radius = float(np.linalg.norm(v64, axis=1).max())
        self._models[key] = _Model(v, f, colors, radius, corners=v64[f])

    def has_model(self, key: int) -> bool:
        return key in self._models

    def _upload(self, ctx, m: _Model) -> None:
        m.vbo = ctx.buffer(m.vertices.tobytes())
        m.ibo = ctx.buffer(m.faces.astype(np.uint32).tobytes())
        m.vao = ctx.vertex_array(self._prog, [(m.vbo, "3f", "in_pos")],
                                 index_buffer=m.ibo, index_element_size=4)
        m.gen = _CTX_GEN

    def _release(self, m: _Model) -> None:
        if m.gen == _CTX_GEN and _CTX_PID == os.getpid():
            for r in (m.vao, m.vbo, m.ibo):
                if r is not None:
                    r.release()
        m.gen = -1

    def _ensure_context(self):
        ctx = get_context()
        if self._gen != _CTX_GEN:  # new process or first use: program and buffers anew
            self._prog = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
            self._fbos.clear()
            self._gen = _CTX_GEN
        return ctx

    def _framebuffer(self, ctx, width: int, height: int):
        key = (width, height)
        if key in self._fbos:
            self._fbos.move_to_end(key)
            return self._fbos[key]["fbo"]
        size = (width, height)
        res = [ctx.renderbuffer(size, 2, dtype="f4"), ctx.depth_renderbuffer(size)]
        fbo = ctx.framebuffer(color_attachments=[res[0]], depth_attachment=res[1])
        self._fbos[key] = {"fbo": fbo, "res": res}
        while len(self._fbos) > self.max_fbos:
            _, old = self._fbos.popitem(last=False)
            old["fbo"].release()
            for r in old["res"]:
                r.release()
        return fbo

    # ---- rendering ---------------------------------------------------------------------

    def render(self, instances: Sequence[tuple[int, np.ndarray, np.ndarray]], K: np.ndarray, *,
               width: int | None = None, height: int | None = None,
               modes: Sequence[str] = ALL_MODES, light_dirs: np.ndarray | None = None,
               obj_colors: Sequence | None = None, ambient: float = 0.3,
               crease_deg: float = 40.0) -> RenderOutput:
        """Render instances ``(model key, R (3,3), t_mm (3,))`` seen by camera ``K`` (3, 3).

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
        fbo = self._framebuffer(ctx, width, height)
        near, far = _near_far([(t, self._models[k].radius) for k, _, t in poses])
        P = projection_matrix(K, width, height, near, far)
        ctx.enable(ctx.DEPTH_TEST)
        if self.cull_back_faces:
            ctx.enable(ctx.CULL_FACE)
            ctx.front_face = "cw"  # the y-mirror of the projection flips the winding
            ctx.cull_face = "back"
        else:
            ctx.disable(ctx.CULL_FACE)
        fbo.use()

        # scene pass: visible face and instance per pixel
        self._draw(fbo, poses, range(n), P)
        ti = np.empty((height, width, 2), np.float32)
        fbo.read_into(ti, components=2, attachment=0, dtype="f4")
        tri_scene = ti[..., 0].astype(np.int32) - 1
        inst_index = ti[..., 1].astype(np.int32) - 1

        out = RenderOutput()
        surf = modes & {"depth", "xyz", "tri", "rgb"}
        fg_v, fg_u = np.nonzero(inst_index >= 0)
        fg_inst = inst_index[fg_v, fg_u]
        if surf or (n == 1 and "mask" in modes):
            bary, xyz, z = self._resolve(poses, fg_inst, tri_scene[fg_v, fg_u], fg_u, fg_v, K)
            if "depth" in modes or (n == 1 and "mask" in modes):
                depth = np.zeros((height, width), np.float32)
                depth[fg_v, fg_u] = z
                if "depth" in modes:
                    out.depth_mm = depth
            if "xyz" in modes:
                out.xyz = np.zeros((height, width, 3), np.float32)
                out.xyz[fg_v, fg_u] = xyz
            if "tri" in modes:
                out.tri_id = tri_scene
                out.bary = np.zeros((height, width, 3), np.float32)
                out.bary[fg_v, fg_u] = bary
            if "rgb" in modes:
                lights = np.array([[0.0, 0.0, -1.0]]) if light_dirs is None else np.asarray(light_dirs, np.float64).reshape(-1, 3)
                lights = lights / np.maximum(np.linalg.norm(lights, axis=1, keepdims=True), 1e-12)
                out.rgb = np.zeros((height, width, 3), np.uint8)
                out.rgb[fg_v, fg_u] = self._shade(poses, fg_inst, tri_scene[fg_v, fg_u], bary, xyz, lights,
                                                  obj_colors, ambient, crease_deg)
        if "mask" in modes:
            out.inst_index = inst_index.astype(np.int16)
            out.visib_masks = out.inst_index[None] == np.arange(n, dtype=np.int16)[:, None, None]
            if n == 1:
                out.inst_depth_mm = depth[None]
            else:
                out.inst_depth_mm = self._render_alone(fbo, poses, K, P, width, height)
            out.amodal_masks = out.inst_depth_mm > 0
        return out

    def _draw(self, fbo, poses, which, P: np.ndarray) -> None:
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        for i in which:
            key, R, t = poses[i]
            mv = np.eye(4)
            mv[:3, :3] = R
            mv[:3, 3] = t
            self._prog["u_mvp"].write((P @ mv).T.astype("f4").tobytes())  # GL is column-major
            self._prog["u_inst"].value = float(i + 1)
            self._models[key].vao.render()

    def _resolve(self, poses, inst: np.ndarray, tri: np.ndarray, u: np.ndarray, v: np.ndarray,
                 K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per covered pixel (P,) of instance ``inst`` and face ``tri``: barycentrics (P, 3),
        model point xyz (P, 3) mm and camera depth z (P,) mm, all float64."""
        bary = np.empty((len(inst), 3))
        xyz = np.empty((len(inst), 3))
        z = np.empty(len(inst))
        rays = pixel_rays(u, v, K)
        for i in np.unique(inst):
            key, R, t = poses[i]
            sel = inst == i
            corners = self._models[key].corners[tri[sel]]
            b = intersect_faces(corners, -R.T @ t, rays[sel] @ R)  # model frame
            miss = ~np.all(b >= 0.0, axis=1)  # NaN too
            if miss.any():
                uv = np.stack([u[sel][miss], v[sel][miss]], axis=1).astype(np.float64)
                b[miss] = snap_to_faces(corners[miss] @ R.T + t, uv, K)
            x = np.einsum("pk,pkd->pd", b, corners)
            bary[sel], xyz[sel], z[sel] = b, x, x @ R[2] + t[2]
        return bary, xyz, z

    def _shade(self, poses, inst, tri, bary, xyz, lights, obj_colors, ambient, crease_deg) -> np.ndarray:
        """(P, 3) uint8 Lambert + ambient colour of covered pixels."""
        rgb = np.empty((len(inst), 3))
        cos_crease = np.cos(np.deg2rad(crease_deg))
        for i in np.unique(inst):
            key, R, t = poses[i]
            m = self._models[key]
            if m.normals is None:
                m.normals = vertex_normals(m.vertices, m.faces).astype(np.float64)
            sel = inst == i
            f = m.faces[tri[sel]]
            b = bary[sel]
            c = m.corners[tri[sel]]
            nf = _cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
            nf /= np.maximum(np.linalg.norm(nf, axis=1, keepdims=True), 1e-12)
            nv = np.einsum("pk,pkd->pd", b, m.normals[f])
            nv /= np.maximum(np.linalg.norm(nv, axis=1, keepdims=True), 1e-12)
            smooth = np.einsum("pd,pd->p", nv, nf) >= cos_crease
            n_cam = np.where(smooth[:, None], nv, nf) @ R.T
            x_cam = xyz[sel] @ R.T + t
            n_cam *= np.where(np.einsum("pd,pd->p", n_cam, x_cam) > 0, -1.0, 1.0)[:, None]  # face the camera
            diffuse = np.clip(n_cam @ lights.T, 0.0, None).mean(axis=1)
            col = None if obj_colors is None else obj_colors[i]
            if col is not None:
                base = np.broadcast_to(np.asarray(col, np.float64).reshape(1, 3), (len(b), 3))
            elif m.colors is not None:
                base = np.einsum("pk,pkd->pd", b, m.colors[f].astype(np.float64) / 255.0)
            else:
                base = np.full((len(b), 3), 0.7)
            rgb[sel] = base * (ambient + (1.0 - ambient) * diffuse)[:, None]
        return np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)

    def _render_alone(self, fbo, poses, K, P, width, height) -> np.ndarray:
        """(n, H, W) float32 camera depth (mm) of each instance drawn alone (0 outside)."""
        out = np.zeros((len(poses), height, width), np.float32)
        tri = np.empty((height, width), np.float32)
        for i in range(len(poses)):
            self._draw(fbo, poses, [i], P)
            fbo.read_into(tri, components=1, attachment=0, dtype="f4")
            v, u = np.nonzero(tri > 0)
            _, _, z = self._resolve(poses, np.full(len(u), i), tri[v, u].astype(np.int64) - 1, u, v, K)
            out[i, v, u] = z
        return out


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
