"""Pose prior of the body fit: joint-angle limits per named joint and the small-rotation penalty.

SMPL's GMM pose prior is licensed (ALGORITHM.md §3.2), so the prior here is a box on each
joint's rotation, expressed in a frame tied to the joint's bone, plus a small quadratic pull of
every non-root rotation towards zero.

The limit frame of joint j. Let t be the unit rest direction of the bone the joint turns (from
the joint to its child, the mean over several children; a leaf joint keeps its parent's bone),
f = +z the body's front (+y when the bone points along z). Then

    b1 = unit(f × t)   (the bending axis: −b1 rotations swing the bone forward),
    t                  (the twist axis, along the bone),
    b3 = unit(t × b1)  (the sideways axis), negated on the body's right side (x < 0),

and the three limited coordinates of θ_j (axis-angle, radians, in the parent's rest-aligned
frame, which is how the LBS pass reads θ) are φ = (−b1·θ_j, t·θ_j, b3·θ_j): "flex" (positive
swings the bone forward: hip flexion, a forward trunk bend, elbow flexion; a knee bends with
negative flex), "twist" about the bone, and "side" (positive swings the bone away from the
midline on either side: hip abduction, raising an arm sideways). The coordinates are linear in
θ_j (for a rotation about one of the axes they are its angle), so the prior's Jacobian is a
constant 3×3 per joint. Rows of ``frames[j]`` are the three coordinate directions.

Tables: ``LIMITS_BUILTIN`` (the built-in body's 31 CMU-named joints, A-pose rest: arms ~45°
below horizontal) and ``LIMITS_SMPL`` (SMPL's 24 joints, T-pose rest: arms horizontal; the
shoulder's "side" range is shifted by the 45° rest difference). Each maps a joint name to
((flex lo, hi), (twist lo, hi), (side lo, hi)) in radians, or to None for a free joint (the
root). Ranges are generous (about the human range of motion plus a margin): they keep the fit
out of impossible poses, they do not pick the likely one. A skeleton neither table names gets
``GENERIC_LIMIT`` on every non-root joint.
"""

from __future__ import annotations

import numpy as np

_D = np.radians


def _r(flex, twist, side):
    return tuple((float(_D(lo)), float(_D(hi))) for lo, hi in (flex, twist, side))


_LOCKED = _r((-3, 3), (-3, 3), (-3, 3))
_HIP = _r((-20, 125), (-45, 45), (-25, 70))
_KNEE = _r((-150, 5), (-15, 15), (-10, 10))
_ANKLE = _r((-50, 40), (-25, 25), (-25, 25))
_TOE = _r((-40, 40), (-10, 10), (-10, 10))
_SPINE = _r((-25, 45), (-25, 25), (-20, 20))
_NECK = _r((-40, 50), (-60, 60), (-35, 35))
_CLAVICLE = _r((-20, 20), (-20, 20), (-15, 30))
_ELBOW = _r((-5, 150), (-90, 90), (-15, 15))
#: The built-in body's rest elbow is already bent ~55° forward (its hand sits 16 cm in front of
#: the elbow): a straight arm is a flex of about −55° from that rest.
_ELBOW_BUILTIN = _r((-75, 140), (-90, 90), (-20, 20))
_WRIST = _r((-70, 70), (-60, 60), (-35, 35))
_FINGERS = _r((-10, 10), (-10, 10), (-10, 10))

#: The built-in body (CMU names, A-pose rest): shoulder side range from the ~45° rest.
_SHOULDER_A = _r((-60, 170), (-90, 90), (-55, 145))
#: SMPL (T-pose rest): the same range of motion, shifted by the 45° rest difference.
_SHOULDER_T = _r((-60, 170), (-90, 90), (-100, 100))

#: Joint-angle limits of the built-in body (its ``joint_names``), radians; None = free.
LIMITS_BUILTIN = {
    "Hips": None,
    "LHipJoint": _LOCKED, "RHipJoint": _LOCKED,
    "LeftUpLeg": _HIP, "RightUpLeg": _HIP,
    "LeftLeg": _KNEE, "RightLeg": _KNEE,
    "LeftFoot": _ANKLE, "RightFoot": _ANKLE,
    "LeftToeBase": _TOE, "RightToeBase": _TOE,
    "LowerBack": _SPINE, "Spine": _SPINE, "Spine1": _SPINE,
    "Neck": _NECK, "Neck1": _LOCKED, "Head": _NECK,
    "LeftShoulder": _CLAVICLE, "RightShoulder": _CLAVICLE,
    "LeftArm": _SHOULDER_A, "RightArm": _SHOULDER_A,
    "LeftForeArm": _ELBOW_BUILTIN, "RightForeArm": _ELBOW_BUILTIN,
    "LeftHand": _WRIST, "RightHand": _WRIST,
    "LeftFingerBase": _FINGERS, "RightFingerBase": _FINGERS,
    "LeftHandFinger1": _FINGERS, "RightHandFinger1": _FINGERS,
    "LThumb": _FINGERS, "RThumb": _FINGERS,
}

#: Joint-angle limits of SMPL's 24 joints, radians; None = free.
LIMITS_SMPL = {
    "pelvis": None,
    "left_hip": _HIP, "right_hip": _HIP,
    "spine1": _SPINE, "spine2": _SPINE, "spine3": _SPINE,
    "left_knee": _KNEE, "right_knee": _KNEE,
    "left_ankle": _ANKLE, "right_ankle": _ANKLE,
    "left_foot": _TOE, "right_foot": _TOE,
    "neck": _NECK, "head": _NECK,
    "left_collar": _CLAVICLE, "right_collar": _CLAVICLE,
    "left_shoulder": _SHOULDER_T, "right_shoulder": _SHOULDER_T,
    "left_elbow": _ELBOW, "right_elbow": _ELBOW,
    "left_wrist": _WRIST, "right_wrist": _WRIST,
    "left_hand": _FINGERS, "right_hand": _FINGERS,
}

#: Limits of every non-root joint of a skeleton neither table names.
GENERIC_LIMIT = _r((-150, 150), (-90, 90), (-90, 90))

#: Joints locked (their limits are ±3°, coordinates the depth cannot see): fingers, thumbs and
#: the zero-length hip links. Listed here so the fit's hypotheses leave them at zero.
_LOCKED_NAMES = {n for n, v in LIMITS_BUILTIN.items() if v is _LOCKED or v is _FINGERS} | \
    {"left_hand", "right_hand"}


def limit_table_for(names) -> tuple[str, dict]:
    """``("builtin" | "smpl" | "generic", name → limits)`` for a list of joint names."""
    names = list(names)
    for key, table in (("builtin", LIMITS_BUILTIN), ("smpl", LIMITS_SMPL)):
        if set(names) == set(table):
            return key, table
    return "generic", {n: (None if i == 0 else GENERIC_LIMIT) for i, n in enumerate(names)}


def bone_directions(joints_rest: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(K, 3) unit rest bone direction of each joint (to its child / mean child; leaves: parent's)."""
    j = np.asarray(joints_rest, np.float64)
    k = j.shape[0]
    out = np.zeros((k, 3))
    for a in range(k):
        kids = [c for c in range(k) if parents[c] == a]
        d = np.zeros(3)
        for c in kids:
            e = j[c] - j[a]
            if np.linalg.norm(e) > 1e-6:
                d += e / np.linalg.norm(e)
        if np.linalg.norm(d) < 1e-6:
            a2 = a
            while np.linalg.norm(d) < 1e-6 and parents[a2] >= 0:
                d = j[a2] - j[parents[a2]]
                a2 = parents[a2]
        out[a] = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-6 else np.array([0.0, 1.0, 0.0])
    return out


def limit_frames(joints_rest: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(K, 3, 3) float64: rows (−b1, t, b3) of every joint's limit frame (see the module doc)."""
    j = np.asarray(joints_rest, np.float64)
    t_all = bone_directions(j, parents)
    frames = np.zeros((j.shape[0], 3, 3))
    for a, t in enumerate(t_all):
        f = np.array([0.0, 0.0, 1.0]) if abs(t[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        b1 = np.cross(f, t)
        b1 /= np.linalg.norm(b1)
        b3 = np.cross(t, b1)
        if j[a, 0] < -1e-3:          # the body's right side (+x is the body's left)
            b3 = -b3
        frames[a] = np.stack([-b1, t, b3])
    return frames


def pose_prior_arrays(names, joints_rest, parents) -> dict:
    """Everything the prior's kernels need, float64 numpy:

    ``frames`` (K, 3, 3) limit frames, ``lo``/``hi`` (K, 3) radians, ``limited`` (K,) bool,
    ``table`` the table's key, ``locked`` (K,) bool (joints the hypotheses leave at zero).
    """
    key, table = limit_table_for(names)
    k = len(names)
    lo = np.zeros((k, 3))
    hi = np.zeros((k, 3))
    limited = np.zeros(k, bool)
    for i, n in enumerate(names):
        lim = table.get(n)
        if lim is None:
            continue
        limited[i] = True
        lo[i] = [a for a, _ in lim]
        hi[i] = [b for _, b in lim]
    locked = np.array([n in _LOCKED_NAMES for n in names])
    return dict(frames=limit_frames(joints_rest, parents), lo=lo, hi=hi, limited=limited,
                table=key, locked=locked)


def np_limit_residual(theta: np.ndarray, frames: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                      limited: np.ndarray) -> np.ndarray:
    """float64 twin of the limit rows: (K, 3) excess of φ = frames θ over [lo, hi] (0 inside)."""
    phi = np.einsum("kab,kb->ka", frames, np.asarray(theta, np.float64).reshape(-1, 3))
    ex = np.maximum(phi - hi, 0.0) + np.minimum(phi - lo, 0.0)
    return np.where(limited[:, None], ex, 0.0)
