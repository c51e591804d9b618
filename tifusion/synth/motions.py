"""Body motions for the synthetic generator: the ``Motion`` container, joint roles, procedural motions.

A :class:`Motion` is a sequence of SMPL-format pose parameters for one skeleton: axis-angle local
rotations ``poses`` (T, 3K) in the model's joint order, root first, and root translations
``trans`` (T, 3) in metres, sampled at ``fps``. It is what ``SMPLModel.forward`` takes, frame by
frame.

Procedural motions (:func:`make_motion`) are written once, in terms of semantic joint *roles*
(pelvis, spine chain, upper arm, ...; :data:`ROLE_TABLES`), so they run on any skeleton whose joint
names one of the role tables covers: the built-in body (CMU names) and SMPL's 24 joints.

How a pose is specified. SMPL-style joint frames are world-aligned at rest, so a joint's local
rotation θ_j is expressed in its parent's rest-aligned frame and its world (global) rotation is
``W_j = W_parent(j) · R(θ_j)``. The motions below state the *world* rotation they want for the
joints they drive (in the body's heading frame: +Y up, +Z front, +X the body's left), e.g. "the
forearm points up and swings about the body's forward axis"; every other joint follows its parent
(θ = 0). One conversion, ``θ_j = W_parentᵀ W_j``, then turns them into local rotations, so a
child's intended rotation is always taken relative to its parent's *current* orientation and
never composed twice. Bone directions are aimed with minimal-swing rotations computed from the
model's own rest joints, so the same motion adapts to the built-in A-pose rest (arms ~45° down)
and to SMPL's T-pose rest (arms horizontal).

Joint positions for the floor constraints come from a float64 forward kinematics of the rest
joints (:func:`joint_positions`): SMPL's posed joints are exactly that chain (the skinning pass
only moves vertices), so it equals ``SMPLModel.forward(...).joints`` without a device round trip
per frame (the tests check the two agree).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "Motion",
    "JointRoles",
    "ROLE_TABLES",
    "REQUIRED_ROLES",
    "MOTION_NAMES",
    "MOTION_OPTIONS",
    "roles_for",
    "make_motion",
    "rest_joints",
    "joint_positions",
    "world_to_local",
    "local_to_world",
]

# ---------------------------------------------------------------------------------------------
# Rotation helpers (float64 numpy; (…, 3, 3) matrices)
# ---------------------------------------------------------------------------------------------


def _rx(a):
    """Rotations about +X by angle(s) ``a`` (radians): (…, 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    m[..., 0, 0] = 1.0
    m[..., 1, 1], m[..., 1, 2] = c, -s
    m[..., 2, 1], m[..., 2, 2] = s, c
    return m


def _ry(a):
    """Rotations about +Y (the vertical) by angle(s) ``a`` (radians): (…, 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    m[..., 1, 1] = 1.0
    m[..., 0, 0], m[..., 0, 2] = c, s
    m[..., 2, 0], m[..., 2, 2] = -s, c
    return m


def _rz(a):
    """Rotations about +Z (the body's front) by angle(s) ``a`` (radians): (…, 3, 3)."""
    a = np.asarray(a, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    m = np.zeros(a.shape + (3, 3))
    m[..., 2, 2] = 1.0
    m[..., 0, 0], m[..., 0, 1] = c, -s
    m[..., 1, 0], m[..., 1, 1] = s, c
    return m


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    if np.any(n < 1e-12):
        raise ValueError("cannot normalise a zero-length direction")
    return v / n


def _arc(a, b):
    """Shortest-arc rotation(s) taking direction(s) ``a`` onto ``b``: (…, 3, 3).

    Antiparallel pairs turn by π about an axis perpendicular to ``a`` (the one closest to +Z × a,
    so the choice is deterministic).
    """
    a, b = np.broadcast_arrays(_unit(a), _unit(b))
    axis = np.cross(a, b)
    s = np.linalg.norm(axis, axis=-1)
    c = np.sum(a * b, axis=-1)
    ang = np.arctan2(s, c)
    small = s < 1e-9
    if np.any(small):
        # parallel: identity; antiparallel: any perpendicular axis
        alt = np.cross(a, np.array([0.0, 0.0, 1.0]))
        weak = np.linalg.norm(alt, axis=-1) < 1e-6
        alt = np.where(weak[..., None], np.cross(a, np.array([1.0, 0.0, 0.0])), alt)
        axis = np.where(small[..., None], alt, axis)
    axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
    rv = axis * ang[..., None]
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(a.shape[:-1] + (3, 3))


def _aim(base, rest_dir, target_dir):
    """World rotation that points a bone at ``target_dir`` with the least swing from ``base``.

    ``base`` (…, 3, 3) is the bone's current world rotation, ``rest_dir`` its direction at rest:
    returns ``arc(base · rest_dir → target_dir) · base``.
    """
    cur = np.einsum("...ab,b->...a", base, _unit(rest_dir))
    return _arc(cur, target_dir) @ base


def _slerp(r0, r1, w):
    """Per-element slerp of rotation matrices r0 → r1 with weights ``w`` (broadcast)."""
    r0, r1, w = np.asarray(r0, dtype=np.float64), np.asarray(r1, dtype=np.float64), np.asarray(w, dtype=np.float64)
    shape = np.broadcast_shapes(r0.shape[:-2], r1.shape[:-2], w.shape)
    r0 = np.broadcast_to(r0, shape + (3, 3))
    r1 = np.broadcast_to(r1, shape + (3, 3))
    w = np.broadcast_to(w, shape)
    rel = Rotation.from_matrix((np.swapaxes(r0, -1, -2) @ r1).reshape(-1, 3, 3)).as_rotvec()
    step = Rotation.from_rotvec(rel * w.reshape(-1, 1)).as_matrix().reshape(shape + (3, 3))
    return r0 @ step


def _smoothstep(x):
    """3x² - 2x³ on [0, 1], clamped: eases in and out with zero end velocities."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def world_to_local(world: np.ndarray, parents) -> np.ndarray:
    """Local rotations θ_j = W_parent(j)ᵀ W_j from world rotations (…, K, 3, 3); the root keeps W_0."""
    world = np.asarray(world, dtype=np.float64)
    parents = np.asarray(parents)
    local = world.copy()
    nonroot = np.flatnonzero(parents >= 0)
    local[..., nonroot, :, :] = np.swapaxes(world[..., parents[nonroot], :, :], -1, -2) @ world[..., nonroot, :, :]
    return local


def local_to_world(local: np.ndarray, parents) -> np.ndarray:
    """World rotations W_j = W_parent(j) · L_j from local rotations (…, K, 3, 3)."""
    local = np.asarray(local, dtype=np.float64)
    world = np.empty_like(local)
    for j, p in enumerate(np.asarray(parents)):
        world[..., j, :, :] = local[..., j, :, :] if p < 0 else world[..., p, :, :] @ local[..., j, :, :]
    return world


# ---------------------------------------------------------------------------------------------
# Model access (SMPLModel, BodyModelData or anything with .data)
# ---------------------------------------------------------------------------------------------


def _model_data(model):
    return getattr(model, "data", model)


def rest_joints(model, betas=None) -> np.ndarray:
    """Rest joints J(β) (K, 3) float64 metres: ``J_regressor @ (T̄ + B_s β)``, as the forward pass does."""
    d = _model_data(model)
    v = np.asarray(d.v_template, dtype=np.float64)
    if betas is not None:
        b = np.asarray(betas, dtype=np.float64).reshape(-1)
        if b.shape[0] > d.num_betas:
            raise ValueError(f"betas: the model has {d.num_betas} shape components, got {b.shape[0]}")
        v = v + np.einsum("ncb,b->nc", d.shapedirs[:, :, : b.shape[0]], b)
    return np.asarray(d.J_regressor @ v, dtype=np.float64)


def _fk(joints_rest, parents, world, trans):
    """Posed joints (T, K, 3) from world rotations (T, K, 3, 3) and root translations (T, 3)."""
    t = world.shape[0]
    k = joints_rest.shape[0]
    pos = np.empty((t, k, 3))
    for j, p in enumerate(parents):
        if p < 0:
            pos[:, j] = joints_rest[j] + trans
        else:
            pos[:, j] = pos[:, p] + world[:, p] @ (joints_rest[j] - joints_rest[p])
    return pos


def joint_positions(model, motion: "Motion", betas=None) -> np.ndarray:
    """Posed joints (T, K, 3) float64 metres of ``motion`` on ``model``: the joint chain of SMPL's
    forward pass (equal to ``SMPLModel.forward(betas, pose, trans).joints`` frame by frame)."""
    d = _model_data(model)
    if motion.num_joints != d.num_joints:
        raise ValueError(f"motion {motion.name!r} has {motion.num_joints} joints, the model {d.num_joints}")
    world = local_to_world(motion.rotations(), d.parents)
    return _fk(rest_joints(model, betas), d.parents, world, motion.trans)


# ---------------------------------------------------------------------------------------------
# Motion
# ---------------------------------------------------------------------------------------------


@dataclass
class Motion:
    """A pose sequence for one SMPL-format skeleton.

    Attributes:
        name: what the motion is ("wave", a BVH clip's file stem, ...).
        fps: frames per second.
        poses: (T, 3K) float64, axis-angle local rotations in radians, model joint order, root first.
        trans: (T, 3) float64, root translation in metres, model frame (SMPL's ``trans``).
        joint_names: the K joint names the poses are ordered by.
    """

    name: str
    fps: float
    poses: np.ndarray
    trans: np.ndarray
    joint_names: tuple = field(default_factory=tuple)

    def __post_init__(self):
        self.poses = np.asarray(self.poses, dtype=np.float64)
        self.trans = np.asarray(self.trans, dtype=np.float64)
        self.joint_names = tuple(self.joint_names)
        self.fps = float(self.fps)
        if self.poses.ndim != 2 or self.poses.shape[1] % 3:
            raise ValueError(f"motion {self.name!r}: poses must be (T, 3K), got {self.poses.shape}")
        t = self.poses.shape[0]
        if self.trans.shape != (t, 3):
            raise ValueError(f"motion {self.name!r}: trans must be ({t}, 3), got {self.trans.shape}")
        if self.joint_names and len(self.joint_names) != self.poses.shape[1] // 3:
            raise ValueError(f"motion {self.name!r}: {len(self.joint_names)} joint names for "
                             f"{self.poses.shape[1] // 3} joints")
        if not self.fps > 0:
            raise ValueError(f"motion {self.name!r}: fps must be positive, got {self.fps}")
        if not (np.all(np.isfinite(self.poses)) and np.all(np.isfinite(self.trans))):
            raise ValueError(f"motion {self.name!r}: holds NaN or infinite values")

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.poses.shape[1] // 3)

    @property
    def duration(self) -> float:
        """Seconds from the first frame to the last: (T - 1) / fps."""
        return max(self.num_frames - 1, 0) / self.fps

    @property
    def times(self) -> np.ndarray:
        """(T,) seconds of each frame from the first."""
        return np.arange(self.num_frames) / self.fps

    def frame(self, i: int):
        """``(pose (3K,), trans (3,))`` of frame ``i``, ready for ``SMPLModel.forward``."""
        return self.poses[i].copy(), self.trans[i].copy()

    def rotations(self) -> np.ndarray:
        """Local rotation matrices (T, K, 3, 3)."""
        t, k = self.num_frames, self.num_joints
        return Rotation.from_rotvec(self.poses.reshape(-1, 3)).as_matrix().reshape(t, k, 3, 3)

    def angular_velocity(self) -> np.ndarray:
        """(T - 1, K) rad/s: angle of each joint's local rotation change between frames, times fps."""
        r = self.rotations()
        rel = np.swapaxes(r[:-1], -1, -2) @ r[1:]
        ang = np.linalg.norm(Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec(), axis=1)
        return ang.reshape(self.num_frames - 1, self.num_joints) * self.fps

    def resample(self, fps: float) -> "Motion":
        """The same motion at ``fps``: joint rotations slerped, translations interpolated linearly.

        Frames fall at i / fps for every i with i / fps ≤ ``duration``, so the duration is kept to
        within one new frame period.
        """
        fps = float(fps)
        if not fps > 0:
            raise ValueError(f"resample: fps must be positive, got {fps}")
        if abs(fps - self.fps) < 1e-9 * self.fps or self.num_frames < 2:
            return Motion(self.name, fps, self.poses.copy(), self.trans.copy(), self.joint_names)
        n = int(np.floor(self.duration * fps + 1e-6)) + 1
        u = np.arange(n) * (self.fps / fps)              # positions in old frames
        i0 = np.minimum(np.floor(u).astype(int), self.num_frames - 2)
        w = u - i0
        r = self.rotations()
        rots = _slerp(r[i0], r[i0 + 1], w[:, None])
        poses = Rotation.from_matrix(rots.reshape(-1, 3, 3)).as_rotvec().reshape(n, -1)
        trans = self.trans[i0] * (1.0 - w)[:, None] + self.trans[i0 + 1] * w[:, None]
        return Motion(self.name, fps, poses, trans, self.joint_names)

    def slice(self, start: int = 0, stop: int | None = None, step: int = 1) -> "Motion":
        """Frames ``start:stop:step`` (fps divided by ``step``)."""
        if step < 1:
            raise ValueError("slice: step must be ≥ 1")
        sl = slice(start, stop, step)
        poses, trans = self.poses[sl], self.trans[sl]
        if poses.shape[0] == 0:
            raise ValueError(f"slice({start}, {stop}, {step}) of {self.num_frames} frames is empty")
        return Motion(self.name, self.fps / step, poses.copy(), trans.copy(), self.joint_names)

    def concatenate(self, other: "Motion", name: str | None = None) -> "Motion":
        """This motion followed by ``other`` (resampled to this fps if needed; same skeleton)."""
        if other.num_joints != self.num_joints or (
                self.joint_names and other.joint_names and self.joint_names != other.joint_names):
            raise ValueError(f"concatenate: {self.name!r} and {other.name!r} have different joints")
        if abs(other.fps - self.fps) > 1e-9 * self.fps:
            other = other.resample(self.fps)
        return Motion(name or f"{self.name}+{other.name}", self.fps,
                      np.concatenate([self.poses, other.poses]), np.concatenate([self.trans, other.trans]),
                      self.joint_names or other.joint_names)


# ---------------------------------------------------------------------------------------------
# Joint roles
# ---------------------------------------------------------------------------------------------

_SIDES = ("left", "right")

#: Roles every table must fill; a chain role ("spine", "neck") is listed root-to-tip.
REQUIRED_ROLES = ("pelvis", "spine", "neck", "head") + tuple(
    f"{s}_{r}" for s in _SIDES for r in ("clavicle", "upper_arm", "forearm", "hand", "upper_leg",
                                          "lower_leg", "foot"))
#: Roles used when the skeleton has them: the joint past the foot and past the hand (bone ends).
OPTIONAL_ROLES = tuple(f"{s}_{r}" for s in _SIDES for r in ("toe", "fingers"))

#: Semantic role → joint name(s), per naming scheme. "cmu": the built-in body (CMU mocap names,
#: MakeHuman's cmu_mb rig); "smpl": SMPL's 24 joints (``tifusion.body.io.SMPL_JOINT_NAMES``).
ROLE_TABLES = {
    "cmu": {
        "pelvis": ("Hips",),
        "spine": ("LowerBack", "Spine", "Spine1"),
        "neck": ("Neck", "Neck1"),
        "head": ("Head",),
        **{f"{s}_{r}": (f"{s.capitalize()}{n}",) for s in _SIDES for r, n in (
            ("clavicle", "Shoulder"), ("upper_arm", "Arm"), ("forearm", "ForeArm"), ("hand", "Hand"),
            ("fingers", "HandFinger1"), ("upper_leg", "UpLeg"), ("lower_leg", "Leg"),
            ("foot", "Foot"), ("toe", "ToeBase"))},
    },
    "smpl": {
        "pelvis": ("pelvis",),
        "spine": ("spine1", "spine2", "spine3"),
        "neck": ("neck",),
        "head": ("head",),
        **{f"{s}_{r}": (f"{s}_{n}",) for s in _SIDES for r, n in (
            ("clavicle", "collar"), ("upper_arm", "shoulder"), ("forearm", "elbow"), ("hand", "wrist"),
            ("fingers", "hand"), ("upper_leg", "hip"), ("lower_leg", "knee"), ("foot", "ankle"),
            ("toe", "foot"))},
    },
}


@dataclass(frozen=True)
class JointRoles:
    """Where each semantic role sits in one skeleton.

    Attributes:
        table: the :data:`ROLE_TABLES` key that matched ("cmu", "smpl").
        names: role → joint names (one, or a root-to-tip chain).
        index: role → joint indices, same order.
    """

    table: str
    names: dict
    index: dict

    def joint(self, role: str) -> int:
        """The index of a single-joint role (the last joint of a chain role)."""
        return self.index[role][-1]

    def chain(self, role: str) -> tuple:
        return self.index[role]

    def has(self, role: str) -> bool:
        return role in self.index


def _names_of(model) -> list:
    if isinstance(model, (list, tuple)):
        return list(model)
    return list(_model_data(model).joint_names)


def roles_for(model) -> JointRoles:
    """The role table whose joint names ``model`` has (an SMPLModel, BodyModelData or a name list).

    Raises ValueError naming, for each table, the joints the model lacks.
    """
    names = _names_of(model)
    where = {n: i for i, n in enumerate(names)}
    missing = {}
    for table, roles in ROLE_TABLES.items():
        lack = [n for r in REQUIRED_ROLES for n in roles[r] if n not in where]
        if not lack:
            got = {r: roles[r] for r in REQUIRED_ROLES + OPTIONAL_ROLES if all(n in where for n in roles[r])}
            return JointRoles(table, got, {r: tuple(where[n] for n in v) for r, v in got.items()})
        missing[table] = lack
    detail = "; ".join(f"{t} names: missing {', '.join(m)}" for t, m in missing.items())
    raise ValueError(f"no joint-role table fits this skeleton ({len(names)} joints) — {detail}")


# ---------------------------------------------------------------------------------------------
# Procedural motions
# ---------------------------------------------------------------------------------------------

#: Degrees from vertical-down of the upper arm in the natural standing pose (outward, to its side).
ARM_HANG_DEG = 10.0
#: Degrees the elbow bends forward in the natural standing pose.
ELBOW_HANG_DEG = 15.0


class _Rig:
    """Rest geometry of one skeleton, seen through its roles; targets are in the heading frame."""

    def __init__(self, model, betas=None):
        d = _model_data(model)
        self.names = list(d.joint_names)
        self.parents = np.asarray(d.parents)
        self.k = len(self.names)
        self.roles = roles_for(self.names)
        self.J = rest_joints(model, betas)
        r = self.roles
        self.side_sign = {"left": 1.0, "right": -1.0}      # +X is the body's left
        self.feet = [r.joint(f"{s}_foot") for s in _SIDES] + [r.joint(f"{s}_toe") for s in _SIDES
                                                             if r.has(f"{s}_toe")]
        self.rest_floor = float(self.J[self.feet, 1].min())

    def j(self, role):
        return self.roles.joint(role)

    def bone(self, role_from, role_to):
        """Rest direction (unit) from one role's joint to another's."""
        return _unit(self.J[self.j(role_to)] - self.J[self.j(role_from)])

    def arm_dirs(self, side):
        """Rest directions of the upper arm (shoulder → elbow) and forearm (elbow → wrist)."""
        return self.bone(f"{side}_upper_arm", f"{side}_forearm"), self.bone(f"{side}_forearm", f"{side}_hand")

    def arms_down(self, side):
        """World rotation bringing the upper arm from its rest direction to ``ARM_HANG_DEG`` from
        vertical-down, out to its side (minimal swing); every arm pose is aimed from here."""
        ua, _ = self.arm_dirs(side)
        a = np.radians(ARM_HANG_DEG)
        return _arc(ua, [self.side_sign[side] * np.sin(a), -np.cos(a), 0.0])

    def arm_pose(self, side, ua_dir, fa_dir=None):
        """(upper arm, forearm) world rotations aiming the upper arm at ``ua_dir`` (from the
        standing pose, least swing) and the forearm at ``fa_dir`` (None: keep the rest elbow)."""
        ua0, fa0 = self.arm_dirs(side)
        w_ua = _aim(self.arms_down(side), ua0, ua_dir)
        w_fa = w_ua if fa_dir is None else _aim(w_ua, fa0, fa_dir)
        return w_ua, w_fa

    def standing_arm(self, side):
        """(upper arm, forearm) world rotations of the standing pose: the upper arm hangs
        ``ARM_HANG_DEG``° from vertical out to its side, the elbow bends ``ELBOW_HANG_DEG``° forward."""
        a = np.radians(ARM_HANG_DEG)
        ua = np.array([self.side_sign[side] * np.sin(a), -np.cos(a), 0.0])
        fa = _rx(-np.radians(ELBOW_HANG_DEG)) @ ua            # −X rotation swings a hanging bone forward
        return self.arm_pose(side, ua, fa)

    def mirror(self, v):
        """A left-side direction mirrored to the right side (x → -x)."""
        v = np.array(v, dtype=np.float64)
        v[..., 0] *= -1.0
        return v


def _standing(rig, t):
    """World-rotation targets (dict joint → (T, 3, 3)) of the standing pose: arms hanging."""
    n = t.shape[0]
    out = {}
    for s in _SIDES:
        ua, fa = rig.standing_arm(s)
        out[rig.j(f"{s}_upper_arm")] = np.broadcast_to(ua, (n, 3, 3))
        out[rig.j(f"{s}_forearm")] = np.broadcast_to(fa, (n, 3, 3))
    return out


def _targets_to_poses(rig, t, targets, heading=None):
    """Local axis-angle poses (T, 3K) from world-rotation targets; other joints follow their parent."""
    n = t.shape[0]
    world = np.empty((n, rig.k, 3, 3))
    h = np.broadcast_to(np.eye(3), (n, 3, 3)) if heading is None else heading
    for j, p in enumerate(rig.parents):
        if j in targets:
            world[:, j] = h @ targets[j]
        elif p < 0:
            world[:, j] = h
        else:
            world[:, j] = world[:, p]
    local = world_to_local(world, rig.parents)
    return Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(n, 3 * rig.k), world


def _floor_trans(rig, world, anchor_feet=False):
    """Root translations (T, 3) keeping the lowest foot joint at its rest height; with
    ``anchor_feet`` the ankles' mean horizontal position also stays where it is at rest."""
    pos = _fk(rig.J, rig.parents, world, np.zeros((world.shape[0], 3)))
    trans = np.zeros((world.shape[0], 3))
    trans[:, 1] = rig.rest_floor - pos[:, rig.feet, 1].min(axis=1)
    if anchor_feet:
        ankles = [rig.j(f"{s}_foot") for s in _SIDES]
        drift = pos[:, ankles].mean(axis=1) - rig.J[ankles].mean(axis=0)
        trans[:, [0, 2]] = -drift[:, [0, 2]]
    return trans


def _keyframes(t, keys):
    """Eased piecewise slerp through keyframes.

    ``keys``: list of (time_s, {joint: (3, 3) world rotation}) with increasing times, every key
    naming the same joints; returns {joint: (T, 3, 3)}. Between keys the weight follows
    :func:`_smoothstep`; before the first and after the last key the pose is held.
    """
    times = np.array([k[0] for k in keys], dtype=np.float64)
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(keys) - 2)
    span = times[seg + 1] - times[seg]
    w = _smoothstep((t - times[seg]) / np.where(span > 0, span, 1.0))
    out = {}
    for j in keys[0][1]:
        stack = np.stack([k[1][j] for k in keys])            # (n_keys, 3, 3)
        out[j] = _slerp(stack[seg], stack[seg + 1], w)
    return out


def _motion_rest(rig, t, opts):
    return _standing(rig, t), None, False


def _motion_bind(rig, t, opts):
    return {}, None, False


def _motion_wave(rig, t, opts):
    """Right arm raised above the shoulder, forearm up and swinging side to side about the body's
    forward axis. The raise takes ``raise_s`` s, then the swing (±``amplitude_deg`` °, period
    ``period_s`` s) eases in over half a period."""
    raise_s, period, amp = opts["raise_s"], opts["period_s"], np.radians(opts["amplitude_deg"])
    side = "right"
    ua_up = rig.mirror(_unit([0.9, 0.35, 0.25]))            # out to the side, 20° above horizontal
    fa_up = rig.mirror(_unit([0.1, 1.0, 0.15]))             # forearm up, slightly outward, forward
    std_ua, std_fa = rig.standing_arm(side)
    up_ua, up_fa = rig.arm_pose(side, ua_up, fa_up)
    j_ua, j_fa = rig.j(f"{side}_upper_arm"), rig.j(f"{side}_forearm")
    targets = _standing(rig, t)
    raised = _keyframes(t, [(0.0, {j_ua: std_ua, j_fa: std_fa}), (raise_s, {j_ua: up_ua, j_fa: up_fa})])
    targets.update(raised)
    tw = np.maximum(t - raise_s, 0.0)
    swing = amp * np.sin(2 * np.pi * tw / period) * _smoothstep(tw / (0.5 * period))
    # the swing turns the forearm about the body's forward axis, through the elbow
    fa_dir = np.einsum("tab,b->ta", _rz(swing), fa_up)
    _, fa0 = rig.arm_dirs(side)
    waving = _aim(raised[j_ua], fa0, fa_dir)
    targets[j_fa] = np.where((t > raise_s)[:, None, None], waving, raised[j_fa])
    return targets, None, False


def _motion_turn(rig, t, opts):
    """The whole body turns about the vertical through the pelvis by ``angle_deg`` over
    ``turn_s`` s, holds ``hold_s`` s, then turns back (``back``) or on by the same angle."""
    ang, turn_s, hold = np.radians(opts["angle_deg"]), opts["turn_s"], opts["hold_s"]
    sign = -1.0 if opts["back"] else 1.0
    yaw = ang * _smoothstep(t / turn_s) + sign * ang * _smoothstep((t - turn_s - hold) / turn_s)
    return _standing(rig, t), _ry(yaw), False


def _motion_squat(rig, t, opts):
    """Squats with period ``period_s`` s: hips flex ``hip_deg``°, shins lean ``shin_deg``° (knees
    forward), feet flat; the pelvis and trunk tip forward and the arms reach forward for balance.
    The root translation keeps the feet planted (lowest foot joint at its rest height)."""
    period = opts["period_s"]
    depth = 0.5 * (1.0 - np.cos(2 * np.pi * t / period))      # 0 standing … 1 bottom
    a_hip, a_shin = np.radians(opts["hip_deg"]), np.radians(opts["shin_deg"])
    a_pelvis, a_trunk = np.radians(20.0), np.radians(35.0)
    r = rig.roles
    targets = {r.joint("pelvis"): _rx(a_pelvis * depth)}
    spine = r.chain("spine")
    for i, j in enumerate(spine):
        targets[j] = _rx((a_pelvis + (a_trunk - a_pelvis) * (i + 1) / len(spine)) * depth)
    targets[r.joint("head")] = _rx(0.4 * a_trunk * depth)     # gaze stays roughly level
    for s in _SIDES:
        targets[rig.j(f"{s}_upper_leg")] = _rx(-a_hip * depth)  # −X rotation swings the thigh forward
        targets[rig.j(f"{s}_lower_leg")] = _rx(a_shin * depth)  # ankle behind knee
        targets[rig.j(f"{s}_foot")] = np.broadcast_to(np.eye(3), (t.shape[0], 3, 3))  # flat
        std_ua, std_fa = rig.standing_arm(s)
        fwd = [rig.side_sign[s] * 0.12, -0.05, 1.0]
        fw_ua, fw_fa = rig.arm_pose(s, fwd, fwd)
        targets[rig.j(f"{s}_upper_arm")] = _slerp(std_ua, fw_ua, depth)
        targets[rig.j(f"{s}_forearm")] = _slerp(std_fa, fw_fa, depth)
    return targets, None, True


def _motion_arms(rig, t, opts):
    """Both arms up overhead (through the sides), then crossed in front of the chest, then down;
    the ``cycle_s`` s cycle repeats."""
    c = opts["cycle_s"]
    tt = np.mod(t, c)
    poses = {}
    for s in _SIDES:
        m = (lambda v: v) if s == "left" else rig.mirror
        std = rig.standing_arm(s)
        up_dir = m(_unit([0.25, 0.97, 0.05]))
        up = rig.arm_pose(s, up_dir, up_dir)
        # crossed: elbows forward at chest height, forearms across the midline, left one above
        lift = 0.12 if s == "left" else -0.12
        cross = rig.arm_pose(s, m(_unit([-0.3, -0.05, 1.0])), m(_unit([-1.0, lift, 0.35])))
        poses[s] = (std, up, cross)
    j = {s: (rig.j(f"{s}_upper_arm"), rig.j(f"{s}_forearm")) for s in _SIDES}

    def key(k):
        return {j[s][b]: poses[s][k][b] for s in _SIDES for b in (0, 1)}

    f = c / 7.0     # default 1 s units: up 1.5 s, hold 0.5, cross 2 s, hold 0.5, down 2 s, rest 0.5
    keys = [(0.0, key(0)), (1.5 * f, key(1)), (2.0 * f, key(1)), (4.0 * f, key(2)), (4.5 * f, key(2)),
            (6.5 * f, key(0)), (7.0 * f, key(0))]
    return _keyframes(tt, keys), None, False


def _motion_walk(rig, t, opts):
    """Walking in place: each leg in turn lifts (hip ``hip_deg``°, knee ``knee_deg``°) while the
    other stands, the arms swing opposite to the legs; stride period ``period_s`` s."""
    period = opts["period_s"]
    a_hip, a_knee, a_arm = (np.radians(opts[k]) for k in ("hip_deg", "knee_deg", "arm_deg"))
    ph = np.sin(2 * np.pi * t / period)
    lift = {"left": np.maximum(ph, 0.0) ** 2, "right": np.maximum(-ph, 0.0) ** 2}
    swing = ph * _smoothstep(t / (0.5 * period))               # + : right arm forward
    targets = _standing(rig, t)
    for s in _SIDES:
        hip = -a_hip * lift[s]
        targets[rig.j(f"{s}_upper_leg")] = _rx(hip)
        targets[rig.j(f"{s}_lower_leg")] = _rx(hip + a_knee * lift[s])
        targets[rig.j(f"{s}_foot")] = _rx(0.3 * (hip + a_knee * lift[s]))   # toes drop a little
        arm = (1.0 if s == "right" else -1.0) * a_arm * swing
        std_ua, std_fa = rig.standing_arm(s)
        targets[rig.j(f"{s}_upper_arm")] = _rx(-arm) @ std_ua   # −X rotation swings forward
        targets[rig.j(f"{s}_forearm")] = _rx(-arm - 0.25 * np.abs(arm)) @ std_fa
    return targets, None, False


_MOTIONS = {
    "rest": (_motion_rest, {}),
    "bind": (_motion_bind, {}),
    "wave": (_motion_wave, {"raise_s": 1.0, "period_s": 1.0, "amplitude_deg": 30.0}),
    "turn": (_motion_turn, {"angle_deg": 180.0, "turn_s": 2.5, "hold_s": 0.5, "back": True}),
    "squat": (_motion_squat, {"period_s": 3.0, "hip_deg": 75.0, "shin_deg": 35.0}),
    "arms": (_motion_arms, {"cycle_s": 7.0}),
    "walk-in-place": (_motion_walk, {"period_s": 1.4, "hip_deg": 40.0, "knee_deg": 60.0, "arm_deg": 25.0}),
}

#: Names :func:`make_motion` knows.
MOTION_NAMES = tuple(_MOTIONS)
#: Each motion's options and their defaults (seconds, degrees); :func:`make_motion` takes them as keywords.
MOTION_OPTIONS = {name: dict(defaults) for name, (_, defaults) in _MOTIONS.items()}


def make_motion(name: str, model, *, num_frames: int, fps: float = 30.0, speed: float = 1.0,
                seed: int = 0, betas=None, **options) -> Motion:
    """A procedural motion for ``model`` (an SMPLModel or BodyModelData with CMU or SMPL joint names).

    Names (:data:`MOTION_NAMES`):

    ``rest``           the standing pose, arms hanging ``ARM_HANG_DEG``° from vertical; static.
    ``bind``           the model's own rest pose (all rotations zero); static.
    ``wave``           the right arm rises above the shoulder, then the forearm waves.
    ``turn``           the whole body turns about the vertical by ``angle_deg`` (180) and back.
    ``squat``          knees and hips bend, the pelvis lowers, the arms reach forward; feet planted.
    ``arms``           both arms up, crossed in front of the chest, then down; repeating.
    ``walk-in-place``  alternating hip/knee lifts with opposite arm swing.

    Every motion starts from the standing pose at t = 0 (``bind`` excepted). ``speed`` scales time
    (2: the same motion twice as fast). Keyword ``options`` override a motion's timing/amplitude
    defaults (:data:`MOTION_OPTIONS`; unknown keys are an error). ``betas`` pick the body shape the rest joints
    (and so the floor constraint) are computed for. ``seed`` is accepted for a uniform interface;
    the motions are deterministic and do not use it.

    Root translation keeps the lowest foot joint at its rest height in every frame (the squat also
    keeps the ankles where they stand), so the feet never sink below the rest floor.
    """
    if name not in _MOTIONS:
        raise ValueError(f"unknown motion {name!r}; known: {', '.join(MOTION_NAMES)}")
    if int(num_frames) < 1:
        raise ValueError(f"num_frames must be ≥ 1, got {num_frames}")
    if not (fps > 0 and speed > 0):
        raise ValueError(f"fps and speed must be positive, got fps={fps}, speed={speed}")
    fn, defaults = _MOTIONS[name]
    unknown = set(options) - set(defaults)
    if unknown:
        raise ValueError(f"motion {name!r}: unknown option(s) {sorted(unknown)}; known: {sorted(defaults)}")
    opts = {**defaults, **options}
    if name == "turn" and abs(opts["angle_deg"]) < 1e-9:
        raise ValueError("turn: angle_deg must be non-zero")
    del seed  # deterministic motions
    rig = _Rig(model, betas)
    t = np.arange(int(num_frames)) / float(fps) * float(speed)
    targets, heading, anchor = fn(rig, t, opts)
    poses, world = _targets_to_poses(rig, t, targets, heading)
    trans = _floor_trans(rig, world, anchor_feet=anchor)
    return Motion(name, fps, poses, trans, rig.names)
