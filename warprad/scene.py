"""Plain scene data that the USD reader produces and every later stage reads.

Conventions: positions are world-space stage units (float64); a face is one
polygon of a source ``UsdGeom.Mesh``; reflectance ``rho`` is the Lambertian
albedo per RGB channel in [0, 1); ``emission`` is the outgoing radiance the
face emits (the units of UsdPreviewSurface ``emissiveColor``).
"""

import math
import weakref
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import connected_components

from .ranking import row_ids

# Points of one mesh closer than this x the scene diagonal (per coordinate, after rounding) are one point.
WELD_QUANTUM_REL = 1e-7
SMOOTH_COPIES_CHUNK = 1 << 18  # triangles per chunk of the point normals in Scene.smooth_point_copies


@dataclass
class SourceMesh:
    """One ``UsdGeom.Mesh`` prim: where its faces and points sit in the scene arrays."""

    prim_path: str
    first_face: int
    face_count: int
    first_point: int
    point_count: int
    # True when the source authors primvars:displayColor:indices, which an
    # output displayColor must block.
    display_color_indexed: bool = False
    # How the output layer carries this mesh's bake: "mesh" (overs on
    # prim_path), "instance" (a new world-space Mesh for one PointInstancer
    # instance; prim_path names it) or "light" (a UsdLux emitter: nothing written).
    output: str = "mesh"
    # Instance prims above an instance proxy: the output de-instances them.
    instance_roots: tuple = ()
    # Topology for "instance" outputs, and the prototype mesh they came from.
    face_vertex_counts: np.ndarray | None = None
    face_vertex_indices: np.ndarray | None = None
    source_prim: str | None = None
    instancer: str | None = None
    # Largest |coordinate| of the authored (float32) points, in the mesh's own space:
    # their rounding step is this x float32 epsilon (warprad.preflight).
    authored_coordinate_max: float = 0.0


@dataclass
class Camera:
    """A pinhole camera in world space; ``forward``/``up``/``right`` are unit vectors."""

    position: np.ndarray
    forward: np.ndarray
    up: np.ndarray
    right: np.ndarray
    tan_half_width: float  # tan of half the horizontal field of view
    tan_half_height: float
    prim_path: str | None = None


@dataclass
class Scene:
    meshes: list[SourceMesh]
    points: np.ndarray  # (P, 3) float64, world space, all meshes concatenated
    triangles: np.ndarray  # (T, 3) int64 indices into points, counter-clockwise seen from the front
    triangle_face: np.ndarray  # (T,) int64 global face index of each triangle
    face_rho: np.ndarray  # (F, 3) float64
    face_emission: np.ndarray  # (F, 3) float64, radiance
    # Faces of doubleSided meshes reflect and receive on both sides (None: none do).
    face_double_sided: np.ndarray | None = None
    # Per triangle corner: UVs (the texture's primvar, else "st") and world-space
    # authored normals; NaN where a mesh has none, None where no mesh has them.
    triangle_uv: np.ndarray | None = None  # (T, 3, 2)
    triangle_normal: np.ndarray | None = None  # (T, 3, 3)
    # Textured inputs: (kind "rho" | "emission", global face indices, usd_textures.Texture).
    textures: list = field(default_factory=list)
    # Light from outside the scene: a uniform DomeLight radiance (3,), suns, and
    # textured dome lights (dome.TexturedDome, each its own sky pass).
    dome_radiance: np.ndarray | None = None
    distant_lights: list = field(default_factory=list)
    textured_domes: list = field(default_factory=list)
    meters_per_unit: float = 1.0
    up_axis: str = "Y"
    camera: Camera | None = None
    source_path: str | None = None
    # Files of the layers the stage is composed of (sublayers, references, payloads): no output may replace them.
    input_layers: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    # What bounds(), welded_point_ids() and smooth_point_copies() computed, by name: (weak references to the
    # points and triangles arrays it was computed on (a dead reference matches no array), its argument, the
    # value). Not an init field, so a dataclasses.replace copy starts without it.
    _computed: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @property
    def face_count(self) -> int:
        return int(self.face_rho.shape[0])

    def _once(self, name, compute, argument=None):
        """``compute(argument)``, computed once per ``points`` and ``triangles`` array and argument (a new array of
        either, assigned or through dataclasses.replace, is computed anew; neither is changed in place)."""
        cached = self._computed.get(name)
        if (
            cached is None
            or cached[0]() is not self.points
            or cached[1]() is not self.triangles
            or cached[2] != argument
        ):
            cached = (weakref.ref(self.points), weakref.ref(self.triangles), argument, compute(argument))
            self._computed[name] = cached
        return cached[3]

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the points the triangles use, computed once per ``points`` and ``triangles`` array."""
        lo, hi = self._once("bounds", self._bounds_of)
        return lo.copy(), hi.copy()

    def _bounds_of(self, _):
        used = np.zeros(len(self.points), dtype=bool)
        used[self.triangles] = True
        points = self.points if used.all() else self.points[used]  # no copy where every point is used
        return points.min(axis=0), points.max(axis=0)

    def diagonal(self) -> float:
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))

    def welded_point_ids(self) -> np.ndarray:
        """(P,) int64 id per point a triangle uses (-1 elsewhere: unused points may lie anywhere), equal for points
        of one mesh at one position (quantised to WELD_QUANTUM_REL x the diagonal): a mesh's faces need not share
        their points (a triangle soup, points split at UV seams), and what connects over an edge or a vertex
        connects over these ids. An id is its key's rank among the distinct (mesh, quantised position) keys in
        lexicographic order, so the ids of any subset of the points order and compare as that subset's own ranks
        would. Computed once per ``points`` and ``triangles`` array, as bounds()."""
        return self._once("welded_point_ids", self._welded_point_ids_of)

    def _welded_point_ids_of(self, _):
        quantum = max(self.diagonal(), 1e-30) * WELD_QUANTUM_REL
        mesh = np.repeat(np.arange(len(self.meshes)), [m.point_count for m in self.meshes])
        used = np.zeros(len(self.points), dtype=bool)
        used[self.triangles] = True
        used = np.flatnonzero(used)
        ids = np.full(len(self.points), -1, dtype=np.int64)
        key = np.column_stack([mesh[used], np.round(self.points[used] / quantum).astype(np.int64)])
        ids[used] = row_ids(key)
        return ids

    def smooth_point_copies(self, crease_angle_deg: float) -> np.ndarray | None:
        """(P,) int64 per point the lowest index among its smooth copies, the point itself where it has none or
        is unused; None where no point has one. Two points of one mesh at one position (welded_point_ids) are
        smooth copies where the faces meeting at them meet within ``crease_angle_deg`` (the area-weighted normals
        of each point's triangles; copies linked so are copies too): a soup's or a UV seam's split points are
        one point, points split at a hard edge stay apart. What a point is where values gather by position.
        Computed once per ``points`` and ``triangles`` array and angle, as bounds()."""
        return self._once("smooth_point_copies", self._smooth_copies_of, crease_angle_deg)

    def _smooth_copies_of(self, crease_angle_deg):
        ids = self.welded_point_ids()
        used = np.flatnonzero(ids >= 0)
        copies = np.bincount(ids[used])
        if not (copies > 1).any():
            return None
        # The points with copies, grouped by position (each group in index order, its lowest first).
        split = used[copies[ids[used]] > 1]
        split = split[np.argsort(ids[split], kind="stable")]
        row = np.full(len(self.points), -1, dtype=np.int64)
        row[split] = np.arange(len(split))
        start = np.flatnonzero(np.r_[True, ids[split[1:]] != ids[split[:-1]]])
        size = np.diff(np.r_[start, len(split)])
        # Each point's normal: the sum of its triangles' corner cross products (area-weighted), a chunk of
        # triangles and a column at a time (no (T, 3, 3) gather the size of a dense mesh).
        tri = np.flatnonzero((row[self.triangles] >= 0).any(axis=1))
        normal = np.zeros((3, len(split)))
        for chunk in range(0, len(tri), SMOOTH_COPIES_CHUNK):
            corners = self.triangles[tri[chunk : chunk + SMOOTH_COPIES_CHUNK]]
            at = row[corners].reshape(-1)
            on = np.flatnonzero(at >= 0)
            at = at[on]
            u, v = (self.points[corners[:, c]] - self.points[corners[:, 0]] for c in (1, 2))
            cross = np.repeat(np.cross(u, v), 3, axis=0)[on]
            for c in range(3):
                normal[c] += np.bincount(at, cross[:, c], len(split))
        del row, tri
        normal /= np.maximum(np.sqrt((normal * normal).sum(axis=0)), 1e-300)
        normal = normal.astype(np.float32)  # 1-D takes of float32 below: the pairs outnumber the points
        # Every pair of copies at one position, by group size (a few sizes: 2 to a fan's count).
        a_parts, b_parts, group_parts = [], [], []
        for k in np.unique(size):
            groups = np.flatnonzero(size == k)
            i, j = np.triu_indices(int(k), 1)
            a_parts.append((start[groups][:, None] + i).reshape(-1))
            b_parts.append((start[groups][:, None] + j).reshape(-1))
            group_parts.append(np.repeat(groups, len(i)))
        index = np.int32 if len(split) < 1 << 31 else np.int64
        a, b, pair_group = (np.concatenate(parts).astype(index) for parts in (a_parts, b_parts, group_parts))
        del a_parts, b_parts, group_parts
        cos_between = np.zeros(len(a), dtype=np.float32)
        for column in normal:
            cos_between += column.take(a) * column.take(b)
        del normal
        smooth = cos_between > math.cos(math.radians(crease_angle_deg))
        del cos_between
        # A group whose pairs all meet smoothly is one point, its lowest; the others part by connected components.
        rough = np.zeros(len(start), dtype=bool)
        rough[pair_group[~smooth]] = True
        group_of_row = np.repeat(np.arange(len(start)), size)
        lowest = split[start][group_of_row]
        if rough.any():
            keep = smooth & rough[pair_group]
            graph = scipy.sparse.coo_matrix((np.ones(int(keep.sum())), (a[keep], b[keep])), (len(split),) * 2)
            _, part = connected_components(graph, directed=False)
            rows = np.flatnonzero(rough[group_of_row])
            first_of_part = np.full(int(part.max()) + 1, len(self.points), dtype=np.int64)
            np.minimum.at(first_of_part, part[rows], split[rows])
            lowest[rows] = first_of_part[part[rows]]
        if np.array_equal(lowest, split):
            return None
        canon = np.arange(len(self.points), dtype=np.int64)
        canon[split] = lowest
        return canon
