"""Synthetic RGB-D sequences with ground truth: an animated body rendered into depth and colour frames.

Motions (``tifusion.synth.motions``, ``tifusion.synth.bvh``): :class:`Motion` pose sequences,
procedural motions for any CMU- or SMPL-named skeleton (:func:`make_motion`), and BVH clips
retargeted onto the built-in skeleton (:func:`load_bvh`, :func:`retarget_bvh`). The names below
are re-exported lazily, so importing this package loads none of its modules.
"""

_EXPORTS = {
    "Motion": "motions", "JointRoles": "motions", "ROLE_TABLES": "motions", "MOTION_NAMES": "motions",
    "MOTION_OPTIONS": "motions",
    "roles_for": "motions", "make_motion": "motions", "joint_positions": "motions",
    "BvhError": "bvh", "BvhClip": "bvh", "load_bvh": "bvh", "parse_bvh": "bvh", "retarget_bvh": "bvh",
}


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_EXPORTS))
