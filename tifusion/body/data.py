"""The numpy form of an SMPL-format body model, shared by every loader and by the field container.

Shapes use N vertices, K joints, B shape components, P = 9 (K - 1) pose-blend features, F faces.
Lengths are metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp


class ModelFormatError(ValueError):
    """A body-model file is missing a key or holds a value of the wrong shape or type.

    The message names the file and the key, e.g. ``model.npz: key 'weights': expected (6890, 24)``.
    """

    def __init__(self, source, message: str):
        self.source = str(source)
        super().__init__(f"{self.source}: {message}")


@dataclass
class BodyModelData:
    """An SMPL-format body model as plain arrays.

    Attributes:
        v_template: (N, 3) float64, rest-pose template vertices T̄, metres.
        shapedirs: (N, 3, B) float64, shape blendshapes B_s; vertex offset = shapedirs @ β, metres.
        posedirs: (N, 3, P) float64 or None, pose blendshapes B_p with P = 9 (K - 1), driven by the
            flattened (row-major) R(θ_j) - I of joints 1..K-1; None when the model has none.
        J_regressor: (K, N) scipy CSR, joint regressor; joints = J_regressor @ v_shaped.
        weights: (N, K) scipy CSR, linear-blend skinning weights (rows sum to 1).
        parents: (K,) int64, parent joint of each joint, -1 for the root (joint 0); every parent
            index is smaller than its child's (topological order).
        faces: (F, 3) int64, triangle vertex indices, counter-clockwise seen from outside.
        joint_names: K names.
        source: where the data came from (a path, or "builtin"), used in error messages.
        meta: free-form extra information (licence, version, shape-space notes).
    """

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray | None
    J_regressor: sp.csr_matrix
    weights: sp.csr_matrix
    parents: np.ndarray
    faces: np.ndarray
    joint_names: list
    source: str = "<memory>"
    meta: dict = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.parents.shape[0])

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    def validate(self) -> "BodyModelData":
        """Coerce dtypes and check every shape and invariant; raise ModelFormatError naming the key."""
        src = self.source

        def bad(key, msg):
            raise ModelFormatError(src, f"key {key!r}: {msg}")

        def finite(key, a):
            if not np.all(np.isfinite(a)):
                bad(key, "holds NaN or infinite values")

        t = np.asarray(self.v_template, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] < 3:
            bad("v_template", f"expected (N, 3) with N >= 3, got {t.shape}")
        finite("v_template", t)
        n = t.shape[0]
        self.v_template = t

        s = np.asarray(self.shapedirs, dtype=np.float64)
        if s.ndim == 2 and s.shape[0] == n * 3:  # flattened (3N, B)
            s = s.reshape(n, 3, -1)
        if s.ndim != 3 or s.shape[:2] != (n, 3):
            bad("shapedirs", f"expected ({n}, 3, B), got {s.shape}")
        finite("shapedirs", s)
        self.shapedirs = s

        par = np.asarray(self.parents).astype(np.int64).reshape(-1)
        k = par.shape[0]
        if k < 1:
            bad("kintree_table", "no joints")
        par = par.copy()
        if par[0] != -1 and par[0] >= k:  # 4294967295 in uint32 files means "no parent"
            par[0] = -1
        if par[0] != -1:
            bad("kintree_table", f"joint 0 must be the root (parent -1), its parent is {par[0]}")
        for j in range(1, k):
            if not (0 <= par[j] < j):
                bad("kintree_table", f"joint {j} has parent {par[j]}; parents must precede children")
        self.parents = par

        jr = self.J_regressor
        jr = sp.csr_matrix(jr, dtype=np.float64) if sp.issparse(jr) else sp.csr_matrix(np.asarray(jr, dtype=np.float64))
        if jr.shape != (k, n):
            bad("J_regressor", f"expected ({k}, {n}), got {jr.shape}")
        finite("J_regressor", jr.data)
        jr.eliminate_zeros()
        jr.sort_indices()
        self.J_regressor = jr

        w = self.weights
        w = sp.csr_matrix(w, dtype=np.float64) if sp.issparse(w) else sp.csr_matrix(np.asarray(w, dtype=np.float64))
        if w.shape != (n, k):
            bad("weights", f"expected ({n}, {k}), got {w.shape}")
        finite("weights", w.data)
        w.eliminate_zeros()
        w.sort_indices()
        if w.nnz and w.data.min() < 0:
            bad("weights", "negative skinning weight")
        rows = np.asarray(w.sum(axis=1)).ravel()
        if np.any(np.abs(rows - 1.0) > 1e-3):
            worst = int(np.argmax(np.abs(rows - 1.0)))
            bad("weights", f"rows must sum to 1 (vertex {worst} sums to {rows[worst]:.6f})")
        self.weights = w

        if self.posedirs is not None:
            p = np.asarray(self.posedirs, dtype=np.float64)
            if p.size == 0:
                p = None
            else:
                if p.ndim == 2 and p.shape[1] == n * 3:  # smplx's internal (P, 3N)
                    p = p.T.reshape(n, 3, -1)
                if p.ndim != 3 or p.shape[:2] != (n, 3) or p.shape[2] != 9 * (k - 1):
                    bad("posedirs", f"expected ({n}, 3, {9 * (k - 1)}), got {p.shape}")
                finite("posedirs", p)
                if not np.any(p):
                    p = None
            self.posedirs = p

        f = np.asarray(self.faces)
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1:
            bad("f", f"expected (F, 3) triangles, got {f.shape}")
        if not np.issubdtype(f.dtype, np.integer):
            if not np.all(np.mod(f, 1) == 0):
                bad("f", "face indices must be integers")
        f = f.astype(np.int64)
        if f.min() < 0 or f.max() >= n:
            bad("f", f"face index out of range [0, {n})")
        self.faces = f

        names = self.joint_names
        if names is None or len(names) == 0:
            names = [f"joint{j}" for j in range(k)]
        names = [str(x) for x in names]
        if len(names) != k:
            bad("joint_names", f"expected {k} names, got {len(names)}")
        self.joint_names = names
        return self

    def vertex_normals_rest(self) -> np.ndarray:
        """Area-weighted vertex normals of the template, (N, 3) float64 unit vectors."""
        v, f = self.v_template, self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        vn = np.zeros_like(v)
        for c in range(3):
            np.add.at(vn, f[:, c], fn)
        return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)
