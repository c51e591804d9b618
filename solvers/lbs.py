"""Linear blend skinning of an SMPL-format body and its analytic Jacobians, as Taichi kernels.

The forward pass follows the reference order, each stage a top-level loop of one kernel (one
launch from Python; the loops run one after another on the device):

1. shape blend and joint regression: J(β) = J_regressor (T̄ + B_s β), evaluated through the
   regressed bases (``BodyModelFields._kernel_regress_joint_bases``); Rodrigues R(θ_k);
2. the kinematic chain: each joint composes its root-to-joint path, A_k = A_parent [R_k | J_k − J_parent],
   and its skinning transform G_k = A_k [I | −J_k] plus the root translation;
3. per vertex: shape blend v_s = T̄ + B_s β, pose blend v̄ = v_s + B_p(R(θ_j) − I, j ≥ 1), skinning
   v = Σ_k w_k G_k v̄;
4. per vertex: the unit normal of the posed mesh (area-weighted over the incident faces).

Jacobians (after a forward pass, same parameters). With P_j the posed position of joint j
(without the translation) and ω_{j,c} = R^world_parent(j) J_l(θ_j) e_c the world axis of pose
column (j, c), a point x carried by joint k moves as ∂x/∂θ_{j,c} = ω_{j,c} × (x − P_j) for every
j on the root-to-k path. The pose blendshapes add R_blend ∂v̄/∂θ_{j,c}, R_blend = Σ_k w_k R^world_k.
For β: ∂v/∂β_b = R_blend B_s[:, b] + Σ_k w_k ∂t_k/∂β_b, where t_k is the translation part of G_k,
and ∂P_k/∂β_b follows the chain like P_k does. ∂v/∂trans = I₃ for every vertex and joint.
"""


import taichi as ti

from tifusion.fields.oriented import fast_kernel

from .geometry import ti_rodrigues, ti_skew, ti_so3_left_jacobian


@ti.func
def _func_lbs(body: ti.template()):
    """Forward pass: rest joints, chain, shape + pose blend, skinning, normals (see module doc).
    Top-level loops: called from a kernel's top level they run as its parallel tasks."""
    K = ti.static(body.num_joints)
    B = ti.static(body.num_betas)
    # 1. rest joints J(β) and local rotations
    for j in range(K):
        acc = body.joint_template[j]
        for b in range(B):
            acc += body.betas[b] * body.joint_shapedirs[b, j]
        body.joints_rest[j] = acc
        body.rot_local[j] = ti_rodrigues(body.pose[j])
    # 2. kinematic chain, each joint walks its own root-to-joint path (no cross-thread order)
    for j in range(K):
        _func_chain_joint(body, j)
    # 3. shape blend, pose blend, skinning
    for i in range(body.num_vertices):
        _func_skin_vertex(body, i)
    # 4. normals of the posed mesh
    for i in range(body.num_vertices):
        _func_vertex_normal(body, i)


@ti.func
def _func_lbs_jacobian(body: ti.template()):
    """Jacobians of posed vertices and joints w.r.t. θ and β at the last forward pass's parameters."""
    K = ti.static(body.num_joints)
    B = ti.static(body.num_betas)
    # 1. world axes and local rotation derivatives per pose column
    for q in range(3 * K):
        _func_column_axis(body, q)
    # 2. ∂P_k/∂β_b down the tree (one thread per b, parents before children), then ∂t_k/∂β_b
    for b in range(B):
        _func_beta_chain(body, b)
    # 3. posed joints w.r.t. θ: joint k moves with every strict ancestor j
    for q, k in ti.ndrange(3 * K, K):
        _func_joint_column(body, q, k)
    # 4. vertices
    for i in range(body.num_vertices):
        _func_vertex_jacobian(body, i)


@fast_kernel
@ti.kernel
def _kernel_lbs(body: ti.template()):
    _func_lbs(body)


@fast_kernel
@ti.kernel
def _kernel_lbs_jacobian(body: ti.template()):
    _func_lbs_jacobian(body)


def lbs_forward(body) -> None:
    """Run the forward pass on ``body`` (a ``BodyModelFields``) from its β, θ, translation fields."""
    _kernel_lbs(body)


def lbs_jacobian(body) -> None:
    """Fill ``body.jac_*`` at the parameters of the last ``lbs_forward`` (call it first)."""
    _kernel_lbs_jacobian(body)


@ti.func
def _func_params_from_vector(body: ti.template(), x: ti.template()):
    K = ti.static(body.num_joints)
    B = ti.static(body.num_betas)
    for i in range(K + B + 1):          # one task: joints, then betas, then the translation
        if i < K:
            body.pose[i] = ti.Vector([x[3 * i], x[3 * i + 1], x[3 * i + 2]], dt=ti.f32)
        elif i < K + B:
            body.betas[i - K] = ti.cast(x[3 * K + i - K], ti.f32)
        else:
            body.trans[None] = ti.Vector([x[3 * K + B], x[3 * K + B + 1], x[3 * K + B + 2]], dt=ti.f32)


@fast_kernel
@ti.kernel
def _kernel_params_from_vector(body: ti.template(), x: ti.template()):
    _func_params_from_vector(body, x)


@ti.func
def _func_chain_joint(body: ti.template(), j):
    """Joint j of the kinematic chain: its own root-to-joint walk (no cross-thread order), the
    world rotation, posed joint and 4×4 transform."""
    R = ti.Matrix.identity(ti.f32, 3)
    P = ti.Vector([0.0, 0.0, 0.0])
    for d in range(body.chain_len[j]):
        c = body.chain[j, d]
        if d == 0:
            R = body.rot_local[c]
            P = body.joints_rest[c]
        else:
            P = P + R @ (body.joints_rest[c] - body.joints_rest[body.parents[c]])
            R = R @ body.rot_local[c]
    t = body.trans[None]
    body.rot_global[j] = R
    body.joints[j] = P + t
    off = P - R @ body.joints_rest[j] + t
    body.transforms[j] = ti.Matrix([[R[0, 0], R[0, 1], R[0, 2], off[0]],
                                    [R[1, 0], R[1, 1], R[1, 2], off[1]],
                                    [R[2, 0], R[2, 1], R[2, 2], off[2]],
                                    [0.0, 0.0, 0.0, 1.0]])


@ti.func
def _func_skin_vertex(body: ti.template(), i):
    """Vertex i of ``_func_lbs`` stage 3: shape blend, pose blend, skinning."""
    K = ti.static(body.num_joints)
    B = ti.static(body.num_betas)
    S = ti.static(body.max_influences)
    v = body.v_template[i]
    for b in range(B):
        v += body.betas[b] * body.shapedirs[b, i]
    body.v_shaped[i] = v
    if ti.static(body.has_posedirs):
        for j in range(1, K):
            Rj = body.rot_local[j]
            for r, c in ti.static(ti.ndrange(3, 3)):
                v += (Rj[r, c] - (1.0 if r == c else 0.0)) * body.posedirs[9 * (j - 1) + 3 * r + c, i]
    body.v_rest_posed[i] = v
    x = ti.Vector([0.0, 0.0, 0.0])
    for s in range(S):
        k = body.skin_joint[s, i]
        if k >= 0:
            G = body.transforms[k]
            x += body.skin_weight[s, i] * (ti.Vector([G[0, 0] * v[0] + G[0, 1] * v[1] + G[0, 2] * v[2] + G[0, 3],
                                                      G[1, 0] * v[0] + G[1, 1] * v[1] + G[1, 2] * v[2] + G[1, 3],
                                                      G[2, 0] * v[0] + G[2, 1] * v[1] + G[2, 2] * v[2] + G[2, 3]]))
    body.vertices[i] = x


@ti.func
def _func_vertex_normal(body: ti.template(), i):
    """Vertex i of ``_func_lbs`` stage 4: the unit normal of the posed mesh."""
    nrm = ti.Vector([0.0, 0.0, 0.0])
    for q in range(body.vf_indptr[i], body.vf_indptr[i + 1]):
        f = body.faces[body.vf_faces[q]]
        a = body.vertices[f[0]]
        nrm += (body.vertices[f[1]] - a).cross(body.vertices[f[2]] - a)
    body.normals[i] = nrm / ti.max(nrm.norm(), 1e-20)


@ti.func
def _func_column_axis(body: ti.template(), q):
    """Pose column q of ``_func_lbs_jacobian`` stage 1: world axis and ∂R_local."""
    j = q // 3
    c = q % 3
    e = ti.Vector([ti.cast(c == 0, ti.f32), ti.cast(c == 1, ti.f32), ti.cast(c == 2, ti.f32)])
    w_local = ti_so3_left_jacobian(body.pose[j]) @ e
    Rp = ti.Matrix.identity(ti.f32, 3)
    p = body.parents[j]
    if p >= 0:
        Rp = body.rot_global[p]
    body.axis_world[q] = Rp @ w_local
    body.drot_local[q] = ti_skew(w_local) @ body.rot_local[j]


@ti.func
def _func_beta_chain(body: ti.template(), b):
    """β_b of ``_func_lbs_jacobian`` stage 2: ∂P_k/∂β_b down the tree, then ∂t_k/∂β_b."""
    K = ti.static(body.num_joints)
    for j in range(K):
        p = body.parents[j]
        d = body.joint_shapedirs[b, j]
        if p >= 0:
            d = body.rot_global[p] @ (body.joint_shapedirs[b, j] - body.joint_shapedirs[b, p]) \
                + body.jac_joints_betas[b, p]
        body.jac_joints_betas[b, j] = d
        body.dtrans_dbeta[b, j] = d - body.rot_global[j] @ body.joint_shapedirs[b, j]


@ti.func
def _func_joint_column(body: ti.template(), q, k):
    """(q, k) of ``_func_lbs_jacobian`` stage 3: ∂(posed joint k)/∂θ_q."""
    j = q // 3
    val = ti.Vector([0.0, 0.0, 0.0])
    for d in range(body.chain_len[k] - 1):
        if body.chain[k, d] == j:
            val = body.axis_world[q].cross(body.joints[k] - body.joints[j])
    body.jac_joints_pose[q, k] = val


@ti.func
def _func_vertex_jacobian(body: ti.template(), i):
    """Vertex i of ``_func_lbs_jacobian`` stage 4: ∂v_i/∂θ and ∂v_i/∂β."""
    K = ti.static(body.num_joints)
    B = ti.static(body.num_betas)
    S = ti.static(body.max_influences)
    for q in range(3 * K):
        body.jac_pose[q, i] = ti.Vector([0.0, 0.0, 0.0])
    t = body.trans[None]
    vb = body.v_rest_posed[i]
    Rb = ti.Matrix.zero(ti.f32, 3, 3)
    for s in range(S):
        k = body.skin_joint[s, i]
        if k >= 0:
            w = body.skin_weight[s, i]
            Rk = body.rot_global[k]
            G = body.transforms[k]
            u = Rk @ vb + ti.Vector([G[0, 3], G[1, 3], G[2, 3]]) - t
            Rb += w * Rk
            for d in range(body.chain_len[k]):
                j = body.chain[k, d]
                rel = w * (u - (body.joints[j] - t))
                for c in ti.static(range(3)):
                    body.jac_pose[3 * j + c, i] += body.axis_world[3 * j + c].cross(rel)
    if ti.static(body.has_posedirs):
        for j in range(1, K):
            for c in ti.static(range(3)):
                dR = body.drot_local[3 * j + c]
                dv = ti.Vector([0.0, 0.0, 0.0])
                for r, cc in ti.static(ti.ndrange(3, 3)):
                    dv += dR[r, cc] * body.posedirs[9 * (j - 1) + 3 * r + cc, i]
                body.jac_pose[3 * j + c, i] += Rb @ dv
    for b in range(B):
        acc = Rb @ body.shapedirs[b, i]
        for s in range(S):
            k = body.skin_joint[s, i]
            if k >= 0:
                acc += body.skin_weight[s, i] * body.dtrans_dbeta[b, k]
        body.jac_betas[b, i] = acc


@ti.func
def ti_pose_from_vector(body: ti.template(), x: ti.template(), jacobian: ti.template()):
    """``pose_from_vector``'s work for a caller's kernel, called at its top level; ``jacobian`` a
    Python bool. What ``_func_params_from_vector``, ``_func_lbs`` and (``jacobian``)
    ``_func_lbs_jacobian`` compute, each element with the same float32 operations in the same
    order, in four top-level loops (four device tasks instead of nine, or five without the
    Jacobians; each task reads only what earlier tasks wrote):

    1. over max(K, B + 1): θ_j, β_b and t from ``x``, and for j < K the rest joint J_j(β) and
       R(θ_j), with β and θ_j read from ``x`` itself (the β field is written in this task);
    2. over K: the kinematic chain;
    3. over N (+ B + 3K with the Jacobians): vertex i's shape and pose blend and skinning;
       ∂P_k/∂β_b and ∂t_k/∂β_b down the tree (one thread per b); the world axis and ∂R_local
       of pose column q;
    4. over N (+ 3K·K with the Jacobians): vertex i's normal and its θ and β Jacobians; the
       posed joints w.r.t. θ, one thread per (column, joint).

    The world axes are computed from the stored world rotations (task 3), not inside the chain
    walk of task 2: any further use of the walk's running rotation changes how LLVM groups and
    fuses its sums under fast math, and the chain's outputs then differ from ``lbs_forward``'s
    in the last bits. Both paths run the same per-element helpers (``_func_chain_joint``,
    ``_func_skin_vertex`` ...); tests/test_lbs.py compares them.
    """
    K = ti.static(body.num_joints)
    B = ti.static(body.num_betas)
    N = ti.static(body.num_vertices)
    # 1. parameters, rest joints and local rotations
    for i in range(ti.static(max(K, B + 1))):
        if i < K:
            th = ti.Vector([x[3 * i], x[3 * i + 1], x[3 * i + 2]], dt=ti.f32)
            body.pose[i] = th
            acc = body.joint_template[i]
            for b in range(B):
                acc += ti.cast(x[3 * K + b], ti.f32) * body.joint_shapedirs[b, i]
            body.joints_rest[i] = acc
            body.rot_local[i] = ti_rodrigues(th)
        if i < B:
            body.betas[i] = ti.cast(x[3 * K + i], ti.f32)
        if i == B:
            body.trans[None] = ti.Vector([x[3 * K + B], x[3 * K + B + 1], x[3 * K + B + 2]], dt=ti.f32)
    # 2. kinematic chain, each joint walks its own root-to-joint path (no cross-thread order)
    for j in range(K):
        _func_chain_joint(body, j)
    # 3. skinned vertices; ∂P/∂β per beta; world axes per pose column
    for i in range(ti.static(N + B + 3 * K if jacobian else N)):
        if i < N:
            _func_skin_vertex(body, i)
        elif ti.static(jacobian):
            if i < N + B:
                _func_beta_chain(body, i - N)
            else:
                _func_column_axis(body, i - N - B)
    # 4. normals and vertex Jacobians; posed joints w.r.t. θ
    for i in range(ti.static(N + 3 * K * K if jacobian else N)):
        if i < N:
            _func_vertex_normal(body, i)
            if ti.static(jacobian):
                _func_vertex_jacobian(body, i)
        elif ti.static(jacobian):
            _func_joint_column(body, (i - N) // K, (i - N) % K)


@fast_kernel
@ti.kernel
def _kernel_pose_from_vector(body: ti.template(), x: ti.template(), jacobian: ti.template()):
    ti_pose_from_vector(body, x, jacobian)


def params_from_vector(body, x) -> None:
    """Set θ, β and t of ``body`` from the stacked unknowns of the body solvers: ``x`` a
    (3K + B + 3,) field (θ axis-angle radians root first, then β, then t metres). One launch."""
    _kernel_params_from_vector(body, x)


def pose_from_vector(body, x, jacobian: bool = False) -> None:
    """``params_from_vector``, ``lbs_forward`` and (``jacobian``) ``lbs_jacobian`` in one launch
    of four device tasks (``ti_pose_from_vector``; the body solvers' evaluation: each launch from
    Python costs tens of µs on a GPU, each task a few µs)."""
    _kernel_pose_from_vector(body, x, bool(jacobian))
