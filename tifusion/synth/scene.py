"""The synthetic scene and the sequence generator: body + loose garment + held object + floor and
wall, a fixed Kinect-like camera, rendered with noise into the tifusion layout with ground truth.

Frames. The body is posed in its model frame (y up, facing +z, +x the body's left, pelvis at the
origin). The camera looks at the body's front: ``p_cam = R_cm (p_model − C)``, with C the camera
centre in the model frame (``distance`` in front of the pelvis, ``camera_height`` above it) and
R_cm = diag(1, −1, −1) tilted down by ``pitch_deg`` about the camera's x axis. The ground truth is
stored in the CAMERA frame: its ``poses``/``trans`` fold R_cm and C into the root, so
``SMPLModel.forward(betas, poses[t], trans[t]).joints == joints[t]`` exactly.

The garment. A loose layer over the torso and upper legs that is not the body: the body faces
whose vertices' dominant skinning joint is the pelvis, a spine joint, a clavicle or an upper leg,
offset 1–4 cm along the shaped body's normals (a smooth seeded field over the surface, widest at
the hem), skinned with the body's own weights, plus a lagging sway: each garment vertex trails
its skinned position by ``sway_gain`` times the gap to an exponentially smoothed copy of it
(smoothing ``sway_smoothing`` per frame), scaled by its looseness, clipped to ``sway_max``.

The object. A box (default) or cylinder held in the right hand: rigid, carried by the hand
joint's skinning transform, so its pose per frame is that transform times its rest placement.

Ground truth (``gt.npz``): betas, poses (T, 3K), trans (T, 3), joints (T, K, 3), joint_names, the
camera-from-model transform, object poses (T, 4, 4) and its rest mesh, and ``surface_points``
(T, S, 3): S fixed samples of the outer surface of person + garment (body faces the garment
covers are excluded, so these points lie on what a sensor sees), for the surface-error metric;
labels per pixel are written as ``label/NNNNNN.png`` (0 none, 1 person, 2 clothing, 3 object,
4 background).
"""

import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

log = logging.getLogger("tifusion.synth")

GARMENT_ROLES = ("pelvis", "spine", "left_clavicle", "right_clavicle", "left_upper_leg", "right_upper_leg")

SKIN_RGB = (0.85, 0.66, 0.55)
GARMENT_RGB = (0.22, 0.38, 0.62)
OBJECT_RGB = (0.85, 0.62, 0.15)
FLOOR_RGB = (0.55, 0.52, 0.48)
WALL_RGB = (0.78, 0.78, 0.74)


@dataclass
class SynthOptions:
    """What the generator makes. Lengths in metres, angles in degrees, times in frames / fps."""

    frames: int = 120
    """number of frames"""
    fps: float = 30.0
    """frame rate of the sequence, frames per second"""
    width: int = 640
    height: int = 480
    fx: float = 525.0
    """focal lengths in pixels at 640x480 (scaled with --size)"""
    fy: float = 525.0
    motion: str = "wave"
    """a procedural motion name (tifusion.synth.motions.MOTION_NAMES); ignored with bvh"""
    bvh: str | None = None
    """a BVH clip (CMU skeleton) to retarget onto the built-in body"""
    speed: float = 1.0
    """motion speed factor"""
    model: str = "builtin"
    """"builtin" or a path of an SMPL-format model file"""
    betas: list | None = None
    """shape coefficients; None draws them from N(0, 0.5²) with the seed"""
    clothes: bool = True
    object: bool = True
    object_shape: str = "box"
    """"box" (8 x 8 x 22 cm) or "cylinder" (radius 3.5 cm, length 22 cm)"""
    background: bool = True
    noise: str = "kinect"
    """"kinect" or "none" (see tifusion.synth.noise.NoiseOptions)"""
    seed: int = 0
    distance: float = 2.6
    """camera to pelvis distance along the viewing axis, metres"""
    camera_height: float = 0.35
    """camera centre above the pelvis, metres"""
    pitch_deg: float = 8.0
    """camera tilted down by this angle, degrees"""
    wall_behind: float = 1.2
    """back wall this far behind the pelvis, metres"""
    depth_scale: float = 1000.0
    """raw depth units per metre in the PNGs"""
    keypoints: bool = True
    """write OpenPose BODY_25 keypoint JSONs (projected GT with pixel noise, occlusion-aware)"""
    keypoint_noise_px: float = 1.5
    surface_samples: int = 4096
    sway_gain: float = 0.8
    sway_smoothing: float = 0.35
    sway_max: float = 0.03
    start_index: int = 0
    """index of the first frame's files"""

    def validate(self) -> "SynthOptions":
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"size must be at least 16x16, got {self.width}x{self.height}")
        if self.fps <= 0 or self.speed <= 0:
            raise ValueError("fps and speed must be positive")
        if self.noise not in ("kinect", "none"):
            raise ValueError(f"noise must be 'kinect' or 'none', got {self.noise!r}")
        if self.object_shape not in ("box", "cylinder"):
            raise ValueError(f"object_shape must be 'box' or 'cylinder', got {self.object_shape!r}")
        return self

    def intrinsics(self):
        """Pinhole intrinsics: fx, fy scale with the width/height from the 640x480 defaults."""
        from tifusion.io import Intrinsics

        sx, sy = self.width / 640.0, self.height / 480.0
        return Intrinsics(width=self.width, height=self.height, fx=self.fx * sx, fy=self.fy * sy,
                          cx=(self.width - 1) / 2.0, cy=(self.height - 1) / 2.0,
                          depth_scale=self.depth_scale, depth_min=0.4, depth_max=4.5, fps=self.fps)


def _rot_x(deg):
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _skin(weights, transforms, points):
    """Σ_k w_ik G_k [p_i; 1] for (n, K) sparse weights, (K, 4, 4) transforms, (n, 3) points."""
    T = (weights @ transforms.reshape(transforms.shape[0], 16)).reshape(-1, 4, 4)
    return np.einsum("nab,nb->na", T[:, :3, :3], points) + T[:, :3, 3]


def _mesh_normals(v, f):
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for c in range(3):
        np.add.at(vn, f[:, c], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


class Garment:
    """The loose garment layer (see the module docstring); numpy, a few thousand vertices."""

    def __init__(self, data, v_shaped, roles, rng, options: SynthOptions):
        w = data.weights.tocsr()
        dominant = np.asarray(w.argmax(axis=1)).ravel()
        covered = np.zeros(data.num_joints, bool)
        for role in GARMENT_ROLES:
            if roles.has(role):
                covered[list(roles.index[role])] = True
        sel = covered[dominant]
        faces = data.faces[sel[data.faces].all(axis=1)]
        self.body_faces_covered = sel[data.faces].all(axis=1)       # (F,) body faces under the garment
        used = np.unique(faces)
        remap = -np.ones(data.num_vertices, np.int64)
        remap[used] = np.arange(used.size)
        self.source = used                                            # garment vertex → body vertex
        self.faces = remap[faces]
        self.weights = w[used]
        n = _mesh_normals(v_shaped, data.faces)[used]
        p = v_shaped[used]
        # smooth offset field in [0, 1]: a few seeded low-frequency waves plus a hem term
        k = rng.normal(0, 6.0, (4, 3))
        ph = rng.uniform(0, 2 * np.pi, 4)
        wave = np.mean(np.sin(p @ k.T + ph), axis=1) * 0.5 + 0.5
        y = p[:, 1]
        hem = (y.max() - y) / max(y.max() - y.min(), 1e-6)
        self.looseness = np.clip(0.5 * wave + 0.5 * hem, 0.0, 1.0)
        self.offset = 0.01 + 0.03 * self.looseness                    # metres, in [1, 4] cm
        self.rest = p + self.offset[:, None] * n
        self.options = options
        self._lag = None

    def reset(self):
        self._lag = None

    def pose(self, transforms):
        """Posed garment vertices (n, 3), model frame, for this frame's body transforms; advances the sway."""
        skinned = _skin(self.weights, transforms, self.rest)
        if self._lag is None:
            self._lag = skinned.copy()
        else:
            self._lag += self.options.sway_smoothing * (skinned - self._lag)
        d = self.options.sway_gain * self.looseness[:, None] * (self._lag - skinned)
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        d *= np.minimum(1.0, self.options.sway_max / np.maximum(norm, 1e-12))
        return skinned + d


def _object_mesh(shape, hand, fingers):
    """Rest-space object mesh held at the hand: its long axis across the palm (vertices, faces)."""
    import trimesh

    if shape == "box":
        m = trimesh.creation.box(extents=(0.08, 0.08, 0.22))
    else:
        m = trimesh.creation.cylinder(radius=0.035, height=0.22, sections=24)
    axis = fingers - hand
    axis = axis / max(np.linalg.norm(axis), 1e-9)
    # long axis (mesh z) horizontal across the palm: perpendicular to the hand direction and to y
    side = np.cross(axis, [0.0, 1.0, 0.0])
    if np.linalg.norm(side) < 1e-6:
        side = np.array([0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, axis)
    R = np.stack([axis, up, side], axis=1)
    centre = hand + 0.07 * axis
    return (np.asarray(m.vertices) @ R.T + centre), np.asarray(m.faces), centre, R


class SyntheticScene:
    """Body, garment, object and background of one synthetic sequence, posed frame by frame."""

    def __init__(self, model, options: SynthOptions):
        from tifusion.body.keypoints import face_vertices
        from tifusion.synth.motions import roles_for

        self.model = model
        self.options = o = options.validate()
        self.rng = np.random.default_rng(o.seed)
        data = model.data
        b = model.num_betas
        if o.betas is None:
            self.betas = np.clip(self.rng.normal(0, 0.5, b), -1.5, 1.5)
        else:
            self.betas = np.zeros(b)
            given = np.asarray(o.betas, dtype=np.float64).reshape(-1)
            if given.size > b:
                raise ValueError(f"betas: the model has {b} shape components, got {given.size}")
            self.betas[: given.size] = given
        self.roles = roles_for(model)
        rest = model.forward(self.betas, None, None)
        self.v_shaped = rest.v_shaped.astype(np.float64)
        self.joints_rest = rest.joints_rest.astype(np.float64)
        self.floor_y = float(rest.vertices[:, 1].min())
        # camera: model → camera frame
        self.R_cm = _rot_x(o.pitch_deg) @ np.diag([1.0, -1.0, -1.0])
        self.C = np.array([0.0, o.camera_height, o.distance])
        self.t_cm = -self.R_cm @ self.C
        self.garment = Garment(data, self.v_shaped, self.roles, self.rng, o) if o.clothes else None
        self.obj = None
        if o.object:
            hand = self.roles.joint("right_hand")
            fingers = (self.joints_rest[self.roles.joint("right_fingers")] if self.roles.has("right_fingers")
                       else 2 * self.joints_rest[hand] - self.joints_rest[self.roles.joint("right_forearm")])
            v, f, c, R = _object_mesh(o.object_shape, self.joints_rest[hand], fingers)
            rest_pose = np.eye(4)
            rest_pose[:3, :3], rest_pose[:3, 3] = R, c
            self.obj = dict(joint=hand, vertices=v, faces=f, rest_pose=rest_pose)
        self._build_mesh()
        self.vertex_points = face_vertices(data.v_template, model.forward(np.zeros(b)).joints_rest, self.roles)
        self._build_surface_samples()

    # ---- static mesh layout ------------------------------------------------------------------
    def _build_mesh(self):
        from tifusion.synth.raster import LABEL_CLOTHING, LABEL_OBJECT, LABEL_PERSON

        data = self.model.data
        parts_f, parts_lab, parts_col = [data.faces], [np.full(len(data.faces), LABEL_PERSON)], []
        n = data.num_vertices
        shade = 0.92 + 0.08 * np.sin(13.0 * self.v_shaped[:, 1])[:, None]
        parts_col.append(np.clip(np.array(SKIN_RGB) * shade, 0, 1))
        self.offsets = {"body": 0}
        if self.garment is not None:
            self.offsets["garment"] = n
            g = self.garment
            parts_f.append(g.faces + n)
            parts_lab.append(np.full(len(g.faces), LABEL_CLOTHING))
            stripes = 0.85 + 0.15 * (np.sin(40.0 * g.rest[:, 1]) > 0)[:, None]
            parts_col.append(np.array(GARMENT_RGB) * stripes)
            n += len(g.rest)
        if self.obj is not None:
            self.offsets["object"] = n
            parts_f.append(self.obj["faces"] + n)
            parts_lab.append(np.full(len(self.obj["faces"]), LABEL_OBJECT))
            parts_col.append(np.tile(OBJECT_RGB, (len(self.obj["vertices"]), 1)))
            n += len(self.obj["vertices"])
        self.num_vertices = n
        self.faces = np.concatenate(parts_f).astype(np.int32)
        self.face_labels = np.concatenate(parts_lab).astype(np.int32)
        self.colors = np.concatenate(parts_col).astype(np.float32)

    def _build_surface_samples(self):
        """S fixed barycentric samples on the outer person + garment surface (rest areas)."""
        data = self.model.data
        faces = [data.faces[~self.garment.body_faces_covered]] if self.garment is not None else [data.faces]
        verts = [self.v_shaped]
        if self.garment is not None:
            faces.append(self.garment.faces + data.num_vertices)
            verts.append(self.garment.rest)
        v = np.concatenate(verts)
        f = np.concatenate(faces)
        area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
        rng = np.random.default_rng(self.options.seed + 7919)
        pick = rng.choice(len(f), self.options.surface_samples, p=area / area.sum())
        u = rng.random((self.options.surface_samples, 2))
        flip = u.sum(1) > 1
        u[flip] = 1 - u[flip]
        self.sample_faces = f[pick]                                  # (S, 3) into [body; garment] vertices
        self.sample_bary = np.stack([1 - u.sum(1), u[:, 0], u[:, 1]], 1)

    def background_planes(self):
        """Floor and back wall as analytic rectangles in the camera frame."""
        from tifusion.synth.raster import PlaneRect

        o = self.options
        to_cam = lambda p: self.R_cm @ np.asarray(p, float) + self.t_cm  # noqa: E731
        rot = lambda d: self.R_cm @ np.asarray(d, float)  # noqa: E731
        zc = 0.5 * (o.distance - o.wall_behind)
        half_z = 0.5 * (o.distance + o.wall_behind) + 1.0
        floor = PlaneRect(to_cam([0.0, self.floor_y, zc]), rot([4.0, 0, 0]), rot([0, 0, half_z]), FLOOR_RGB)
        wall = PlaneRect(to_cam([0.0, self.floor_y + 2.0, -o.wall_behind]), rot([4.0, 0, 0]), rot([0, 2.0, 0]),
                         WALL_RGB)
        return [floor, wall]

    # ---- per frame ---------------------------------------------------------------------------
    def pose_frame(self, pose, trans):
        """Pose everything for one frame: dict of camera-frame arrays and ground truth."""
        out = self.model.forward(self.betas, pose, trans)
        G = out.transforms.astype(np.float64)
        parts = [out.vertices.astype(np.float64)]
        garment = None
        if self.garment is not None:
            garment = self.garment.pose(G)
            parts.append(garment)
        obj_pose = None
        if self.obj is not None:
            Gh = G[self.obj["joint"]]
            parts.append(self.obj["vertices"] @ Gh[:3, :3].T + Gh[:3, 3])
            obj_pose = Gh @ self.obj["rest_pose"]
        v_model = np.concatenate(parts)
        v_cam = v_model @ self.R_cm.T + self.t_cm
        surf = np.concatenate([out.vertices.astype(np.float64)] + ([garment] if garment is not None else []))
        samples = np.einsum("sc,scd->sd", self.sample_bary, surf[self.sample_faces])
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.R_cm, self.t_cm
        return dict(vertices_cam=v_cam.astype(np.float32),
                    joints_cam=(out.joints.astype(np.float64) @ self.R_cm.T + self.t_cm),
                    body_vertices_cam=(out.vertices.astype(np.float64) @ self.R_cm.T + self.t_cm),
                    surface_cam=(samples @ self.R_cm.T + self.t_cm).astype(np.float32),
                    object_pose_cam=(M @ obj_pose) if obj_pose is not None else np.full((4, 4), np.nan))

    def camera_params(self, pose, trans):
        """Fold the camera transform into the root: (pose', trans') giving camera-frame output."""
        from scipy.spatial.transform import Rotation

        pose = np.asarray(pose, dtype=np.float64).copy()
        r0 = Rotation.from_rotvec(pose[:3]).as_matrix()
        pose[:3] = Rotation.from_matrix(self.R_cm @ r0).as_rotvec()
        j0 = self.joints_rest[0]
        trans_c = self.R_cm @ (j0 + np.asarray(trans, float)) + self.t_cm - j0
        return pose, trans_c


def make_motion_for(model, options: SynthOptions, betas=None):
    """The Motion the options name: a BVH clip retargeted, or a procedural motion."""
    from tifusion.synth.motions import make_motion

    if options.bvh:
        from tifusion.synth.bvh import load_bvh, retarget_bvh

        clip = load_bvh(options.bvh)
        motion = retarget_bvh(clip, model, fps=options.fps / options.speed, betas=betas)
        motion = type(motion)(motion.name, options.fps, motion.poses, motion.trans, motion.joint_names)
        if motion.num_frames < options.frames:
            # hold the last pose: a clip shorter than the request still gives every frame
            extra = options.frames - motion.num_frames
            motion = type(motion)(motion.name, motion.fps,
                                  np.concatenate([motion.poses, np.repeat(motion.poses[-1:], extra, 0)]),
                                  np.concatenate([motion.trans, np.repeat(motion.trans[-1:], extra, 0)]),
                                  motion.joint_names)
        return motion.slice(0, options.frames)
    return make_motion(options.motion, model, num_frames=options.frames, fps=options.fps,
                       speed=options.speed, seed=options.seed, betas=betas)


def _progress(i, n, t0, stream=None):
    """A one-line progress bar on a terminal; on a pipe or log, a line every 10 % of the frames."""
    stream = sys.stderr if stream is None else stream
    done = i + 1
    el = time.perf_counter() - t0
    text = f"synth {done}/{n} frames, {el:.1f} s, {1e3 * el / done:.0f} ms/frame"
    if stream.isatty():
        bar = "#" * int(30 * done / n)
        stream.write(f"\rsynth [{bar:30s}] {done}/{n} frames, {el:.1f} s, {1e3 * el / done:.0f} ms/frame")
        if done == n:
            stream.write("\n")
    elif done == n or done % max(1, n // 10) == 0:
        stream.write(text + "\n")
    stream.flush()


def generate(out_dir, options: SynthOptions | None = None, *, model=None, overwrite=False,
             progress=True) -> Path:
    """Render a synthetic sequence into ``out_dir`` (tifusion layout + gt.npz + label PNGs).

    Needs ``tifusion.init`` first. ``model``: an SMPLModel (default: ``options.model``).
    Returns the output path. The same options (seed included) give byte-identical files.
    """
    from tifusion import SMPLModel
    from tifusion.body.keypoints import body25_points
    from tifusion.io import SequenceWriter
    from tifusion.io.atomic import atomic_write_bytes
    from tifusion.io.png import encode_png
    from tifusion.synth.noise import DepthNoise, NoiseOptions
    from tifusion.synth.raster import DepthRasterizer

    o = (options or SynthOptions()).validate()
    out_dir = Path(out_dir)
    model = model if model is not None else SMPLModel.from_name(o.model)
    scene = SyntheticScene(model, o)
    motion = make_motion_for(model, o, scene.betas)
    intr = o.intrinsics()
    writer = SequenceWriter(out_dir, intr, overwrite=overwrite, fsync=False)
    (out_dir / "label").mkdir(exist_ok=True)
    rast = DepthRasterizer(o.width, o.height, max_vertices=scene.num_vertices,
                           max_faces=len(scene.faces), max_planes=4)
    rast.set_intrinsics(intr.fx, intr.fy, intr.cx, intr.cy)
    rast.set_planes(scene.background_planes() if o.background else [])
    noise = DepthNoise(o.width, o.height, NoiseOptions(model=o.noise, seed=o.seed, depth_scale=o.depth_scale))
    kp_rng = np.random.default_rng(o.seed + 104729)

    T, K = o.frames, model.num_joints
    gt = dict(poses=np.zeros((T, 3 * K)), trans=np.zeros((T, 3)), joints=np.zeros((T, K, 3)),
              surface_points=np.zeros((T, o.surface_samples, 3), np.float32),
              object_pose=np.full((T, 4, 4), np.nan), frame_index=np.arange(T) + o.start_index)
    first = True
    t0 = time.perf_counter()
    for t in range(T):
        pose, trans = motion.poses[t], motion.trans[t]
        st = scene.pose_frame(pose, trans)
        if first:
            rast.set_mesh(vertices=st["vertices_cam"], faces=scene.faces, colors=scene.colors,
                          face_labels=scene.face_labels)
            first = False
        else:
            rast.set_mesh(vertices=st["vertices_cam"])
        rast.render_fields()
        noise.apply(rast, t)
        img = rast.to_numpy(("color", "label"))
        depth = noise.depth.to_numpy()
        label = img["label"]
        mask = (label == 1) | (label == 2)
        kps = None
        if o.keypoints:
            kps = _keypoints(body25_points(st["joints_cam"], st["body_vertices_cam"], scene.roles,
                                       scene.vertex_points), intr, rast, kp_rng, o.keypoint_noise_px)
        idx = t + o.start_index
        writer.write_frame(idx, depth, color=img["color"], mask=mask, keypoints=kps)
        atomic_write_bytes(out_dir / "label" / f"{idx:06d}.png", encode_png(label), fsync=False)
        pc, tc = scene.camera_params(pose, trans)
        gt["poses"][t], gt["trans"][t], gt["joints"][t] = pc, tc, st["joints_cam"]
        gt["surface_points"][t] = st["surface_cam"]
        gt["object_pose"][t] = st["object_pose_cam"]
        if progress:
            _progress(t, T, t0)
    cam = np.eye(4)
    cam[:3, :3], cam[:3, 3] = scene.R_cm, scene.t_cm
    gt.update(betas=scene.betas, joint_names=np.array(model.joint_names), camera_from_model=cam,
              model=np.array(o.model if o.model == "builtin" else str(Path(o.model).resolve())),
              fps=np.array(o.fps), motion=np.array(motion.name),
              object_rest_vertices=(scene.obj["vertices"] if scene.obj else np.zeros((0, 3))),
              object_faces=(scene.obj["faces"] if scene.obj else np.zeros((0, 3), np.int64)),
              options_json=np.array(json.dumps(asdict(o), sort_keys=True)))
    writer.write_gt(gt)
    return out_dir


def _keypoints(points_cam, intr, rast, rng, noise_px):
    """BODY_25 (25, 3) pixel keypoints with confidence: projected GT, 0 where occluded or unmapped."""
    kp = np.zeros((25, 3), np.float32)
    z = points_cam[:, 2]
    ok = np.isfinite(z) & (z > 0.1)
    u = np.where(ok, intr.fx * points_cam[:, 0] / np.where(ok, z, 1) + intr.cx, -1)
    v = np.where(ok, intr.fy * points_cam[:, 1] / np.where(ok, z, 1) + intr.cy, -1)
    ui, vi = np.rint(u).astype(int), np.rint(v).astype(int)
    inside = ok & (ui >= 0) & (ui < intr.width) & (vi >= 0) & (vi < intr.height)
    depth = rast.depth.to_numpy()
    for j in np.flatnonzero(inside):
        # a keypoint is seen when the rendered surface at its pixel is not well in front of it
        d = depth[vi[j], ui[j]]
        if d > 0 and d > z[j] - 0.12:
            kp[j] = (u[j] + rng.normal(0, noise_px), v[j] + rng.normal(0, noise_px), 0.9)
    return kp
