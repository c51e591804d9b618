"""Geodesic sampling of a body mesh: the on-body node candidates and their geodesic neighbours.

Host-side, once per body shape (β): the result depends on the rest-shape mesh only, not on the
pose, so it is computed from ``v_shaped`` (T̄ + B_s(β), metres) and the faces, and reused for
every frame and every reinitialisation with that shape. This is a one-off precomputation, so it
runs on the CPU with scipy's graph algorithms rather than in kernels; the per-frame work (which
samples become nodes, where they are posed, their edges) runs on the device in
``tifusion.solvers.body_binding``.

Metric. Geodesic distance is approximated by the shortest path along mesh edges (Dijkstra over
the edge-length graph, ``scipy.sparse.csgraph.dijkstra``). A path along edges zig-zags, so it
overestimates the true surface distance by a few per cent on a regular triangle mesh (at most
2/√3 − 1 ≈ 15 % across equilateral triangles, typically ~5 %); it never underestimates it and it
is never shorter than the Euclidean distance, which is what matters here: two body parts that
touch in space (two legs, an arm against the torso) are far apart along the mesh, so samples on
them are neither merged by the spacing rule nor joined by an edge.

Sampling. Geodesic Poisson-disc by a greedy pass over the vertices in index order: a vertex not
yet covered (mesh distance ≥ ``spacing`` from every sample so far) becomes a sample and covers the
vertices within ``spacing`` of it (one Dijkstra limited to ``spacing``). Hence, in the mesh metric,
(i) every vertex is closer than ``spacing`` to a sample and (ii) no two samples are closer than
``spacing``: the samples are a ``spacing``-net. Each vertex is then assigned to its nearest
sample (a multi-source Dijkstra: the geodesic Voronoi cell, ``vertex_sample``), which is how the
device decides which samples observed surfels need.

Neighbours. Each sample keeps its ``table_size`` geodesically nearest other samples within
``max_edge_length`` (nearest first, ties by smaller sample index, -1 padding): the device draws a
node's ARAP edges from this table, keeping the nearest ones that are nodes in the current graph.
"""

import dataclasses

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

# Geodesic neighbours kept per sample (the device's static table width). On the built-in body's
# 2.1 cm net the 32nd nearest sample is a median 9.6 cm away along the mesh; on a limb seen from
# one side about half of them are behind it, which still leaves more than the 8 edges a node keeps.
GEODESIC_TABLE = 32

# Sources per batched Dijkstra of the neighbour tables: the dense (batch, N) f64 distance block
# is batch · N · 8 bytes (27 MB at 256 × 13380).
_BATCH = 256


@dataclasses.dataclass
class GeodesicSampling:
    """A geodesic ``spacing``-net of a body mesh and its neighbour table (numpy, host).

    M samples of an N-vertex mesh; distances are mesh-edge path lengths in metres.
    """

    spacing: float
    """metres: the net's radius and minimum separation (mesh metric)."""
    max_edge_length: float
    """metres: the neighbour table's distance limit (mesh metric)."""
    sample_vertex: np.ndarray
    """(M,) i32: the body vertex of each sample, increasing."""
    vertex_sample: np.ndarray
    """(N,) i32: the nearest sample of each vertex (its geodesic Voronoi cell)."""
    vertex_distance: np.ndarray
    """(N,) f64 metres: the mesh distance from each vertex to that sample (< spacing)."""
    neighbours: np.ndarray
    """(M, GEODESIC_TABLE) i32: the nearest other samples within max_edge_length, nearest first,
    ties by smaller index, -1 padding."""
    neighbour_distance: np.ndarray
    """(M, GEODESIC_TABLE) f64 metres: their mesh distances, +inf padding."""

    @property
    def num_samples(self) -> int:
        return int(len(self.sample_vertex))


def mesh_edge_graph(vertices, faces) -> sp.csr_matrix:
    """The symmetric (N, N) CSR matrix of the mesh's edge lengths (metres), float64.

    ``vertices`` (N, 3) metres, ``faces`` (F, 3) int. Each undirected edge appears once per
    direction; an edge shared by two faces is not doubled. A zero-length edge (coincident
    vertices) is stored as 1e-12 m so the graph keeps it (scipy drops explicit zeros).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    n = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, axis=1)
    e = np.unique(e, axis=0)
    e = e[e[:, 0] != e[:, 1]]
    length = np.maximum(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1), 1e-12)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return sp.csr_matrix((np.concatenate([length, length]), (rows, cols)), shape=(n, n))


def geodesic_sampling(vertices, faces, spacing: float, max_edge_length: float = 0.20,
                      table_size: int = GEODESIC_TABLE) -> GeodesicSampling:
    """The geodesic ``spacing``-net of the mesh and each sample's neighbour table (see module doc).

    ``vertices`` (N, 3) metres (the rest shape v_shaped), ``faces`` (F, 3) int, ``spacing`` and
    ``max_edge_length`` metres. Vertices on no face are samples of their own (nothing else
    reaches them). Costs one limited Dijkstra per sample plus batched ones for the tables: 1.3 s
    for the 13 380-vertex built-in body at 2.125 cm (2159 samples; 0.9 s at 2.5 cm) on a 2-core CPU.
    """
    if not spacing > 0.0:
        raise ValueError(f"geodesic_sampling: spacing must be > 0, not {spacing}")
    if not max_edge_length > 0.0:
        raise ValueError(f"geodesic_sampling: max_edge_length must be > 0, not {max_edge_length}")
    graph = mesh_edge_graph(vertices, faces)
    n = graph.shape[0]
    covered = np.zeros(n, dtype=bool)
    samples = []
    # The greedy pass: a loop over the samples (one scipy call each), not over the vertices.
    v = 0
    while True:
        rest = np.flatnonzero(~covered[v:])
        if len(rest) == 0:
            break
        v += int(rest[0])
        samples.append(v)
        d = dijkstra(graph, directed=False, indices=v, limit=spacing)
        covered |= d < spacing
    sample_vertex = np.asarray(samples, dtype=np.int32)
    dist, _, src = dijkstra(graph, directed=False, indices=sample_vertex, min_only=True,
                            return_predecessors=True)
    owner = np.full(n, -1, dtype=np.int64)
    owner_of_vertex = np.full(n, -1, dtype=np.int64)
    owner_of_vertex[sample_vertex] = np.arange(len(sample_vertex))
    ok = src >= 0
    owner[ok] = owner_of_vertex[src[ok]]
    nbr, nbr_d = _neighbour_table(graph, sample_vertex, max_edge_length, table_size)
    return GeodesicSampling(spacing=float(spacing), max_edge_length=float(max_edge_length),
                            sample_vertex=sample_vertex, vertex_sample=owner.astype(np.int32),
                            vertex_distance=dist, neighbours=nbr, neighbour_distance=nbr_d)


def _neighbour_table(graph, sample_vertex, max_edge_length, table_size):
    """(M, table_size) nearest other samples within max_edge_length, and their distances."""
    m = len(sample_vertex)
    nbr = np.full((m, table_size), -1, dtype=np.int32)
    nbr_d = np.full((m, table_size), np.inf)
    for b0 in range(0, m, _BATCH):
        rows = np.arange(b0, min(b0 + _BATCH, m))
        d = dijkstra(graph, directed=False, indices=sample_vertex[rows], limit=max_edge_length)
        d = d[:, sample_vertex]                                   # (batch, M) sample-to-sample
        d[np.arange(len(rows)), rows] = np.inf                    # not itself
        d[~(d < max_edge_length)] = np.inf
        # Nearest first, ties by smaller sample index (lexsort's last key is the primary one).
        cols = np.broadcast_to(np.arange(m), d.shape)
        order = np.lexsort((cols, d), axis=1)[:, :table_size]
        dd = np.take_along_axis(d, order, axis=1)
        k = order.shape[1]
        nbr[rows, :k] = np.where(np.isfinite(dd), order, -1)
        nbr_d[rows, :k] = dd
    return nbr, nbr_d
