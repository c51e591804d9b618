"""OpenPose BODY_25 keypoints from an SMPL-format skeleton: the documented joint mapping.

BODY_25 order: 0 Nose, 1 Neck, 2 RShoulder, 3 RElbow, 4 RWrist, 5 LShoulder, 6 LElbow,
7 LWrist, 8 MidHip, 9 RHip, 10 RKnee, 11 RAnkle, 12 LHip, 13 LKnee, 14 LAnkle, 15 REye,
16 LEye, 17 REar, 18 LEar, 19 LBigToe, 20 LSmallToe, 21 LHeel, 22 RBigToe, 23 RSmallToe, 24 RHeel.

The body keypoints map to joints through semantic roles (``tifusion.synth.motions.ROLE_TABLES``:
the built-in CMU-named skeleton and SMPL's 24 joints), so the same table serves both:

| BODY_25            | role (joint position)      | built-in joint      | SMPL joint       |
|--------------------|----------------------------|---------------------|------------------|
| Neck               | first joint of ``neck``    | Neck                | neck             |
| R/LShoulder        | ``*_upper_arm``            | RightArm / LeftArm  | right_shoulder   |
| R/LElbow           | ``*_forearm``              | RightForeArm        | right_elbow      |
| R/LWrist           | ``*_hand``                 | RightHand           | right_wrist      |
| MidHip             | ``pelvis``                 | Hips                | pelvis           |
| R/LHip             | ``*_upper_leg``            | RightUpLeg          | right_hip        |
| R/LKnee            | ``*_lower_leg``            | RightLeg            | right_knee       |
| R/LAnkle           | ``*_foot``                 | RightFoot           | right_ankle      |
| R/LBigToe, SmallToe| ``*_toe``                  | RightToeBase        | right_foot       |

Nose, eyes, ears and heels have no joint; they are template vertices picked by geometry
(``face_vertices``): the nose tip is the most forward head vertex near the midline, the ears the
outermost head vertices at nose height, the eyes the vertices nearest the points 3.2 cm to each
side of and 3.5 cm above the nose tip, 2 cm behind it, the heels the rearmost sole vertices.
"""

import numpy as np

BODY25_NAMES = ("Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist",
                "MidHip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye",
                "REar", "LEar", "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel")

#: BODY_25 index → (role, which joint of the role's chain: 0 first, -1 last)
BODY25_JOINT_ROLES = {
    1: ("neck", 0), 2: ("right_upper_arm", -1), 3: ("right_forearm", -1), 4: ("right_hand", -1),
    5: ("left_upper_arm", -1), 6: ("left_forearm", -1), 7: ("left_hand", -1), 8: ("pelvis", -1),
    9: ("right_upper_leg", -1), 10: ("right_lower_leg", -1), 11: ("right_foot", -1),
    12: ("left_upper_leg", -1), 13: ("left_lower_leg", -1), 14: ("left_foot", -1),
    19: ("left_toe", -1), 20: ("left_toe", -1), 22: ("right_toe", -1), 23: ("right_toe", -1),
}
#: BODY_25 indices taken from template vertices
BODY25_VERTEX_POINTS = (0, 15, 16, 17, 18, 21, 24)


def face_vertices(v_template: np.ndarray, joints_rest: np.ndarray, roles) -> dict:
    """BODY_25 index → template vertex index for the nose, eyes, ears and heels (see module doc).

    ``v_template`` (N, 3) and ``joints_rest`` (K, 3) in the model frame (y up, facing +z, +x left).
    """
    v = np.asarray(v_template, dtype=np.float64)
    head = joints_rest[roles.joint("head")]
    neck = joints_rest[roles.index["neck"][0]]
    near_head = np.linalg.norm(v - head, axis=1) < max(0.16, 1.2 * np.linalg.norm(head - neck))
    mid = near_head & (np.abs(v[:, 0] - head[0]) < 0.015)
    cand = np.flatnonzero(mid if mid.any() else near_head)
    nose = int(cand[np.argmax(v[cand, 2])])
    pn = v[nose]
    out = {0: nose}
    for idx, side in ((15, -1.0), (16, 1.0)):       # REye at -x (the body's right), LEye at +x
        target = pn + np.array([side * 0.032, 0.035, -0.02])
        out[idx] = int(np.argmin(np.linalg.norm(v - target, axis=1) + 1e3 * (~near_head)))
    band = near_head & (np.abs(v[:, 1] - pn[1]) < 0.03)
    band_idx = np.flatnonzero(band if band.any() else near_head)
    out[17] = int(band_idx[np.argmin(v[band_idx, 0])])   # REar: outermost on the right (-x)
    out[18] = int(band_idx[np.argmax(v[band_idx, 0])])   # LEar
    floor = v[:, 1].min()
    sole = v[:, 1] < floor + 0.03
    for idx, side in ((21, 1.0), (24, -1.0)):
        s = np.flatnonzero(sole & (np.sign(v[:, 0] - joints_rest[roles.joint("pelvis")][0]) == side))
        s = s if s.size else np.flatnonzero(sole)
        out[idx] = int(s[np.argmin(v[s, 2])])            # rearmost: the heel
    return out


def body25_points(joints: np.ndarray, vertices: np.ndarray, roles, vertex_points: dict) -> np.ndarray:
    """(25, 3) BODY_25 points from posed joints (K, 3) and posed vertices (N, 3); NaN where unmapped."""
    pts = np.full((25, 3), np.nan)
    for b, (role, which) in BODY25_JOINT_ROLES.items():
        if roles.has(role):
            pts[b] = joints[roles.index[role][which]]
    for b, vi in vertex_points.items():
        pts[b] = vertices[vi]
    return pts
