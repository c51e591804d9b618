"""OpenPose 2D body keypoints: read a per-frame JSON into a (25, 3) BODY_25 array, and write one.

The file is OpenPose's ``--write_json`` output::

    {"version": 1.3, "people": [{"pose_keypoints_2d": [x0, y0, c0, x1, y1, c1, ...]}, ...]}

with x, y in pixels and c the detection confidence (0 for an undetected joint). A frame shows
one subject, so the person with the highest summed confidence is taken; a file with no people
gives None. OpenPose 1.0's key ``pose_keypoints`` is read like ``pose_keypoints_2d``.

COCO-18 files (54 values per person) are mapped into BODY_25 order rather than returned as a
second shape, so everything downstream handles one layout: each COCO joint goes to the BODY_25
joint of the same name (:data:`COCO18_TO_BODY25`), and the seven joints COCO lacks — MidHip and
the six foot points — get confidence 0, i.e. "not detected". MidHip is not synthesised from the
hips: a made-up joint would be fitted as if it had been measured.
"""

from __future__ import annotations

import json
import math
import numbers

import numpy as np

from .errors import BadJSONError
from .frames import read_json

__all__ = ["BODY25_NAMES", "COCO18_NAMES", "COCO18_TO_BODY25", "read_openpose_json",
           "parse_openpose", "openpose_json"]

BODY25_NAMES = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "MidHip",
    "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
    "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
)
COCO18_NAMES = (
    "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist", "RHip",
    "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
)
#: COCO18_TO_BODY25[i] is the BODY_25 slot of COCO-18 joint i (matched by name).
COCO18_TO_BODY25 = np.array([BODY25_NAMES.index(name) for name in COCO18_NAMES], dtype=np.int64)


def read_openpose_json(path, *, index: int | None = None) -> np.ndarray | None:
    """The (25, 3) float32 BODY_25 keypoints of the most confident person in an OpenPose JSON,
    or None when it lists nobody. Raises BadJSONError naming the file (and line and column for
    a syntax error, the person and key for a structural fault)."""
    return parse_openpose(read_json(path, index=index), source=path, index=index)


def parse_openpose(doc, *, source=None, index: int | None = None) -> np.ndarray | None:
    """:func:`read_openpose_json` on an already parsed JSON document."""

    def bad(why):
        return BadJSONError(source, f"not an OpenPose keypoint file: {why}", index=index)

    if not isinstance(doc, dict):
        raise bad(f"expected a JSON object, got {type(doc).__name__}")
    people = doc.get("people")
    if not isinstance(people, list):
        raise bad("no 'people' list")
    best, best_score = None, -math.inf
    for p, person in enumerate(people):
        if not isinstance(person, dict):
            raise bad(f"people[{p}] is a {type(person).__name__}, not an object")
        key = "pose_keypoints_2d" if "pose_keypoints_2d" in person else "pose_keypoints"
        values = person.get(key)
        if values is None:
            raise bad(f"people[{p}] has no 'pose_keypoints_2d'")
        if not isinstance(values, list):
            raise bad(f"people[{p}].{key} is not a list")
        if not values:  # OpenPose run without the body network: no body keypoints
            continue
        if len(values) not in (75, 54):
            raise bad(f"people[{p}].{key} has {len(values)} values; expected 75 (BODY_25) or "
                      "54 (COCO-18)")
        if not all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                   for v in values):
            raise bad(f"people[{p}].{key} holds a value that is not a finite number")
        kp = np.asarray(values, dtype=np.float32).reshape(-1, 3)
        score = float(kp[:, 2].sum(dtype=np.float64))
        if score > best_score:
            best, best_score = kp, score
    if best is None:
        return None
    if best.shape[0] == 18:
        body = np.zeros((25, 3), dtype=np.float32)
        body[COCO18_TO_BODY25] = best
        best = body
    return np.ascontiguousarray(best)


def openpose_json(keypoints: np.ndarray | None) -> bytes:
    """OpenPose JSON bytes for one person's (25, 3) keypoints (None: a file with no people).

    Values are written as the shortest decimal of their float32 value read as float64, so a
    read gives back the same float32 keypoints.
    """
    people = []
    if keypoints is not None:
        kp = np.asarray(keypoints, dtype=np.float32)
        people.append({"pose_keypoints_2d": [float(v) for v in kp.reshape(-1)]})
    doc = {"version": 1.3, "people": people}
    return (json.dumps(doc, separators=(",", ":"), allow_nan=False) + "\n").encode("utf-8")
