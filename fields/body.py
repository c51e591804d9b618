"""Taichi field container of an SMPL-format body model: its static data, its state and its scratch.

Sizes: N vertices, K joints, B shape components, P = 9 (K - 1) pose-blend features, F faces,
S = the largest number of skinning influences of any vertex, Q = regressor non-zeros.

Layout. Every body vertex is live for the model's whole life and N is known when the file is
read, so per-vertex data sit in dense SoA fields (a sparse SNode would only add a lookup to
every access; sparse layouts are for surfels and nodes, whose activity changes per frame).
Blendshape and Jacobian fields are stored feature-major, shape (B, N) / (P, N) / (3K, N), so
that neighbouring threads (neighbouring vertices) touch neighbouring addresses: the inner loop
of every vertex thread runs over the feature index with coalesced reads and writes.

Sparse data are stored sparse: the joint regressor as CSR rows (one per joint) and the skinning
weights as a padded per-vertex list of S (joint, weight) pairs, feature-major (S, N).
"""


import numpy as np
import taichi as ti
from .oriented import data_oriented

F32 = ti.f32


def _chains(parents):
    """Root-to-joint paths: chain[k, :len[k]] lists the joints from the root down to k."""
    k = parents.shape[0]
    paths = []
    for j in range(k):
        p = [j]
        while parents[p[-1]] >= 0:
            p.append(int(parents[p[-1]]))
        paths.append(p[::-1])
    depth = max(len(p) for p in paths)
    chain = np.full((k, depth), -1, dtype=np.int32)
    lens = np.zeros(k, dtype=np.int32)
    for j, p in enumerate(paths):
        chain[j, : len(p)] = p
        lens[j] = len(p)
    return chain, lens


def _vertex_faces(faces, n):
    """CSR of the faces around each vertex: faces of vertex i are vf[ptr[i]:ptr[i+1]]."""
    vid = faces.reshape(-1)
    fid = np.repeat(np.arange(faces.shape[0], dtype=np.int64), 3)
    order = np.argsort(vid, kind="stable")
    counts = np.bincount(vid, minlength=n)
    ptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(counts, out=ptr[1:])
    return ptr, fid[order].astype(np.int32)


@data_oriented
class BodyModelFields:
    """The fields of one SMPL-format body: static model data, pose state, outputs and Jacobians.

    Build it from a validated ``BodyModelData`` (``tifusion.body``) after ``tifusion.init``.
    Static sizes (N, K, B, P, S, chain depth) are Python ints fixed at construction; they size
    fields and unroll nothing that depends on the data's values.
    """

    def __init__(self, data):
        n, k, b = data.num_vertices, data.num_joints, data.num_betas
        self.num_vertices = n
        self.num_joints = k
        self.num_betas = b
        self.has_posedirs = data.posedirs is not None
        self.num_pose_features = 9 * (k - 1)
        self.num_faces = int(data.faces.shape[0])
        w = data.weights.tocsr()
        influences = np.diff(w.indptr)
        self.max_influences = max(int(influences.max()), 1)
        chain, chain_len = _chains(data.parents)
        self.chain_depth = int(chain.shape[1])
        jr = data.J_regressor.tocsr()
        self.regressor_nnz = max(int(jr.nnz), 1)

        bb = max(b, 1)                                # fields need a non-zero size
        pp = self.num_pose_features if self.has_posedirs else 1
        pn = n if self.has_posedirs else 1
        s = self.max_influences
        vec3 = ti.types.vector(3, F32)

        # ---- static model data ------------------------------------------------------------
        #: (N,) vec3 f32, template vertices T̄, metres.
        self.v_template = ti.Vector.field(3, F32, shape=n)
        #: (B, N) vec3 f32, shape blendshapes: offset of vertex i per unit β_b, metres.
        self.shapedirs = ti.Vector.field(3, F32, shape=(bb, n))
        #: (P, N) vec3 f32, pose blendshapes per unit of pose feature p (a (1,1) dummy when absent).
        self.posedirs = ti.Vector.field(3, F32, shape=(pp, pn))
        #: (K+1,) i32 / (Q,) i32 / (Q,) f32: joint regressor in CSR, rows are joints.
        self.jreg_indptr = ti.field(ti.i32, shape=k + 1)
        self.jreg_indices = ti.field(ti.i32, shape=self.regressor_nnz)
        self.jreg_values = ti.field(F32, shape=self.regressor_nnz)
        #: (K,) vec3 f32, J_regressor @ T̄: joints of the template, metres.
        self.joint_template = ti.Vector.field(3, F32, shape=k)
        #: (B, K) vec3 f32, J_regressor @ shapedirs: joint offset per unit β_b, metres.
        self.joint_shapedirs = ti.Vector.field(3, F32, shape=(bb, k))
        #: (S, N) i32 / f32: skinning influences of vertex i (joint −1 and weight 0 pad the list).
        self.skin_joint = ti.field(ti.i32, shape=(s, n))
        self.skin_weight = ti.field(F32, shape=(s, n))
        #: (K,) i32, parent joint, −1 for the root.
        self.parents = ti.field(ti.i32, shape=k)
        #: (K, D) i32 / (K,) i32: the joints from the root down to joint k, and how many.
        self.chain = ti.field(ti.i32, shape=(k, self.chain_depth))
        self.chain_len = ti.field(ti.i32, shape=k)
        #: (F,) ivec3: triangles; (N+1,) / (3F,) i32: CSR of the faces around each vertex.
        self.faces = ti.Vector.field(3, ti.i32, shape=self.num_faces)
        self.vf_indptr = ti.field(ti.i32, shape=n + 1)
        self.vf_faces = ti.field(ti.i32, shape=3 * self.num_faces)

        # ---- state: the parameters of the current pass -------------------------------------
        #: (B,) f32, shape coefficients β (unitless, ~N(0, 1)).
        self.betas = ti.field(F32, shape=bb)
        #: (K,) vec3 f32, axis-angle pose θ per joint, radians, root first.
        self.pose = ti.Vector.field(3, F32, shape=k)
        #: () vec3 f32, root translation, metres.
        self.trans = ti.Vector.field(3, F32, shape=())

        # ---- outputs of the forward pass ---------------------------------------------------
        #: (N,) vec3 f32, T̄ + B_s(β), metres.
        self.v_shaped = ti.Vector.field(3, F32, shape=n)
        #: (N,) vec3 f32, T̄ + B_s(β) + B_p(θ) in the rest pose (v̄, what skinning moves), metres.
        self.v_rest_posed = ti.Vector.field(3, F32, shape=n)
        #: (N,) vec3 f32, posed (skinned, translated) vertices, metres.
        self.vertices = ti.Vector.field(3, F32, shape=n)
        #: (N,) vec3 f32, unit area-weighted normals of the posed mesh.
        self.normals = ti.Vector.field(3, F32, shape=n)
        #: (K,) vec3 f32, rest joints J(β), metres.
        self.joints_rest = ti.Vector.field(3, F32, shape=k)
        #: (K,) vec3 f32, posed joints (with the translation), metres.
        self.joints = ti.Vector.field(3, F32, shape=k)
        #: (K,) mat3 f32, R(θ_k) and the accumulated (world) rotation of joint k.
        self.rot_local = ti.Matrix.field(3, 3, F32, shape=k)
        self.rot_global = ti.Matrix.field(3, 3, F32, shape=k)
        #: (K,) mat4 f32, skinning transforms G_k (rest space → posed space, translation included):
        #: a vertex moves as v = Σ_k w_k G_k [v̄; 1].
        self.transforms = ti.Matrix.field(4, 4, F32, shape=k)

        # ---- Jacobians (filled by the Jacobian kernel after a forward pass) ------------------
        #: (3K, N) vec3 f32: ∂v_i/∂θ_c, column c = 3 joint + axis, metres per radian.
        self.jac_pose = ti.Vector.field(3, F32, shape=(3 * k, n))
        #: (B, N) vec3 f32: ∂v_i/∂β_b, metres.
        self.jac_betas = ti.Vector.field(3, F32, shape=(bb, n))
        #: (3K, K) / (B, K) vec3 f32: the same for the posed joints.
        self.jac_joints_pose = ti.Vector.field(3, F32, shape=(3 * k, k))
        self.jac_joints_betas = ti.Vector.field(3, F32, shape=(bb, k))
        # scratch of the Jacobian pass
        #: (3K,) vec3 f32: world axis ω of column c: ∂x/∂θ_c = ω_c × (x − joint).
        self.axis_world = ti.Vector.field(3, F32, shape=3 * k)
        #: (3K,) mat3 f32: ∂R(θ_j)/∂θ_{j,axis} (drives the pose-blend part).
        self.drot_local = ti.Matrix.field(3, 3, F32, shape=3 * k)
        #: (B, K) vec3 f32: ∂(translation part of G_k)/∂β_b, metres.
        self.dtrans_dbeta = ti.Vector.field(3, F32, shape=(bb, k))
        del vec3

        self._load(data, chain, chain_len)

    # -------------------------------------------------------------------------------------
    def _load(self, data, chain, chain_len):
        n = self.num_vertices
        f32 = np.float32
        self.v_template.from_numpy(data.v_template.astype(f32))
        sd = np.zeros((max(self.num_betas, 1), n, 3), f32)
        if self.num_betas:
            sd[:] = np.transpose(data.shapedirs, (2, 0, 1))
        self.shapedirs.from_numpy(sd)
        if self.has_posedirs:
            self.posedirs.from_numpy(np.ascontiguousarray(np.transpose(data.posedirs, (2, 0, 1))).astype(f32))
        jr = data.J_regressor.tocsr()
        self.jreg_indptr.from_numpy(jr.indptr.astype(np.int32))
        ind = np.zeros(self.regressor_nnz, np.int32)
        val = np.zeros(self.regressor_nnz, f32)
        ind[: jr.nnz] = jr.indices
        val[: jr.nnz] = jr.data
        self.jreg_indices.from_numpy(ind)
        self.jreg_values.from_numpy(val)
        w = data.weights.tocsr()
        sj = np.full((self.max_influences, n), -1, np.int32)
        sw = np.zeros((self.max_influences, n), f32)
        counts = np.diff(w.indptr)
        rows = np.repeat(np.arange(n), counts)
        slot = np.arange(w.nnz) - np.repeat(w.indptr[:-1], counts)
        sj[slot, rows] = w.indices
        sw[slot, rows] = w.data
        self.skin_joint.from_numpy(sj)
        self.skin_weight.from_numpy(sw)
        self.parents.from_numpy(data.parents.astype(np.int32))
        self.chain.from_numpy(chain)
        self.chain_len.from_numpy(chain_len)
        self.faces.from_numpy(data.faces.astype(np.int32))
        ptr, vf = _vertex_faces(data.faces, n)
        self.vf_indptr.from_numpy(ptr)
        self.vf_faces.from_numpy(vf)
        self.betas.fill(0.0)
        self.pose.fill(0.0)
        self.trans[None] = [0.0, 0.0, 0.0]
        self._kernel_regress_joint_bases()

    @ti.kernel
    def _kernel_regress_joint_bases(self):
        """joint_template = J_regressor @ T̄ and joint_shapedirs = J_regressor @ shapedirs.

        Joint regression is linear in the shaped template, so J(β) = J_regressor (T̄ + B_s β)
        = joint_template + joint_shapedirs β exactly; regressing the bases once at load keeps
        the per-frame pass at K·B multiply-adds instead of a sparse pass over the vertices.
        """
        for j in range(self.num_joints):
            acc = ti.Vector([0.0, 0.0, 0.0])
            for q in range(self.jreg_indptr[j], self.jreg_indptr[j + 1]):
                acc += self.jreg_values[q] * self.v_template[self.jreg_indices[q]]
            self.joint_template[j] = acc
        for b, j in ti.ndrange(self.shapedirs.shape[0], self.num_joints):
            acc = ti.Vector([0.0, 0.0, 0.0])
            for q in range(self.jreg_indptr[j], self.jreg_indptr[j + 1]):
                acc += self.jreg_values[q] * self.shapedirs[b, self.jreg_indices[q]]
            self.joint_shapedirs[b, j] = acc

    # -------------------------------------------------------------------------------------
    def set_params(self, betas: np.ndarray, pose: np.ndarray, trans: np.ndarray) -> None:
        """Copy β (B,), θ (K, 3) radians and the translation (3,) metres into the state fields."""
        bb = np.zeros(self.betas.shape[0], np.float32)
        bb[: betas.shape[0]] = betas
        self.betas.from_numpy(bb)
        self.pose.from_numpy(np.asarray(pose, np.float32).reshape(self.num_joints, 3))
        self.trans[None] = [float(x) for x in trans]

    def to_numpy(self) -> dict:
        """The state and outputs as numpy arrays (float32), in (N, 3) / (K, ...) shapes."""
        return {
            "betas": self.betas.to_numpy()[: self.num_betas],
            "pose": self.pose.to_numpy(),
            "trans": self.trans.to_numpy(),
            "v_shaped": self.v_shaped.to_numpy(),
            "v_rest_posed": self.v_rest_posed.to_numpy(),
            "vertices": self.vertices.to_numpy(),
            "normals": self.normals.to_numpy(),
            "joints_rest": self.joints_rest.to_numpy(),
            "joints": self.joints.to_numpy(),
            "transforms": self.transforms.to_numpy(),
        }

    def from_numpy(self, state: dict) -> None:
        """Restore the pass parameters (β, θ, translation) saved by ``to_numpy``."""
        self.set_params(np.asarray(state["betas"]), np.asarray(state["pose"]), np.asarray(state["trans"]))
