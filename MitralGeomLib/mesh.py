"""Triangle meshes: the `Mesh` type, file I/O through VTK, cleaning and topology.

Coordinates are millimetres in physical LPS (as ITK and Slicer's model files use them).
Legacy ``.vtk`` files are written with Slicer's ``SPACE=LPS`` header; a file whose header
says ``SPACE=RAS`` is converted to LPS on reading.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from .errors import InputError, MeshError

log = logging.getLogger(__name__)

#: File extensions `read_mesh` and `write_mesh` understand.
MESH_EXTENSIONS = (".vtk", ".vtp", ".stl", ".ply", ".obj")


@dataclass
class HalfEdges:
    """The triangles' half-edges sorted by undirected edge: the one pairing that edges,
    adjacency, boundaries, orientation and rims are all read from.

    Half-edge ``h`` runs ``directed[h]`` and belongs to triangle ``h // 3``; ``pair_a[i]`` and
    ``pair_b[i]`` are half-edges of the same edge (consecutive in sorted order, so an edge
    with three triangles gives two pairs).
    """

    directed: np.ndarray  # (3M, 2)
    order: np.ndarray  # (3M,) half-edges sorted by undirected edge key
    sorted_keys: np.ndarray  # (3M,) those keys
    pair_a: np.ndarray
    pair_b: np.ndarray
    n_points: int

    @classmethod
    def of(cls, faces: np.ndarray, n_points: int) -> HalfEdges:
        directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
        key = np.minimum(directed[:, 0], directed[:, 1]) * np.int64(max(n_points, 1)) + \
            np.maximum(directed[:, 0], directed[:, 1])  # the undirected edge (a row sort is 6x slower)
        order = np.argsort(key, kind="stable")
        ks = key[order]
        same = np.flatnonzero(ks[1:] == ks[:-1])
        return cls(directed, order, ks, order[same], order[same + 1], int(n_points))

    def edge_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """(E, 2) unique sorted edges and how many half-edges use each."""
        ks = self.sorted_keys
        starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]]) if len(ks) else np.zeros(0, np.int64)
        counts = np.diff(np.r_[starts, len(ks)])
        keys = ks[starts]
        n = np.int64(max(self.n_points, 1))
        return np.stack([keys // n, keys % n], 1), counts

    def use_count(self) -> np.ndarray:
        """(3M,) how many half-edges share each half-edge's edge."""
        _, counts = self.edge_counts()
        out = np.empty(len(self.order), np.int64)
        out[self.order] = np.repeat(counts, counts)
        return out


@dataclass
class Mesh:
    """A triangle surface.

    Attributes
    ----------
    points : (N, 3) float64 array
        Vertex coordinates in mm (LPS).
    faces : (M, 3) int64 array
        Vertex indices of each triangle, counter-clockwise seen from outside.
    point_data, cell_data : dict of str to ndarray
        Per-vertex arrays (first axis N) and per-triangle arrays (first axis M).
    """

    points: np.ndarray
    faces: np.ndarray
    point_data: dict = field(default_factory=dict)
    cell_data: dict = field(default_factory=dict)

    def __post_init__(self):
        self.points = np.ascontiguousarray(self.points, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        for name, arr in self.point_data.items():
            if len(arr) != len(self.points):
                raise MeshError(f"point_data[{name!r}] has {len(arr)} rows but the mesh has "
                                f"{len(self.points)} points; give one value per point.")
        for name, arr in self.cell_data.items():
            if len(arr) != len(self.faces):
                raise MeshError(f"cell_data[{name!r}] has {len(arr)} rows but the mesh has "
                                f"{len(self.faces)} triangles; give one value per triangle.")

    # ------------------------------------------------------------------ basics
    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def copy(self) -> Mesh:
        return Mesh(self.points.copy(), self.faces.copy(),
                    {k: np.array(v, copy=True) for k, v in self.point_data.items()},
                    {k: np.array(v, copy=True) for k, v in self.cell_data.items()})

    def transformed(self, rotation: np.ndarray, translation=(0.0, 0.0, 0.0)) -> Mesh:
        """Rigidly moved copy: ``x -> rotation @ x + translation`` (normals stay outward)."""
        out = self.copy()
        out.points = self.points @ np.asarray(rotation, float).T + np.asarray(translation, float)
        return out

    def bounds(self) -> np.ndarray:
        """(2, 3) array of the minimum and maximum corner in mm."""
        return np.stack([self.points.min(axis=0), self.points.max(axis=0)])

    # ------------------------------------------------------------- geometry
    def face_cross(self) -> np.ndarray:
        """Per triangle, the cross product of its two edges from the first vertex (mm^2):
        twice the area times the unit normal (right-hand rule)."""
        p = self.points
        f = self.faces
        return np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])

    def face_areas(self) -> np.ndarray:
        """Triangle areas in mm^2."""
        return 0.5 * np.linalg.norm(self.face_cross(), axis=1)

    def face_normals(self) -> np.ndarray:
        """Unit normals of the triangles (right-hand rule); zero for degenerate triangles."""
        c = self.face_cross()
        n = np.linalg.norm(c, axis=1, keepdims=True)
        return np.divide(c, n, out=np.zeros_like(c), where=n > 0)

    def face_centroids(self) -> np.ndarray:
        return self.points[self.faces].mean(axis=1)

    def vertex_areas(self) -> np.ndarray:
        """Area in mm^2 attributed to each vertex (a third of each incident triangle).

        Used as a quadrature weight so that densely meshed regions do not dominate fits.
        """
        a = np.repeat(self.face_areas() / 3.0, 3)
        return np.bincount(self.faces.ravel(), weights=a, minlength=self.n_points)

    def vertex_sums(self, face_vectors: np.ndarray) -> np.ndarray:
        """Per vertex, the sum of the (M, 3) per-triangle vectors over its triangles: (N, 3).

        The same numbers, summed in the same order, as ``np.add.at`` over each corner in
        turn, several times faster."""
        corners = self.faces.T.ravel()  # every triangle's first corner, then second, third
        values = np.tile(np.asarray(face_vectors, float), (3, 1))
        return np.stack([np.bincount(corners, values[:, c], minlength=self.n_points) for c in range(3)], 1)

    def vertex_normals(self) -> np.ndarray:
        """Area-weighted unit vertex normals."""
        n = self.vertex_sums(self.face_cross())  # length = 2 * area, so the sum is area weighted
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)

    def signed_volume(self) -> float:
        """Enclosed volume in mm^3; positive when a closed surface is oriented outward."""
        p = self.points[self.faces]
        return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)

    def area(self) -> float:
        return float(self.face_areas().sum())

    # -------------------------------------------------------------- topology
    def edges(self) -> tuple[np.ndarray, np.ndarray]:
        """Unique undirected edges and, for each, how many triangles use it.

        Returns
        -------
        edges : (E, 2) int64, sorted vertex pairs
        counts : (E,) int64
        """
        return self.half_edges().edge_counts()

    def half_edges(self) -> HalfEdges:
        return HalfEdges.of(self.faces, self.n_points)

    def euler_characteristic(self) -> int:
        """V - E + F over the vertices that triangles use."""
        edges, _ = self.edges()
        n_used = int(np.count_nonzero(np.bincount(self.faces.ravel(), minlength=self.n_points)))
        return int(n_used - len(edges) + self.n_faces)

    def is_closed(self) -> bool:
        _, counts = self.edges()
        return bool(np.all(counts == 2))

    def non_manifold_edges(self) -> np.ndarray:
        """(K, 2) edges used by more than two triangles."""
        edges, counts = self.edges()
        return edges[counts > 2]

    def genus(self) -> int:
        """Genus of a closed, connected surface (0 sphere, 1 torus).

        Raises
        ------
        MeshError
            If the surface is open or in several pieces, where genus is not defined.
        """
        if not self.is_closed():
            raise MeshError("genus is defined for a closed surface, but this mesh has "
                            f"{len(self.boundary_loops())} boundary loop(s); close it or use "
                            "euler_characteristic().")
        n_comp = int(self.face_components().max()) + 1 if self.n_faces else 0
        if n_comp != 1:
            raise MeshError(f"genus is defined for one connected surface, but this mesh has "
                            f"{n_comp} pieces; split it with split_components() first.")
        return (2 - self.euler_characteristic()) // 2

    def face_adjacency(self, half_edges: HalfEdges | None = None) -> sparse.csr_matrix:
        """Sparse (M, M) matrix linking triangles that share an edge."""
        m = self.n_faces
        he = self.half_edges() if half_edges is None else half_edges
        a, b = he.pair_a // 3, he.pair_b // 3
        data = np.ones(2 * len(a), dtype=np.int8)
        return sparse.csr_matrix((data, (np.r_[a, b], np.r_[b, a])), shape=(m, m))

    def face_components(self, adjacency: sparse.csr_matrix | None = None) -> np.ndarray:
        """(M,) component index of each triangle (edge-connected); pass ``adjacency``
        (`face_adjacency`) when it is at hand already."""
        if self.n_faces == 0:
            return np.zeros(0, dtype=np.int64)
        adj = self.face_adjacency() if adjacency is None else adjacency
        _, labels = csgraph.connected_components(adj, directed=False)
        return labels.astype(np.int64)

    def split_components(self) -> list[Mesh]:
        """The edge-connected pieces, largest (by triangle count) first."""
        labels = self.face_components()
        order = np.argsort(-np.bincount(labels), kind="stable")
        return [self.submesh(labels == k)[0] for k in order]

    def submesh(self, face_mask: np.ndarray) -> tuple[Mesh, np.ndarray]:
        """Triangles selected by a mask, with the unused vertices dropped.

        Returns
        -------
        mesh : Mesh
        vertex_map : (n,) int64
            Index in this mesh of each vertex of the sub-mesh.
        """
        face_mask = np.asarray(face_mask)
        faces = self.faces[face_mask]
        is_used = np.zeros(self.n_points, bool)
        is_used[faces.ravel()] = True
        used = np.flatnonzero(is_used)  # sorted, as np.unique would give, without the sort
        remap = np.full(self.n_points, -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        sub = Mesh(self.points[used], remap[faces],
                   {k: v[used] for k, v in self.point_data.items()},
                   {k: v[face_mask] for k, v in self.cell_data.items()})
        return sub, used

    def boundary_loops(self) -> list[np.ndarray]:
        """Closed loops of boundary edges, each an ordered array of vertex indices.

        Boundary edges are those used by exactly one triangle. Loops follow the direction of
        the triangles' edges. Where a vertex touches several boundary loops (a pinch) the
        chaining picks one continuation; such vertices are rare in clean meshes.
        """
        he = self.half_edges()
        boundary = he.directed[he.use_count() == 1]
        if len(boundary) == 0:
            return []
        nxt = {}
        for a, b in boundary:
            nxt.setdefault(int(a), []).append(int(b))
        loops = []
        remaining = {int(a) for a in boundary[:, 0]}
        while remaining:
            start = min(remaining)
            loop = [start]
            remaining.discard(start)
            cur = start
            while True:
                cands = nxt.get(cur, [])
                if not cands:
                    break
                n = cands.pop()
                if n == start:
                    break
                loop.append(n)
                remaining.discard(n)
                cur = n
            loops.append(np.asarray(loop, dtype=np.int64))
        return loops

    # ------------------------------------------------------------ validation
    def validate(self, require_manifold: bool = True, half_edges: HalfEdges | None = None) -> Mesh:
        """Check the mesh can be analysed; returns self, or raises `MeshError`.

        Checks: not empty, finite coordinates, indices in range and, optionally, that no
        edge is shared by more than two triangles (pass ``half_edges`` when at hand).
        """
        if self.n_points == 0 or self.n_faces == 0:
            raise MeshError(f"the mesh is empty ({self.n_points} points, {self.n_faces} "
                            "triangles); check the file or the segmentation it came from.")
        bad = ~np.isfinite(self.points).all(axis=1)
        if bad.any():
            idx = np.flatnonzero(bad)
            raise MeshError(f"{bad.sum()} point(s) have NaN or infinite coordinates (first "
                            f"indices {idx[:5].tolist()}); remove or repair them before analysis.")
        if self.faces.min() < 0 or self.faces.max() >= self.n_points:
            raise MeshError(f"triangle indices range over [{self.faces.min()}, "
                            f"{self.faces.max()}] but there are {self.n_points} points.")
        if require_manifold:
            edges, counts = (half_edges or self.half_edges()).edge_counts()
            nm = edges[counts > 2]
            if len(nm):
                where = self.points[nm[:5]].mean(axis=1).round(2).tolist()
                raise MeshError(f"{len(nm)} non-manifold edge(s) (shared by more than two "
                                f"triangles), e.g. at {where} mm; separate the touching "
                                "surfaces or remesh (e.g. re-export the segment as a surface).")
        return self


def join_meshes(meshes) -> Mesh:
    """One mesh of several (vertices renumbered); point arrays all of them carry are kept."""
    offset = 0
    pts, faces = [], []
    keys = set.intersection(*[set(m.point_data) for m in meshes]) if meshes else set()
    pdata = {k: [] for k in keys}
    for m in meshes:
        pts.append(m.points)
        faces.append(m.faces + offset)
        offset += m.n_points
        for k in keys:
            pdata[k].append(m.point_data[k])
    return Mesh(np.vstack(pts), np.vstack(faces), {k: np.concatenate(v) for k, v in pdata.items()})


def closed_grid_solid(atrial: Mesh, ventricular: Mesh, rows: int, cols: int) -> Mesh:
    """One closed, outward-oriented solid from two sides sampled on the same rows x cols
    grid (points row-major, triangles on the same grid, each side wound either way): the
    atrial side's points first, then the ventricular side's, joined by a strip of
    triangles round the grid's boundary.

    The ventricular side is wound against the atrial one (in a closed surface the two
    sides of a sheet face opposite ways) and the strip runs each boundary edge the other
    way from the atrial side's own triangle on it, so the surface is consistently
    oriented whatever the grid's handedness; only then does the sign of its volume say
    whether it faces out (the volume of a surface oriented inconsistently depends on
    where it lies).
    """
    n = atrial.n_points
    f = atrial.faces
    # the same triangle, wound the same way, on both sides: turn the ventricular one over
    first = ventricular.faces[0]
    same = np.any(np.all(f == first, axis=1) | np.all(f == np.roll(first, 1), axis=1)
                  | np.all(f == np.roll(first, 2), axis=1))
    vent_faces = ventricular.faces[:, ::-1] if same else ventricular.faces
    idx = np.arange(n).reshape(rows, cols)
    ring = np.concatenate([idx[0, :], idx[1:, -1], idx[-1, -2::-1], idx[-2:0:-1, 0]])
    nxt = np.roll(ring, -1)
    strip = np.concatenate([np.stack([ring, nxt, nxt + n], 1), np.stack([ring, nxt + n, ring + n], 1)])
    # does an atrial triangle already run the first boundary edge as ring[0] -> nxt[0]?
    forward = np.any((f == ring[0]) & (np.roll(f, -1, axis=1) == nxt[0]))
    faces = np.vstack([f, vent_faces + n, strip[:, ::-1] if forward else strip])
    solid = Mesh(np.vstack([atrial.points, ventricular.points]), faces)
    if solid.signed_volume() < 0:
        solid = Mesh(solid.points, faces[:, ::-1])
    return solid


def grid_faces(n_rows: int, n_cols: int, periodic_columns: bool = False,
               periodic_rows: bool = False) -> np.ndarray:
    """Triangles of a structured (rows x columns) grid of vertices numbered row-major.

    Each quad (r, c), (r, c+1), (r+1, c+1), (r+1, c) is split along the same diagonal.
    """
    rows = np.arange(n_rows if periodic_rows else n_rows - 1)
    cols = np.arange(n_cols if periodic_columns else n_cols - 1)
    R, C = np.meshgrid(rows, cols, indexing="ij")
    R, C = R.ravel(), C.ravel()
    R1 = (R + 1) % n_rows
    C1 = (C + 1) % n_cols
    v00 = R * n_cols + C
    v01 = R * n_cols + C1
    v11 = R1 * n_cols + C1
    v10 = R1 * n_cols + C
    return np.concatenate([np.stack([v00, v01, v11], 1), np.stack([v00, v11, v10], 1)]).astype(np.int64)


# ---------------------------------------------------------------- cleaning
def clean_mesh(mesh: Mesh, tolerance: float = 0.0, orient: bool = True) -> Mesh:
    """Merge duplicate points, drop degenerate and duplicate triangles, orient consistently.

    Parameters
    ----------
    mesh : Mesh
    tolerance : float
        Points closer than this (mm) are merged; 0 merges only identical points.
    orient : bool
        Make triangle orientation consistent in each connected piece and, for closed pieces,
        point the normals outward (positive enclosed volume).

    Returns
    -------
    Mesh
        A new mesh. Point data of merged points is taken from the first of them; cell data
        follows the triangles kept.
    """
    pts = mesh.points
    if tolerance > 0:
        keyed = np.round(pts / tolerance).astype(np.int64)
        _, first, inv = np.unique(keyed, axis=0, return_index=True, return_inverse=True)
    else:
        _, first, inv = np.unique(pts, axis=0, return_index=True, return_inverse=True)
    # Number merged points by first occurrence so a mesh without duplicates keeps its order.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    first = first[order]
    inv = rank[inv.ravel()]
    faces = inv[mesh.faces]
    ok = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    srt = np.sort(faces, axis=1)
    _, keep_first = np.unique(srt, axis=0, return_index=True)
    unique_mask = np.zeros(len(faces), bool)
    unique_mask[keep_first] = True
    keep = ok & unique_mask
    out = Mesh(pts[first], faces[keep],
               {k: np.asarray(v)[first] for k, v in mesh.point_data.items()},
               {k: np.asarray(v)[keep] for k, v in mesh.cell_data.items()})
    # Drop points no triangle uses.
    out, _ = out.submesh(np.ones(out.n_faces, bool))
    # Zero-area triangles with three distinct vertices are degenerate too.
    areas = out.face_areas()
    scale = np.ptp(out.points, axis=0).max() if out.n_points else 1.0
    degenerate = areas <= (1e-12 * scale) ** 2
    if degenerate.any():
        out, _ = out.submesh(~degenerate)
    if orient:
        out = orient_consistently(out)
    return out


def orient_consistently(mesh: Mesh) -> Mesh:
    """Flip triangles so neighbours agree; closed pieces end up with outward normals.

    A breadth-first walk over the triangle adjacency of each piece propagates the
    orientation of its first triangle; a closed piece whose enclosed volume comes out
    negative is then flipped whole.
    """
    faces = mesh.faces.copy()
    m = len(faces)
    if m == 0:
        return mesh.copy()
    he = HalfEdges.of(faces, mesh.n_points)
    directed, ha, hb = he.directed, he.pair_a, he.pair_b
    fa, fb = ha // 3, hb // 3
    # Two neighbours agree when they traverse the shared edge in opposite directions.
    disagree = directed[ha, 0] == directed[hb, 0]
    adj = sparse.csr_matrix((np.ones(2 * len(fa)), (np.r_[fa, fb], np.r_[fb, fa])), shape=(m, m))
    n_comp, comp = csgraph.connected_components(adj, directed=False)
    # Spanning forest: each triangle's parent in a breadth-first walk from its piece's root.
    parent = np.arange(m)
    for c in range(n_comp):
        start = int(np.argmax(comp == c))
        _, pred = csgraph.breadth_first_order(adj, start, directed=False, return_predecessors=True)
        reached = pred >= 0
        parent[reached] = pred[reached]
    # Relation of each triangle to its parent, looked up among the shared-edge pairs.
    pair_key = np.r_[fa * np.int64(m) + fb, fb * np.int64(m) + fa]
    pair_rel = np.r_[disagree, disagree]
    srt = np.argsort(pair_key)
    pair_key, pair_rel = pair_key[srt], pair_rel[srt]
    child = np.flatnonzero(parent != np.arange(m))
    pos = np.searchsorted(pair_key, child * np.int64(m) + parent[child])
    flip = np.zeros(m, bool)
    flip[child] = pair_rel[pos]
    # Parity to the root by pointer doubling (log depth vectorised steps).
    anc = parent.copy()
    while np.any(anc != anc[anc]):
        flip = flip ^ flip[anc]
        anc = anc[anc]
    faces[flip] = faces[flip][:, ::-1]
    out = Mesh(mesh.points, faces, dict(mesh.point_data), dict(mesh.cell_data))
    # Outward orientation for each closed piece.
    for c in range(n_comp):
        sel = comp == c
        piece, _ = out.submesh(sel)
        if piece.is_closed() and piece.signed_volume() < 0:
            faces[sel] = faces[sel][:, ::-1]
    return Mesh(mesh.points, faces, dict(mesh.point_data), dict(mesh.cell_data))


# ---------------------------------------------------------------- VTK bridge
def to_vtk(mesh: Mesh):
    """Convert to ``vtkPolyData`` (point and cell data as named arrays)."""
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

    poly = vtkPolyData()
    pts = vtkPoints()
    pts.SetData(ns.numpy_to_vtk(np.ascontiguousarray(mesh.points), deep=True))
    poly.SetPoints(pts)
    cells = vtkCellArray()
    offsets = np.arange(0, 3 * mesh.n_faces + 1, 3, dtype=np.int64)
    cells.SetData(ns.numpy_to_vtkIdTypeArray(offsets, deep=True),
                  ns.numpy_to_vtkIdTypeArray(np.ascontiguousarray(mesh.faces.ravel()), deep=True))
    poly.SetPolys(cells)
    for target, data in ((poly.GetPointData(), mesh.point_data), (poly.GetCellData(), mesh.cell_data)):
        for name, arr in data.items():
            arr = np.ascontiguousarray(arr)
            if arr.dtype == np.bool_:
                arr = arr.astype(np.uint8)
            va = ns.numpy_to_vtk(arr, deep=True)
            va.SetName(name)
            target.AddArray(va)
    return poly


def from_vtk(poly) -> Mesh:
    """Convert a ``vtkPolyData`` to a `Mesh`; polygons are triangulated, lines dropped."""
    from vtkmodules.util import numpy_support as ns
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter

    if poly is None or poly.GetNumberOfPoints() == 0:
        raise MeshError("the surface has no points; check the file or the node it came from.")
    polys = poly.GetPolys()
    needs_triangulation = poly.GetNumberOfStrips() > 0
    if not needs_triangulation and polys.GetNumberOfCells():
        offsets = ns.vtk_to_numpy(polys.GetOffsetsArray())
        needs_triangulation = bool(np.any(np.diff(offsets) != 3))
    if needs_triangulation:
        tri = vtkTriangleFilter()
        tri.SetInputData(poly)
        tri.PassLinesOff()
        tri.PassVertsOff()
        tri.Update()
        poly = tri.GetOutput()
        polys = poly.GetPolys()
    points = ns.vtk_to_numpy(poly.GetPoints().GetData()).astype(np.float64)
    n_polys = polys.GetNumberOfCells()
    faces = ns.vtk_to_numpy(polys.GetConnectivityArray()).astype(np.int64).reshape(-1, 3)
    # Cells of a polydata are ordered verts, lines, polys, strips: keep the polys' rows.
    n_verts = poly.GetNumberOfVerts()
    n_lines = poly.GetNumberOfLines()
    point_data, cell_data = {}, {}
    pd = poly.GetPointData()
    for i in range(pd.GetNumberOfArrays()):
        arr = pd.GetArray(i)
        if arr is not None and arr.GetName():
            point_data[arr.GetName()] = ns.vtk_to_numpy(arr).copy()
    cd = poly.GetCellData()
    for i in range(cd.GetNumberOfArrays()):
        arr = cd.GetArray(i)
        if arr is not None and arr.GetName():
            vals = ns.vtk_to_numpy(arr)
            cell_data[arr.GetName()] = vals[n_verts + n_lines:n_verts + n_lines + n_polys].copy()
    return Mesh(points, faces, point_data, cell_data)


# ---------------------------------------------------------------- file I/O
def _check_extension(path: Path) -> str:
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(f"unknown mesh file extension {ext!r} in {str(path)!r}; use one of "
                         f"{', '.join(MESH_EXTENSIONS)}.")
    return ext


#: Environment variable: "1" reads mesh files in this process (no isolating child process).
READ_IN_PROCESS_ENV = "MITRALGEOM_READ_IN_PROCESS"


def read_mesh(path) -> Mesh:
    """Read a triangle surface from .vtk, .vtp, .stl, .ply or .obj.

    Legacy .vtk files whose header says ``SPACE=RAS`` are converted to LPS.

    VTK's readers can crash (segmentation fault) or try to allocate without bound on a
    corrupt or truncated file; where the platform can fork, the file is parsed in a child
    process with a memory and time budget, so such a file gives a `MeshError` too (set
    ``MITRALGEOM_READ_IN_PROCESS=1`` to read in this process).

    Raises
    ------
    InputError
        Missing file or unknown extension.
    MeshError
        The file is empty, corrupt or truncated, holds no triangles, has triangle indices
        out of range, or non-finite coordinates.
    """
    path = Path(path)
    ext = _check_extension(path)
    if not path.is_file():
        raise InputError(f"mesh file {str(path)!r} does not exist; check the path.")
    size = path.stat().st_size
    if size == 0:
        raise MeshError(f"{str(path)!r} is empty (0 bytes): it holds no triangles; export the surface again.")
    if _can_fork():
        kind, payload, messages = _read_in_child(path, ext, size)
    else:
        kind, payload, messages = _read_guarded(path, ext)
    if kind == "error":
        raise MeshError(payload)
    points, faces, point_data, cell_data, header = payload
    mesh = Mesh(points, faces, point_data, cell_data)
    if mesh.n_points == 0 or mesh.n_faces == 0:
        reason = f" (the reader said: {messages})" if messages else ""
        raise MeshError(f"{str(path)!r} holds no triangles: empty, unreadable or not a {ext} surface file"
                        f"{reason}; export the surface again or check that it is a surface mesh."
                        + _format_hint(path, ext))
    if mesh.faces.min() < 0 or mesh.faces.max() >= mesh.n_points:
        raise MeshError(f"{str(path)!r} is corrupt: triangle vertex indices range over [{mesh.faces.min()}, "
                        f"{mesh.faces.max()}] but it has {mesh.n_points} points; export the surface again.")
    if ext == ".vtk" and "SPACE=RAS" in (header or "").upper():
        mesh.points[:, :2] *= -1.0
    bad = ~np.isfinite(mesh.points).all(axis=1)
    if bad.any():
        raise MeshError(f"{str(path)!r} has {bad.sum()} point(s) with NaN or infinite "
                        "coordinates; repair the file before analysis.")
    return mesh


def _can_fork() -> bool:
    import sys

    # Never fork Slicer's GUI process (it has slicer.app); the slicer-core wheel's "slicer"
    # package alone is no reason not to.
    return (hasattr(os, "fork") and os.environ.get(READ_IN_PROCESS_ENV) != "1"
            and not hasattr(sys.modules.get("slicer"), "app"))


def _vtk_messages(text: str) -> str:
    """The gist of VTK's error output: its "vtkSomething (0x...): message" lines, printable."""
    import re

    text = re.sub(r"\x1b\[[0-9;]*m", "", text or "")
    found = []
    for m in re.findall(r"vtk\w+ \(0x[0-9a-fA-F]+\): ([^\n]+)", text):
        m = "".join(ch if ch.isascii() and ch.isprintable() else "?" for ch in m).strip()
        if m and not m.startswith("Algorithm ") and m not in found:
            found.append(m[:120])
    return "; ".join(found[:2])


def _sniff_format(path: Path) -> str | None:
    """What the file's first bytes say it is: a mesh extension, "image", or None."""
    import re

    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
        size = path.stat().st_size
    except OSError:
        return None
    if head.startswith(b"# vtk DataFile"):
        return ".vtk"
    if head.lstrip().startswith((b"<?xml", b"<VTKFile")):
        return ".vtp" if b"PolyData" in head else None
    if head.startswith(b"ply"):
        return ".ply"
    if head.startswith((b"NRRD", b"ObjectType")) or head[:2] == b"\x1f\x8b" or head[344:348] in (b"n+1\0", b"ni1\0"):
        return "image"
    if len(head) >= 84 and size == 84 + 50 * int.from_bytes(head[80:84], "little"):
        return ".stl"
    if head.startswith(b"solid") and b"facet" in head:
        return ".stl"
    if re.search(rb"^v\s+[-+0-9.eE]+\s", head, re.M):
        return ".obj"
    return None


def _format_hint(path: Path, ext: str) -> str:
    seen = _sniff_format(path)
    if seen == "image":
        return " It looks like an image (a volume or label map): give it as an image to segment."
    if seen and seen != ext:
        return f" It looks like a {seen} file: rename it to {path.with_suffix(seen).name}."
    return ""


def _read_guarded(path: Path, ext: str, quiet: bool = True):
    """Read with VTK in this process: ("ok", arrays, "") or ("error", message, "")."""
    try:
        return _read_with_vtk(path, ext, quiet)
    except MeshError as exc:
        return "error", str(exc), ""
    except Exception as exc:  # noqa: BLE001 - whatever a corrupt file makes the reader do
        return "error", (f"{str(path)!r} could not be read as a {ext} surface ({type(exc).__name__}: {exc}); "
                         "the file is corrupt or of another format: export the surface again."), ""


def _read_with_vtk(path: Path, ext: str, quiet: bool = True):
    from vtkmodules import vtkIOGeometry, vtkIOLegacy, vtkIOPLY, vtkIOXML
    from vtkmodules.vtkCommonCore import vtkObject

    reader = {
        ".vtk": vtkIOLegacy.vtkPolyDataReader,
        ".vtp": vtkIOXML.vtkXMLPolyDataReader,
        ".stl": vtkIOGeometry.vtkSTLReader,
        ".ply": vtkIOPLY.vtkPLYReader,
        ".obj": vtkIOGeometry.vtkOBJReader,
    }[ext]()
    reader.SetFileName(str(path))
    if ext == ".vtk":
        reader.ReadAllScalarsOn()
        reader.ReadAllVectorsOn()
        reader.ReadAllFieldsOn()
    shown = vtkObject.GetGlobalWarningDisplay()
    if quiet:
        vtkObject.GlobalWarningDisplayOff()  # VTK's reports of a failure: the error says it
    try:
        reader.Update()
    finally:
        vtkObject.SetGlobalWarningDisplay(shown)
    poly = reader.GetOutput()
    header = (reader.GetHeader() or "") if ext == ".vtk" else ""
    if poly is None or poly.GetNumberOfPoints() == 0 or poly.GetNumberOfPolys() + poly.GetNumberOfStrips() == 0:
        return "ok", (np.zeros((0, 3)), np.zeros((0, 3), np.int64), {}, {}, header), ""
    n_points = poly.GetNumberOfPoints()
    polys = poly.GetPolys()
    if polys.GetNumberOfCells():  # indices out of range crash the triangulation: check first
        from vtkmodules.util import numpy_support as ns

        conn = ns.vtk_to_numpy(polys.GetConnectivityArray())
        if len(conn) and (conn.min() < 0 or conn.max() >= n_points):
            raise MeshError(f"{str(path)!r} is corrupt: polygon vertex indices range over [{conn.min()}, "
                            f"{conn.max()}] but it has {n_points} points; export the surface again.")
    mesh = from_vtk(poly)
    return "ok", (mesh.points, mesh.faces, mesh.point_data, mesh.cell_data, header), ""


def _read_in_child(path: Path, ext: str, size: int):
    """`_read_guarded` in a forked child with a memory and time budget; a crash of the
    reader there becomes an error message here."""
    import pickle
    import select
    import signal
    import tempfile
    import time

    budget = 2 * 1024 ** 3 + 64 * size  # bytes of address space the reader may add
    timeout = 120.0 + 10.0 * size / 1e6
    r, w = os.pipe()
    err = tempfile.TemporaryFile()
    pid = os.fork()
    if pid == 0:  # child: read, send the arrays, exit without running any cleanup
        try:
            import faulthandler

            faulthandler.disable()  # a crash here is expected and reported by the parent
            os.close(r)
            os.dup2(err.fileno(), 1)
            os.dup2(err.fileno(), 2)
            try:
                import resource

                with open("/proc/self/statm") as fh:
                    vsz = int(fh.read().split()[0]) * resource.getpagesize()
                resource.setrlimit(resource.RLIMIT_AS, (vsz + budget, resource.getrlimit(resource.RLIMIT_AS)[1]))
            except (ImportError, OSError, ValueError):
                pass
            data = pickle.dumps(_read_guarded(path, ext, quiet=False), protocol=pickle.HIGHEST_PROTOCOL)
            with os.fdopen(w, "wb") as fh:
                fh.write(data)
        finally:
            os._exit(0)
    os.close(w)
    chunks = []
    deadline = time.monotonic() + timeout
    timed_out = False
    with os.fdopen(r, "rb", buffering=0) as fh:
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fh], [], [], left)[0]:
                timed_out = True
                os.kill(pid, signal.SIGKILL)
                break
            chunk = fh.read(1 << 20)
            if not chunk:
                break
            chunks.append(chunk)
    _, status = os.waitpid(pid, 0)
    err.seek(0)
    messages = _vtk_messages(err.read().decode("utf-8", "replace"))
    err.close()
    said = f" (the reader said: {messages})" if messages else ""
    if timed_out:
        return "error", (f"reading {str(path)!r} took longer than {timeout:.0f} s and was stopped{said}; the file "
                         "is corrupt or far larger than a valve surface: export it again."), ""
    if os.WIFSIGNALED(status) or not chunks:
        what = f"signal {os.WTERMSIG(status)}" if os.WIFSIGNALED(status) else "no result"
        return "error", (f"{str(path)!r} is corrupt or truncated: VTK's {ext} reader failed on it ({what}, e.g. "
                         f"a crash or running out of memory){said}; export the surface again."), ""
    try:
        kind, payload, child_messages = pickle.loads(b"".join(chunks))
    except Exception:  # noqa: BLE001 - a child killed while writing
        return "error", f"{str(path)!r} could not be read (the reader stopped while sending it){said}.", ""
    return kind, payload, child_messages or messages


def write_mesh(mesh: Mesh, path) -> Path:
    """Write a mesh by extension; point/cell data kept in .vtk and .vtp.

    The file is written next to its destination and renamed into place, so a failed write
    never leaves a half-written file.
    """
    path = Path(path)
    ext = _check_extension(path)
    if mesh.n_faces == 0:
        raise MeshError(f"refusing to write an empty mesh to {str(path)!r}.")
    from vtkmodules import vtkIOGeometry, vtkIOLegacy, vtkIOPLY, vtkIOXML

    poly = to_vtk(mesh)
    writer = {
        ".vtk": vtkIOLegacy.vtkPolyDataWriter,
        ".vtp": vtkIOXML.vtkXMLPolyDataWriter,
        ".stl": vtkIOGeometry.vtkSTLWriter,
        ".ply": vtkIOPLY.vtkPLYWriter,
        ".obj": vtkIOGeometry.vtkOBJWriter,
    }[ext]()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{ext}")
    writer.SetFileName(str(tmp))
    writer.SetInputData(poly)
    if ext == ".vtk":
        writer.SetHeader("MitralGeom output. SPACE=LPS")
        writer.SetFileVersion(42)  # the legacy version Slicer and most tools read
        writer.SetFileTypeToBinary()
    elif ext in (".stl", ".ply"):
        writer.SetFileTypeToBinary()
    elif ext == ".vtp":
        writer.SetDataModeToBinary()
    ok = writer.Write()
    if not ok or not tmp.exists():
        tmp.unlink(missing_ok=True)
        raise InputError(f"could not write {str(path)!r}; check the folder exists and is writable.")
    os.replace(tmp, path)
    return path
