"""Z-buffer rasterizer of triangle meshes and analytic rectangles into depth, normal, colour and label images.

Camera model (OpenCV pinhole): camera-frame points, x right, y down, z forward, metres. Pixel
(u, v) — column u, row v — has its *centre* at the integer coordinates (u, v) and its ray goes
through ((u − cx) / fx, (v − cy) / fy, 1); a camera whose principal point sits in the middle of
a W × H image therefore has cx = (W − 1) / 2, cy = (H − 1) / 2. Images are (H, W), row-major.

Method, one kernel launch per frame (``render_fields``), five top-level loops:

1. per vertex: project to pixel coordinates once, so every triangle sharing a vertex sees the
   same bits (the edge tests below are watertight only with identical vertex coordinates);
2. per pixel: clear the z-buffer;
3. per triangle: scan the pixel centres inside the triangle's clipped bounding box and
   ``atomic_min`` an int64 key ``(float bits of z) << 32 | triangle id`` into the z-buffer. A
   positive float's bit pattern orders like the float, so the minimum key is the nearest
   surface, and equal depths go to the lower triangle id: the result does not depend on thread
   scheduling. The depth used here is already the exact ray–plane depth of the triangle at the
   pixel centre (not a screen-space interpolation);
4. triangles whose bounding box exceeds ``BIG_TRIANGLE_PIXELS`` are not scanned by one thread
   in step 3 but queued, and each queued triangle is scanned by ``BIG_TRIANGLE_SPLIT`` threads
   (an interleaved 16 × 16 tiling of its box), so one huge triangle cannot serialise the frame;
5. per pixel: resolve — recompute the exact ray–triangle intersection of the winning triangle
   (Möller–Trumbore: depth, barycentrics, face normal, shaded colour) and intersect the analytic
   rectangles (floor, back wall), keeping the nearest hit.

Coverage uses edge functions of the projected vertices, inclusive on the edge, and each edge is
evaluated in the order of its two global vertex ids: the two triangles sharing an edge get
exactly opposite values (also under FMA contraction), so a pixel centre on a shared edge is
never missed by both. Triangles with any vertex nearer than ``near`` are dropped whole (not
clipped): the generator keeps its scene well beyond the near plane, and the background, the
only geometry that reaches the camera, is drawn as analytic rectangles. No back-face culling
(clothing is open, so its inside shows).

Shading: albedo = interpolated vertex colour (rectangles: their colour), a point light at the
camera centre: ``albedo · (ambient + (1 − ambient) · |n_s · ray|)`` with n_s the interpolated
vertex normal when vertex normals were given, else the face normal. The ``normal`` image is
always the geometric (face / rectangle) normal, unit, turned to face the camera: the normal a
depth sensor sees, the one the noise model's incidence angle needs.
"""


from dataclasses import dataclass
from typing import Sequence

import numpy as np
import taichi as ti
from tifusion.fields.oriented import data_oriented

from ..runtime import require_init

__all__ = ["DepthRasterizer", "PlaneRect", "LABEL_NONE", "LABEL_PERSON", "LABEL_CLOTHING",
           "LABEL_OBJECT", "LABEL_BACKGROUND", "OUTPUT_KEYS"]

# Label values of the ``label`` image.
LABEL_NONE = 0
LABEL_PERSON = 1
LABEL_CLOTHING = 2
LABEL_OBJECT = 3
LABEL_BACKGROUND = 4

# A triangle whose clipped pixel bounding box holds more pixels than this is scanned by
# BIG_TRIANGLE_SPLIT threads instead of one. A body triangle at 640 × 480 covers a few pixels;
# 256 keeps every body triangle on the one-thread path and bounds a thread's work at
# max(256, W·H / BIG_TRIANGLE_SPLIT) pixel tests.
BIG_TRIANGLE_PIXELS = 256
BIG_TRIANGLE_TILE = 16                      # interleave step, per axis, of a big triangle's box
BIG_TRIANGLE_SPLIT = BIG_TRIANGLE_TILE * BIG_TRIANGLE_TILE

DEFAULT_NEAR_M = 0.05
DEFAULT_AMBIENT = 0.3
DEFAULT_VERTEX_COLOR = (0.7, 0.7, 0.7)

OUTPUT_KEYS = ("depth", "normal", "color", "label", "tri_id", "bary", "plane_id")


@dataclass
class PlaneRect:
    """An analytic rectangle, intersected per pixel exactly: ``center + a·half_u + b·half_v``, |a|, |b| ≤ 1.

    center (3,) metres, camera frame. half_u, half_v (3,) metres: the two half-extent axes (their
    lengths are the half sizes; they need not be orthogonal, only independent). color (3,) RGB
    in [0, 1]. label: written to the label image (default 4, background).
    """

    center: Sequence[float]
    half_u: Sequence[float]
    half_v: Sequence[float]
    color: Sequence[float] = (0.6, 0.6, 0.6)
    label: int = LABEL_BACKGROUND


@ti.func
def _func_orient(a, b, p):
    """Twice the signed area of the 2-D triangle (a, b, p), pixels², computed relative to p."""
    return (a[0] - p[0]) * (b[1] - p[1]) - (a[1] - p[1]) * (b[0] - p[0])


@ti.func
def _func_edge(ia, ib, sa, sb, p):
    """orient(sa, sb, p) evaluated in the order of the global vertex ids ia, ib (watertight edges)."""
    lo = sa
    hi = sb
    sgn = 1.0
    if ia > ib:
        lo = sb
        hi = sa
        sgn = -1.0
    return sgn * _func_orient(lo, hi, p)


@ti.func
def _func_ray_triangle(d, p0, p1, p2):
    """Möller–Trumbore for the ray t·d from the camera centre: (t, b1, b2), hit = p0 + b1 e1 + b2 e2."""
    e1 = p1 - p0
    e2 = p2 - p0
    q = d.cross(e2)
    det = e1.dot(q)
    inv = 1.0 / det
    s = -p0
    b1 = s.dot(q) * inv
    r = s.cross(e1)
    b2 = d.dot(r) * inv
    t = e2.dot(r) * inv
    return t, b1, b2


@data_oriented
class DepthRasterizer:
    """Renders a triangle mesh plus up to ``max_planes`` analytic rectangles into (H, W) images.

    Inputs live in fields the caller (or another kernel) writes; ``render_fields()`` renders what
    they hold, ``render(...)`` copies numpy inputs in first and returns numpy images::

        rast = DepthRasterizer(640, 480, max_vertices=20000, max_faces=40000)
        rast.set_intrinsics(525.0, 525.0, 319.5, 239.5)
        rast.set_planes([PlaneRect((0, 0.9, 3), (3, 0, 0), (0, 0, 3))])
        img = rast.render(vertices_cam, faces, colors=rgb, face_labels=labels)
        img["depth"], img["color"], img["label"], img["tri_id"], img["bary"]

    Capacities are fixed at construction; counts are 0-D fields, so a mesh of any size up to
    the capacity renders with the same compiled kernel.
    """

    def __init__(self, width: int, height: int, max_vertices: int, max_faces: int, max_planes: int = 4):
        require_init()
        if width < 1 or height < 1 or max_vertices < 1 or max_faces < 1 or max_planes < 1:
            raise ValueError("DepthRasterizer: sizes and capacities must be positive")
        self.width, self.height = int(width), int(height)
        self.max_vertices, self.max_faces, self.max_planes = int(max_vertices), int(max_faces), int(max_planes)
        H, W, NV, NF, NP = self.height, self.width, self.max_vertices, self.max_faces, self.max_planes

        # ---- runtime parameters (0-D fields: read at every launch, never frozen) ----
        self.intrinsics = ti.Vector.field(4, ti.f32, shape=())   # (fx, fy, cx, cy), pixels
        self.near = ti.field(ti.f32, shape=())                   # near plane, metres
        self.ambient = ti.field(ti.f32, shape=())                # ambient share of the shading, [0, 1]
        self.num_vertices = ti.field(ti.i32, shape=())           # live vertex count
        self.num_faces = ti.field(ti.i32, shape=())              # live face count
        self.num_planes = ti.field(ti.i32, shape=())             # live rectangle count
        self.has_normals = ti.field(ti.i32, shape=())            # 1: shade with vertex_normal

        # ---- mesh inputs: dense, capacity-sized; rows [0, num_*) are live ----
        self.vertices = ti.Vector.field(3, ti.f32, shape=NV)        # (NV, 3) camera frame, metres
        self.vertex_color = ti.Vector.field(3, ti.f32, shape=NV)    # (NV, 3) RGB albedo in [0, 1]
        self.vertex_normal = ti.Vector.field(3, ti.f32, shape=NV)   # (NV, 3) camera frame, unit (optional)
        self.faces = ti.Vector.field(3, ti.i32, shape=NF)           # (NF, 3) vertex ids
        self.face_label = ti.field(ti.i32, shape=NF)                # (NF,) 1 person, 2 clothing, 3 object, 0 none

        # ---- analytic rectangles (see PlaneRect) ----
        self.plane_center = ti.Vector.field(3, ti.f32, shape=NP)    # (NP, 3) metres
        self.plane_half_u = ti.Vector.field(3, ti.f32, shape=NP)    # (NP, 3) metres
        self.plane_half_v = ti.Vector.field(3, ti.f32, shape=NP)    # (NP, 3) metres
        self.plane_color = ti.Vector.field(3, ti.f32, shape=NP)     # (NP, 3) RGB in [0, 1]
        self.plane_label = ti.field(ti.i32, shape=NP)               # (NP,)

        # ---- scratch ----
        self.screen = ti.Vector.field(2, ti.f32, shape=NV)          # (NV, 2) projected (u, v), pixels
        self.zbuf = ti.field(ti.i64, shape=(H, W))                  # (H, W) (z bits << 32 | triangle id)
        self.big_list = ti.field(ti.i32, shape=NF)                  # (NF,) queued big triangles
        self.big_count = ti.field(ti.i32, shape=())                 # live length of big_list

        # ---- outputs, (H, W) ----
        self.depth = ti.field(ti.f32, shape=(H, W))                 # z, metres; 0 where nothing is hit
        self.normal = ti.Vector.field(3, ti.f32, shape=(H, W))      # unit, camera frame, facing the camera; 0 on a miss
        self.color = ti.Vector.field(3, ti.u8, shape=(H, W))        # shaded RGB, 0..255; 0 on a miss
        self.label = ti.field(ti.u8, shape=(H, W))                  # LABEL_*; 0 on a miss
        self.tri_id = ti.field(ti.i32, shape=(H, W))                # hit triangle, −1 none (also on rectangles)
        self.bary = ti.Vector.field(3, ti.f32, shape=(H, W))        # barycentrics of faces[tri_id]'s vertices; 0 off mesh
        self.plane_id = ti.field(ti.i32, shape=(H, W))              # hit rectangle, −1 none

        self.near[None] = DEFAULT_NEAR_M
        self.ambient[None] = DEFAULT_AMBIENT
        self.vertex_color.fill(ti.Vector(DEFAULT_VERTEX_COLOR))
        self.face_label.fill(LABEL_PERSON)
        self.plane_label.fill(LABEL_BACKGROUND)
        # a 60° horizontal field of view until set_intrinsics is called
        f = 0.5 * W / np.tan(np.radians(30.0))
        self.set_intrinsics(f, f, 0.5 * (W - 1), 0.5 * (H - 1))

    # ---- parameters ------------------------------------------------------------------------
    def set_intrinsics(self, fx: float, fy: float, cx: float, cy: float) -> None:
        """Pinhole intrinsics, pixels (pixel centres at integer coordinates)."""
        if not (fx > 0 and fy > 0):
            raise ValueError(f"set_intrinsics: fx, fy must be positive, got {fx}, {fy}")
        self.intrinsics[None] = ti.Vector([float(fx), float(fy), float(cx), float(cy)])

    def set_near(self, near: float) -> None:
        """Triangles with a vertex nearer than ``near`` (metres) are dropped; rectangles hit nearer are ignored."""
        if not near > 0:
            raise ValueError(f"set_near: near must be positive, got {near}")
        self.near[None] = float(near)

    def set_ambient(self, ambient: float) -> None:
        """Share of the albedo that does not depend on the incidence angle, in [0, 1]."""
        if not 0.0 <= ambient <= 1.0:
            raise ValueError(f"set_ambient: ambient must be in [0, 1], got {ambient}")
        self.ambient[None] = float(ambient)

    # ---- inputs from numpy -----------------------------------------------------------------
    @ti.kernel
    def _kernel_set_vertices(self, pos: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        self.num_vertices[None] = pos.shape[0]
        for i in range(pos.shape[0]):
            self.vertices[i] = ti.Vector([pos[i, 0], pos[i, 1], pos[i, 2]])

    @ti.kernel
    def _kernel_set_vertex_normals(self, nrm: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        for i in range(nrm.shape[0]):
            self.vertex_normal[i] = ti.Vector([nrm[i, 0], nrm[i, 1], nrm[i, 2]])

    @ti.kernel
    def _kernel_set_vertex_colors(self, col: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        for i in range(col.shape[0]):
            self.vertex_color[i] = ti.Vector([col[i, 0], col[i, 1], col[i, 2]])

    @ti.kernel
    def _kernel_set_faces(self, tri: ti.types.ndarray(dtype=ti.i32, ndim=2)):
        self.num_faces[None] = tri.shape[0]
        for i in range(tri.shape[0]):
            self.faces[i] = ti.Vector([tri[i, 0], tri[i, 1], tri[i, 2]])

    @ti.kernel
    def _kernel_set_face_labels(self, lab: ti.types.ndarray(dtype=ti.i32, ndim=1)):
        for i in range(lab.shape[0]):
            self.face_label[i] = lab[i]

    def set_mesh(self, vertices=None, faces=None, colors=None, normals=None, face_labels=None) -> None:
        """Copy numpy mesh inputs into the fields; an argument left None keeps what the field holds.

        vertices (N, 3) metres, camera frame; normals (N, 3) per-vertex shading normals, given
        with the vertices of the same frame (passing vertices without normals switches vertex
        normals off); colors (N, 3) RGB in [0, 1]; faces (F, 3) int vertex ids; face_labels
        (F,) or a scalar label for all faces. Faces must index live vertices.
        """
        if vertices is not None:
            v = np.ascontiguousarray(vertices, dtype=np.float32).reshape(-1, 3)
            if v.shape[0] > self.max_vertices:
                raise ValueError(f"set_mesh: {v.shape[0]} vertices exceed the capacity {self.max_vertices}")
            if not np.all(np.isfinite(v)):
                raise ValueError("set_mesh: vertices hold NaN or infinite values")
            if v.shape[0]:
                self._kernel_set_vertices(v)
            else:
                self.num_vertices[None] = 0
            if normals is not None:
                n = np.ascontiguousarray(normals, dtype=np.float32).reshape(-1, 3)
                if n.shape[0] != v.shape[0]:
                    raise ValueError(f"set_mesh: {n.shape[0]} normals for {v.shape[0]} vertices")
                if n.shape[0]:
                    self._kernel_set_vertex_normals(n)
            self.has_normals[None] = int(normals is not None)
            self._nv = v.shape[0]
        elif normals is not None:
            raise ValueError("set_mesh: normals are given with the vertices of the same frame")
        if colors is not None:
            c = np.ascontiguousarray(colors, dtype=np.float32).reshape(-1, 3)
            if c.shape[0] > self.max_vertices:
                raise ValueError(f"set_mesh: {c.shape[0]} colours exceed the capacity {self.max_vertices}")
            if c.shape[0]:
                self._kernel_set_vertex_colors(c)
        if faces is not None:
            f = np.ascontiguousarray(faces, dtype=np.int32).reshape(-1, 3)
            if f.shape[0] > self.max_faces:
                raise ValueError(f"set_mesh: {f.shape[0]} faces exceed the capacity {self.max_faces}")
            nv = getattr(self, "_nv", None)
            if f.size and (f.min() < 0 or (nv is not None and f.max() >= nv)):
                raise ValueError(f"set_mesh: face indices must lie in [0, {nv})")
            if f.shape[0]:
                self._kernel_set_faces(f)
            else:
                self.num_faces[None] = 0
            self._nf = f.shape[0]
        if face_labels is not None:
            nf = getattr(self, "_nf", self.max_faces)
            lab = np.asarray(face_labels, dtype=np.int32)
            lab = np.full(nf, int(lab), np.int32) if lab.ndim == 0 else np.ascontiguousarray(lab.reshape(-1))
            if lab.shape[0] > self.max_faces:
                raise ValueError(f"set_mesh: {lab.shape[0]} labels exceed the capacity {self.max_faces}")
            if lab.shape[0]:
                self._kernel_set_face_labels(lab)

    def set_planes(self, planes: Sequence[PlaneRect]) -> None:
        """Replace the analytic rectangles (at most ``max_planes``; an empty list removes them)."""
        planes = list(planes)
        if len(planes) > self.max_planes:
            raise ValueError(f"set_planes: {len(planes)} rectangles exceed the capacity {self.max_planes}")
        arr = {k: np.zeros((self.max_planes, 3), np.float32) for k in ("center", "half_u", "half_v", "color")}
        lab = np.full(self.max_planes, LABEL_BACKGROUND, np.int32)
        for i, p in enumerate(planes):
            for k in arr:
                arr[k][i] = np.asarray(getattr(p, k), dtype=np.float32).reshape(3)
            lab[i] = int(p.label)
            if np.linalg.norm(np.cross(arr["half_u"][i], arr["half_v"][i])) <= 0:
                raise ValueError(f"set_planes: rectangle {i} has parallel or zero half axes")
        self.plane_center.from_numpy(arr["center"])
        self.plane_half_u.from_numpy(arr["half_u"])
        self.plane_half_v.from_numpy(arr["half_v"])
        self.plane_color.from_numpy(arr["color"])
        self.plane_label.from_numpy(lab)
        self.num_planes[None] = len(planes)

    def from_numpy(self, inputs: dict) -> None:
        """Set inputs from a dict with any of: vertices, faces, colors, normals, face_labels,
        planes (list of PlaneRect), intrinsics (fx, fy, cx, cy), near, ambient."""
        unknown = set(inputs) - {"vertices", "faces", "colors", "normals", "face_labels", "planes",
                                 "intrinsics", "near", "ambient"}
        if unknown:
            raise KeyError(f"DepthRasterizer.from_numpy: unknown keys {sorted(unknown)}")
        if inputs.get("intrinsics") is not None:
            self.set_intrinsics(*inputs["intrinsics"])
        if inputs.get("near") is not None:
            self.set_near(inputs["near"])
        if inputs.get("ambient") is not None:
            self.set_ambient(inputs["ambient"])
        if inputs.get("planes") is not None:
            self.set_planes(inputs["planes"])
        self.set_mesh(inputs.get("vertices"), inputs.get("faces"), inputs.get("colors"),
                      inputs.get("normals"), inputs.get("face_labels"))

    # ---- rendering -------------------------------------------------------------------------
    @ti.func
    def _func_cover(self, f, x, y, s0, s1, s2, i0, i1, i2, sgn, n, nd0, fx, fy, cx, cy):
        """Depth-test pixel centre (x, y) against triangle f; atomic-min its key into the z-buffer."""
        p = ti.Vector([ti.cast(x, ti.f32), ti.cast(y, ti.f32)])
        e0 = sgn * _func_edge(i1, i2, s1, s2, p)
        e1 = sgn * _func_edge(i2, i0, s2, s0, p)
        e2 = sgn * _func_edge(i0, i1, s0, s1, p)
        if e0 >= 0.0 and e1 >= 0.0 and e2 >= 0.0:
            d = ti.Vector([(p[0] - cx) / fx, (p[1] - cy) / fy, 1.0])
            den = n.dot(d)
            if den != 0.0:
                z = nd0 / den
                if z > 0.0:
                    key = (ti.cast(ti.bit_cast(z, ti.i32), ti.i64) << 32) | ti.cast(f, ti.i64)
                    ti.atomic_min(self.zbuf[y, x], key)

    @ti.func
    def _func_setup(self, f):
        """Per-triangle set-up: vertex ids, screen positions, clipped box, orientation, plane (n, n·p0)."""
        ids = self.faces[f]
        i0, i1, i2 = ids[0], ids[1], ids[2]
        p0, p1, p2 = self.vertices[i0], self.vertices[i1], self.vertices[i2]
        s0, s1, s2 = self.screen[i0], self.screen[i1], self.screen[i2]
        near = self.near[None]
        # clamp in float first: a float beyond the i32 range has no defined conversion
        x0 = ti.cast(ti.ceil(ti.max(ti.min(s0[0], s1[0], s2[0]), 0.0)), ti.i32)
        x1 = ti.cast(ti.floor(ti.min(ti.max(s0[0], s1[0], s2[0]), self.width - 1.0)), ti.i32)
        y0 = ti.cast(ti.ceil(ti.max(ti.min(s0[1], s1[1], s2[1]), 0.0)), ti.i32)
        y1 = ti.cast(ti.floor(ti.min(ti.max(s0[1], s1[1], s2[1]), self.height - 1.0)), ti.i32)
        area = _func_orient(s0, s1, s2)
        ok = p0[2] >= near and p1[2] >= near and p2[2] >= near and area != 0.0
        if not ok:
            x1 = x0 - 1   # empty box
        sgn = 1.0
        if area < 0.0:
            sgn = -1.0
        n = (p1 - p0).cross(p2 - p0)
        return i0, i1, i2, s0, s1, s2, x0, x1, y0, y1, sgn, n, n.dot(p0)

    @ti.kernel
    def _kernel_render(self):
        intr = self.intrinsics[None]
        fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
        near = self.near[None]
        # 1. project every live vertex once
        for i in range(self.num_vertices[None]):
            p = self.vertices[i]
            zc = ti.max(p[2], 1e-12)   # vertices behind the near plane cull their triangles below
            self.screen[i] = ti.Vector([fx * p[0] / zc + cx, fy * p[1] / zc + cy])
        # 2. clear
        for v, u in self.zbuf:
            self.zbuf[v, u] = (ti.i64(0x7F800000) << 32) | 0x7FFFFFFF
        self.big_count[None] = 0
        # 3. small triangles, one thread each; big ones are queued
        for f in range(self.num_faces[None]):
            i0, i1, i2, s0, s1, s2, x0, x1, y0, y1, sgn, n, nd0 = self._func_setup(f)
            if x0 <= x1 and y0 <= y1:
                if (x1 - x0 + 1) * (y1 - y0 + 1) > BIG_TRIANGLE_PIXELS:
                    self.big_list[ti.atomic_add(self.big_count[None], 1)] = f
                else:
                    for y in range(y0, y1 + 1):
                        for x in range(x0, x1 + 1):
                            self._func_cover(f, x, y, s0, s1, s2, i0, i1, i2, sgn, n, nd0, fx, fy, cx, cy)
        # 4. big triangles: BIG_TRIANGLE_SPLIT threads each, interleaved over the box
        for k in range(self.big_count[None] * BIG_TRIANGLE_SPLIT):
            f = self.big_list[k // BIG_TRIANGLE_SPLIT]
            part = k % BIG_TRIANGLE_SPLIT
            i0, i1, i2, s0, s1, s2, x0, x1, y0, y1, sgn, n, nd0 = self._func_setup(f)
            y = y0 + part // BIG_TRIANGLE_TILE
            while y <= y1:
                x = x0 + part % BIG_TRIANGLE_TILE
                while x <= x1:
                    self._func_cover(f, x, y, s0, s1, s2, i0, i1, i2, sgn, n, nd0, fx, fy, cx, cy)
                    x += BIG_TRIANGLE_TILE
                y += BIG_TRIANGLE_TILE
        # 5. resolve: exact intersection of the winner, the rectangles, shading
        ambient = self.ambient[None]
        for v, u in self.depth:
            d = ti.Vector([(ti.cast(u, ti.f32) - cx) / fx, (ti.cast(v, ti.f32) - cy) / fy, 1.0])
            dn = d.normalized()
            best = ti.math.inf
            tri = -1
            plane = -1
            bary = ti.Vector([0.0, 0.0, 0.0])
            nrm = ti.Vector([0.0, 0.0, 0.0])
            albedo = ti.Vector([0.0, 0.0, 0.0])
            shade_n = ti.Vector([0.0, 0.0, 0.0])
            lab = 0
            key = self.zbuf[v, u]
            f = ti.cast(key & 0x7FFFFFFF, ti.i32)
            if f != 0x7FFFFFFF:
                ids = self.faces[f]
                p0, p1, p2 = self.vertices[ids[0]], self.vertices[ids[1]], self.vertices[ids[2]]
                t, b1, b2 = _func_ray_triangle(d, p0, p1, p2)
                if t > 0.0:
                    best = t
                    tri = f
                    bary = ti.Vector([1.0 - b1 - b2, b1, b2])
                    nrm = (p1 - p0).cross(p2 - p0).normalized()
                    if nrm.dot(d) > 0.0:
                        nrm = -nrm
                    shade_n = nrm
                    if self.has_normals[None] != 0:
                        sn = (bary[0] * self.vertex_normal[ids[0]] + bary[1] * self.vertex_normal[ids[1]]
                              + bary[2] * self.vertex_normal[ids[2]])
                        if sn.norm_sqr() > 0.0:
                            shade_n = sn.normalized()
                            if shade_n.dot(d) > 0.0:
                                shade_n = -shade_n
                    albedo = (bary[0] * self.vertex_color[ids[0]] + bary[1] * self.vertex_color[ids[1]]
                              + bary[2] * self.vertex_color[ids[2]])
                    lab = self.face_label[f]
            for k in range(self.num_planes[None]):
                c = self.plane_center[k]
                hu = self.plane_half_u[k]
                hv = self.plane_half_v[k]
                pn = hu.cross(hv)
                den = pn.dot(d)
                if den != 0.0:
                    t = pn.dot(c) / den
                    if t > near and t < best:
                        q = t * d - c
                        a = q.dot(hu) / hu.norm_sqr()
                        b = q.dot(hv) / hv.norm_sqr()
                        if ti.abs(a) <= 1.0 and ti.abs(b) <= 1.0:
                            best = t
                            tri = -1
                            plane = k
                            bary = ti.Vector([0.0, 0.0, 0.0])
                            nrm = pn.normalized()
                            if den > 0.0:
                                nrm = -nrm
                            shade_n = nrm
                            albedo = self.plane_color[k]
                            lab = self.plane_label[k]
            if tri >= 0 or plane >= 0:
                self.depth[v, u] = best
                shade = ambient + (1.0 - ambient) * ti.max(0.0, -shade_n.dot(dn))
                rgb = ti.min(ti.max(albedo * shade * 255.0 + 0.5, 0.0), 255.0)
                self.color[v, u] = ti.cast(rgb, ti.u8)
            else:
                self.depth[v, u] = 0.0
                self.color[v, u] = ti.Vector([0, 0, 0], ti.u8)
            self.normal[v, u] = nrm
            self.label[v, u] = ti.cast(lab, ti.u8)
            self.tri_id[v, u] = tri
            self.plane_id[v, u] = plane
            self.bary[v, u] = bary

    def render_fields(self) -> None:
        """Render what the input fields hold into the output fields (one kernel launch, no host sync)."""
        self._kernel_render()

    def to_numpy(self, keys: Sequence[str] | None = None) -> dict:
        """Output images as numpy: depth (H, W) f32 m, normal (H, W, 3) f32, color (H, W, 3) u8,
        label (H, W) u8, tri_id (H, W) i32, bary (H, W, 3) f32, plane_id (H, W) i32 (``keys`` picks)."""
        keys = OUTPUT_KEYS if keys is None else tuple(keys)
        bad = [k for k in keys if k not in OUTPUT_KEYS]
        if bad:
            raise KeyError(f"DepthRasterizer.to_numpy: unknown outputs {bad}; known: {OUTPUT_KEYS}")
        return {k: getattr(self, k).to_numpy() for k in keys}

    @ti.kernel
    def _kernel_export_images(self, depth: ti.template(), depth_out: ti.types.ndarray(dtype=ti.f32, ndim=2),
                              color_out: ti.types.ndarray(dtype=ti.u8, ndim=3),
                              label_out: ti.types.ndarray(dtype=ti.u8, ndim=2)):
        for v, u in self.depth:
            depth_out[v, u] = depth[v, u]
            c = self.color[v, u]
            for k in ti.static(range(3)):
                color_out[v, u, k] = c[k]
            label_out[v, u] = self.label[v, u]

    @ti.kernel
    def _kernel_export_all(self, depth: ti.template(), depth_out: ti.types.ndarray(dtype=ti.f32, ndim=2),
                           color_out: ti.types.ndarray(dtype=ti.u8, ndim=3),
                           label_out: ti.types.ndarray(dtype=ti.u8, ndim=2),
                           tri_out: ti.types.ndarray(dtype=ti.i32, ndim=2),
                           bary_out: ti.types.ndarray(dtype=ti.f32, ndim=3)):
        for v, u in self.depth:
            depth_out[v, u] = depth[v, u]
            c = self.color[v, u]
            b = self.bary[v, u]
            for k in ti.static(range(3)):
                color_out[v, u, k] = c[k]
                bary_out[v, u, k] = b[k]
            label_out[v, u] = self.label[v, u]
            tri_out[v, u] = self.tri_id[v, u]

    def read_back(self, depth=None, ground_truth: bool = False, out: dict | None = None) -> dict:
        """This frame's images for a generator, copied to numpy in one launch.

        Returns {"depth" (H, W) f32, "color" (H, W, 3) u8, "label" (H, W) u8} and, with
        ``ground_truth``, also "tri_id" (H, W) i32 and "bary" (H, W, 3) f32. ``depth`` picks the
        (H, W) f32 field exported as "depth" (e.g. ``DepthNoise.depth``; default the clean
        ``self.depth``). ``out``, a dict returned by an earlier call, is written in place instead
        of allocating new arrays. Why: Taichi copies a host array both ways around a CUDA launch
        and every field's ``to_numpy`` is a launch of its own; one launch into reused arrays took
        half the time of three ``to_numpy`` calls on an H200 (benchmarks/bench_synth_raster.py).
        """
        H, W = self.height, self.width
        want = {"depth": ((H, W), np.float32), "color": ((H, W, 3), np.uint8), "label": ((H, W), np.uint8)}
        if ground_truth:
            want.update(tri_id=((H, W), np.int32), bary=((H, W, 3), np.float32))
        if out is None:
            out = {}
        for k, (shape, dtype) in want.items():
            a = out.get(k)
            if a is None or a.shape != shape or a.dtype != dtype or not a.flags.c_contiguous:
                out[k] = np.empty(shape, dtype)
        src = self.depth if depth is None else depth
        if tuple(src.shape) != (H, W):
            raise ValueError(f"read_back: depth field is {tuple(src.shape)}, expected {(H, W)}")
        if ground_truth:
            self._kernel_export_all(src, out["depth"], out["color"], out["label"], out["tri_id"], out["bary"])
        else:
            self._kernel_export_images(src, out["depth"], out["color"], out["label"])
        return out

    def render(self, vertices=None, faces=None, colors=None, normals=None, face_labels=None,
               planes: Sequence[PlaneRect] | None = None, intrinsics=None,
               keys: Sequence[str] | None = None) -> dict:
        """Set the given inputs (see ``set_mesh``; None keeps the current one), render, return ``to_numpy(keys)``."""
        self.from_numpy(dict(vertices=vertices, faces=faces, colors=colors, normals=normals,
                             face_labels=face_labels, planes=planes, intrinsics=intrinsics))
        self.render_fields()
        return self.to_numpy(keys)
