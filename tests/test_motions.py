"""Motions for the synthetic generator: BVH parsing and retargeting, procedural motions.

References are independent of the code under test: BVH forward kinematics redone here with
scipy's Euler rotations from offsets read straight off the file text, hand-computed positions for
a tiny BVH, and posed joints from ``SMPLModel.forward`` (the Taichi pass) for the retargeted and
procedural poses.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import SHARED, TOL_F64
from body_reference import random_model

from tifusion.body.io import SMPL_JOINT_NAMES
from tifusion.synth.bvh import CMU_ASF_TO_RIG, BvhError, load_bvh, parse_bvh, retarget_bvh
from tifusion.synth.motions import (MOTION_NAMES, Motion, joint_positions, make_motion, rest_joints,
                                    roles_for)

MOCAP = SHARED / "data" / "mocap"
CLIPS = {"walk": "cmu_scaled_131_01.bvh", "hop": "cmu_scaled_131_03.bvh"}

TOL_POS = 1e-5       # float32 forward pass against float64 FK, metres
TOL_ANG = 1e-6       # radians, float64 rotation algebra
TOL_FLOOR = 0.01     # the squat's feet: lowest foot joint within 1 cm of its rest height
MAX_ANG_VEL = 6.0    # rad/s, procedural motions at speed 1 and 30 fps
MIN_COS = 0.95       # retargeted bone directions against the BVH's

SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)


# ---- fixtures ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model():
    from tifusion import SMPLModel

    return SMPLModel.builtin()


@pytest.fixture(scope="module")
def smpl_data():
    """A small random SMPL-format model with SMPL's 24 joints, names and tree."""
    data = random_model(seed=3, n=400, parents=SMPL_PARENTS, b=4, posedirs=False)
    data.joint_names = list(SMPL_JOINT_NAMES)
    return data


def _clip_path(key):
    path = MOCAP / CLIPS[key]
    if not path.exists():
        pytest.skip(f"mocap clip {path} is not available (shared data folder absent)")
    return path


@pytest.fixture(scope="module")
def clips():
    return {k: load_bvh(_clip_path(k)) for k in CLIPS}


@pytest.fixture(scope="module")
def retargeted(clips, model):
    return {k: retarget_bvh(c, model, fps=30) for k, c in clips.items()}


def _idx(model, *names):
    return [model.joint_names.index(n) for n in names]


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ---- BVH parser -------------------------------------------------------------------------------


def _header(text):
    """Frames, frame time, per-joint channel lists and joint OFFSETs, read off the text by regex."""
    frames = int(re.search(r"^\s*Frames:\s*(\d+)", text, re.M).group(1))
    ftime = float(re.search(r"^\s*Frame Time:\s*([0-9.eE+-]+)", text, re.M).group(1))
    chans = [tuple(m.group(2).split()) for m in re.finditer(r"^\s*CHANNELS\s+(\d+)\s+(.*)$", text, re.M)]
    # an OFFSET belongs to a joint unless the line before the '{' says "End Site"
    lines = text.splitlines()
    offsets = []
    for i, ln in enumerate(lines):
        if ln.strip().startswith("OFFSET") and not lines[i - 2].strip().startswith("End Site"):
            offsets.append([float(x) for x in ln.split()[1:4]])
    return frames, ftime, chans, np.array(offsets)


@pytest.mark.parametrize("key", sorted(CLIPS))
def test_bvh_header_and_channels(key):
    path = _clip_path(key)
    clip = load_bvh(path)
    frames, ftime, chans, offsets = _header(path.read_text())
    assert clip.num_frames == frames and clip.values.shape == (frames, sum(len(c) for c in chans))
    assert clip.frame_time == ftime and clip.fps == 120.0
    assert clip.num_joints == 31 and len(set(clip.joint_names)) == 31
    assert [tuple(c) for c in clip.channels] == chans
    assert clip.channels[0] == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert clip.channels[clip.index("LeftElbow")] == ("Zrotation", "Xrotation", "Yrotation")
    assert clip.channels[clip.index("LeftKnee")] == ("Zrotation", "Yrotation", "Xrotation")
    np.testing.assert_allclose(clip.offsets, offsets, atol=TOL_F64)
    assert clip.parents[0] == -1 and all(clip.parents[j] < j for j in range(1, 31))


def test_bvh_fk_matches_independent_fk(clips):
    """World joint positions against a numpy FK from the file's offsets and scipy Euler angles."""
    clip = clips["walk"]
    frames = [0, 311, 640, clip.num_frames - 1]
    _, pos = clip.forward_kinematics(clip.values[frames])
    cols = np.cumsum([0] + [len(c) for c in clip.channels])
    for n, f in enumerate(frames):
        v = clip.values[f]
        world_r, world_p = [None] * clip.num_joints, [None] * clip.num_joints
        for j, p in enumerate(clip.parents):
            ch = clip.channels[j]
            vals = v[cols[j]: cols[j + 1]]
            rot_names = [c[0] for c in ch if c.endswith("rotation")]
            rot_vals = [x for c, x in zip(ch, vals) if c.endswith("rotation")]
            loc = Rotation.from_euler("".join(rot_names), rot_vals, degrees=True).as_matrix()  # intrinsic
            t = clip.offsets[j] + np.array([dict(zip(ch, vals)).get(a + "position", 0.0) for a in "XYZ"])
            if p < 0:
                world_r[j], world_p[j] = loc, t
            else:
                world_r[j], world_p[j] = world_r[p] @ loc, world_p[p] + world_r[p] @ t
        np.testing.assert_allclose(pos[n], np.array(world_p), atol=1e-9)
    # bone lengths are the offsets' lengths in every frame
    _, allpos = clip.forward_kinematics()
    for j in range(1, clip.num_joints):
        length = np.linalg.norm(allpos[:, j] - allpos[:, clip.parents[j]], axis=1)
        np.testing.assert_allclose(length, np.linalg.norm(clip.offsets[j]), atol=1e-9)


TINY = """HIERARCHY
ROOT Base
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT Arm
  {
    OFFSET 0 1 0
    CHANNELS 3 {order}
    JOINT Tip
    {
      OFFSET 1 0 0
      CHANNELS 3 Zrotation Yrotation Xrotation
      End Site
      {
        OFFSET 0 0 2
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 0 0 0 0 0 0 0 0 0 0 0
1 2 3 90 0 0 {a} {b} 0 0 0 0
"""


@pytest.mark.parametrize("order, a, b, tip", [
    # frame 1: Base at (1, 2, 3) turned Rz(90), so Arm (offset (0,1,0)) sits at (0, 2, 3); the
    # Tip offset (1, 0, 0) goes through Arm's local rotation (first listed channel = a, second = b)
    # and then Rz(90). Worked by hand:
    ("Xrotation Yrotation Zrotation", 0, 90, (0.0, 2.0, 2.0)),   # Ry90 x̂ = -ẑ; Rz90 (-ẑ) = -ẑ
    ("Xrotation Yrotation Zrotation", 90, 90, (-1.0, 2.0, 3.0)),  # Rx90 Ry90 x̂ = Rx90 (-ẑ) = ŷ; Rz90 ŷ = -x̂
    ("Yrotation Xrotation Zrotation", 90, 90, (0.0, 2.0, 2.0)),   # Ry90 Rx90 x̂ = Ry90 x̂ = -ẑ
])
def test_bvh_tiny_known_rotation(order, a, b, tip):
    text = TINY.replace("{order}", order).replace("{a}", str(a)).replace("{b}", str(b))
    clip = parse_bvh(text, "tiny.bvh")
    assert clip.joint_names == ["Base", "Arm", "Tip"] and list(clip.parents) == [-1, 0, 1]
    assert clip.fps == 25.0 and clip.num_frames == 2
    np.testing.assert_allclose(clip.end_sites[2], [0, 0, 2])
    _, pos = clip.forward_kinematics()
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [0, 1, 0], [1, 1, 0]], atol=TOL_F64)
    np.testing.assert_allclose(pos[1, 0], [1, 2, 3], atol=TOL_F64)
    np.testing.assert_allclose(pos[1, 1], [0, 2, 3], atol=TOL_F64)
    np.testing.assert_allclose(pos[1, 2], tip, atol=TOL_F64)


def _malformed_cases():
    good = TINY.replace("{order}", "Xrotation Yrotation Zrotation").replace("{a}", "0").replace("{b}", "0")
    lines = good.splitlines()
    n_frame1 = len(lines)                       # last line: the second frame

    def with_line(i, new):
        out = list(lines)
        out[i - 1] = new
        return "\n".join(out) + "\n"

    return [
        ("offset not a number", with_line(8, "    OFFSET 0 one 0"), 8, "not a number"),
        ("unknown channel", with_line(9, "    CHANNELS 3 Xrotation Yrotation Wrotation"), 9, "unknown channel"),
        ("channel count", with_line(9, "    CHANNELS 4 Xrotation Yrotation Zrotation"), 9, "count says 4"),
        ("short frame", with_line(n_frame1, "1 2 3 90 0 0 0 0"), n_frame1, "expected 12 channel values"),
        ("bad value", with_line(n_frame1, "1 2 3 90 0 0 0 x 0 0 0 0"), n_frame1, "'x' is not a number"),
        ("frame count", good.replace("Frames: 2", "Frames: 3"), n_frame1, "says 3 frames"),
        ("missing brace", "\n".join(lines[:8]) + "\n", 8, "unexpected end of file"),
        ("no hierarchy", "ROOT Base\n{\n", 1, "expected HIERARCHY"),
    ]


@pytest.mark.parametrize("case", _malformed_cases(), ids=lambda c: c[0])
def test_bvh_malformed_names_file_and_line(tmp_path, case):
    _, text, line, words = case
    path = tmp_path / "broken_clip.bvh"
    path.write_text(text)
    with pytest.raises(BvhError) as err:
        load_bvh(path)
    assert str(err.value).startswith(f"{path}:{line}: "), str(err.value)
    assert words in str(err.value)
    assert err.value.line == line


# ---- retargeting ------------------------------------------------------------------------------

MAJOR_BONES = [("LeftArm", "LeftForeArm"), ("RightArm", "RightForeArm"), ("LeftForeArm", "LeftHand"),
               ("RightForeArm", "RightHand"), ("LeftUpLeg", "LeftLeg"), ("RightUpLeg", "RightLeg"),
               ("LeftLeg", "LeftFoot"), ("RightLeg", "RightFoot"), ("LowerBack", "Spine"), ("Spine", "Spine1")]


@pytest.mark.parametrize("key", sorted(CLIPS))
def test_retarget_bone_directions_match_bvh(clips, retargeted, model, key):
    """Posed model bones (SMPLModel.forward) point where the BVH bones point (world frames agree)."""
    clip, motion = clips[key], retargeted[key]
    _, bpos = clip.forward_kinematics()
    inv = {CMU_ASF_TO_RIG[n]: i for i, n in enumerate(clip.joint_names)}
    for f in np.linspace(0, motion.num_frames - 1, 5).astype(int):
        pose, trans = motion.frame(f)
        joints = model.forward(pose=pose, trans=trans).joints.astype(np.float64)
        for a, b in MAJOR_BONES:
            ia, ib = _idx(model, a, b)
            d_model = _unit(joints[ib] - joints[ia])
            d_bvh = _unit(bpos[4 * f, inv[b]] - bpos[4 * f, inv[a]])   # 120 fps → 30 fps: frame 4f
            assert d_model @ d_bvh >= MIN_COS, (key, f, a, b, d_model @ d_bvh)


def test_retarget_palm_twist(clips, retargeted, model):
    """The palm twist (an option) turns each forearm and hand about the forearm so the model's
    thumb lies where the BVH thumb does: at the BVH rest the posed model's thumb vertices (their centroid's
    part across the hand bone) point along the BVH thumb's End Site (float64 numpy here, not the
    retargeting's helpers); it moves no joint but the thumbs and finger bases (the bone
    directions are those without the twist) and brings the walk's forearms inside the prior's
    limits (on CMU 131_01 the shortest arc alone left them 26–34° outside)."""
    from tifusion.solvers.body_prior import pose_prior_arrays

    clip = clips["walk"]
    with_t, without = retarget_bvh(clip, model, fps=30, palm_twist=True), retargeted["walk"]
    d = model.data
    names = list(d.joint_names)
    _, bpos = clip.forward_kinematics()
    # 1. the twist is about the bones: every joint but the thumbs and finger bases stays put
    moved = {names.index(n) for n in ("LThumb", "RThumb", "LeftFingerBase", "RightFingerBase")}
    keep = [j for j in range(len(names)) if j not in moved]
    for f in (0, 40, 80):
        ja = model.forward(pose=with_t.frame(f)[0], trans=with_t.frame(f)[1]).joints.astype(np.float64)
        jb = model.forward(pose=without.frame(f)[0], trans=without.frame(f)[1]).joints.astype(np.float64)
        np.testing.assert_allclose(ja[keep], jb[keep], atol=2e-5)
    # 2. at the BVH rest (every channel zero) the model's thumb points along the BVH thumb
    rest = retarget_bvh(type(clip)(source=clip.source, joint_names=list(clip.joint_names),
                                   parents=clip.parents.copy(), offsets=clip.offsets.copy(),
                                   channels=list(clip.channels), end_sites=dict(clip.end_sites),
                                   frame_time=clip.frame_time, values=np.zeros((2, clip.values.shape[1]))),
                        model, fps=30, palm_twist=True)
    out = model.forward(pose=rest.frame(0)[0], trans=rest.frame(0)[1])
    verts, joints = out.vertices.astype(np.float64), out.joints.astype(np.float64)
    w = d.weights.tocsc()
    for side, hand, fing, thumb, bthumb in (("left", "LeftHand", "LeftHandFinger1", "LThumb", "LThumb"),
                                           ("right", "RightHand", "RightHandFinger1", "RThumb", "RThumb")):
        ih, i_f, it = names.index(hand), names.index(fing), names.index(thumb)
        axis = _unit(joints[i_f] - joints[ih])
        u = verts[w[:, it].toarray().ravel() > 0.5].mean(0) - joints[ih]
        u = _unit(u - (u @ axis) * axis)
        b = clip.end_sites[clip.index(bthumb)]                    # the rest world rotation is I
        b = _unit(b - (b @ axis) * axis)
        assert u @ b > np.cos(np.radians(2.0)), (side, np.degrees(np.arccos(np.clip(u @ b, -1, 1))))
    # 3. the forearms' prior coordinates: inside the limits with the twist, not without
    jr = rest_joints(model)
    pa = pose_prior_arrays(names, jr, d.parents)

    def excess(motion, name):
        k = names.index(name)
        phi = np.einsum("ab,tb->ta", pa["frames"][k], motion.poses.reshape(motion.num_frames, -1, 3)[:, k])
        return float(np.max(np.maximum(phi - pa["hi"][k], 0) + np.maximum(pa["lo"][k] - phi, 0)))

    for fore in ("LeftForeArm", "RightForeArm"):
        assert excess(with_t, fore) < np.radians(2.0), (fore, np.degrees(excess(with_t, fore)))
        assert excess(without, fore) > np.radians(15.0), (fore, np.degrees(excess(without, fore)))


def _rotated_clip(clip, m):
    """The same clip in a world frame turned by the rotation ``m`` (offsets, channels, root path)."""
    from tifusion.synth.bvh import BvhClip

    rot, _ = clip.local_transforms()
    values = clip.values.copy()
    cols = np.cumsum([0] + [len(c) for c in clip.channels])
    for j, ch in enumerate(clip.channels):
        rnames = [c for c in ch if c.endswith("rotation")]
        order = "".join(c[0] for c in rnames)
        ang = Rotation.from_matrix(m @ rot[:, j] @ m.T).as_euler(order, degrees=True)   # intrinsic
        pos = values[:, cols[j]: cols[j + 1]][:, [ch.index(a + "position") for a in "XYZ"]] \
            if "Xposition" in ch else None
        for i, c in enumerate(rnames):
            values[:, cols[j] + ch.index(c)] = ang[:, i]
        if pos is not None:
            new = pos @ m.T
            for i, a in enumerate("XYZ"):
                values[:, cols[j] + ch.index(a + "position")] = new[:, i]
    return BvhClip(source=clip.source, joint_names=list(clip.joint_names), parents=clip.parents.copy(),
                   offsets=clip.offsets @ m.T, channels=list(clip.channels),
                   end_sites={k: m @ v for k, v in clip.end_sites.items()}, frame_time=clip.frame_time,
                   values=values)


def test_retarget_undoes_the_bvh_world_frame(clips, retargeted, model):
    """A Z-up clip facing -X (same motion) retargets to the same model motion."""
    m = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])   # +Y up → +Z up, +Z front → -X
    assert abs(np.linalg.det(m) - 1.0) < TOL_F64
    clip = clips["walk"]
    turned = _rotated_clip(clip, m)
    np.testing.assert_allclose(turned.forward_kinematics(turned.values[:3])[1],
                               clip.forward_kinematics(clip.values[:3])[1] @ m.T, atol=1e-9)
    motion = retarget_bvh(turned, model, fps=30)
    r0 = Rotation.from_rotvec(motion.poses.reshape(-1, 3))
    r1 = Rotation.from_rotvec(retargeted["walk"].poses.reshape(-1, 3))
    assert (r0.inv() * r1).magnitude().max() < 1e-6
    np.testing.assert_allclose(motion.trans, retargeted["walk"].trans, atol=1e-9)


def test_retarget_onto_smpl_names(clips, smpl_data):
    """Through the role tables the CMU clip drives an SMPL-named skeleton, bones aligned."""
    clip = clips["walk"]
    motion = retarget_bvh(clip, smpl_data, fps=30)
    joints = joint_positions(smpl_data, motion)
    _, bpos = clip.forward_kinematics()
    bones = [("left_shoulder", "left_elbow", "LeftShoulder", "LeftElbow"),
             ("right_elbow", "right_wrist", "RightElbow", "RightWrist"),
             ("left_hip", "left_knee", "LeftHip", "LeftKnee"), ("right_knee", "right_ankle", "RightKnee", "RightAnkle"),
             ("spine1", "spine2", "lowerback", "Chest")]
    for a, b, ba, bb in bones:
        ia, ib = SMPL_JOINT_NAMES.index(a), SMPL_JOINT_NAMES.index(b)
        d_model = _unit(joints[:, ib] - joints[:, ia])
        d_bvh = _unit(bpos[::4, clip.index(bb)] - bpos[::4, clip.index(ba)])[: motion.num_frames]
        assert np.sum(d_model * d_bvh, axis=1).min() >= MIN_COS, (a, b)


def test_retarget_walk_moves_forward_feet_on_floor(clips, retargeted, model):
    clip, motion = clips["walk"], retargeted["walk"]
    joints = joint_positions(model, motion)
    feet = _idx(model, "LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")
    rest = rest_joints(model)
    floor = rest[feet, 1].min()
    # starts where the body stands in the model frame
    np.testing.assert_allclose(joints[0, 0, [0, 2]], rest[0, [0, 2]], atol=TOL_POS)
    # walks forward: along the pelvis' initial facing (its +Z), more than 2 m over the clip
    facing = Rotation.from_rotvec(motion.poses[0, :3]).apply([0.0, 0.0, 1.0])
    facing[1] = 0.0
    assert (joints[-1, 0] - joints[0, 0]) @ _unit(facing) > 2.0
    # the feet touch the floor and never go under it
    lowest = joints[:, feet, 1].min(axis=1)
    assert abs(lowest.min() - floor) < TOL_POS
    assert np.median(lowest) - floor < 0.06
    # the height of the lowest foot over time follows the BVH's, scaled (scale ≈ 1 here)
    _, bpos = clip.forward_kinematics()
    bfeet = [clip.index(n) for n in ("LeftAnkle", "LeftToe", "RightAnkle", "RightToe")]
    blow = bpos[::4, bfeet, 1].min(axis=1)[: motion.num_frames]
    assert np.percentile(np.abs((lowest - lowest.min()) - (blow - blow.min())), 90) < 0.03


def test_retarget_resampling_keeps_duration(clips, model):
    clip = clips["walk"]
    full = retarget_bvh(clip, model, fps=120)
    assert full.num_frames == clip.num_frames and abs(full.duration - clip.duration) < TOL_F64
    for fps in (30, 25):
        m = retarget_bvh(clip, model, fps=fps)
        assert m.fps == fps and abs(m.duration - clip.duration) < 1.0 / fps
        assert m.num_frames == int(np.floor(clip.duration * fps + 1e-6)) + 1
    # 30 fps frames are the 120 fps frames 4i (rotations exact, vertical shift may differ)
    m30 = retarget_bvh(clip, model, fps=30)
    r30 = Rotation.from_rotvec(m30.poses.reshape(-1, 3))
    r120 = Rotation.from_rotvec(full.poses[::4].reshape(-1, 3))
    assert np.abs((r30.inv() * r120).magnitude()).max() < TOL_ANG
    np.testing.assert_allclose(m30.trans[:, [0, 2]], full.trans[::4, [0, 2]], atol=TOL_ANG)


def test_retarget_explicit_map_and_scale(clips, model):
    clip = clips["walk"]
    auto = retarget_bvh(clip, model, fps=30)
    explicit = retarget_bvh(clip, model, fps=30, joint_map=CMU_ASF_TO_RIG)
    np.testing.assert_allclose(explicit.poses, auto.poses, atol=TOL_F64)
    doubled = retarget_bvh(clip, model, fps=30, scale=2.0)
    np.testing.assert_allclose(doubled.poses, auto.poses, atol=TOL_F64)
    step = np.linalg.norm(auto.trans[-1, [0, 2]])
    assert step > 1.0
    np.testing.assert_allclose(np.linalg.norm(doubled.trans[-1, [0, 2]]) / step, 2.0 / _default_scale(clip, model),
                               rtol=1e-9)
    with pytest.raises(ValueError, match="does not have"):
        retarget_bvh(clip, model, joint_map={"Hips": "pelvis"})


def _default_scale(clip, model):
    """Model thigh + shin over the BVH's, both sides averaged (the documented default)."""
    rest, brest = rest_joints(model), clip.rest_positions()

    def leg(p, a, b, c):
        return np.linalg.norm(p[b] - p[a]) + np.linalg.norm(p[c] - p[b])

    m = np.mean([leg(rest, *_idx(model, f"{s}UpLeg", f"{s}Leg", f"{s}Foot")) for s in ("Left", "Right")])
    b = np.mean([leg(brest, *(clip.index(f"{s}{n}") for n in ("Hip", "Knee", "Ankle"))) for s in ("Left", "Right")])
    return m / b


# ---- procedural motions -----------------------------------------------------------------------

FRAMES = 300      # 10 s at 30 fps: every motion completes at least one cycle


@pytest.fixture(scope="module")
def motions(model):
    return {n: make_motion(n, model, num_frames=FRAMES, fps=30) for n in MOTION_NAMES}


@pytest.fixture(scope="module")
def motion_joints(model, motions):
    return {n: joint_positions(model, m) for n, m in motions.items()}


def test_fk_matches_forward_pass(model, motions, motion_joints):
    for name, frames in (("squat", (45, 90)), ("arms", (60, 130)), ("turn", (40,))):
        for f in frames:
            pose, trans = motions[name].frame(f)
            out = model.forward(pose=pose, trans=trans)
            np.testing.assert_allclose(out.joints, motion_joints[name][f], atol=TOL_POS)


@pytest.mark.parametrize("name", MOTION_NAMES)
def test_motion_shape_start_and_smoothness(model, motions, name):
    m = motions[name]
    assert m.poses.shape == (FRAMES, 3 * model.num_joints) and m.trans.shape == (FRAMES, 3)
    assert m.joint_names == tuple(model.joint_names) and m.fps == 30 and m.name == name
    assert np.all(np.isfinite(m.poses)) and np.all(np.isfinite(m.trans))
    if name != "bind":     # every motion starts in the standing pose
        np.testing.assert_allclose(m.poses[0], motions["rest"].poses[0], atol=TOL_ANG)
    assert m.angular_velocity().max() <= MAX_ANG_VEL


def _arm_hang_deg(joints, model, side):
    ua, fa = _idx(model, f"{side}Arm", f"{side}ForeArm")
    d = _unit(joints[fa] - joints[ua])
    return np.degrees(np.arccos(-d[1])), d[0]


def test_rest_arms_hang_near_vertical(model, motion_joints):
    j = motion_joints["rest"][0]
    for side, sign in (("Left", 1), ("Right", -1)):
        ang, x = _arm_hang_deg(j, model, side)
        assert abs(ang - 10.0) < 1e-6 and np.sign(x) == sign     # 10° out to its own side
    # the bind pose is the A-pose: about 45° out
    ang, _ = _arm_hang_deg(motion_joints["bind"][0], model, "Left")
    assert 35.0 < ang < 55.0


def _yaw_deg(motion):
    fwd = Rotation.from_rotvec(motion.poses[:, :3]).apply([0.0, 0.0, 1.0])
    return np.degrees(np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2]))), fwd


def test_turn_reaches_half_turn_and_back(model, motions, motion_joints):
    yaw, fwd = _yaw_deg(motions["turn"])
    assert np.abs(fwd[:, 1]).max() < TOL_ANG                   # about the vertical only
    assert yaw.max() >= 90.0 and abs(yaw.max() - 180.0) < 1e-6
    assert abs(yaw[-1]) < 1e-6                                  # and back
    # the body really faces the other way: the left hand crosses to -X
    lh = _idx(model, "LeftHand")[0]
    half = int(np.argmax(yaw))
    assert motion_joints["turn"][0, lh, 0] > 0.15 and motion_joints["turn"][half, lh, 0] < -0.15
    onward, _ = _yaw_deg(make_motion("turn", model, num_frames=FRAMES, angle_deg=90, back=False))
    assert abs(onward[-1] - 180.0) < 1e-6 and np.all(np.diff(onward) >= -1e-9)


def test_wave_lifts_right_hand_above_head(model, motions, motion_joints):
    j = motion_joints["wave"]
    rh, lh, head, rsh = _idx(model, "RightHand", "LeftHand", "Head", "RightArm")
    peak = int(np.argmax(j[:, rh, 1] - j[:, head, 1]))
    out = model.forward(*([None] + list(motions["wave"].frame(peak))))
    assert out.joints[rh, 1] > out.joints[head, 1] + 0.05
    assert np.all(j[:, lh, 1] < j[:, rsh, 1])                  # the left arm stays down
    # the forearm oscillates: the hand sweeps side to side once raised (t > 1.5 s)
    x = j[45:, rh, 0] - j[45:, rsh, 0]
    assert x.max() - x.min() > 0.15
    assert np.sum(np.diff(np.sign(x - x.mean())) != 0) >= 8   # ~one sweep per half second


def test_squat_lowers_pelvis_feet_planted(model, motions, motion_joints):
    j = motion_joints["squat"]
    rest = rest_joints(model)
    feet = _idx(model, "LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")
    ankles = _idx(model, "LeftFoot", "RightFoot")
    assert rest[0, 1] - j[:, 0, 1].min() >= 0.15
    assert np.abs(j[:, feet, 1].min(axis=1) - rest[feet, 1].min()).max() < TOL_FLOOR
    assert np.abs(j[:, ankles][:, :, [0, 2]] - rest[ankles][:, [0, 2]]).max() < TOL_FLOOR
    bottom = int(np.argmin(j[:, 0, 1]))
    out = model.forward(*([None] + list(motions["squat"].frame(bottom))))
    assert abs(out.joints[feet, 1].min() - rest[feet, 1].min()) < TOL_FLOOR
    knees = _idx(model, "LeftLeg", "RightLeg")
    assert np.all(out.joints[knees, 2] > out.joints[ankles, 2] + 0.1)   # knees forward of the feet
    hands = _idx(model, "LeftHand", "RightHand")
    assert np.all(out.joints[hands, 2] > out.joints[13, 2] + 0.3)        # arms reach forward


def test_arms_up_then_crossed(model, motion_joints):
    j = motion_joints["arms"]
    lh, rh, head = _idx(model, "LeftHand", "RightHand", "Head")
    up = (j[:, lh, 1] > j[:, head, 1]) & (j[:, rh, 1] > j[:, head, 1])
    crossed = (j[:, lh, 0] < j[:, 0, 0]) & (j[:, rh, 0] > j[:, 0, 0])   # each hand past the midline
    assert up.any() and crossed.any()
    assert np.flatnonzero(up)[0] < np.flatnonzero(crossed)[0]           # up first, then crossed
    assert not (up & crossed).any()
    # then down again: the 7 s cycle ends in the standing pose
    np.testing.assert_allclose(j[210], j[0], atol=TOL_POS)


def test_walk_in_place_alternates(model, motion_joints):
    j = motion_joints["walk-in-place"]
    rest = rest_joints(model)
    kl, kr = _idx(model, "LeftLeg", "RightLeg")
    feet = _idx(model, "LeftFoot", "LeftToeBase", "RightFoot", "RightToeBase")
    left, right = j[:, kl, 1] - rest[kl, 1], j[:, kr, 1] - rest[kr, 1]
    assert left.max() > 0.1 and right.max() > 0.1
    assert np.all(np.minimum(left, right) < 0.005)                     # one leg always down
    assert np.corrcoef(left, right)[0, 1] < -0.3
    lifts_l = np.flatnonzero((left[1:-1] > left[:-2]) & (left[1:-1] >= left[2:]) & (left[1:-1] > 0.05))
    lifts_r = np.flatnonzero((right[1:-1] > right[:-2]) & (right[1:-1] >= right[2:]) & (right[1:-1] > 0.05))
    assert len(lifts_l) >= 5 and abs(len(lifts_l) - len(lifts_r)) <= 1
    merged = sorted([(f, "L") for f in lifts_l] + [(f, "R") for f in lifts_r])
    assert all(a[1] != b[1] for a, b in zip(merged, merged[1:]))       # L, R, L, R …
    assert np.abs(j[:, feet, 1].min(axis=1) - rest[feet, 1].min()).max() < TOL_POS


@pytest.mark.parametrize("name", ["walk-in-place", "wave", "squat"])
def test_speed_scales_time(model, motions, name):
    fast = make_motion(name, model, num_frames=FRAMES // 2, fps=30, speed=2.0)
    np.testing.assert_allclose(fast.poses, motions[name].poses[::2], atol=TOL_ANG)
    np.testing.assert_allclose(fast.trans, motions[name].trans[::2], atol=TOL_ANG)


def test_speed_halves_walk_period(model, motions):
    def period(m):
        k = _idx(model, "LeftLeg")[0]
        y = joint_positions(model, m)[:, k, 1]
        peaks = np.flatnonzero((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:]) & (y[1:-1] > y.min() + 0.05)) + 1
        return np.diff(peaks).mean() / m.fps
    slow = period(motions["walk-in-place"])
    fast = period(make_motion("walk-in-place", model, num_frames=FRAMES, speed=2.0))
    assert abs(slow - 1.4) < 1.0 / 30 and abs(fast - slow / 2) < 1.0 / 30


def _moving(motion, tol=1e-6):
    """Names of the joints whose local rotation changes over the motion."""
    r = motion.rotations()
    dev = np.linalg.norm((r - r[:1]).reshape(r.shape[0], r.shape[1], 9), axis=2).max(axis=0)
    return {motion.joint_names[j] for j in np.flatnonzero(dev > tol)}


ROLE_MOVES = {
    "rest": set(), "bind": set(),
    "wave": {"right_upper_arm", "right_forearm"},
    "turn": {"pelvis"},
    "squat": {"pelvis", "spine", "head"} | {f"{s}_{r}" for s in ("left", "right")
                                             for r in ("upper_leg", "lower_leg", "foot", "upper_arm", "forearm")},
    "arms": {f"{s}_{r}" for s in ("left", "right") for r in ("upper_arm", "forearm")},
    "walk-in-place": {f"{s}_{r}" for s in ("left", "right")
                      for r in ("upper_leg", "lower_leg", "foot", "upper_arm", "forearm")},
}


def _role_joints(roles, role_set):
    return {n for r in role_set for n in roles.names[r]}


@pytest.mark.parametrize("name", MOTION_NAMES)
def test_motions_drive_the_right_joints(model, motions, name):
    roles = roles_for(model)
    assert _moving(motions[name]) == _role_joints(roles, ROLE_MOVES[name])


@pytest.mark.parametrize("name", MOTION_NAMES)
def test_motions_on_smpl_named_model(smpl_data, name):
    m = make_motion(name, smpl_data, num_frames=120, fps=30)
    assert m.poses.shape == (120, 72) and np.all(np.isfinite(m.poses))
    assert m.joint_names == tuple(SMPL_JOINT_NAMES)
    roles = roles_for(smpl_data)
    assert roles.table == "smpl"
    assert _moving(m) == _role_joints(roles, ROLE_MOVES[name])
    if name == "rest":      # SMPL-style T-pose rest or not, the upper arms end up hanging at 10°
        j = joint_positions(smpl_data, m)[0]
        for side, sign in (("left", 1), ("right", -1)):
            d = _unit(j[SMPL_JOINT_NAMES.index(f"{side}_elbow")] - j[SMPL_JOINT_NAMES.index(f"{side}_shoulder")])
            assert abs(np.degrees(np.arccos(-d[1])) - 10.0) < 1e-6 and np.sign(d[0]) == sign


def test_smpl_model_forward_runs_a_motion(smpl_data):
    from tifusion import SMPLModel

    body = SMPLModel(smpl_data)
    m = make_motion("squat", body, num_frames=50)
    out = body.forward(pose=m.poses[45], trans=m.trans[45])
    np.testing.assert_allclose(out.joints, joint_positions(body, m)[45], atol=TOL_POS)


def test_roles_for_names_missing_joints(smpl_data):
    names = list(SMPL_JOINT_NAMES)
    names[SMPL_JOINT_NAMES.index("left_knee")] = "knee_L"
    with pytest.raises(ValueError, match="left_knee"):
        roles_for(names)
    with pytest.raises(ValueError, match="unknown motion"):
        make_motion("cartwheel", smpl_data, num_frames=3)
    with pytest.raises(ValueError, match="unknown option"):
        make_motion("turn", smpl_data, num_frames=3, angel_deg=90)


# ---- Motion container -------------------------------------------------------------------------


def test_motion_resample_slice_concatenate():
    rng = np.random.default_rng(5)
    k = 4
    rots = Rotation.from_rotvec(rng.normal(0, 0.6, (6 * k, 3)))
    m = Motion("m", 10, rots.as_rotvec().reshape(6, 3 * k), rng.normal(0, 1, (6, 3)), [f"j{i}" for i in range(k)])
    up = m.resample(20)
    assert up.num_frames == 11 and abs(up.duration - m.duration) < TOL_F64
    r = up.rotations()
    r0, r1 = m.rotations()[0], m.rotations()[1]
    # the midpoint is the slerp half-way: equal angles to both ends
    a0 = Rotation.from_matrix(np.swapaxes(r0, -1, -2) @ r[1]).magnitude()
    a1 = Rotation.from_matrix(np.swapaxes(r[1], -1, -2) @ r1).magnitude()
    np.testing.assert_allclose(a0, a1, atol=TOL_ANG)
    np.testing.assert_allclose(a0 + a1, Rotation.from_matrix(np.swapaxes(r0, -1, -2) @ r1).magnitude(), atol=TOL_ANG)
    np.testing.assert_allclose(up.trans[1], 0.5 * (m.trans[0] + m.trans[1]), atol=TOL_F64)
    np.testing.assert_allclose(up.rotations()[::2], m.rotations(), atol=TOL_ANG)
    back = up.resample(10)
    np.testing.assert_allclose(back.rotations(), m.rotations(), atol=TOL_ANG)
    down = m.resample(3)
    assert down.num_frames == 2 and abs(down.duration - 1 / 3) < TOL_F64
    s = m.slice(2, 5)
    assert s.num_frames == 3 and np.array_equal(s.poses, m.poses[2:5])
    c = s.concatenate(up)
    assert c.num_frames == 3 + m.num_frames and c.fps == 10
    with pytest.raises(ValueError):
        Motion("bad", 30, np.zeros((3, 7)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        Motion("bad", 30, np.full((3, 6), np.nan), np.zeros((3, 3)))
