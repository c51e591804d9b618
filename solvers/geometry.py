"""Rotation math shared by the kernels: each ``ti_*`` device function has a float64 numpy twin ``np_*``.

The twins are listed in ``TWINS`` so that one generic test checks every pair on random inputs.
Angles are radians; axis-angle vectors θ ∈ R³ have angle ‖θ‖ and axis θ/‖θ‖.
"""


import numpy as np
import taichi as ti

# Below this angle (radians) the series forms are used: the closed forms lose digits to
# cancellation in float32 (1 - cos t, t - sin t), the series are exact to ~t^6 here.
SMALL_ANGLE = 0.05


@ti.func
def ti_skew(v):
    """[v]×, the 3×3 cross-product matrix: [v]× x = v × x."""
    return ti.Matrix([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@ti.func
def _func_rotation_coeffs(t):
    """(sin t / t, (1 - cos t) / t², (t - sin t) / t³), stable near t = 0."""
    a = 1.0
    b = 0.5
    c = 1.0 / 6.0
    if t < SMALL_ANGLE:
        t2 = t * t
        a = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        b = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        c = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    else:
        s = ti.sin(t)
        h = ti.sin(0.5 * t)
        a = s / t
        b = 2.0 * h * h / (t * t)
        c = (t - s) / (t * t * t)
    return a, b, c


@ti.func
def ti_rodrigues(theta):
    """Rotation matrix exp([θ]×) of an axis-angle vector θ (3,), radians."""
    t = theta.norm()
    a, b, _c = _func_rotation_coeffs(t)
    k = ti_skew(theta)
    return ti.Matrix.identity(ti.f32, 3) + a * k + b * (k @ k)


@ti.func
def ti_so3_left_jacobian(theta):
    """Left Jacobian J_l(θ) of SO(3): d/dε exp(θ + ε) = exp([J_l(θ) ε]×) exp(θ) to first order."""
    t = theta.norm()
    _a, b, c = _func_rotation_coeffs(t)
    k = ti_skew(theta)
    return ti.Matrix.identity(ti.f32, 3) + b * k + c * (k @ k)


def np_skew(v: np.ndarray) -> np.ndarray:
    """[v]× for v (..., 3) → (..., 3, 3), float64."""
    v = np.asarray(v, dtype=np.float64)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def _np_rotation_coeffs(t):
    t = np.asarray(t, dtype=np.float64)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    t2 = t * t
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / ts ** 2)
    c = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / ts ** 3)
    return a, b, c


def np_rodrigues(theta: np.ndarray) -> np.ndarray:
    """exp([θ]×) for θ (..., 3) → (..., 3, 3), float64."""
    theta = np.asarray(theta, dtype=np.float64)
    a, b, _ = _np_rotation_coeffs(np.linalg.norm(theta, axis=-1))
    k = np_skew(theta)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def np_so3_left_jacobian(theta: np.ndarray) -> np.ndarray:
    """J_l(θ) for θ (..., 3) → (..., 3, 3), float64."""
    theta = np.asarray(theta, dtype=np.float64)
    _, b, c = _np_rotation_coeffs(np.linalg.norm(theta, axis=-1))
    k = np_skew(theta)
    return np.eye(3) + b[..., None, None] * k + c[..., None, None] * (k @ k)


# (name, device function, numpy twin, input vector sizes, output shape, input scale)
TWINS = [
    ("skew", ti_skew, np_skew, (3,), (3, 3), 1.0),
    ("rodrigues", ti_rodrigues, np_rodrigues, (3,), (3, 3), 2.0),
    ("rodrigues_small", ti_rodrigues, np_rodrigues, (3,), (3, 3), 0.03),
    ("so3_left_jacobian", ti_so3_left_jacobian, np_so3_left_jacobian, (3,), (3, 3), 2.0),
    ("so3_left_jacobian_small", ti_so3_left_jacobian, np_so3_left_jacobian, (3,), (3, 3), 0.03),
]
