"""``SMPLModel``: an SMPL-format body on Taichi fields, with a numpy-facing forward pass.

The kernels that ``forward`` and ``jacobians`` launch (``tifusion.solvers.lbs``) are the ones the
pipeline runs on ``model.fields`` directly; the numpy methods here only copy parameters in and
results out, for scripts, tests and tools.
"""

from __future__ import annotations

import os
from pathlib import Path
from dataclasses import dataclass

import numpy as np

from ..runtime import require_init
from .data import BodyModelData


@dataclass
class BodyOutput:
    """Result of ``SMPLModel.forward``; float32 numpy arrays, metres, in the model's frame.

    vertices (N, 3): posed vertices. normals (N, 3): unit normals of the posed mesh.
    joints (K, 3): posed joints. transforms (K, 4, 4): skinning transforms G_k, translation
    included, so that vertices = Σ_k w_k G_k [v_rest_posed; 1]. v_shaped (N, 3): T̄ + B_s(β).
    v_rest_posed (N, 3): T̄ + B_s(β) + B_p(θ) before skinning. joints_rest (K, 3): J(β).
    """

    vertices: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    transforms: np.ndarray
    v_shaped: np.ndarray
    v_rest_posed: np.ndarray
    joints_rest: np.ndarray


class SMPLModel:
    """An SMPL-format body model (SMPL's own files, smplx-style npz, JSON, or the built-in body).

    ``K`` (joints) and ``B`` (shape components) come from the file. Build it after
    ``tifusion.init``::

        model = SMPLModel.builtin()
        out = model.forward(betas=np.zeros(model.num_betas), pose=np.zeros(3 * model.num_joints))
    """

    def __init__(self, data: BodyModelData):
        require_init()
        from tifusion.fields.body import BodyModelFields

        self.data = data.validate()
        self.fields = BodyModelFields(self.data)
        #: where the model came from: "builtin", a resolved file path, or None (built from data)
        self.source = None

    # ---- construction --------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike) -> "SMPLModel":
        """Load ``.pkl`` (official SMPL, no chumpy needed), ``.npz`` (smplx layout) or ``.json``."""
        from .io import load_body_data

        m = cls(load_body_data(path))
        m.source = str(Path(path).resolve())
        return m

    @classmethod
    def builtin(cls) -> "SMPLModel":
        """The built-in CC0 body (MakeHuman-derived, 31 CMU-named joints, 10 shape components)."""
        from .io import load_builtin

        m = cls(load_builtin())
        m.source = "builtin"
        return m

    @classmethod
    def from_name(cls, name: str | os.PathLike) -> "SMPLModel":
        """``"builtin"`` or a path."""
        return cls.builtin() if str(name) == "builtin" else cls.load(name)

    # ---- properties ----------------------------------------------------------------------
    @property
    def num_joints(self) -> int:
        return self.data.num_joints

    @property
    def num_betas(self) -> int:
        return self.data.num_betas

    @property
    def num_vertices(self) -> int:
        return self.data.num_vertices

    @property
    def joint_names(self) -> list:
        return list(self.data.joint_names)

    @property
    def parents(self) -> np.ndarray:
        return self.data.parents.copy()

    @property
    def faces(self) -> np.ndarray:
        return self.data.faces.copy()

    def save_npz(self, path: str | os.PathLike) -> None:
        """Write the model in the smplx ``.npz`` layout (atomically)."""
        from .io import save_npz

        save_npz(self.data, path)

    # ---- passes --------------------------------------------------------------------------
    def _params(self, betas, pose, trans):
        k, b = self.num_joints, self.num_betas
        betas = np.zeros(b) if betas is None else np.asarray(betas, dtype=np.float64).reshape(-1)
        if betas.shape[0] > b:
            raise ValueError(f"betas: the model has {b} shape components, got {betas.shape[0]}")
        pose = np.zeros(3 * k) if pose is None else np.asarray(pose, dtype=np.float64).reshape(-1)
        if pose.shape[0] != 3 * k:
            raise ValueError(f"pose: expected {3 * k} axis-angle values ({k} joints x 3, root first), got {pose.shape[0]}")
        trans = np.zeros(3) if trans is None else np.asarray(trans, dtype=np.float64).reshape(-1)
        if trans.shape[0] != 3:
            raise ValueError(f"trans: expected 3 values (metres), got {trans.shape[0]}")
        for name, a in (("betas", betas), ("pose", pose), ("trans", trans)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: holds NaN or infinite values")
        return betas, pose, trans

    def forward(self, betas=None, pose=None, trans=None) -> BodyOutput:
        """Pose the body: β (≤ B,), θ axis-angle (3K,) radians root first, translation (3,) metres.

        Missing arguments are zeros; fewer than B betas are padded with zeros.
        """
        from tifusion.solvers.lbs import lbs_forward

        betas, pose, trans = self._params(betas, pose, trans)
        self.fields.set_params(betas, pose, trans)
        lbs_forward(self.fields)
        st = self.fields.to_numpy()
        return BodyOutput(vertices=st["vertices"], normals=st["normals"], joints=st["joints"],
                          transforms=st["transforms"], v_shaped=st["v_shaped"],
                          v_rest_posed=st["v_rest_posed"], joints_rest=st["joints_rest"])

    def pose_fields(self, betas=None, pose=None, trans=None) -> None:
        """Pose the body fields at (β, θ, translation) as ``forward`` does, without reading
        anything back (the device state other solvers read)."""
        from tifusion.solvers.lbs import lbs_forward

        betas, pose, trans = self._params(betas, pose, trans)
        self.fields.set_params(betas, pose, trans)
        lbs_forward(self.fields)

    def posed_joints(self, betas=None, pose=None, trans=None) -> np.ndarray:
        """Pose the body fields and return only the posed joints (K, 3) float32 metres: one
        read instead of ``forward``'s ten."""
        self.pose_fields(betas, pose, trans)
        return self.fields.joints.to_numpy()

    def joints_np(self, betas=None, pose=None, trans=None) -> np.ndarray:
        """The posed joints (K, 3) float64 metres, camera/model frame, by float64 numpy on the
        host: the joint regression of the shaped template (regressed bases, cached) and the
        kinematic chain, as ``forward`` computes them — no device work and no read."""
        from scipy.spatial.transform import Rotation

        betas, pose, trans = self._params(betas, pose, trans)
        if getattr(self, "_joint_bases", None) is None:
            d = self.data
            n, b = d.v_template.shape[0], self.num_betas
            jt = np.asarray(d.J_regressor @ d.v_template, np.float64)
            js = np.asarray(d.J_regressor @ d.shapedirs.reshape(n, 3 * b), np.float64).reshape(-1, 3, b)
            self._joint_bases = (jt, js)
        jt, js = self._joint_bases
        beta = np.zeros(self.num_betas)
        beta[: betas.shape[0]] = betas
        rest = jt + js @ beta
        k = self.num_joints
        rot = Rotation.from_rotvec(pose.reshape(k, 3)).as_matrix()
        parents = self.parents
        g_rot = np.empty((k, 3, 3))
        pos = np.empty((k, 3))
        for j in range(k):
            p = int(parents[j])
            if p < 0:
                g_rot[j], pos[j] = rot[j], rest[j]
            else:
                g_rot[j] = g_rot[p] @ rot[j]
                pos[j] = pos[p] + g_rot[p] @ (rest[j] - rest[p])
        return pos + trans

    def jacobians(self, betas=None, pose=None, trans=None) -> dict:
        """Analytic Jacobians at (β, θ, trans), float32 numpy:

        ``pose`` (N, 3, 3K), ``betas`` (N, 3, B), ``trans`` (N, 3, 3) of the posed vertices, and
        ``joints_pose`` (K, 3, 3K), ``joints_betas`` (K, 3, B), ``joints_trans`` (K, 3, 3) of the
        posed joints. Units: metres per radian, metres per unit β, unitless.
        """
        from tifusion.solvers.lbs import lbs_forward, lbs_jacobian

        betas, pose, trans = self._params(betas, pose, trans)
        f = self.fields
        f.set_params(betas, pose, trans)
        lbs_forward(f)
        lbs_jacobian(f)
        n, k, b = self.num_vertices, self.num_joints, self.num_betas
        eye = np.eye(3, dtype=np.float32)
        return {
            "pose": np.transpose(f.jac_pose.to_numpy(), (1, 2, 0)),
            "betas": np.transpose(f.jac_betas.to_numpy()[:b], (1, 2, 0)),
            "trans": np.broadcast_to(eye, (n, 3, 3)).copy(),
            "joints_pose": np.transpose(f.jac_joints_pose.to_numpy(), (1, 2, 0)),
            "joints_betas": np.transpose(f.jac_joints_betas.to_numpy()[:b], (1, 2, 0)),
            "joints_trans": np.broadcast_to(eye, (k, 3, 3)).copy(),
        }
