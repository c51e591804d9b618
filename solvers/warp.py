"""The warp of surfels by the deformation graph (dual-quaternion blending) and its inverse.

Forward warp (thesis eq. 15). A surfel at v_ref with nodes k ∈ N(v) (4 slots) and weights w_k:

    W(v) = normalise(Σ_k s_k w_k q̂_k),   v_live = W(v) v_ref,   n_live = R(W(v)) n_ref,

s_k = ±1 the antipodal fix of ``dualquat.ti_dq_blend4`` (the pivot is the slot of largest
weight). Skinning weights (``surfel_node_weights``) are w_k = exp(−‖x − g_k‖² / (2 r_node²))
normalised over the valid slots.

Inverse warp of appended surfels. A candidate surfel is born in the live frame at x, and its
reference position must satisfy W(v_ref) v_ref = x, where W(v_ref) is blended with reference-frame
weights. That is implicit; like SurfelWarp we take the blend at the live point instead:

1. its nodes are the nearest *live* nodes g̃_k = q̂_k g_k (``warp_nodes``), found in the live
   frame by the caller;
2. the weights are w̃_k = exp(−‖x − g̃_k‖² / (2 r_node²)), normalised (``surfel_node_weights`` on
   the live node positions);
3. W̃ = normalise(Σ s_k w̃_k q̂_k) and v_ref = W̃⁻¹ x, n_ref = R(W̃)ᵀ n_live.

``inverse_warp_live_weights`` does 2–3 in one launch; ``inverse_warp`` does 3 with weights given.
With the weights of the forward warp, the inverse is exact (float32 rounding, ~1e-6 m). With
live-frame weights it is exact where the neighbourhood moves rigidly (a rigid motion keeps every
distance ‖x − g̃_k‖ = ‖v − g_k‖, so w̃ = w); where it bends, the error is of second order in the
deformation gradient across a node radius (tests/test_dualquat.py states the bound it checks).
The caller then recomputes the appended surfel's neighbours and weights in the reference frame.

Fields (all 1-D, any length, any layout; SoA is the fast one for per-surfel data):

- positions: ``ti.Vector.field(3, f32)`` metres, or a 4-float record ``(x, y, z, c)``
  (position + confidence); normals: ``ti.Vector.field(3, f32)`` unit, or ``(nx, ny, nz, r)``
  (normal + radius). Only xyz are transformed. An output record of 4 floats takes its 4th float
  from the input record when that has 4, else keeps its own;
- node index: ``ti.Vector.field(4, i32)``, node ids into the node fields, −1 padding (weight 0);
- node weight: ``ti.Vector.field(4, f32)``, unitless; sums need not be 1 (blending normalises);
- node DQs: ``ti.Vector.field(8, f32)``, unit DQs in the ``dualquat`` layout (real wxyz, dual wxyz);
- node positions: ``ti.Vector.field(3, f32)`` (or 4-float records), metres.

Every kernel works on rows ``start .. start+count-1`` of its per-row fields (other rows are not
read or written) in one launch, with the loop over the field's static length and a guard: a
runtime range bound would add a serial task (another GPU launch) to every call.
"""


import dataclasses
import math

import numpy as np
import taichi as ti

from tifusion.fields.oriented import fast_kernel

from .dualquat import (ti_dq_blend4, ti_dq_conj, ti_dq_identity, ti_dq_transform_normal,
                       ti_dq_transform_point, np_dq_blend, np_dq_conj, np_dq_transform_normal,
                       np_dq_transform_point)

# Slots per surfel: fixed by the method (4 nearest nodes), a compile-time size.
K_NODES = 4


@dataclasses.dataclass
class WarpOptions:
    """Options of the skinning weights (kernel arguments: changing them needs no recompile)."""

    node_radius: float = 0.025
    """Metres. r_node of w_k = exp(−‖x − g_k‖² / (2 r_node²)) (SurfelWarp's 2.5 cm)."""

    def validate(self) -> "WarpOptions":
        """Raise ValueError on an out-of-range option; return self."""
        if not (self.node_radius > 0.0 and math.isfinite(self.node_radius)):
            raise ValueError(f"WarpOptions.node_radius must be finite and > 0, not {self.node_radius}")
        return self


# ---------------------------------------------------------------------------- device helpers


@ti.func
def _func_xyz(v):
    """The first three components of a 3- or 4-float record."""
    return ti.Vector([v[0], v[1], v[2]])


@ti.func
def _func_store(out: ti.template(), src: ti.template(), i, xyz):
    """out[i] ← xyz; a 4-float out keeps a 4th float (src[i]'s when src has 4, else its own)."""
    if ti.static(out.n == 4):
        extra = out[i][3]
        if ti.static(src.n == 4):
            extra = src[i][3]
        out[i] = ti.Vector([xyz[0], xyz[1], xyz[2], extra])
    else:
        out[i] = xyz


@ti.func
def _func_node_dq(node_dq: ti.template(), j):
    """node_dq[j], or the identity for padding (j < 0)."""
    q = ti_dq_identity()
    if j >= 0:
        q = node_dq[j]
    return q


@ti.func
def _func_blend(node_dq: ti.template(), idx, w):
    """Blended unit DQ of the 4 slots (idx (4,) i32, w (4,) f32); padding slots weigh 0."""
    wm = ti.Vector([ti.select(idx[k] >= 0, w[k], 0.0) for k in ti.static(range(K_NODES))])
    return ti_dq_blend4(_func_node_dq(node_dq, idx[0]), _func_node_dq(node_dq, idx[1]),
                        _func_node_dq(node_dq, idx[2]), _func_node_dq(node_dq, idx[3]), wm)


@ti.func
def _func_weights(x, idx, node_position: ti.template(), inv_two_r2):
    """Normalised Gaussian weights (4,) of point x to the slots' nodes; 0 for padding.

    Evaluated as exp(−(d_k² − d_min²) / (2 r²)): the same after normalisation, but a point many
    radii from its nodes gets finite weights (its nearest node ~1) instead of 0/0 from underflow.
    """
    d2 = ti.Vector([0.0] * K_NODES)
    d2min = ti.math.inf
    for k in ti.static(range(K_NODES)):
        if idx[k] >= 0:
            diff = x - _func_xyz(node_position[idx[k]])
            d2[k] = diff.dot(diff)
            d2min = ti.min(d2min, d2[k])
    w = ti.Vector([0.0] * K_NODES)
    for k in ti.static(range(K_NODES)):
        if idx[k] >= 0:
            w[k] = ti.exp(-(d2[k] - d2min) * inv_two_r2)
    total = w.sum()
    if total > 0.0:
        w /= total
    return w


# ---------------------------------------------------------------------------- kernels


@fast_kernel
@ti.kernel
def _kernel_warp_surfels(start: ti.i32, count: ti.i32, ref_position: ti.template(), ref_normal: ti.template(),
                         node_index: ti.template(), node_weight: ti.template(), node_dq: ti.template(),
                         live_position: ti.template(), live_normal: ti.template()):
    """Rows start..start+count−1: v_live = W(v) v_ref, n_live = R(W(v)) n_ref."""
    for i in range(ref_position.shape[0]):
        if start <= i and i < start + count:
            q = _func_blend(node_dq, node_index[i], node_weight[i])
            _func_store(live_position, ref_position, i, ti_dq_transform_point(q, _func_xyz(ref_position[i])))
            _func_store(live_normal, ref_normal, i, ti_dq_transform_normal(q, _func_xyz(ref_normal[i])))


@fast_kernel
@ti.kernel
def _kernel_warp_counted(ref_position: ti.template(), ref_normal: ti.template(), node_index: ti.template(),
                         node_weight: ti.template(), node_dq: ti.template(), live_position: ti.template(),
                         live_normal: ti.template(), surfel_count: ti.template(), node_position: ti.template(),
                         node_live_position: ti.template(), node_count: ti.template()):
    """Surfels [0, surfel_count) and nodes [0, node_count) warped, the counts read on the device."""
    ti_warp_counted(ref_position, ref_normal, node_index, node_weight, node_dq, live_position, live_normal,
                    surfel_count, node_position, node_live_position, node_count)


@ti.func
def ti_warp_counted(ref_position: ti.template(), ref_normal: ti.template(), node_index: ti.template(),
                    node_weight: ti.template(), node_dq: ti.template(), live_position: ti.template(),
                    live_normal: ti.template(), surfel_count: ti.template(), node_position: ti.template(),
                    node_live_position: ti.template(), node_count: ti.template()):
    """``warp_counted`` for a caller's kernel, called at its top level (two top-level loops)."""
    for i in range(ref_position.shape[0]):
        if i < surfel_count[None]:
            q = _func_blend(node_dq, node_index[i], node_weight[i])
            _func_store(live_position, ref_position, i, ti_dq_transform_point(q, _func_xyz(ref_position[i])))
            _func_store(live_normal, ref_normal, i, ti_dq_transform_normal(q, _func_xyz(ref_normal[i])))
    for k in range(node_position.shape[0]):
        if k < node_count[None]:
            _func_store(node_live_position, node_position, k,
                        ti_dq_transform_point(node_dq[k], _func_xyz(node_position[k])))


@fast_kernel
@ti.kernel
def _kernel_node_weights(start: ti.i32, count: ti.i32, points: ti.template(), node_index: ti.template(),
                         node_position: ti.template(), inv_two_r2: ti.f32, node_weight: ti.template()):
    """Rows start..start+count−1: node_weight[i] = normalised Gaussian weights to the slots' nodes."""
    for i in range(points.shape[0]):
        if start <= i and i < start + count:
            node_weight[i] = _func_weights(_func_xyz(points[i]), node_index[i], node_position, inv_two_r2)


@fast_kernel
@ti.kernel
def _kernel_warp_nodes(start: ti.i32, count: ti.i32, node_position: ti.template(), node_dq: ti.template(),
                       node_live_position: ti.template()):
    """Nodes start..start+count−1: g̃_k = q̂_k g_k."""
    for k in range(node_position.shape[0]):
        if start <= k and k < start + count:
            _func_store(node_live_position, node_position, k,
                        ti_dq_transform_point(node_dq[k], _func_xyz(node_position[k])))


@fast_kernel
@ti.kernel
def _kernel_inverse_warp(start: ti.i32, count: ti.i32, live_position: ti.template(), live_normal: ti.template(),
                         node_index: ti.template(), node_weight: ti.template(), node_dq: ti.template(),
                         ref_position: ti.template(), ref_normal: ti.template()):
    """Rows start..start+count−1: v_ref = W̃⁻¹ x, n_ref = R(W̃)ᵀ n with the given weights."""
    for i in range(live_position.shape[0]):
        if start <= i and i < start + count:
            qi = ti_dq_conj(_func_blend(node_dq, node_index[i], node_weight[i]))
            _func_store(ref_position, live_position, i, ti_dq_transform_point(qi, _func_xyz(live_position[i])))
            _func_store(ref_normal, live_normal, i, ti_dq_transform_normal(qi, _func_xyz(live_normal[i])))


@fast_kernel
@ti.kernel
def _kernel_inverse_warp_live_weights(start: ti.i32, count: ti.i32, live_position: ti.template(),
                                      live_normal: ti.template(), node_index: ti.template(),
                                      node_live_position: ti.template(), inv_two_r2: ti.f32,
                                      node_dq: ti.template(), ref_position: ti.template(),
                                      ref_normal: ti.template()):
    """Rows start..start+count−1: weights from the live node positions, then the inverse warp."""
    for i in range(live_position.shape[0]):
        if start <= i and i < start + count:
            x = _func_xyz(live_position[i])
            idx = node_index[i]
            w = _func_weights(x, idx, node_live_position, inv_two_r2)
            qi = ti_dq_conj(_func_blend(node_dq, idx, w))
            _func_store(ref_position, live_position, i, ti_dq_transform_point(qi, x))
            _func_store(ref_normal, live_normal, i, ti_dq_transform_normal(qi, _func_xyz(live_normal[i])))


# ---------------------------------------------------------------------------- Python entry points


def _rows(start, count, *fields):
    """Validated (start, count); count None means up to the end of the shortest field."""
    n = min(int(f.shape[0]) for f in fields)
    start = int(start)
    count = n - start if count is None else int(count)
    if start < 0 or count < 0 or start + count > n:
        raise ValueError(f"rows [{start}, {start + count}) do not fit fields of length {n}")
    return start, count


def _inv_two_r2(options):
    opts = (options or WarpOptions()).validate()
    return 1.0 / (2.0 * opts.node_radius ** 2)


def warp_counted(ref_position, ref_normal, node_index, node_weight, node_dq, live_position, live_normal,
                 surfel_count, node_position, node_live_position, node_count) -> None:
    """``warp_surfels`` and ``warp_nodes`` of every live surfel and node in one launch, with the
    live counts given as 0-D i32 fields (read on the device: no host read)."""
    _kernel_warp_counted(ref_position, ref_normal, node_index, node_weight, node_dq, live_position, live_normal,
                         surfel_count, node_position, node_live_position, node_count)


@fast_kernel
@ti.kernel
def _kernel_warp_nodes_counted(node_position: ti.template(), node_dq: ti.template(),
                               node_live_position: ti.template(), node_count: ti.template()):
    for k in range(node_position.shape[0]):
        if k < node_count[None]:
            _func_store(node_live_position, node_position, k,
                        ti_dq_transform_point(node_dq[k], _func_xyz(node_position[k])))


def warp_nodes_counted(node_position, node_dq, node_live_position, node_count) -> None:
    """``warp_nodes`` of nodes [0, node_count) with the count a 0-D i32 field (no host read)."""
    _kernel_warp_nodes_counted(node_position, node_dq, node_live_position, node_count)


def warp_surfels(ref_position, ref_normal, node_index, node_weight, node_dq, live_position, live_normal,
                 start: int = 0, count: int | None = None) -> None:
    """Warp surfel rows [start, start+count) into the live frame (one launch).

    ``ref_position``/``ref_normal`` → ``live_position``/``live_normal`` (see the module docstring
    for field types); ``node_index``/``node_weight`` per surfel, ``node_dq`` per node. ``count``
    None: to the end of the per-surfel fields.
    """
    start, count = _rows(start, count, ref_position, ref_normal, node_index, node_weight, live_position,
                         live_normal)
    _kernel_warp_surfels(start, count, ref_position, ref_normal, node_index, node_weight, node_dq,
                         live_position, live_normal)


def surfel_node_weights(points, node_index, node_position, node_weight, start: int = 0,
                        count: int | None = None, options: WarpOptions | None = None) -> None:
    """node_weight[i] ← normalised exp(−‖x_i − g_k‖² / (2 r_node²)) over the slots of node_index[i].

    ``points`` and ``node_position`` must be in the same frame: reference surfels with reference
    nodes (skinning), or live points with live nodes (``warp_nodes``) for the inverse warp.
    Padding slots get 0.
    """
    start, count = _rows(start, count, points, node_index, node_weight)
    _kernel_node_weights(start, count, points, node_index, node_position, _inv_two_r2(options), node_weight)


def warp_nodes(node_position, node_dq, node_live_position, start: int = 0, count: int | None = None) -> None:
    """node_live_position[k] ← q̂_k g_k for nodes [start, start+count) (one launch)."""
    start, count = _rows(start, count, node_position, node_dq, node_live_position)
    _kernel_warp_nodes(start, count, node_position, node_dq, node_live_position)


def inverse_warp(live_position, live_normal, node_index, node_weight, node_dq, ref_position, ref_normal,
                 start: int = 0, count: int | None = None) -> None:
    """Bring live rows [start, start+count) to the reference frame with the blend of the given weights."""
    start, count = _rows(start, count, live_position, live_normal, node_index, node_weight, ref_position,
                         ref_normal)
    _kernel_inverse_warp(start, count, live_position, live_normal, node_index, node_weight, node_dq,
                         ref_position, ref_normal)


def inverse_warp_live_weights(live_position, live_normal, node_index, node_live_position, node_dq,
                              ref_position, ref_normal, start: int = 0, count: int | None = None,
                              options: WarpOptions | None = None) -> None:
    """Inverse warp of live rows [start, start+count) with weights from the live node positions.

    ``node_index``: the rows' nodes found among ``node_live_position`` (the output of
    ``warp_nodes``). The weights are not stored: recompute them in the reference frame once the
    surfels are there (``surfel_node_weights`` with the reference node positions).
    """
    start, count = _rows(start, count, live_position, live_normal, node_index, ref_position, ref_normal)
    _kernel_inverse_warp_live_weights(start, count, live_position, live_normal, node_index, node_live_position,
                                      _inv_two_r2(options), node_dq, ref_position, ref_normal)


# ---------------------------------------------------------------------------- float64 numpy references


def _np_gather(node_dq, node_index, node_weight):
    """(n, 4, 8) slot DQs (identity for padding) and (n, 4) weights (0 for padding)."""
    idx = np.asarray(node_index)
    valid = idx >= 0
    dq = np.asarray(node_dq, dtype=np.float64)[np.where(valid, idx, 0)]
    dq[~valid] = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    w = np.where(valid, np.asarray(node_weight, dtype=np.float64), 0.0)
    return dq, w


def np_surfel_node_weights(points, node_index, node_position, node_radius=WarpOptions.node_radius):
    """Normalised Gaussian weights (n, 4), float64, of points (n, 3) to nodes (m, 3) by index (n, 4)."""
    idx = np.asarray(node_index)
    valid = idx >= 0
    g = np.asarray(node_position, dtype=np.float64)[np.where(valid, idx, 0)]
    d2 = np.sum((np.asarray(points, dtype=np.float64)[:, None, :] - g) ** 2, axis=-1)
    d2 = np.where(valid, d2, np.inf)
    w = np.where(valid, np.exp(-(d2 - d2.min(axis=1, keepdims=True)) / (2.0 * node_radius ** 2)), 0.0)
    s = w.sum(axis=1, keepdims=True)
    return np.where(s > 0, w / np.where(s > 0, s, 1.0), 0.0)


def np_blend_nodes(node_dq, node_index, node_weight):
    """Blended unit DQs (n, 8), float64, of surfels' slots (n, 4) and weights (n, 4)."""
    return np_dq_blend(*_np_gather(node_dq, node_index, node_weight))


def np_warp_surfels(ref_position, ref_normal, node_index, node_weight, node_dq):
    """(live positions (n, 3), live normals (n, 3)), float64: the reference of ``warp_surfels``."""
    q = np_blend_nodes(node_dq, node_index, node_weight)
    return np_dq_transform_point(q, ref_position), np_dq_transform_normal(q, ref_normal)


def np_warp_nodes(node_position, node_dq):
    """Live node positions (m, 3), float64."""
    return np_dq_transform_point(node_dq, node_position)


def np_inverse_warp(live_position, live_normal, node_index, node_weight, node_dq):
    """(reference positions, reference normals) (n, 3), float64: the reference of ``inverse_warp``."""
    qi = np_dq_conj(np_blend_nodes(node_dq, node_index, node_weight))
    return np_dq_transform_point(qi, live_position), np_dq_transform_normal(qi, live_normal)
