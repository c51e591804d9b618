"""Quaternion and unit-dual-quaternion math of the deformation graph: ``ti_*`` device functions,
each with a float64 numpy twin ``np_*``, all listed in ``TWINS`` for one generic test.

Layouts (used everywhere in tifusion):

- a quaternion is a 4-vector ``(w, x, y, z)``, scalar first (Hamilton product, ``i² = j² = k² =
  ijk = −1``); a unit quaternion q rotates a vector v as ``q (0, v) q*``;
- a dual quaternion (DQ) ``q̂ = r + ε d`` is one 8-vector ``(r_w, r_x, r_y, r_z, d_w, d_x, d_y,
  d_z)``: the real part r is the rotation, the dual part is ``d = ½ (0, t) r`` for a translation t,
  so that ``q̂ x = R(r) x + t`` (rotate first, then translate). A node field is a
  ``ti.Vector.field(8, ti.f32)``.

A *unit* DQ has ‖r‖ = 1 and r·d = 0; it represents the rigid transform (R, t) and so does −q̂
(the antipodal pair): blending fixes the sign per term (``ti_dq_blend4``).

Twist. The solver's 6-DoF twist ξ = (ω, v) (radians, metres; ω first) means the SE(3)
exponential: ``T(ξ) = exp(ξ^) = [exp([ω]×) | V(ω) v]`` with V(ω) = J_l(ω) the left Jacobian of
SO(3) (``geometry.ti_so3_left_jacobian``), i.e. a screw motion. Updates multiply on the left, in the
camera (world) frame: ``q̂ ← dq_from_twist(ξ) q̂``. To first order at ξ = 0 a point moves as
``d/dξ (T(ξ) y) = [−[y]× | I]`` for y the already transformed point (``ti_twist_point_jacobian``);
V(0) = I, so the simpler "rotate by exp([ω]×), translate by v" map (``ti_dq_from_qt(ti_quat_from_rotvec(ω), v)``)
has the same Jacobian at 0 and differs from the exponential only at second order.

Robustness: ``ti_quat_from_matrix`` uses Shepperd's method (the largest of w, x, y, z is solved
for first), so 180° rotations, where w → 0, lose no digits; the rotation-vector maps switch to
their series below ``geometry.SMALL_ANGLE`` (no 0/0 at ξ = 0).
"""


import numpy as np
import taichi as ti

from .geometry import SMALL_ANGLE, np_so3_left_jacobian, ti_so3_left_jacobian

# Below this ‖real part‖ a DQ has no rotation to speak of (a blend of weights that sum to 0, or an
# all-padding neighbourhood): normalisation returns the identity instead of dividing by ~0.
DQ_NORM_EPS = 1e-12


# ---------------------------------------------------------------------------- quaternions


@ti.func
def ti_quat_mul(a, b):
    """Hamilton product a b of quaternions (w, x, y, z): rotating by b, then by a."""
    return ti.Vector([a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
                      a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
                      a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
                      a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]])


@ti.func
def ti_quat_conj(q):
    """Conjugate q* = (w, −x, −y, −z); the inverse of a unit quaternion."""
    return ti.Vector([q[0], -q[1], -q[2], -q[3]])


@ti.func
def ti_quat_rotate(q, v):
    """R(q) v for a unit quaternion q and a vector v (3,): v + 2w (u × v) + 2 u × (u × v), u = q.xyz."""
    u = ti.Vector([q[1], q[2], q[3]])
    c = u.cross(v)
    return v + 2.0 * (q[0] * c + u.cross(c))


@ti.func
def ti_quat_to_matrix(q):
    """3×3 rotation matrix R(q) of a unit quaternion q (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ti.Matrix([[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
                      [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
                      [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)]])


@ti.func
def ti_quat_from_matrix(R):
    """Unit quaternion of a rotation matrix R (3×3), with w ≥ 0 (Shepperd's method).

    The component of largest magnitude among w, x, y, z is taken from the diagonal, the others
    from off-diagonal sums/differences divided by it, so no branch divides by a small number
    (a 180° rotation has w = 0 and is solved through x, y or z). The result is renormalised,
    which absorbs a slightly non-orthonormal float32 R.
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    q = ti.Vector([1.0, 0.0, 0.0, 0.0])
    if tr >= R[0, 0] and tr >= R[1, 1] and tr >= R[2, 2]:
        s = 2.0 * ti.sqrt(ti.max(1.0 + tr, 0.0))
        q = ti.Vector([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] >= R[1, 1] and R[0, 0] >= R[2, 2]:
        s = 2.0 * ti.sqrt(ti.max(1.0 + R[0, 0] - R[1, 1] - R[2, 2], 0.0))
        q = ti.Vector([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] >= R[2, 2]:
        s = 2.0 * ti.sqrt(ti.max(1.0 + R[1, 1] - R[0, 0] - R[2, 2], 0.0))
        q = ti.Vector([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * ti.sqrt(ti.max(1.0 + R[2, 2] - R[0, 0] - R[1, 1], 0.0))
        q = ti.Vector([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    if q[0] < 0.0:
        q = -q
    return q / q.norm()


@ti.func
def ti_quat_from_rotvec(omega):
    """Unit quaternion (cos(θ/2), sin(θ/2) ω/θ) of the axis-angle vector ω (3,), θ = ‖ω‖, radians."""
    t = omega.norm()
    c = 1.0
    s = 0.5  # sin(θ/2) / θ
    if t < SMALL_ANGLE:
        t2 = t * t
        c = 1.0 - t2 / 8.0 + t2 * t2 / 384.0
        s = 0.5 - t2 / 48.0 + t2 * t2 / 3840.0
    else:
        c = ti.cos(0.5 * t)
        s = ti.sin(0.5 * t) / t
    return ti.Vector([c, s * omega[0], s * omega[1], s * omega[2]])


# ---------------------------------------------------------------------------- dual quaternions


@ti.func
def ti_dq_real(dq):
    """Real (rotation) part r (4,) of a DQ (8,)."""
    return ti.Vector([dq[0], dq[1], dq[2], dq[3]])


@ti.func
def ti_dq_dual(dq):
    """Dual part d (4,) of a DQ (8,)."""
    return ti.Vector([dq[4], dq[5], dq[6], dq[7]])


@ti.func
def ti_dq_pack(r, d):
    """The DQ (8,) r + ε d from its real and dual quaternions (4,)."""
    return ti.Vector([r[0], r[1], r[2], r[3], d[0], d[1], d[2], d[3]])


@ti.func
def ti_dq_identity():
    """The identity transform (1, 0, 0, 0, 0, 0, 0, 0)."""
    return ti.Vector([1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])


@ti.func
def ti_dq_from_qt(q, t):
    """Unit DQ of "rotate by the unit quaternion q (4,), then translate by t (3,), metres"."""
    d = 0.5 * ti_quat_mul(ti.Vector([0.0, t[0], t[1], t[2]]), q)
    return ti_dq_pack(q, d)


@ti.func
def ti_dq_from_rt(R, t):
    """Unit DQ of the rigid transform x ↦ R x + t (R 3×3 rotation, t (3,) metres)."""
    return ti_dq_from_qt(ti_quat_from_matrix(R), t)


@ti.func
def ti_dq_translation(dq):
    """Translation t (3,) of a unit DQ: t = 2 d r*, vector part."""
    p = ti_quat_mul(ti_dq_dual(dq), ti_quat_conj(ti_dq_real(dq)))
    return 2.0 * ti.Vector([p[1], p[2], p[3]])


@ti.func
def ti_dq_rotation(dq):
    """Rotation matrix R (3×3) of a unit DQ."""
    return ti_quat_to_matrix(ti_dq_real(dq))


@ti.func
def ti_dq_to_rt(dq):
    """(R 3×3, t (3,)) of a unit DQ: the transform x ↦ R x + t."""
    return ti_dq_rotation(dq), ti_dq_translation(dq)


@ti.func
def ti_dq_mul(a, b):
    """DQ product a b = (a_r b_r) + ε (a_r b_d + a_d b_r): apply b first, then a."""
    ar = ti_dq_real(a)
    br = ti_dq_real(b)
    return ti_dq_pack(ti_quat_mul(ar, br), ti_quat_mul(ar, ti_dq_dual(b)) + ti_quat_mul(ti_dq_dual(a), br))


@ti.func
def ti_dq_conj(dq):
    """Quaternion conjugate of both parts (r*, d*): the inverse transform of a unit DQ.

    (Of the three DQ conjugates this is the one that inverts a rigid transform; the dual-number
    conjugate r − ε d and the combined one r* − ε d* are not used here.)
    """
    return ti.Vector([dq[0], -dq[1], -dq[2], -dq[3], dq[4], -dq[5], -dq[6], -dq[7]])


@ti.func
def ti_dq_inverse(dq):
    """Inverse q̂⁻¹ of any DQ with r ≠ 0: (r⁻¹, −r⁻¹ d r⁻¹); equals ``ti_dq_conj`` for unit DQs."""
    r = ti_dq_real(dq)
    ri = ti_quat_conj(r) / r.dot(r)
    return ti_dq_pack(ri, -ti_quat_mul(ti_quat_mul(ri, ti_dq_dual(dq)), ri))


@ti.func
def ti_dq_normalize(dq):
    """The unit DQ nearest in the blending sense: r/‖r‖ and d/‖r‖ with its part along r removed.

    Removing (r·d) r changes only the scalar part of d r*, so the translation 2 d r* is the one of
    q̂/‖r‖ (Kavan et al. 2008), and the result satisfies r·d = 0 exactly up to rounding. A real
    part of norm below DQ_NORM_EPS gives the identity.
    """
    r = ti_dq_real(dq)
    n = r.norm()
    out = ti_dq_identity()
    if n > DQ_NORM_EPS:
        rn = r / n
        dn = ti_dq_dual(dq) / n
        out = ti_dq_pack(rn, dn - rn.dot(dn) * rn)
    return out


@ti.func
def ti_dq_transform_point(dq, p):
    """q̂ p = R p + t for a unit DQ and a point p (3,), metres."""
    return ti_quat_rotate(ti_dq_real(dq), p) + ti_dq_translation(dq)


@ti.func
def ti_dq_transform_normal(dq, n):
    """R n for a unit DQ and a direction n (3,): rotation only."""
    return ti_quat_rotate(ti_dq_real(dq), n)


@ti.func
def ti_dq_from_twist(xi):
    """Unit DQ of the SE(3) exponential of the twist ξ = (ω, v) (6,), radians and metres.

    Rotation exp([ω]×), translation J_l(ω) v (the SE(3) "V" matrix); see the module docstring
    for the first-order Jacobian this is consistent with.
    """
    omega = ti.Vector([xi[0], xi[1], xi[2]])
    v = ti.Vector([xi[3], xi[4], xi[5]])
    return ti_dq_from_qt(ti_quat_from_rotvec(omega), ti_so3_left_jacobian(omega) @ v)


@ti.func
def ti_twist_point_jacobian(y):
    """d/dξ (dq_from_twist(ξ) y) at ξ = 0: the 3×6 matrix [−[y]× | I], y (3,) metres."""
    return ti.Matrix([[0.0, y[2], -y[1], 1.0, 0.0, 0.0],
                      [-y[2], 0.0, y[0], 0.0, 1.0, 0.0],
                      [y[1], -y[0], 0.0, 0.0, 0.0, 1.0]])


@ti.func
def ti_dq_blend4(q0, q1, q2, q3, w):
    """Dual-quaternion blend normalise(Σ_k s_k w_k q̂_k) of four DQs (8,) with weights w (4,).

    Antipodal fix: the pivot is the term of largest weight (the first on ties); every term whose
    real part has a negative dot with the pivot's enters with s_k = −1, so q̂ and −q̂ blend alike.
    Weights need not sum to 1 (normalisation removes the scale); zero weights drop a term
    (padding). All weights 0 gives the identity.
    """
    qs = [q0, q1, q2, q3]
    pivot = ti_dq_real(q0)
    wmax = w[0]
    for k in ti.static(range(1, 4)):
        if w[k] > wmax:
            wmax = w[k]
            pivot = ti_dq_real(qs[k])
    acc = ti.Vector([0.0] * 8)
    for k in ti.static(range(4)):
        s = w[k]
        if ti_dq_real(qs[k]).dot(pivot) < 0.0:
            s = -s
        acc += s * qs[k]
    return ti_dq_normalize(acc)


# ---------------------------------------------------------------------------- numpy twins (float64)
# Every twin takes and returns arrays with any leading batch shape: quaternions (..., 4), DQs
# (..., 8), points (..., 3), matrices (..., 3, 3).


def _f64(a):
    return np.asarray(a, dtype=np.float64)


def np_quat_mul(a, b):
    """Hamilton product a b, (..., 4) × (..., 4) → (..., 4)."""
    a, b = _f64(a), _f64(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], -1)


def np_quat_conj(q):
    """(w, −x, −y, −z), (..., 4)."""
    q = _f64(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def np_quat_rotate(q, v):
    """R(q) v through q (0, v) q*, (..., 4) × (..., 3) → (..., 3)."""
    q, v = _f64(q), _f64(v)
    pv = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], -1)
    return np_quat_mul(np_quat_mul(q, pv), np_quat_conj(q))[..., 1:]


def np_quat_to_matrix(q):
    """R(q) for unit q (..., 4) → (..., 3, 3)."""
    w, x, y, z = np.moveaxis(_f64(q), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def np_quat_from_matrix(R):
    """Unit quaternion with w ≥ 0 of rotation matrices (..., 3, 3) → (..., 4), Shepperd's method."""
    R = _f64(R)
    d0, d1, d2 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = d0 + d1 + d2
    cands = []
    s = 2.0 * np.sqrt(np.maximum(1.0 + tr, 1e-300))
    cands.append(np.stack([0.25 * s, (R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                           (R[..., 1, 0] - R[..., 0, 1]) / s], -1))
    s = 2.0 * np.sqrt(np.maximum(1.0 + d0 - d1 - d2, 1e-300))
    cands.append(np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, 0.25 * s, (R[..., 0, 1] + R[..., 1, 0]) / s,
                           (R[..., 0, 2] + R[..., 2, 0]) / s], -1))
    s = 2.0 * np.sqrt(np.maximum(1.0 + d1 - d0 - d2, 1e-300))
    cands.append(np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s, (R[..., 0, 1] + R[..., 1, 0]) / s, 0.25 * s,
                           (R[..., 1, 2] + R[..., 2, 1]) / s], -1))
    s = 2.0 * np.sqrt(np.maximum(1.0 + d2 - d0 - d1, 1e-300))
    cands.append(np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                           (R[..., 1, 2] + R[..., 2, 1]) / s, 0.25 * s], -1))
    pick = np.argmax(np.stack([tr, d0, d1, d2], -1), axis=-1)
    q = np.take_along_axis(np.stack(cands, -2), pick[..., None, None], axis=-2)[..., 0, :]
    q = np.where(q[..., :1] < 0.0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def np_quat_from_rotvec(omega):
    """(cos(θ/2), sin(θ/2) ω/θ) for axis-angle ω (..., 3) → (..., 4)."""
    omega = _f64(omega)
    t = np.linalg.norm(omega, axis=-1)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    c = np.where(small, 1.0 - t * t / 8.0, np.cos(0.5 * ts))
    s = np.where(small, 0.5 - t * t / 48.0, np.sin(0.5 * ts) / ts)
    return np.concatenate([c[..., None], s[..., None] * omega], -1)


def np_dq_from_qt(q, t):
    """Unit DQ (..., 8) of rotation q (..., 4) then translation t (..., 3); batch shapes broadcast."""
    q, t = _f64(q), _f64(t)
    batch = np.broadcast_shapes(q.shape[:-1], t.shape[:-1])
    q, t = np.broadcast_to(q, batch + (4,)), np.broadcast_to(t, batch + (3,))
    pt = np.concatenate([np.zeros(t.shape[:-1] + (1,)), t], -1)
    return np.concatenate([q, 0.5 * np_quat_mul(pt, q)], -1)


def np_dq_from_rt(R, t):
    """Unit DQ (..., 8) of x ↦ R x + t, R (..., 3, 3), t (..., 3)."""
    return np_dq_from_qt(np_quat_from_matrix(R), t)


def np_dq_translation(dq):
    """t = vec(2 d r*) of unit DQs (..., 8) → (..., 3)."""
    dq = _f64(dq)
    return 2.0 * np_quat_mul(dq[..., 4:], np_quat_conj(dq[..., :4]))[..., 1:]


def np_dq_rotation(dq):
    """R of unit DQs (..., 8) → (..., 3, 3)."""
    return np_quat_to_matrix(_f64(dq)[..., :4])


def np_dq_to_rt(dq):
    """(R (..., 3, 3), t (..., 3)) of unit DQs (..., 8)."""
    return np_dq_rotation(dq), np_dq_translation(dq)


def np_dq_to_matrix(dq):
    """4×4 homogeneous matrices (..., 4, 4) of unit DQs (..., 8)."""
    R, t = np_dq_to_rt(dq)
    M = np.zeros(R.shape[:-2] + (4, 4))
    M[..., :3, :3] = R
    M[..., :3, 3] = t
    M[..., 3, 3] = 1.0
    return M


def np_dq_mul(a, b):
    """DQ product a b (apply b, then a), (..., 8) × (..., 8) → (..., 8)."""
    a, b = _f64(a), _f64(b)
    return np.concatenate([np_quat_mul(a[..., :4], b[..., :4]),
                           np_quat_mul(a[..., :4], b[..., 4:]) + np_quat_mul(a[..., 4:], b[..., :4])], -1)


def np_dq_conj(dq):
    """(r*, d*), (..., 8)."""
    dq = _f64(dq)
    return np.concatenate([np_quat_conj(dq[..., :4]), np_quat_conj(dq[..., 4:])], -1)


def np_dq_inverse(dq):
    """(r⁻¹, −r⁻¹ d r⁻¹) of DQs with r ≠ 0, (..., 8)."""
    dq = _f64(dq)
    r = dq[..., :4]
    ri = np_quat_conj(r) / np.sum(r * r, axis=-1, keepdims=True)
    return np.concatenate([ri, -np_quat_mul(np_quat_mul(ri, dq[..., 4:]), ri)], -1)


def np_dq_normalize(dq):
    """r/‖r‖, d/‖r‖ − (r̂·d/‖r‖) r̂; the identity where ‖r‖ ≤ DQ_NORM_EPS. (..., 8)."""
    dq = _f64(dq)
    n = np.linalg.norm(dq[..., :4], axis=-1, keepdims=True)
    ok = n > DQ_NORM_EPS
    ns = np.where(ok, n, 1.0)
    rn = dq[..., :4] / ns
    dn = dq[..., 4:] / ns
    dn = dn - np.sum(rn * dn, axis=-1, keepdims=True) * rn
    ident = np.zeros(dq.shape)
    ident[..., 0] = 1.0
    return np.where(ok, np.concatenate([rn, dn], -1), ident)


def np_dq_transform_point(dq, p):
    """R p + t, (..., 8) × (..., 3) → (..., 3)."""
    R, t = np_dq_to_rt(dq)
    return np.einsum("...ij,...j->...i", R, _f64(p)) + t


def np_dq_transform_normal(dq, n):
    """R n, (..., 8) × (..., 3) → (..., 3)."""
    return np.einsum("...ij,...j->...i", np_dq_rotation(dq), _f64(n))


def np_dq_from_twist(xi):
    """Unit DQ (..., 8) of exp(ξ^), ξ = (ω, v) (..., 6): rotation exp([ω]×), translation J_l(ω) v."""
    xi = _f64(xi)
    omega, v = xi[..., :3], xi[..., 3:]
    t = np.einsum("...ij,...j->...i", np_so3_left_jacobian(omega), v)
    return np_dq_from_qt(np_quat_from_rotvec(omega), t)


def np_twist_point_jacobian(y):
    """d/dξ (dq_from_twist(ξ) y) at ξ = 0: [−[y]× | I], y (..., 3) → (..., 3, 6)."""
    y = _f64(y)
    z = np.zeros(y.shape[:-1])
    skew_neg = -np.stack([np.stack([z, -y[..., 2], y[..., 1]], -1),
                          np.stack([y[..., 2], z, -y[..., 0]], -1),
                          np.stack([-y[..., 1], y[..., 0], z], -1)], -2)
    return np.concatenate([skew_neg, np.broadcast_to(np.eye(3), skew_neg.shape)], -1)


def np_dq_blend(dqs, w):
    """Blend of K DQs per row: dqs (..., K, 8), weights (..., K) → unit DQs (..., 8).

    The pivot is the largest weight (the first on ties); terms whose real part has a negative dot
    with the pivot's are flipped; then ``np_dq_normalize``.
    """
    dqs, w = _f64(dqs), _f64(w)
    piv = np.take_along_axis(dqs, np.argmax(w, axis=-1)[..., None, None], axis=-2)[..., 0, :4]
    sign = np.where(np.sum(dqs[..., :4] * piv[..., None, :], axis=-1) < 0.0, -1.0, 1.0)
    return np_dq_normalize(np.sum((sign * w)[..., None] * dqs, axis=-2))


def np_dq_blend4(q0, q1, q2, q3, w):
    """``np_dq_blend`` of four DQs (..., 8) with weights w (..., 4): the twin of ti_dq_blend4."""
    return np_dq_blend(np.stack([_f64(q0), _f64(q1), _f64(q2), _f64(q3)], -2), w)


# ---------------------------------------------------------------------------- input domains of the twin test
# A domain is ``f(rng, m, scale) -> [array (m, *shape) float64, one per input]``: the inputs a
# function is meant for (unit quaternions, rotations, unit DQs), with special cases in the first
# rows (identity, 180° rotations, the zero twist).


def np_random_rotvec(rng, m, max_angle):
    """m axis-angle vectors (m, 3), uniform axes, angles uniform in [0, max_angle] radians."""
    axis = rng.normal(size=(m, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0.0, max_angle, (m, 1))


def np_random_unit_dq(rng, m, max_angle=np.pi, trans_scale=1.0):
    """m unit DQs (m, 8): random axes, angles in [0, max_angle], translations N(0, trans_scale²) metres."""
    q = np_quat_from_rotvec(np_random_rotvec(rng, m, max_angle))
    return np_dq_from_qt(q, rng.normal(0.0, trans_scale, (m, 3)))


def _domain_unit_quat_vec(rng, m, scale):
    q = np_quat_from_rotvec(np_random_rotvec(rng, m, np.pi))
    q[0] = (1.0, 0.0, 0.0, 0.0)
    q[1] = (0.0, 0.0, 0.0, 1.0)  # 180° about z
    return [q, rng.normal(0.0, scale, (m, 3))]


def _domain_unit_quat(rng, m, scale):
    return _domain_unit_quat_vec(rng, m, scale)[:1]


def _domain_rotation(rng, m, scale):
    # Angles stay 0.05 rad short of π: at exactly 180° q and −q are both "w ≥ 0" and float32
    # may pick the other one (the 180° case has a test of its own, up to sign).
    R = np_quat_to_matrix(np_quat_from_rotvec(np_random_rotvec(rng, m, np.pi - 0.05)))
    R[0] = np.eye(3)
    return [R]


def _domain_rotation_translation(rng, m, scale):
    return _domain_rotation(rng, m, scale) + [rng.normal(0.0, scale, (m, 3))]


def _domain_quat_translation(rng, m, scale):
    return _domain_unit_quat(rng, m, scale) + [rng.normal(0.0, scale, (m, 3))]


def _domain_unit_dq(rng, m, scale):
    dq = np_random_unit_dq(rng, m, np.pi, scale)
    dq[0] = (1.0, 0, 0, 0, 0, 0, 0, 0)
    return [dq]


def _domain_two_unit_dq(rng, m, scale):
    return [np_random_unit_dq(rng, m, np.pi, scale), np_random_unit_dq(rng, m, np.pi, scale)]


def _domain_unit_dq_vec(rng, m, scale):
    return _domain_unit_dq(rng, m, scale) + [rng.normal(0.0, scale, (m, 3))]


def _domain_any_dq(rng, m, scale):
    # Real parts of norm 0.3..3 (as a weighted sum of DQs has), dual parts not orthogonal to them.
    dq = np_random_unit_dq(rng, m, np.pi, scale) * rng.uniform(0.3, 3.0, (m, 1))
    dq[:, 4:] += rng.normal(0.0, 0.1, (m, 4))
    return [dq]


def _domain_any_dq_and_zero(rng, m, scale):
    dq = _domain_any_dq(rng, m, scale)[0]
    dq[0] = 0.0  # no rotation at all: normalisation falls back to the identity
    return [dq]


def _domain_blend(rng, m, scale):
    # Four nodes of one neighbourhood: a common motion and spreads of up to ~0.6 rad / 5 cm
    # between them, random antipodal signs, weights in (0, 1] with some padding zeros.
    base = np_random_unit_dq(rng, m, np.pi, scale)
    out = []
    for _ in range(4):
        local = np_random_unit_dq(rng, m, 0.6, 0.05)
        sign = np.where(rng.uniform(size=(m, 1)) < 0.5, -1.0, 1.0)
        out.append(sign * np_dq_mul(local, base))
    w = rng.uniform(0.05, 1.0, (m, 4))
    w[rng.uniform(size=(m, 4)) < 0.15] = 0.0
    w[:, 0] = np.maximum(w[:, 0], 0.05)
    w /= w.sum(1, keepdims=True)
    w[0] = (0.25, 0.25, 0.25, 0.25)  # ties: the pivot is the first term
    return out + [w]


def _domain_twist(rng, m, scale):
    xi = rng.normal(0.0, scale, (m, 6))
    xi[0] = 0.0
    return [xi]


# (name, device function, numpy twin, input sizes, output shape, input scale[, input domain])
# As in geometry.TWINS; extended compatibly: an input size may be an (rows, cols) matrix shape, the
# output shape may be a list of shapes (a function returning a tuple), and an optional 7th entry
# names the input domain (None or absent: every input ~ N(0, scale²) independently, row 0 zero).
TWINS = [
    ("quat_mul", ti_quat_mul, np_quat_mul, (4, 4), (4,), 1.0),
    ("quat_conj", ti_quat_conj, np_quat_conj, (4,), (4,), 1.0),
    ("quat_rotate", ti_quat_rotate, np_quat_rotate, (4, 3), (3,), 1.0, _domain_unit_quat_vec),
    ("quat_to_matrix", ti_quat_to_matrix, np_quat_to_matrix, (4,), (3, 3), 1.0, _domain_unit_quat),
    ("quat_from_matrix", ti_quat_from_matrix, np_quat_from_matrix, ((3, 3),), (4,), 1.0, _domain_rotation),
    ("quat_from_rotvec", ti_quat_from_rotvec, np_quat_from_rotvec, (3,), (4,), 2.0),
    ("quat_from_rotvec_small", ti_quat_from_rotvec, np_quat_from_rotvec, (3,), (4,), 0.03),
    ("dq_from_qt", ti_dq_from_qt, np_dq_from_qt, (4, 3), (8,), 1.0, _domain_quat_translation),
    ("dq_from_rt", ti_dq_from_rt, np_dq_from_rt, ((3, 3), 3), (8,), 1.0, _domain_rotation_translation),
    ("dq_to_rt", ti_dq_to_rt, np_dq_to_rt, (8,), [(3, 3), (3,)], 1.0, _domain_unit_dq),
    ("dq_mul", ti_dq_mul, np_dq_mul, (8, 8), (8,), 1.0, _domain_two_unit_dq),
    ("dq_conj", ti_dq_conj, np_dq_conj, (8,), (8,), 1.0),
    ("dq_inverse", ti_dq_inverse, np_dq_inverse, (8,), (8,), 1.0, _domain_any_dq),
    ("dq_normalize", ti_dq_normalize, np_dq_normalize, (8,), (8,), 1.0, _domain_any_dq_and_zero),
    ("dq_transform_point", ti_dq_transform_point, np_dq_transform_point, (8, 3), (3,), 1.0, _domain_unit_dq_vec),
    ("dq_transform_normal", ti_dq_transform_normal, np_dq_transform_normal, (8, 3), (3,), 1.0, _domain_unit_dq_vec),
    ("dq_from_twist", ti_dq_from_twist, np_dq_from_twist, (6,), (8,), 1.0, _domain_twist),
    ("dq_from_twist_small", ti_dq_from_twist, np_dq_from_twist, (6,), (8,), 0.02, _domain_twist),
    ("twist_point_jacobian", ti_twist_point_jacobian, np_twist_point_jacobian, (3,), (3, 6), 1.0),
    ("dq_blend4", ti_dq_blend4, np_dq_blend4, (8, 8, 8, 8, 4), (8,), 1.0, _domain_blend),
]
