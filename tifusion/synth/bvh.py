"""BVH motion capture: a small parser and retargeting onto an SMPL-format skeleton by joint name.

Parsing (:func:`load_bvh`). ``HIERARCHY`` with ``ROOT`` / ``JOINT`` / ``End Site`` blocks,
``OFFSET x y z`` and ``CHANNELS n ...`` in any order, then ``MOTION`` with ``Frames:``,
``Frame Time:`` and one line of ``n`` channel values per frame. A joint's local transform is
``T(offset + position channels) · R``, where ``R`` multiplies the rotation channels' elementary
rotations in the order they are listed (CMU's ``Zrotation Yrotation Xrotation`` is
``Rz · Ry · Rx``, i.e. intrinsic Z-Y-X), angles in degrees. Malformed input raises
:class:`BvhError` naming the file and the line.

Retargeting (:func:`retarget_bvh`) sets every mapped model joint's *world* rotation from the BVH
joint's world rotation and converts to SMPL local rotations; see its docstring for the rest-pose
alignment. The CMU clips come in two naming schemes: the cgspeed conversion's names (``LeftUpLeg``,
``LeftArm`` ..., those of the built-in rig) and the ASF-style names of other conversions
(``LeftHip``, ``LeftShoulder`` for the upper arm, ``LeftCollar`` ...; :data:`CMU_ASF_TO_RIG`).
Both name the same 31 joints of the same tree, so the scheme that covers more of the model's joints
is used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .motions import (ROLE_TABLES, Motion, _SIDES, _arc, _fk, _model_data, _unit, local_to_world, rest_joints,
                      roles_for, world_to_local)

__all__ = ["BvhError", "BvhClip", "load_bvh", "parse_bvh", "retarget_bvh", "CMU_ASF_TO_RIG"]


class BvhError(ValueError):
    """A BVH file is malformed; the message reads ``<file>:<line>: <what is wrong>``."""

    def __init__(self, source, line: int | None, message: str):
        self.source = str(source)
        self.line = line
        where = f"{self.source}:{line}" if line is not None else self.source
        super().__init__(f"{where}: {message}")


_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CHANNEL_BY_LOWER = {c.lower(): c for c in _CHANNELS}


@dataclass
class BvhClip:
    """A parsed BVH file.

    Attributes:
        source: the file it came from (for messages).
        joint_names: J names in file order (every parent precedes its children).
        parents: (J,) int64, parent index, -1 for the root.
        offsets: (J, 3) float64, OFFSET of each joint from its parent, in the file's length unit.
        channels: J tuples of channel names (``"Zrotation"``, ...), in file order.
        end_sites: joint index → (3,) OFFSET of its End Site (the tip of a leaf bone).
        frame_time: seconds per frame, as written.
        values: (F, C) float64, the MOTION block, C = total channel count (degrees, length unit).
    """

    source: str
    joint_names: list
    parents: np.ndarray
    offsets: np.ndarray
    channels: list
    end_sites: dict = field(default_factory=dict)
    frame_time: float = 1.0 / 120.0
    values: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    @property
    def name(self) -> str:
        return Path(self.source).stem

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_frames(self) -> int:
        return int(self.values.shape[0])

    @property
    def fps(self) -> float:
        """1 / frame_time, snapped to the nearest integer when within 1e-4 relative (a six-decimal
        ``0.008333`` reads as 120.005 fps, meant as 120)."""
        f = 1.0 / self.frame_time
        r = round(f)
        return float(r) if r > 0 and abs(f - r) <= 1e-4 * r else f

    @property
    def duration(self) -> float:
        return max(self.num_frames - 1, 0) / self.fps

    def index(self, name: str) -> int:
        return self.joint_names.index(name)

    def _columns(self):
        starts = np.cumsum([0] + [len(c) for c in self.channels])
        return starts[:-1]

    def local_transforms(self, values: np.ndarray | None = None):
        """Local rotations (F, J, 3, 3) and translations (F, J, 3) from channel ``values`` (F, C)
        (default: the clip's)."""
        v = self.values if values is None else np.atleast_2d(np.asarray(values, dtype=np.float64))
        f = v.shape[0]
        rot = np.broadcast_to(np.eye(3), (f, self.num_joints, 3, 3)).copy()
        tra = np.broadcast_to(self.offsets, (f, self.num_joints, 3)).copy()
        for j, (chans, c0) in enumerate(zip(self.channels, self._columns())):
            for c, ch in enumerate(chans):
                x = v[:, c0 + c]
                axis = "XYZ".index(ch[0])
                if ch.endswith("position"):
                    tra[:, j, axis] += x
                else:
                    rot[:, j] = rot[:, j] @ _axis_rotation(axis, np.radians(x))
        return rot, tra

    def forward_kinematics(self, values: np.ndarray | None = None):
        """World rotations (F, J, 3, 3) and joint positions (F, J, 3) of every frame (or of
        ``values``), in the file's world frame and length unit."""
        rot, tra = self.local_transforms(values)
        w_rot = np.empty_like(rot)
        w_pos = np.empty_like(tra)
        for j, p in enumerate(self.parents):
            if p < 0:
                w_rot[:, j], w_pos[:, j] = rot[:, j], tra[:, j]
            else:
                w_rot[:, j] = w_rot[:, p] @ rot[:, j]
                w_pos[:, j] = w_pos[:, p] + np.einsum("fab,fb->fa", w_rot[:, p], tra[:, j])
        return w_rot, w_pos

    def rest_positions(self) -> np.ndarray:
        """(J, 3) joint positions with every channel zero (the skeleton's rest pose)."""
        c = sum(len(ch) for ch in self.channels)
        return self.forward_kinematics(np.zeros((1, c)))[1][0]


def _axis_rotation(axis: int, ang: np.ndarray) -> np.ndarray:
    """(F, 3, 3) right-handed rotations about coordinate axis 0/1/2 by ``ang`` radians."""
    c, s = np.cos(ang), np.sin(ang)
    m = np.zeros(ang.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m[..., axis, axis] = 1.0
    m[..., i, i], m[..., i, j] = c, -s
    m[..., j, i], m[..., j, j] = s, c
    return m


# ---------------------------------------------------------------------------------------------
# Parser
# ---------------------------------------------------------------------------------------------


class _Lines:
    """Non-empty lines as (line number, tokens), with a cursor."""

    def __init__(self, text: str, source: str):
        self.source = source
        self.rows = [(i + 1, ln.split()) for i, ln in enumerate(text.splitlines()) if ln.strip()]
        self.pos = 0
        self.last = len(text.splitlines())

    def error(self, msg, line=None):
        if line is None:
            line = self.rows[self.pos][0] if self.pos < len(self.rows) else self.last
        return BvhError(self.source, line, msg)

    def next(self, what):
        if self.pos >= len(self.rows):
            raise self.error(f"unexpected end of file, expected {what}")
        row = self.rows[self.pos]
        self.pos += 1
        return row

    def peek(self):
        return self.rows[self.pos] if self.pos < len(self.rows) else (self.last, [])


def _floats(lines, line, toks, n, what):
    if len(toks) != n:
        raise lines.error(f"{what}: expected {n} numbers, got {len(toks)}", line)
    try:
        return [float(t) for t in toks]
    except ValueError:
        bad = next(t for t in toks if not _is_float(t))
        raise lines.error(f"{what}: {bad!r} is not a number", line) from None


def _is_float(t):
    try:
        float(t)
        return True
    except ValueError:
        return False


def parse_bvh(text: str, source: str = "<string>") -> BvhClip:
    """Parse BVH text (see the module docstring); ``source`` names it in errors."""
    lines = _Lines(text, source)
    line, toks = lines.next("HIERARCHY")
    if toks[0].upper() != "HIERARCHY":
        raise lines.error(f"expected HIERARCHY, got {toks[0]!r}", line)
    names, parents, offsets, channels, end_sites = [], [], [], [], {}

    def block(parent, keyword_line, keyword, name):
        line, toks = lines.next("'{'")
        if toks != ["{"]:
            raise lines.error(f"expected '{{' after {keyword} {name}, got {' '.join(toks)!r}", line)
        is_end = keyword == "End"
        offset, chans, me = None, None, None
        if not is_end:
            if name in names:
                raise lines.error(f"joint {name!r} is defined twice", keyword_line)
            me = len(names)
            names.append(name)
            parents.append(parent)
            offsets.append(None)
            channels.append(())
        while True:
            line, toks = lines.next("'}'")
            key = toks[0]
            if key == "}":
                break
            if key.upper() == "OFFSET":
                if offset is not None:
                    raise lines.error("OFFSET given twice", line)
                offset = _floats(lines, line, toks[1:], 3, "OFFSET")
            elif key.upper() == "CHANNELS":
                if is_end:
                    raise lines.error("an End Site has no CHANNELS", line)
                if chans is not None:
                    raise lines.error("CHANNELS given twice", line)
                if len(toks) < 2 or not toks[1].isdigit():
                    raise lines.error("CHANNELS: expected a channel count", line)
                n = int(toks[1])
                if len(toks) - 2 != n:
                    raise lines.error(f"CHANNELS: count says {n}, {len(toks) - 2} names follow", line)
                chans = []
                for c in toks[2:]:
                    if c.lower() not in _CHANNEL_BY_LOWER:
                        raise lines.error(f"CHANNELS: unknown channel {c!r} (known: {', '.join(_CHANNELS)})", line)
                    chans.append(_CHANNEL_BY_LOWER[c.lower()])
                if len(set(chans)) != len(chans):
                    raise lines.error("CHANNELS: a channel is listed twice", line)
            elif key.upper() == "JOINT":
                if is_end:
                    raise lines.error("an End Site has no children", line)
                if len(toks) < 2:
                    raise lines.error("JOINT without a name", line)
                block(me, line, "JOINT", " ".join(toks[1:]))
            elif key == "End":
                if is_end:
                    raise lines.error("an End Site has no children", line)
                if len(toks) != 2 or toks[1] != "Site":
                    raise lines.error(f"expected 'End Site', got {' '.join(toks)!r}", line)
                block(me, line, "End", "Site")
            else:
                raise lines.error(f"unexpected {key!r} inside {keyword} {name}", line)
        if offset is None:
            raise lines.error(f"{keyword} {name} has no OFFSET", keyword_line)
        if is_end:
            end_sites[parent] = np.array(offset)
        else:
            offsets[me] = offset
            channels[me] = tuple(chans or ())

    line, toks = lines.next("ROOT")
    if toks[0].upper() != "ROOT" or len(toks) < 2:
        raise lines.error(f"expected 'ROOT <name>', got {' '.join(toks)!r}", line)
    block(-1, line, "ROOT", " ".join(toks[1:]))

    line, toks = lines.next("MOTION")
    if toks[0].upper() == "ROOT":
        raise lines.error("only one ROOT is supported", line)
    if toks[0].upper() != "MOTION":
        raise lines.error(f"expected MOTION, got {toks[0]!r}", line)
    line, toks = lines.next("'Frames: <n>'")
    if len(toks) != 2 or toks[0] != "Frames:" or not toks[1].isdigit():
        raise lines.error(f"expected 'Frames: <count>', got {' '.join(toks)!r}", line)
    num_frames = int(toks[1])
    line, toks = lines.next("'Frame Time: <seconds>'")
    if len(toks) != 3 or toks[:2] != ["Frame", "Time:"] or not _is_float(toks[2]) or not float(toks[2]) > 0:
        raise lines.error(f"expected 'Frame Time: <seconds>' (positive), got {' '.join(toks)!r}", line)
    frame_time = float(toks[2])

    ncol = sum(len(c) for c in channels)
    rows = lines.rows[lines.pos:]
    if len(rows) < num_frames:
        raise lines.error(f"the header says {num_frames} frames, the file holds {len(rows)}", lines.last)
    if len(rows) > num_frames:
        raise lines.error(f"the header says {num_frames} frames, more lines follow", rows[num_frames][0])
    values = np.empty((num_frames, ncol))
    for f, (line, toks) in enumerate(rows):
        if len(toks) != ncol:
            raise lines.error(f"frame {f}: expected {ncol} channel values, got {len(toks)}", line)
        try:
            values[f] = [float(t) for t in toks]
        except ValueError:
            bad = next(t for t in toks if not _is_float(t))
            raise lines.error(f"frame {f}: {bad!r} is not a number", line) from None
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(values), axis=1))[0])
        raise lines.error(f"frame {bad}: non-finite value", rows[bad][0])
    return BvhClip(source=source, joint_names=names, parents=np.array(parents, dtype=np.int64),
                   offsets=np.array(offsets, dtype=np.float64).reshape(-1, 3), channels=channels,
                   end_sites=end_sites, frame_time=frame_time, values=values)


def load_bvh(path: str | os.PathLike) -> BvhClip:
    """Read a BVH file (:func:`parse_bvh`); errors name ``path`` and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except UnicodeDecodeError as exc:
        raise BvhError(path, None, f"not a text file ({exc})") from None
    return parse_bvh(text, str(path))


# ---------------------------------------------------------------------------------------------
# Retargeting
# ---------------------------------------------------------------------------------------------

#: CMU joint names of the ASF-style BVH conversions → the built-in rig's (cgspeed-style) names.
#: Several names exist in both schemes for different joints (``LeftShoulder`` is the upper arm
#: here and the clavicle in the rig; ``Neck`` is the rig's ``Neck1``), so a scheme is applied whole.
CMU_ASF_TO_RIG = {
    "Hips": "Hips", "lowerback": "LowerBack", "Chest": "Spine", "Chest2": "Spine1",
    "lowerneck": "Neck", "Neck": "Neck1", "Head": "Head",
    **{f"{s[0].upper()}HipJoint": f"{s[0].upper()}HipJoint" for s in _SIDES},
    **{a.format(S=s.capitalize(), s=s[0], U=s[0].upper()): b.format(S=s.capitalize(), U=s[0].upper())
       for s in _SIDES for a, b in (
           ("{S}Hip", "{S}UpLeg"), ("{S}Knee", "{S}Leg"), ("{S}Ankle", "{S}Foot"), ("{S}Toe", "{S}ToeBase"),
           ("{S}Collar", "{S}Shoulder"), ("{S}Shoulder", "{S}Arm"), ("{S}Elbow", "{S}ForeArm"),
           ("{S}Wrist", "{S}Hand"), ("{s}hand", "{S}FingerBase"), ("{U}Fingers", "{S}HandFinger1"),
           ("{U}Thumb", "{U}Thumb"))},
}

#: Roles whose bone *direction* is matched at rest (see :func:`retarget_bvh`): (role, end role).
_DIRECTION_ROLES = tuple((f"{s}_{a}", f"{s}_{b}") for s in _SIDES for a, b in (
    ("upper_arm", "forearm"), ("forearm", "hand"), ("hand", "fingers"),
    ("upper_leg", "lower_leg"), ("lower_leg", "foot"), ("foot", "toe")))


def _joint_map(clip: BvhClip, model_names, joint_map):
    """BVH joint index → model joint index."""
    where = {n: i for i, n in enumerate(model_names)}
    if joint_map is not None:
        schemes = [dict(joint_map)]
    else:
        base = [{n: n for n in clip.joint_names}, {n: CMU_ASF_TO_RIG.get(n, n) for n in clip.joint_names}]
        schemes = list(base)
        # through the role tables: rig (CMU) names → the same roles' joints in another scheme
        for table, roles in ROLE_TABLES.items():
            if table == "cmu":
                continue
            rig_to = {}
            for role, rig_names in ROLE_TABLES["cmu"].items():
                for a, b in zip(rig_names, roles[role]):
                    rig_to[a] = b
            schemes += [{n: rig_to[t] for n, t in sch.items() if t in rig_to} for sch in base]
    best = None
    for scheme in schemes:
        m = {}
        for b, n in enumerate(clip.joint_names):
            target = scheme.get(n)
            if target is None:
                continue
            if target not in where:
                if joint_map is not None:
                    raise ValueError(f"joint_map: {n!r} → {target!r}, which the model does not have")
                continue
            if where[target] in m.values():
                continue
            m[b] = where[target]
        if best is None or len(m) > len(best):
            best = m
    if not best:
        raise ValueError(f"{clip.source}: no BVH joint name matches the model's joints "
                         f"(BVH: {', '.join(clip.joint_names[:6])}, ...; model: {', '.join(model_names[:6])}, ...)")
    return best


def _snap_axis(v):
    """The signed coordinate axis nearest to direction ``v``."""
    v = _unit(v)
    i = int(np.argmax(np.abs(v)))
    out = np.zeros(3)
    out[i] = np.sign(v[i])
    return out


def _bone_end(clip, rest, b, b_end):
    """Rest position of the end of the BVH bone b → b_end; walks past zero-length links
    (CMU's ``lowerneck`` and ``lhand`` sit on their parents) to the first joint that is away."""
    cur = b_end
    while np.linalg.norm(rest[cur] - rest[b]) < 1e-6:
        kids = np.flatnonzero(clip.parents == cur)
        if kids.size == 0:
            return None
        cur = int(kids[0])
    return rest[cur]


def retarget_bvh(clip: BvhClip, model, *, fps: float = 30.0, scale: float | None = None,
                 joint_map: dict | None = None, betas=None, name: str | None = None,
                 palm_twist: bool = False) -> Motion:
    """Retarget a BVH clip onto an SMPL-format model by joint name; returns a :class:`Motion` at ``fps``.

    Names. BVH joint → model joint by name, in the scheme that matches most joints: identical
    names, :data:`CMU_ASF_TO_RIG` (the CMU ASF-style names), or either of those carried through
    :data:`ROLE_TABLES` onto another naming (so CMU clips also drive SMPL-named models: role by
    role, a chain's joints pairing off from its root, so SMPL's single ``neck`` takes the rig's
    ``Neck``, CMU's ``lowerneck``) — or an explicit ``joint_map`` {bvh name: model name}. Model joints without a BVH joint keep their rest local rotation (they
    follow their parent). BVH joints without a model joint are folded into the nearest mapped
    descendant: world rotations are transferred, so an unmapped BVH joint's rotation still reaches
    every mapped joint below it; unmapped BVH leaves are ignored.

    Frames. The BVH world frame is turned into the model's by the axis permutation ``C`` that
    takes the BVH rest skeleton's up (hips → head) to +Y and its left (right hip → left hip) to +X
    (identity for CMU: +Y up, facing +Z, left at +X).

    Rest alignment. The BVH rest (all channels zero) and the model rest differ (CMU's arms hang
    straight down, its legs splay; the built-in body stands in an A-pose with bent elbows). Each
    model joint j gets a rest alignment A_j, and its world rotation is
    ``W_j = C R_bvh(j) Cᵀ · A_j``, so at the BVH rest (R_bvh = I) the model stands in the BVH's
    rest posture. For the limb bones (upper arm, forearm, hand, thigh, shin, foot) and the spine
    chain, ``A_j = arc(A_parent d_model(j) → C d_bvh(j)) · A_parent`` with ``d`` the rest bone
    direction (joint → its next joint in the role chain) and ``arc`` the shortest-arc rotation:
    the bone is swung, without twist relative to its parent, onto the BVH bone, so posed model
    bones point where the BVH bones point. The other joints (pelvis, the CMU hip links, neck,
    head, clavicles, toes, fingers) take ``A_j = A_parent``: their joints sit at different places
    in the two skeletons (the CMU clavicle starts at the spine, the rig's near the shoulder), so
    their rest directions are not comparable and only the BVH's rotation *about the rest* is
    transferred. With ``palm_twist`` each forearm and hand are then turned about the forearm so
    the model's thumb lies where the BVH's thumb does (:func:`_twist_palms`): the arc alone
    leaves the palm's roll to chance. Off by default: the body fit's hypotheses, its relaxed pose
    and the built-in synthetic motions aim their bones by the same shortest arcs, so their palms
    share the arc's roll; with the twist the CMU walk's hands keep the actor's roll, ~43° from
    theirs, and the tracker did worse on it (2026-12-24, 150 frames 640×480, "track": 18.2 cm
    mean of per-frame maxima, 128 frames over 10 cm, against 13.0 cm and 67 without — the
    forearm twist it must then find is hardly seen in depth), though without the twist the
    clip's elbow motion bends the model's forearms sideways past the prior's limits. Local
    rotations are then ``θ_j = W_parentᵀ W_j``.

    Root translation. The BVH root trajectory, scaled by ``scale`` (default: the model's leg
    length over the BVH's, thigh + shin averaged over both sides), relative to the first frame's
    horizontal position (the body starts where it stands in the model frame), and shifted
    vertically so the lowest foot joint over the whole clip sits at the model's rest foot height.

    Resampling from the clip's rate (CMU: 120 fps) to ``fps`` slerps joint rotations.
    """
    d = _model_data(model)
    names = list(d.joint_names)
    parents = np.asarray(d.parents)
    k = len(names)
    roles = roles_for(names)
    bmap = _joint_map(clip, names, joint_map)              # bvh index → model index
    inv = {mj: b for b, mj in bmap.items()}                # model index → bvh index
    if 0 not in inv:
        raise ValueError(f"{clip.source}: the model's root {names[0]!r} has no BVH joint")
    jrest = rest_joints(model, betas)
    brest = clip.rest_positions()

    def bvh_of(role):
        return inv.get(roles.joint(role)) if roles.has(role) else None

    # world frame: BVH up and left axes onto the model's +Y and +X
    head, lhip, rhip = bvh_of("head"), bvh_of("left_upper_leg"), bvh_of("right_upper_leg")
    c = np.eye(3)
    if head is not None and lhip is not None and rhip is not None:
        up = _snap_axis(brest[head] - brest[inv[0]])
        left = _snap_axis(brest[lhip] - brest[rhip])
        if abs(up @ left) > 0.5:
            raise ValueError(f"{clip.source}: cannot tell the rest skeleton's up from its left")
        # rows: the model's x, y, z axes in BVH coordinates, so C @ left = +X and C @ up = +Y
        c = np.stack([left, up, np.cross(left, up)])
    # rest alignments A_j (model order, parents first); pairs: bone start → bone end joint
    pairs = {}
    for r0, r1 in _DIRECTION_ROLES:
        if roles.has(r0) and roles.has(r1):
            pairs[roles.joint(r0)] = roles.joint(r1)
    for j0, j1 in _spine_bones(roles):
        pairs[j0] = j1
    align = np.empty((k, 3, 3))
    for j, p in enumerate(parents):
        a_p = np.eye(3) if p < 0 else align[p]
        align[j] = a_p
        if j in pairs and j in inv and pairs[j] in inv:
            end = _bone_end(clip, brest, inv[j], inv[pairs[j]])
            if end is None:
                continue
            d_model = jrest[pairs[j]] - jrest[j]
            d_bvh = c @ (end - brest[inv[j]])
            if np.linalg.norm(d_model) < 1e-9:
                continue
            align[j] = _arc(a_p @ _unit(d_model), d_bvh) @ a_p
    if palm_twist:
        _twist_palms(align, clip, brest, c, d, jrest, parents, roles, inv, betas)

    w_bvh, p_bvh = clip.forward_kinematics()
    nf = clip.num_frames
    world = np.empty((nf, k, 3, 3))
    for j, p in enumerate(parents):
        if j in inv:
            world[:, j] = c @ w_bvh[:, inv[j]] @ c.T @ align[j]
        else:
            world[:, j] = np.eye(3) if p < 0 else world[:, p]
    local = world_to_local(world, parents)
    poses = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_rotvec().reshape(nf, 3 * k)

    if scale is None:
        scale = _leg_length(jrest, roles, lambda j: jrest[j]) / _leg_length(
            brest, roles, lambda j: brest[inv[j]] if j in inv else None, bvh=True)
    root = (c @ p_bvh[:, inv[0]].T).T * float(scale)
    trans = root - jrest[0]
    trans[:, [0, 2]] = root[:, [0, 2]] - root[0, [0, 2]]
    motion = Motion(name or clip.name, clip.fps, poses, trans, names).resample(fps)

    # vertical: the lowest foot joint over the clip at the model's rest foot height
    feet = [roles.joint(f"{s}_{r}") for s in _SIDES for r in ("foot", "toe") if roles.has(f"{s}_{r}")]
    pos = _fk(jrest, parents, local_to_world(motion.rotations(), parents), motion.trans)
    motion.trans[:, 1] += jrest[feet, 1].min() - pos[:, feet, 1].min()
    return motion


def _thumb_reference(d, jrest, betas, hand, thumb, d_hand):
    """The model's palm reference at rest: the thumb's vertices' centroid from the wrist, the
    part perpendicular to the hand bone ``d_hand`` (unit), or None."""
    w = d.weights.tocsc()[:, thumb].toarray().ravel()
    sel = w > 0.5
    if sel.sum() < 3:
        return None
    v = np.asarray(d.v_template, np.float64)[sel]
    if betas is not None:
        b = np.asarray(betas, np.float64).reshape(-1)
        v = v + np.einsum("ncb,b->nc", d.shapedirs[sel][:, :, : b.shape[0]], b)
    u = v.mean(0) - jrest[hand]
    u = u - (u @ d_hand) * d_hand
    return u if np.linalg.norm(u) > 1e-4 else None


def _twist_palms(align, clip, brest, c, d, jrest, parents, roles, inv, betas):
    """Turn each side's forearm and hand alignments about the BVH forearm so the model's thumb
    lies where the BVH's thumb does (in place). The shortest arc leaves a bone's twist to chance:
    the built-in body's hand, which points forward at its rest and down at CMU's, comes out with
    its thumb 43° round from the BVH's, so the BVH's wrist and elbow motion turns the model's hand
    and forearm about the wrong axes (on CMU 131_01 the forearms swung sideways 26–34° past the
    prior's limits, the right hand's side deviation reached 99°; with the twist: forearms inside,
    the hand 87° — the clip's own wrist channels are that wild). The turn is about the BVH
    forearm's rest direction; the hand, aligned by the arc from its parent, turns with it (the arc
    commutes with a rotation about its target when the BVH hand continues the forearm, as CMU's
    does), and a remainder, if any, is taken at the hand. Needs a thumb joint on both sides with vertices
    skinned to it and a BVH thumb with an End Site; a side without them is left as it was."""
    names = list(d.joint_names)
    # the BVH's rest world rotations (every channel zero)
    w_rest, _ = clip.forward_kinematics(np.zeros((1, sum(len(ch) for ch in clip.channels))))
    for side in _SIDES:
        U = side[0].upper()
        if not all(roles.has(f"{side}_{r}") for r in ("forearm", "hand", "fingers")):
            continue
        fore, hand, fing = (roles.joint(f"{side}_{r}") for r in ("forearm", "hand", "fingers"))
        thumb = next((names.index(n) for n in (f"{U}Thumb", f"{side}_thumb") if n in names), None)
        if thumb is None or hand not in inv or fing not in inv or thumb not in inv or fore not in inv:
            continue
        bt = inv[thumb]
        if bt not in clip.end_sites:
            continue
        d_hand = _unit(jrest[fing] - jrest[hand])
        u_model = _thumb_reference(d, jrest, betas, hand, thumb, d_hand)
        end = _bone_end(clip, brest, inv[hand], inv[fing])
        if u_model is None or end is None:
            continue
        d_bvh = _unit(c @ (end - brest[inv[hand]]))
        # the BVH thumb's tip direction at rest (world rotation of its joint, then the End Site)
        u_bvh = c @ (w_rest[0, bt] @ clip.end_sites[bt])
        u_bvh = u_bvh - (u_bvh @ d_bvh) * d_bvh
        if np.linalg.norm(u_bvh) < 1e-6:
            continue
        end_f = _bone_end(clip, brest, inv[fore], inv[hand])
        axis = _unit(c @ (end_f - brest[inv[fore]])) if end_f is not None else d_bvh
        for top, ax in ((fore, axis), (hand, d_bvh)):
            a = align[hand] @ u_model
            a = a - (a @ d_bvh) * d_bvh
            if np.linalg.norm(a) < 1e-9:
                break
            a, b = _unit(a), _unit(u_bvh)
            rot = Rotation.from_rotvec(ax * np.arctan2(np.cross(a, b) @ d_bvh, a @ b)).as_matrix()
            # the turned joint's subtree (parents precede children)
            sub = {top}
            for k in range(top + 1, len(parents)):
                if parents[k] in sub:
                    sub.add(k)
            for k in sub:
                align[k] = rot @ align[k]


def _spine_bones(roles):
    """(joint, next joint) along the spine chain, the last one ending at the neck's first joint."""
    chain = list(roles.chain("spine")) + [roles.chain("neck")[0]]
    return list(zip(chain[:-1], chain[1:]))


def _leg_length(points, roles, pos, bvh=False):
    total, n = 0.0, 0
    for s in _SIDES:
        js = [roles.joint(f"{s}_{r}") for r in ("upper_leg", "lower_leg", "foot")]
        ps = [pos(j) for j in js]
        if any(p is None for p in ps):
            continue
        total += np.linalg.norm(ps[1] - ps[0]) + np.linalg.norm(ps[2] - ps[1])
        n += 1
    if n == 0:
        raise ValueError("cannot measure the legs: the BVH lacks the thigh/shin joints; pass scale=")
    return total / n
