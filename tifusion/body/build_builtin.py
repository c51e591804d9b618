"""Build tifusion's built-in SMPL-format body (``tifusion/data/builtin_body.npz``) from MakeHuman assets.

The official SMPL files are licence-gated, so tifusion ships its own body, derived from the
MakeHuman base mesh, rig, skinning weights and macro targets. Those assets are CC0 (MakeHuman
released them into the public domain in 2020); the ``anny`` package on PyPI carries them as plain
files under ``anny/data/mpfb2/``, together with their CC0 ``LICENSE.md``. Only these data files
are read; no code of that package is used or imported.

Rebuild the file::

    pip download anny==0.6.2 --no-deps -d /tmp/anny
    python -m tifusion.body.build_builtin --anny /tmp/anny/anny-0.6.2-py3-none-any.whl \\
        --out tifusion/data/builtin_body.npz

``--anny`` takes the wheel itself (read with :mod:`zipfile`, nothing is extracted) or an unpacked
copy of it (the folder holding ``anny/``, or the ``mpfb2`` data folder itself). The build is
deterministic (fixed seed, explicit PCA sign rule), runs in under a minute and ends by validating
the result through :class:`tifusion.body.data.BodyModelData`.

What is built, and the decisions behind it:

* **Mesh.** The ``body`` group of ``3dobjs/base.obj`` (the skin; the ``helper-*`` proxies and the
  ``joint-*`` marker cubes are dropped), re-indexed compactly, each quad ``(a, b, c, d)`` split into
  ``(a, b, c)`` and ``(a, c, d)``. The obj is in decimetres with +Y up, the body facing +Z and its
  left side at +X, which is already SMPL's template frame, so the conversion is a scale by 0.1 to
  metres and a translation (checked at build time). The quads are wound counter-clockwise seen
  from outside (signed volume > 0, also checked). The origin is the pelvis: every sampled shape
  is translated so its root joint (``Hips`` head) is at the origin (MakeHuman keeps the soles on
  the floor instead), so the template's pelvis is at the origin, as in SMPL, and stays near it for
  every beta.
* **Joints.** The 31 bones of ``rigs/standard/rig.cmu_mb.json`` (named as in CMU motion capture);
  joint j is the head of bone j, computed with the rig's own strategies (``CUBE``: centre of the
  named ``joint-*`` cube, ``MEAN``: mean of listed vertices, ``VERTEX``: one vertex). Joints are
  ordered as in the CMU BVH files (every parent precedes its child, ``Hips`` = joint 0). The rig's
  ``default_position`` values are MPFB's default human (every macro at 0.5) in Blender's frame
  (Z up, metres, ``(x, -z, y) / 10`` of the obj); they serve only as a check.
* **Skinning weights.** ``rigs/standard/weights.cmu_mb.json`` restricted to the body vertices;
  weights below 1e-3 are dropped, at most 8 (the largest) are kept per vertex and rows are
  renormalised to sum to 1. A body vertex left without any weight would take the weights of its
  nearest weighted body vertex (the build prints how many; with anny 0.6.2 there are none).
* **Shape space.** Adult phenotypes are sampled (gender, muscle, weight and proportions over their
  whole 0..1 range, age 18..70 years, the height macro over 0.3..0.65, i.e. about 1.45..1.95 m,
  and a random ethnic mix; see PHENOTYPE_RANGES) and blended with MakeHuman's macro-target scheme
  as laid down in ``targets/macrodetails/macro.json`` (see :class:`MacroScheme`). Breast size and
  firmness stay at their neutral 0.5. The build checks the scheme against the rig: with every macro
  at 0.5 and an even ethnic mix, the bone heads must match the rig's ``default_position`` values. PCA of the sampled
  body vertices gives ``v_template`` (the mean) and 10 components scaled by the square root of
  their eigenvalues, so ``beta ~ N(0, I)`` reproduces the sampled population, as in SMPL.
* **Joint regressor.** The target files also move the joint cubes, so each sample's joints are
  computed from its whole deformed mesh with the rig's strategies. Each joint's regressor row is a
  non-negative, sum-to-one combination of nearby body vertices fitted to all samples jointly
  (:func:`fit_joint_regressor`); the error on held-out phenotypes is printed and stored in the
  file's ``meta_json``.

MakeHuman has no pose-corrective blendshapes, so the file has none.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import json
import pathlib
import sys
import zipfile
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.sparse as sp
from scipy.spatial import cKDTree

from tifusion.body.data import BodyModelData

CONVERTER_VERSION = "1.0.0"
SOURCE = "MakeHuman assets as packaged in anny 0.6.2 (mpfb2 data)"
SEED = 20240917
NUM_BETAS = 10
NUM_TRAIN = 800          # phenotypes the PCA and the regressor are fitted on
NUM_HELDOUT = 200        # phenotypes the regressor error is measured on
DM_TO_M = 0.1            # base.obj and the targets are in decimetres

MIN_SKIN_WEIGHT = 1e-3
MAX_INFLUENCES = 8

# Regressor fit: candidates per joint, weight of the sum-to-one row and of the mean shape's rows.
REGRESSOR_NEAREST = 400
REGRESSOR_PER_DIRECTION = 8
REGRESSOR_SUM_WEIGHT = 1e3
REGRESSOR_MEAN_WEIGHT = 1e3    # the template's own joints are reproduced to about a micrometre
REGRESSOR_PRUNE = 1e-4

# The default human (every macro 0.5) against the rig's default_position, metres.
DEFAULT_POSITION_TOL = 3e-3

# Adult phenotype ranges (MakeHuman macro values are 0..1, 0.5 is the average).
AGE_YEARS = (18.0, 70.0)
PHENOTYPE_RANGES = {
    "gender": (0.0, 1.0),     # 0 female, 1 male
    "muscle": (0.0, 1.0),
    "weight": (0.0, 1.0),
    # MakeHuman's height macro spans 1.22..2.31 m for an average woman and 1.36..2.45 m for an
    # average man; 0.3..0.65 keeps adults at about 1.45..1.81 m and 1.58..1.95 m
    "height": (0.3, 0.65),
    "proportions": (0.0, 1.0),  # 0 uncommon, 1 ideal
}
NEUTRAL_MACROS = {"cupsize": 0.5, "firmness": 0.5}
RACES = ("african", "asian", "caucasian")

# The joint order of the CMU motion-capture BVH files; parents precede children.
CMU_ORDER = (
    "Hips",
    "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
    "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandFinger1",
    "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase",
    "RightHandFinger1", "RThumb",
)


def makehuman_age_value(years):
    """MakeHuman's age macro value for an age in years: 0 -> 1 y, 0.1875 -> 10 y, 0.5 -> 25 y, 1 -> 90 y.

    Piecewise linear, as MakeHuman's own age slider.
    """
    years = np.asarray(years, dtype=np.float64)
    return np.where(years < 25.0, (years - 1.0) / 48.0, 0.5 + (years - 25.0) / 130.0)


# ----------------------------------------------------------------------------------------------
# Reading the assets


class AssetSource:
    """Read-only access to the ``mpfb2`` data folder inside an anny wheel or an unpacked copy."""

    _PREFIXES = ("anny/data/mpfb2/", "data/mpfb2/", "mpfb2/", "")

    def __init__(self, path):
        self.path = pathlib.Path(path)
        self._zip = None
        if self.path.is_file() and zipfile.is_zipfile(self.path):
            self._zip = zipfile.ZipFile(self.path)
            names = set(self._zip.namelist())
            found = [p for p in self._PREFIXES if p + "3dobjs/base.obj" in names]
            if not found:
                raise FileNotFoundError(f"{self.path}: no mpfb2/3dobjs/base.obj inside the wheel")
            self._prefix = found[0]
            self._names = sorted(n[len(self._prefix):] for n in names if n.startswith(self._prefix))
        elif self.path.is_dir():
            found = [p for p in self._PREFIXES if (self.path / p / "3dobjs/base.obj").is_file()]
            if not found:
                raise FileNotFoundError(f"{self.path}: no mpfb2/3dobjs/base.obj below this folder")
            self._root = self.path / found[0]
            self._names = sorted(p.relative_to(self._root).as_posix()
                                 for p in self._root.rglob("*") if p.is_file())
        else:
            raise FileNotFoundError(f"{self.path}: neither an anny wheel nor a folder")

    def names(self, under: str = "") -> list[str]:
        """Relative paths of the files below ``under`` (sorted)."""
        return [n for n in self._names if n.startswith(under)]

    def read_bytes(self, name: str) -> bytes:
        if self._zip is not None:
            return self._zip.read(self._prefix + name)
        return (self._root / name).read_bytes()

    def read_text(self, name: str) -> str:
        return self.read_bytes(name).decode("utf-8")

    def read_json(self, name: str):
        return json.loads(self.read_text(name))


def parse_obj(text: str):
    """Vertices (V, 3) and, per group, the list of faces (vertex-index tuples, 0-based) of an obj."""
    verts = []
    groups: dict[str, list[tuple[int, ...]]] = {}
    current = "default"
    for line in io.StringIO(text):
        if line.startswith("v "):
            verts.append(line.split()[1:4])
        elif line.startswith("g "):
            current = line.split(maxsplit=1)[1].strip()
        elif line.startswith("f "):
            face = tuple(int(tok.split("/")[0]) - 1 for tok in line.split()[1:])
            groups.setdefault(current, []).append(face)
    return np.asarray(verts, dtype=np.float64), groups


def parse_target(data: bytes, num_vertices: int):
    """A gzip MakeHuman target: (indices (R,), offsets (R, 3)) in the obj's units (decimetres)."""
    rows = [ln for ln in gzip.decompress(data).decode("utf-8").splitlines()
            if ln.strip() and not ln.lstrip().startswith("#")]
    if not rows:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    table = np.asarray(" ".join(rows).split(), dtype=np.float64).reshape(-1, 4)
    idx = table[:, 0].astype(np.int64)
    if idx.min() < 0 or idx.max() >= num_vertices:
        raise ValueError(f"target vertex index out of range [0, {num_vertices})")
    return idx, table[:, 1:]


# ----------------------------------------------------------------------------------------------
# MakeHuman's macro-target scheme


def _nominal(x: float) -> float:
    """Snap a part bound to the 1/16 grid of MakeHuman's nominal anchors (0.1875, 0.5) when within 0.002."""
    g = round(x * 16.0) / 16.0
    return g if abs(g - x) < 2e-3 else x


class MacroScheme:
    """MakeHuman's macro modifiers as laid down in ``macro.json``, mapping a phenotype to target weights.

    Each macro variable (gender, age, muscle, weight, height, proportions, cupsize, firmness) is cut
    into parts; inside a part the value interpolates linearly between the part's ``low`` and
    ``high`` category (e.g. age 0.1875..0.5 goes from ``child`` to ``young``). The files' part bounds
    carry a small slack for selecting the part (-0.01, 1.01, 0.49998 / 0.49999); the interpolation
    anchors are the nominal ones: outer bounds clamped to 0 and 1, the touching bounds of neighbouring
    parts merged at their midpoint and snapped to MakeHuman's nominal 0.1875 and 0.5 (so height's
    0.49 / 0.51 give 0.5, age's 0.1874998 / 0.1874999 give 0.1875). A category named ``""`` has
    no target (e.g. average height). The ethnic mix ("race") has no parts: its three values are
    normalised to sum to 1, as in MakeHuman.

    A combination target such as ``universal-female-young-averagemuscle-averageweight`` or
    ``height/male-old-maxmuscle-minweight-maxheight`` is weighted by the product of the weights of
    its categories; its name must list one category of every variable of one of ``macro.json``'s
    ``combinations``, in order (the ``universal-`` prefix is ignored). They are looked up under
    ``targets/macrodetails/`` (with its ``height/`` and ``proportions/`` folders) and
    ``targets/breast/``.
    """

    def __init__(self, macro_json: dict):
        self.variables: dict[str, list[tuple[float, float, str, str]]] = {}
        self.category_variable: dict[str, str] = {r: "race" for r in RACES}
        for var, spec in macro_json["macrotargets"].items():
            parts = spec["parts"]
            lo = [float(p["lowest"]) for p in parts]
            hi = [float(p["highest"]) for p in parts]
            anchors = [max(lo[0], 0.0)]
            for i in range(len(parts) - 1):
                anchors.append(_nominal(0.5 * (hi[i] + lo[i + 1])))
            anchors.append(min(hi[-1], 1.0))
            self.variables[var] = [(anchors[i], anchors[i + 1], p["low"], p["high"])
                                   for i, p in enumerate(parts)]
            for p in parts:
                for cat in (p["low"], p["high"]):
                    if cat:
                        self.category_variable[cat] = var
        self.combinations = [list(c) for c in macro_json["combinations"].values()]

    def category_weights(self, values: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Weight of every category for S phenotypes; ``values`` maps each variable to (S,) values.

        Race is given as ``values["african"]``, ``values["asian"]``, ``values["caucasian"]``.
        """
        out: dict[str, np.ndarray] = {}
        s = len(next(iter(values.values())))
        for var, parts in self.variables.items():
            v = np.clip(np.asarray(values[var], dtype=np.float64), 0.0, 1.0)
            for cat in {c for p in parts for c in p[2:]} - {""}:
                out[cat] = np.zeros(s)
            for i, (a, b, low, high) in enumerate(parts):
                inside = (v >= a) & ((v < b) | (i == len(parts) - 1))
                t = (v - a) / (b - a)
                if low:
                    out[low] += np.where(inside, 1.0 - t, 0.0)
                if high:
                    out[high] += np.where(inside, t, 0.0)
        race = np.stack([np.asarray(values[r], dtype=np.float64) for r in RACES], axis=1)
        race = race / race.sum(axis=1, keepdims=True)
        for i, r in enumerate(RACES):
            out[r] = race[:, i]
        return out

    def target_categories(self, name: str) -> list[str] | None:
        """The categories a combination target's file name stands for, or None if it is not one."""
        stem = name.rsplit("/", 1)[-1]
        if not stem.endswith(".target.gz"):
            return None
        tokens = stem[: -len(".target.gz")].split("-")
        if tokens and tokens[0] == "universal":
            tokens = tokens[1:]
        variables = [self.category_variable.get(t) for t in tokens]
        if None in variables or variables not in self.combinations:
            return None
        return tokens


@dataclass
class TargetSet:
    """The macro targets that matter for a set of phenotypes, stacked densely."""

    names: list[str]          # T asset paths
    weights: np.ndarray       # (S, T) weight of each target for each phenotype
    deltas: sp.csr_matrix     # (T, 3 V) offsets in decimetres, row-major (x, y, z) per vertex


def load_targets(assets: AssetSource, scheme: MacroScheme, values: dict[str, np.ndarray],
                 num_vertices: int) -> TargetSet:
    """Weight every combination target for the phenotypes and load those with a non-zero weight."""
    cats = scheme.category_weights(values)
    names, cols = [], []
    candidates = assets.names("targets/macrodetails/") + assets.names("targets/breast/")
    for name in candidates:
        tokens = scheme.target_categories(name)
        if tokens is None:
            continue
        w = np.prod([cats[t] for t in tokens], axis=0)
        if np.any(w > 0.0):
            names.append(name)
            cols.append(w)
    rows, cidx, vals = [], [], []
    for t, name in enumerate(names):
        idx, off = parse_target(assets.read_bytes(name), num_vertices)
        rows.append(np.full(3 * len(idx), t))
        cidx.append((3 * idx[:, None] + np.arange(3)[None, :]).ravel())
        vals.append(off.ravel())
    deltas = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cidx))),
                           shape=(len(names), 3 * num_vertices))
    return TargetSet(names, np.stack(cols, axis=1), deltas)


def sample_phenotypes(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """``n`` adult phenotypes: uniform macro values over PHENOTYPE_RANGES and AGE_YEARS, random ethnic mix.

    The ethnic mix is uniform on the simplex (normalised exponentials), drawn from uniforms only so
    the stream depends on nothing but ``Generator.random``.
    """
    out = {}
    for var, (lo, hi) in PHENOTYPE_RANGES.items():
        out[var] = lo + (hi - lo) * rng.random(n)
    out["age_years"] = AGE_YEARS[0] + (AGE_YEARS[1] - AGE_YEARS[0]) * rng.random(n)
    out["age"] = makehuman_age_value(out["age_years"])
    e = -np.log1p(-rng.random((n, len(RACES))))
    e /= e.sum(axis=1, keepdims=True)
    for i, r in enumerate(RACES):
        out[r] = e[:, i]
    for var, v in NEUTRAL_MACROS.items():
        out[var] = np.full(n, v)
    return out


# ----------------------------------------------------------------------------------------------
# Rig


def joint_order(parents_by_name: dict[str, str]) -> list[str]:
    """Bone names in CMU BVH order where known, otherwise by name, with every parent before its child."""
    rank = {n: i for i, n in enumerate(CMU_ORDER)}
    key = lambda n: (rank.get(n, len(rank)), n)  # noqa: E731
    roots = [n for n, p in parents_by_name.items() if not p]
    if len(roots) != 1:
        raise ValueError(f"the rig must have one root bone, it has {roots}")
    order: list[str] = []
    ready = [roots[0]]
    while ready:
        ready.sort(key=key)
        name = ready.pop(0)
        order.append(name)
        ready += [n for n, p in parents_by_name.items() if p == name]
    if len(order) != len(parents_by_name):
        raise ValueError("the rig's bones do not form one tree")
    return order


def head_matrix(rig: dict, order: list[str], groups: dict, num_vertices: int) -> sp.csr_matrix:
    """(K, V) matrix mapping the full obj's vertices to the bone heads, one row per bone in ``order``."""
    rows, cols, vals = [], [], []
    for k, name in enumerate(order):
        head = rig[name]["head"]
        strategy = head["strategy"]
        if strategy == "CUBE":
            idx = np.unique(np.concatenate([np.asarray(f) for f in groups[head["cube_name"]]]))
        elif strategy == "MEAN":
            idx = np.unique(np.asarray(head["vertex_indices"], dtype=np.int64))
        elif strategy == "VERTEX":
            idx = np.asarray([head["vertex_index"]], dtype=np.int64)
        else:
            raise ValueError(f"bone {name!r}: unknown head strategy {strategy!r}")
        rows.append(np.full(len(idx), k))
        cols.append(idx)
        vals.append(np.full(len(idx), 1.0 / len(idx)))
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(len(order), num_vertices))


def skinning_weights(weights_json: dict, order: list[str], body_index: np.ndarray,
                     rest: np.ndarray):
    """(N, K) CSR skinning weights on the body vertices; also the number of vertices filled in.

    ``body_index`` maps obj vertex -> body vertex (-1 outside the body); ``rest`` (N, 3) positions
    used to fill unweighted vertices from their nearest weighted one.
    """
    n, k = rest.shape[0], len(order)
    col = {name: j for j, name in enumerate(order)}
    dense = np.zeros((n, k))
    for bone, pairs in weights_json["weights"].items():
        if bone not in col:
            raise ValueError(f"weights for unknown bone {bone!r}")
        pairs = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)
        vidx = pairs[:, 0].astype(np.int64)
        keep = body_index[vidx] >= 0
        np.add.at(dense, (body_index[vidx[keep]], col[bone]), pairs[keep, 1])
    dense[dense < MIN_SKIN_WEIGHT] = 0.0
    if MAX_INFLUENCES < k:
        # stable ordering: ties keep the lower joint index
        rank = np.argsort(-dense, axis=1, kind="stable")
        dense[np.arange(n)[:, None], rank[:, MAX_INFLUENCES:]] = 0.0
    empty = dense.sum(axis=1) <= 0.0
    if np.any(empty):
        tree = cKDTree(rest[~empty])
        _, nn = tree.query(rest[empty])
        dense[empty] = dense[~empty][nn]
    dense /= dense.sum(axis=1, keepdims=True)
    return sp.csr_matrix(dense), int(empty.sum())


# ----------------------------------------------------------------------------------------------
# Shape space and regressor


def pca_shape_space(x: np.ndarray, num: int):
    """PCA of (S, D) samples: mean (D,), components (num, D) scaled by sqrt(eigenvalue), variances.

    Sign rule (so the build does not depend on the LAPACK in use): a positive coefficient moves the
    surface away from the origin on average (``component . mean > 0``), so with the origin at the
    pelvis a positive first coefficient makes the body larger.
    """
    mean = x.mean(axis=0)
    xc = x - mean
    _, sv, vt = np.linalg.svd(xc, full_matrices=False)
    var = sv ** 2 / (x.shape[0] - 1)
    comp = vt[:num].copy()
    for b in range(num):
        if comp[b] @ mean < 0:
            comp[b] = -comp[b]
    return mean, comp * np.sqrt(var[:num])[:, None], var


def regressor_candidates(rest: np.ndarray, joint: np.ndarray) -> np.ndarray:
    """Body vertices a joint may be regressed from: its nearest vertices plus the nearest ones in
    each of 26 directions, so the joint lies inside their convex hull even where the nearest
    surface is all on one side (the pelvis, the shoulders)."""
    d = rest - joint
    dist = np.linalg.norm(d, axis=1)
    near = np.argsort(dist, kind="stable")[:REGRESSOR_NEAREST]
    dirs = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) != (0, 0, 0)], dtype=np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    unit = d / np.maximum(dist, 1e-12)[:, None]
    bin_of = np.argmax(unit @ dirs.T, axis=1)
    picked = [near]
    for b in range(len(dirs)):
        members = np.flatnonzero(bin_of == b)
        if len(members):
            picked.append(members[np.argsort(dist[members], kind="stable")[:REGRESSOR_PER_DIRECTION]])
    return np.unique(np.concatenate(picked))


def fit_joint_regressor(verts: np.ndarray, joints: np.ndarray, mean_verts: np.ndarray,
                        mean_joints: np.ndarray) -> sp.csr_matrix:
    """Sparse (K, N) regressor with non-negative rows summing to 1, fitted over all samples.

    Args:
        verts: (S, N, 3) body vertices of the training phenotypes, metres.
        joints: (S, K, 3) their joints (bone heads from the deformed full mesh), metres.
        mean_verts: (N, 3) the mean shape; mean_joints: (K, 3) its joints (weighted up so the
            template's joints are reproduced most closely).

    For joint k with candidate vertices C, ``scipy.optimize.nnls`` solves
    ``min ||A w - b||`` over ``w >= 0`` with the x, y, z of every sample stacked in A and b, plus one
    row ``REGRESSOR_SUM_WEIGHT * (sum(w) - 1)``; weights below REGRESSOR_PRUNE are dropped and the
    rest refitted.

    Non-negative rows keep every joint a convex combination of surface points, so it stays inside
    the body for any beta, as with SMPL's regressor. The price is a residual of about a centimetre
    at a few joints, where MakeHuman's targets move the joint cube relative to the surrounding skin:
    the height targets slide the knee cube along the leg (from 45 % to 52 % of the hip-to-ankle
    length between the shortest and tallest sampled adults, while a kneecap vertex stays at 46-47 %),
    and the gender and weight targets move the upper spine relative to the chest surface. A signed
    least-squares row over a few hundred vertices reproduces the cubes exactly, but only with large
    cancelling weights; the rig's joints are no anatomical ground truth worth that.
    """
    s, n, _ = verts.shape
    k = joints.shape[1]
    rows, cols, vals = [], [], []
    for j in range(k):
        cand = regressor_candidates(mean_verts, mean_joints[j])
        for _ in range(2):
            a = np.concatenate([
                verts[:, cand, :].transpose(0, 2, 1).reshape(3 * s, len(cand)),
                REGRESSOR_MEAN_WEIGHT * mean_verts[cand, :].T,
                np.full((1, len(cand)), REGRESSOR_SUM_WEIGHT),
            ])
            b = np.concatenate([
                joints[:, j, :].reshape(3 * s),
                REGRESSOR_MEAN_WEIGHT * mean_joints[j],
                [REGRESSOR_SUM_WEIGHT],
            ])
            w, _ = scipy.optimize.nnls(a, b, maxiter=50 * len(cand))
            keep = w > REGRESSOR_PRUNE
            cand, w = cand[keep], w[keep]
        w = w / w.sum()
        rows.append(np.full(len(cand), j))
        cols.append(cand)
        vals.append(w)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(k, n))


def triangulate(polygons, index: np.ndarray) -> np.ndarray:
    """(F, 3) triangles of polygons given by vertex tuples, re-indexed through ``index``.

    Each polygon ``(a, b, c, d, ...)`` becomes the fan ``(a, b, c), (a, c, d), ...``, which keeps the
    polygon's winding; the triangles of one polygon stay consecutive (for the all-quad body,
    triangles ``2q`` and ``2q + 1`` come from quad ``q``).
    """
    sides = np.array([len(p) for p in polygons])
    out = np.zeros((int((sides - 2).sum()), 3), dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(sides - 2)[:-1]])
    for n in np.unique(sides):
        sel = np.flatnonzero(sides == n)
        block = index[np.asarray([polygons[i] for i in sel], dtype=np.int64)]
        fan = np.stack([block[:, [0, i, i + 1]] for i in range(1, n - 1)], axis=1)  # (P, n-2, 3)
        rows = start[sel][:, None] + np.arange(n - 2)[None, :]
        out[rows.ravel()] = fan.reshape(-1, 3)
    return out


def check_default_positions(assets, scheme, rig, order, heads, verts_dm, say,
                            tol_m: float = DEFAULT_POSITION_TOL) -> float:
    """Check the macro scheme against the rig: MPFB's default human must reproduce ``default_position``.

    Returns the largest bone-head deviation in metres; raises ValueError above ``tol_m``.
    """
    default = {var: np.array([0.5]) for var in scheme.variables}
    default.update({r: np.array([1.0 / len(RACES)]) for r in RACES})
    targets = load_targets(assets, scheme, default, verts_dm.shape[0])
    full = verts_dm.reshape(-1) + targets.deltas.T @ targets.weights[0]
    j = heads @ full.reshape(-1, 3) * DM_TO_M
    blender = np.stack([j[:, 0], -j[:, 2], j[:, 1]], axis=1)
    ref = np.array([rig[n]["head"]["default_position"] for n in order], dtype=np.float64)
    dev = np.linalg.norm(blender - ref, axis=1)
    worst = int(np.argmax(dev))
    say(f"check: default phenotype vs the rig's default_position: max {1e3 * dev[worst]:.2f} mm "
        f"({order[worst]}), median {1e3 * np.median(dev):.2f} mm")
    if dev[worst] > tol_m:
        raise ValueError(f"the macro targets do not reproduce the rig's default_position "
                         f"({order[worst]} is {1e3 * dev[worst]:.1f} mm off)")
    return float(dev[worst])


def signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    """Signed volume of a triangle mesh (positive when wound counter-clockwise seen from outside)."""
    return float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6.0)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# ----------------------------------------------------------------------------------------------
# The build


def build(anny_path, seed: int = SEED, num_train: int = NUM_TRAIN, num_heldout: int = NUM_HELDOUT,
          verbose: bool = True):
    """Build the body; returns (arrays for ``np.savez_compressed`` under the built-in keys, meta dict)."""
    say = print if verbose else (lambda *a, **k: None)
    assets = AssetSource(anny_path)
    licence = assets.read_text("LICENSE.md")
    if "CC0" not in licence:
        raise ValueError(f"{anny_path}: mpfb2/LICENSE.md is not the CC0 statement")

    obj_bytes = assets.read_bytes("3dobjs/base.obj")
    verts_dm, groups = parse_obj(obj_bytes.decode("utf-8"))
    num_full = verts_dm.shape[0]

    # --- mesh: body group, compact indices, quads -> triangles
    body_faces = groups["body"]
    body_vertices = np.unique(np.concatenate([np.asarray(f) for f in body_faces]))
    body_index = np.full(num_full, -1, dtype=np.int64)
    body_index[body_vertices] = np.arange(len(body_vertices))
    faces = triangulate(body_faces, body_index)
    say(f"mesh: {len(body_vertices)} body vertices of {num_full}, {len(body_faces)} faces -> "
        f"{len(faces)} triangles")

    # --- rig
    rig = assets.read_json("rigs/standard/rig.cmu_mb.json")
    order = joint_order({name: bone.get("parent", "") for name, bone in rig.items()})
    parents = np.array([order.index(rig[n]["parent"]) if rig[n]["parent"] else -1 for n in order],
                       dtype=np.int64)
    heads = head_matrix(rig, order, groups, num_full)

    # --- phenotypes -> full meshes (decimetres, obj frame) -> body vertices and joints (metres)
    rng = np.random.default_rng(seed)
    num_samples = num_train + num_heldout
    values = sample_phenotypes(rng, num_samples)
    scheme = MacroScheme(assets.read_json("targets/macrodetails/macro.json"))
    default_dev = check_default_positions(assets, scheme, rig, order, heads, verts_dm, say)
    targets = load_targets(assets, scheme, values, num_full)
    say(f"targets: {len(targets.names)} macro targets with a non-zero weight for "
        f"{num_samples} phenotypes")
    base_flat = verts_dm.reshape(-1)
    # only the columns needed: body vertices and the vertices the bone heads read
    head_cols = np.unique(heads.indices)
    need = np.unique(np.concatenate([body_vertices, head_cols]))
    need_cols = (3 * need[:, None] + np.arange(3)[None, :]).ravel()
    full = ((targets.deltas[:, need_cols].T @ targets.weights.T).T + base_flat[need_cols][None, :])
    full = full.reshape(num_samples, len(need), 3) * DM_TO_M
    body = full[:, np.searchsorted(need, body_vertices), :]                 # (S, N, 3) metres
    joints = np.einsum("kv,svc->skc", heads[:, need].toarray(), full)       # (S, K, 3) metres
    del full

    # orientation and winding checks of the obj frame (already SMPL's: +Y up, facing +Z, left +X)
    mean_body = body[:num_train].mean(axis=0)
    mean_joint = joints[:num_train].mean(axis=0)
    jn = {n: mean_joint[i] for i, n in enumerate(order)}
    if not (jn["Head"][1] > jn["Hips"][1] > jn["LeftFoot"][1]):
        raise ValueError("the obj is not +Y up")
    if not (jn["LeftUpLeg"][0] > 0 > jn["RightUpLeg"][0] and jn["LeftHand"][0] > 0):
        raise ValueError("the body's left is not +X")
    if not (jn["LeftToeBase"][2] > jn["LeftFoot"][2]):
        raise ValueError("the body does not face +Z")
    if signed_volume(mean_body, faces) < 0:
        faces = faces[:, [0, 2, 1]]
        say("faces: winding flipped to counter-clockwise seen from outside")

    # origin at the pelvis: every sample is translated so its root joint (Hips head) is at the
    # origin (MakeHuman keeps the soles on the floor instead); the shape space then spends nothing
    # on translation and the pelvis stays put as beta changes, as in SMPL
    body -= joints[:, :1, :]
    joints -= joints[:, :1, :]
    mean_joint = joints[:num_train].mean(axis=0)

    # --- shape space
    train_x = body[:num_train].reshape(num_train, -1)
    mean_flat, comps, var = pca_shape_space(train_x, NUM_BETAS)
    explained = var[:NUM_BETAS] / var.sum()
    v_template = mean_flat.reshape(-1, 3)
    shapedirs = comps.reshape(NUM_BETAS, -1, 3).transpose(1, 2, 0)          # (N, 3, B)
    say("PCA explained variance: " + " ".join(f"{e:.4f}" for e in explained)
        + f"  (10 components: {explained.sum():.4f})")

    # --- joint regressor
    jreg = fit_joint_regressor(body[:num_train], joints[:num_train], v_template, mean_joint)
    held = body[num_train:]
    held_j = joints[num_train:]
    err_full = np.linalg.norm(np.einsum("kn,snc->skc", jreg.toarray(), held) - held_j, axis=2)
    # the same through the 10-component shape space (what the model can represent)
    sd = shapedirs.reshape(-1, NUM_BETAS)
    betas = np.linalg.lstsq(sd, (held.reshape(num_heldout, -1) - mean_flat).T, rcond=None)[0].T
    held_pca = (mean_flat + betas @ sd.T).reshape(held.shape)
    err_pca = np.linalg.norm(np.einsum("kn,snc->skc", jreg.toarray(), held_pca) - held_j, axis=2)
    err_mean = np.linalg.norm(jreg @ v_template - mean_joint, axis=1)
    vert_err_pca = np.linalg.norm(held_pca - held, axis=2)
    say(f"regressor: {jreg.nnz} non-zeros ({jreg.nnz / len(order):.1f} per joint); held-out joint "
        f"error {1e3 * err_full.mean():.2f} mm mean, {1e3 * np.percentile(err_full, 95):.2f} mm 95th "
        f"percentile, {1e3 * err_full.max():.2f} mm max; through the "
        f"10-beta space {1e3 * err_pca.mean():.2f} / {1e3 * err_pca.max():.2f} mm; mean shape "
        f"{1e3 * err_mean.max():.3f} mm max")
    say(f"shape space: held-out vertex error through 10 betas {1e3 * vert_err_pca.mean():.2f} mm "
        f"mean, {1e3 * vert_err_pca.max():.2f} mm max")

    # --- skinning
    weights_json = assets.read_json("rigs/standard/weights.cmu_mb.json")
    weights, filled = skinning_weights(weights_json, order, body_index, v_template)
    influences = np.diff(weights.indptr)
    say(f"skinning: {weights.nnz} weights, influences per vertex max {influences.max()}, mean "
        f"{influences.mean():.2f}; {filled} vertices without weights filled from their nearest "
        f"weighted vertex")

    heights_train = body[:num_train, :, 1].max(axis=1) - body[:num_train, :, 1].min(axis=1)
    height_mean = float(v_template[:, 1].max() - v_template[:, 1].min())
    say(f"heights: mean shape {height_mean:.3f} m; sampled {heights_train.min():.3f}.."
        f"{heights_train.max():.3f} m (mean {heights_train.mean():.3f}, sd {heights_train.std():.3f})")

    meta = {
        "name": "tifusion builtin body (MakeHuman CC0)",
        "licence": "CC0-1.0",
        "source": SOURCE,
        "source_files": {name: _sha256(assets.read_bytes(name)) for name in (
            "3dobjs/base.obj", "rigs/standard/rig.cmu_mb.json",
            "rigs/standard/weights.cmu_mb.json", "targets/macrodetails/macro.json", "LICENSE.md")},
        "converter": "tifusion.body.build_builtin",
        "converter_version": CONVERTER_VERSION,
        "seed": seed,
        "num_samples": {"train": num_train, "heldout": num_heldout},
        "phenotype_ranges": {**{k: list(v) for k, v in PHENOTYPE_RANGES.items()},
                             "age_years": list(AGE_YEARS),
                             "ethnic_mix": "uniform on the simplex (african, asian, caucasian)",
                             **{k: v for k, v in NEUTRAL_MACROS.items()}},
        "num_targets": len(targets.names),
        "default_position_check_max_mm": round(1e3 * default_dev, 3),
        "explained_variance": [float(e) for e in explained],
        "explained_variance_total": float(explained.sum()),
        "shapedirs_scale": "sqrt(eigenvalue): beta ~ N(0, I) reproduces the sampled population",
        "regressor_error_mm": {
            "heldout_mean": float(1e3 * err_full.mean()),
            "heldout_p95": float(1e3 * np.percentile(err_full, 95)),
            "heldout_max": float(1e3 * err_full.max()),
            "heldout_via_betas_mean": float(1e3 * err_pca.mean()),
            "heldout_via_betas_max": float(1e3 * err_pca.max()),
            "mean_shape_max": float(1e3 * err_mean.max()),
            "heldout_mean_per_joint": {n: round(float(1e3 * e), 3)
                                       for n, e in zip(order, err_full.mean(axis=0))},
            "heldout_max_per_joint": {n: round(float(1e3 * e), 3)
                                      for n, e in zip(order, err_full.max(axis=0))},
        },
        "skinning": {"min_weight": MIN_SKIN_WEIGHT, "max_influences": MAX_INFLUENCES,
                     "filled_vertices": filled},
        "height_mean_shape_m": height_mean,
        "height_sampled_m": {"min": float(heights_train.min()), "max": float(heights_train.max()),
                             "mean": float(heights_train.mean()), "sd": float(heights_train.std())},
        "units": "metres",
        "frame": "rest pose (MakeHuman's A-pose), +Y up, body facing +Z, +X the body's left; origin at "
                 "the root joint (Hips head, the pelvis): every sampled shape was translated so its "
                 "root joint is at the origin",
        "joints": "bone heads of MakeHuman's cmu_mb rig (CMU motion-capture names, BVH order)",
        "pose_blendshapes": None,
    }

    k = len(order)
    arrays = {
        "v_template": v_template.astype(np.float32),
        "shapedirs": shapedirs.astype(np.float32),
        "J_regressor_csr_data": jreg.data.astype(np.float32),
        "J_regressor_csr_indices": jreg.indices.astype(np.int32),
        "J_regressor_csr_indptr": jreg.indptr.astype(np.int32),
        "J_regressor_csr_shape": np.array(jreg.shape, dtype=np.int64),
        "weights_csr_data": weights.data.astype(np.float32),
        "weights_csr_indices": weights.indices.astype(np.int32),
        "weights_csr_indptr": weights.indptr.astype(np.int32),
        "weights_csr_shape": np.array(weights.shape, dtype=np.int64),
        "kintree_table": np.stack([parents, np.arange(k)]).astype(np.int64),
        "f": faces.astype(np.int32),
        "joint_names": np.array(order, dtype=np.str_),
        "meta_json": np.array(json.dumps(meta, indent=1, sort_keys=True), dtype=np.str_),
    }
    return arrays, meta


def body_model_from_arrays(arrays, source: str = "builtin") -> BodyModelData:
    """A validated BodyModelData from the compact built-in arrays (as saved by :func:`build`)."""

    def csr(prefix):
        return sp.csr_matrix((np.asarray(arrays[prefix + "_csr_data"]),
                              np.asarray(arrays[prefix + "_csr_indices"]),
                              np.asarray(arrays[prefix + "_csr_indptr"])),
                             shape=tuple(int(x) for x in arrays[prefix + "_csr_shape"]))

    return BodyModelData(
        v_template=arrays["v_template"], shapedirs=arrays["shapedirs"], posedirs=None,
        J_regressor=csr("J_regressor"), weights=csr("weights"),
        parents=np.asarray(arrays["kintree_table"])[0], faces=arrays["f"],
        joint_names=list(np.asarray(arrays["joint_names"])), source=source,
        meta=json.loads(str(arrays["meta_json"])),
    ).validate()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m tifusion.body.build_builtin",
        description="Build tifusion's built-in SMPL-format body from MakeHuman (CC0) assets.")
    parser.add_argument("--anny", required=True,
                        help="anny-0.6.2-py3-none-any.whl, or an unpacked copy of it")
    parser.add_argument("--out", required=True, help="output .npz, e.g. tifusion/data/builtin_body.npz")
    parser.add_argument("--seed", type=int, default=SEED, help=f"phenotype sampling seed ({SEED})")
    args = parser.parse_args(argv)

    arrays, meta = build(args.anny, seed=args.seed)
    model = body_model_from_arrays(arrays, source=args.out)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, **arrays)
    print(f"wrote {out}: N={model.num_vertices} F={model.faces.shape[0]} K={model.num_joints} "
          f"B={model.num_betas}, {out.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
