"""Patches from clusters of small source faces (dense production meshes).

Where a source face is smaller than the patch size (its longest triangle edge
at most the patch size: the k x k grid of warprad.patches would give it k = 1),
neighbouring faces are grouped into one patch, so the cost follows the patch
size, not the triangle count. A cluster is a set of source faces that is

- connected over shared edges (positions welded, as usd_in's meshes need not share points),
- within one mesh, one material (rho and emission per face equal) and one texture binding,
- within a normal cone: every member face's normal within CONE_DEG / 2 of the
  cluster's area-weighted normal, so any two members within CONE_DEG,
- within the patch size: members whose centroids fall in one cell of a grid of
  side CELL_FRACTION x the patch size, and the members' bounding-box diagonal
  at most the patch size (a cluster breaking either is split in two, again
  and again, along its longest axis or its normals' spread).

Faces that belong to a UsdLux light or have no area are not clustered, and a
face that no cluster takes at factor 1 keeps today's patches (one per triangle), so a scene
without neighbouring small faces bakes bit-identically. Refinement splits a cluster down to
single faces, each then one patch (a cluster of one face, its triangles its members). doubleSided faces
cluster by the same rules but never with single-sided ones; each doubleSided
cluster gets a back twin (reversed corners, negated normal, the same members,
its own seed key), as warprad.patches gives each plain doubleSided patch.

A cluster is traced through its member source triangles, or where clustered faces are coplanar
through their planar region's few triangles (warprad.ray_regions; ``merge_coplanar_rays``), a hit
there located to the source triangle under it. Each member row and each located triangle points at
its cluster, so the triangle -> patch table is ``ray_first_patch`` with ``ray_located_patch``. A
cluster patch's ray origins are drawn over its member source triangles, one chosen by its area (a
CDF over them), then a uniform point in it, with its own normal: the exact estimator of the cluster's
area-mean form factor. The cluster's ``corners`` are those of its largest member triangle and its
``normal`` the area-weighted mean; both only stand in for the patch where a triangle is asked for.

Output per source face and point (``source_values``): a linear function per
cluster, L(x) = B + g . (x - c) on the cluster's area centroid c, its gradient
g fitted by least squares to the neighbouring clusters of the same material
and normal cone and limited (Barth and Jespersen 1989) so that L stays within
the neighbours' values at every member corner. A face reads L at its centroid
(the area-weighted mean of its face values is the cluster's B, exactly, where the
limiter leaves L alone); a source point reads the area-weighted mean over the
clustered triangles around it of their cluster's L at the point, around it by position:
coincident points of one mesh that meet smoothly (Scene.smooth_point_copies) are one point.
"""

import math
import os
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse
import warp as wp
from scipy.sparse.csgraph import connected_components

from .patches import BACK_SEED, Patches, empty_patches, grid_sizes_of_edges, patch_seed_keys
from .ranking import row_ids, unique_ints
from .raytrace import RAY_OFFSET_REL
from .scene import Scene
from .warp_setup import FORWARD_ONLY, host_array, init_warp, over_row_ranges

wp.set_module_options(FORWARD_ONLY)

CONE_DEG = 12.0  # full cone of the member normals: no cluster crosses a crease sharper than this
CELL_FRACTION = 0.5  # cell side / patch size: a flat cluster about as large as two grid patches
MAX_SPLITS = 48  # rounds of splitting; what still breaks a rule after them is left as single faces
BURIED_PROBE_TILT = 0.5  # cos of the tilted probes' angle from the normal, as formfactors' cover probes


@wp.kernel
def buried_faces(
    mesh: wp.uint64,
    centroid: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
    offset: float,
    max_distance: float,
    first: int,
    buried: wp.array(dtype=wp.int32),
):
    """1 where the face's centroid is buried: its normal and four 60-degree probes all meet back faces first.
    Row ``first + tid`` (a launch covers a range of rows)."""
    i = first + wp.tid()
    n = normal[i]
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(n[0]) > 0.9:
        helper = wp.vec3(0.0, 1.0, 0.0)
    t = wp.normalize(wp.cross(n, helper))
    b = wp.cross(n, t)
    origin = centroid[i] + n * offset
    side = wp.sqrt(1.0 - BURIED_PROBE_TILT * BURIED_PROBE_TILT)
    result = int(1)
    for probe in range(5):
        if result == 0:  # one probe not meeting a back face decides: the rest need not be traced
            continue
        d = n
        if probe == 1:
            d = BURIED_PROBE_TILT * n + side * t
        elif probe == 2:
            d = BURIED_PROBE_TILT * n - side * t
        elif probe == 3:
            d = BURIED_PROBE_TILT * n + side * b
        elif probe == 4:
            d = BURIED_PROBE_TILT * n - side * b
        query = wp.mesh_query_ray(mesh, origin, d, max_distance)
        if not query.result or wp.dot(d, query.normal) < 0.0:
            result = 0
    buried[i] = result


@wp.kernel
def face_triangle_sums(
    points: wp.array(dtype=wp.vec3d),
    triangles: wp.array2d(dtype=wp.int64),
    triangle_face: wp.array(dtype=wp.int64),
    half_cross: wp.array2d(dtype=wp.float64),
    triangle_area: wp.array(dtype=wp.float64),
    face_area: wp.array(dtype=wp.float64),
    face_cross: wp.array(dtype=wp.vec3d),
    face_moment: wp.array(dtype=wp.vec3d),
    face_lo: wp.array(dtype=wp.vec3d),
    face_hi: wp.array(dtype=wp.vec3d),
    face_edge: wp.array(dtype=wp.float64),
):
    """Per triangle: half its corner cross product (area x unit normal; (3, T) out) and its area; summed into its
    face: area, cross product, area x corner mean (the centroid's moment), corner bounds, longest edge.
    One serial launch on a CPU (its adds run in triangle order, as np.bincount's), atomic on a GPU."""
    t = wp.tid()
    a = points[triangles[t, 0]]
    b = points[triangles[t, 1]]
    c = points[triangles[t, 2]]
    h = wp.float64(0.5) * wp.cross(b - a, c - a)
    area = wp.length(h)
    half_cross[0, t] = h[0]
    half_cross[1, t] = h[1]
    half_cross[2, t] = h[2]
    triangle_area[t] = area
    f = triangle_face[t]
    wp.atomic_add(face_area, f, area)
    wp.atomic_add(face_cross, f, h)
    wp.atomic_add(face_moment, f, area * ((a + b + c) / wp.float64(3.0)))
    wp.atomic_min(face_lo, f, wp.min(wp.min(a, b), c))
    wp.atomic_max(face_hi, f, wp.max(wp.max(a, b), c))
    edge = wp.max(wp.max(wp.length_sq(a - c), wp.length_sq(b - a)), wp.length_sq(c - b))
    wp.atomic_max(face_edge, f, wp.sqrt(edge))


@dataclass
class FaceClusters:
    """The clusters of a Patches (``Patches.clusters``); patch indices are the Patches' own.

    A CSR per patch (empty rows for the plain patches) of its source members: the scene triangles a
    cluster is made of, what its ray origins are drawn over and what the reconstruction, the refinement,
    the materials and ``--refined-mesh`` read.
    """

    # (F,) int64 cluster patch of each clustered source face, -1 elsewhere; for a doubleSided face the
    # front cluster, its back twin being patches.twin of it (twins follow all the front clusters).
    # A back twin's row holds its front's members again (the ray surface holds the fronts only).
    face_patch: np.ndarray
    member_start: np.ndarray  # (n + 1,) int64 CSR patch -> source members
    member_source_triangle: np.ndarray  # (M,) int64 scene triangle of each source member
    face_pairs: np.ndarray  # (E, 2) int64 clustered faces sharing an edge, in different clusters
    first_cluster: int  # patches from this index on are clusters


def eligible_faces(scene: Scene, patch_size: float, device="cpu") -> np.ndarray:
    """(F,) bool: faces the grid gives k = 1 at ``patch_size``, with area, not a UsdLux light (doubleSided
    faces too: ``_face_data``'s kind keeps them apart from single-sided ones)."""
    geometry, longest_edge, _ = _scene_geometry(scene, device)
    # k of faces without triangles is 1, but their area is 0: they are not eligible either way.
    ok = (grid_sizes_of_edges(longest_edge, patch_size) == 1) & (geometry.area > 0)
    for mesh in scene.meshes:
        if mesh.output == "light":
            ok[mesh.first_face : mesh.first_face + mesh.face_count] = False
    return ok


def cluster_faces(scene: Scene, patch_size: float, cone_deg: float = CONE_DEG, face_refinement=None, device="cpu"):
    """((F,) int64 cluster of each face, -1 where a face stays alone or is not eligible; (E, 2) face pairs).

    ``face_refinement``: optional (F,) factor dividing the cluster size limits of each face
    (faces of different factors never share a cluster). The pairs are the eligible faces sharing an edge.
    Faces whose centroid is buried under other geometry (``buried_faces``: the floor under a block)
    never share a cluster with open ones, so a cluster's buried fraction is 0 or 1 but at its edge faces.
    Clusters are numbered by their lowest face (cluster 0 holds the lowest clustered face, and so on).

    The first cut's cells split into connected components; every later split is per label, so the
    final partition of a component depends on its faces and their factors alone. A call on the scene
    of the last call (same patch size, cone and device) keeps that call's partition of every component
    whose faces and factors are unchanged and splits only the others (``_last_partition``): the result
    equals a fresh call's.
    """
    faces, geometry, pairs, kind = _face_data(scene, patch_size, device)
    factor = np.ones(scene.face_count) if face_refinement is None else np.asarray(face_refinement, dtype=np.float64)
    cos_half = math.cos(math.radians(cone_deg) / 2.0)
    face_factor = factor[faces]
    state_key = (float(patch_size), float(cone_deg), str(device))
    cached = _recall(_last_partition, scene, state_key)
    if cached is None:
        component = _initial_components(
            geometry.centroid[faces], kind, face_factor, patch_size, pairs, scene.face_count, faces
        )
    else:
        component = _updated_components(scene, faces, geometry, pairs, kind, factor, patch_size, cached[:2])
    dirty = np.ones(len(faces), dtype=bool)
    final = np.zeros(len(faces), dtype=np.int64)  # partition label of each eligible face
    if cached is not None:
        old_component, old_factor, old_final = cached
        dirty = ~_unchanged_components(component, old_component, face_factor != old_factor)[component]
        final[~dirty] = old_final[~dirty]
    run = np.flatnonzero(dirty)
    if len(run):
        limit = (patch_size / factor)[faces[run]]
        member = _FaceGeometry(
            *(getattr(geometry, name)[faces[run]] for name in ("area", "normal", "centroid", "lo", "hi"))
        )
        run_pairs = _pairs_among(pairs, faces[run], scene.face_count)
        parts = _split_rounds(unique_ints(component[run], inverse=True)[1], member, limit, run_pairs, cos_half)
        final[run] = parts + (int(final.max()) + 1 if len(run) < len(faces) else 0)
    # Canonical numbering: by each part's lowest face (faces ascend, so a part's first row is its lowest).
    values, part = unique_ints(final, inverse=True)
    _remember(_last_partition, scene, (component, face_factor, part), state_key)
    size = np.bincount(part, minlength=len(values))
    # A part of one face stays a patch where refinement split its cluster down to it and the face has more
    # than one triangle: the face is the finest a refined cluster gets (its triangles are not cut further,
    # and its face value is one value); a face alone at factor 1 keeps today's patches, one per triangle.
    grouped = size[part] >= 2
    if face_refinement is not None:
        many_triangles = np.bincount(scene.triangle_face, minlength=scene.face_count)[faces] >= 2
        grouped |= (face_factor > 1) & many_triangles
    kept_part = np.zeros(len(values), dtype=bool)
    kept_part[part[grouped]] = True
    first_row = np.full(len(values), len(faces), dtype=np.int64)
    np.minimum.at(first_row, part[grouped], np.flatnonzero(grouped))
    rank = np.full(len(values), -1, dtype=np.int64)
    kept = np.flatnonzero(kept_part)
    rank[kept[np.argsort(first_row[kept], kind="stable")]] = np.arange(len(kept))
    cluster = np.full(scene.face_count, -1, dtype=np.int64)
    cluster[faces] = rank[part]
    return cluster, pairs


def _initial_components(centroid, kind, factor, patch_size, pairs, count, rows) -> np.ndarray:
    """(len(rows),) initial component of each of the faces ``rows`` (of ``count``; centroid, kind and factor
    row for row): connected over ``pairs`` within one cell of the first cut (mesh, material, buried or not,
    refinement, grid cell of the centroid). Labels are ids only (equal within a component)."""
    cell = np.floor(centroid / (CELL_FRACTION * patch_size / factor[:, None])).astype(np.int64)
    key = np.column_stack([kind, np.round(np.log2(factor) * 64).astype(np.int64), cell])
    labels = np.full(count, -1, dtype=np.int64)
    labels[rows] = row_ids(key)
    return _components(labels, pairs, count)[rows]


def _updated_components(scene, faces, geometry, pairs, kind, factor, patch_size, last) -> np.ndarray:
    """The initial components of the eligible ``faces`` given the ``last`` call's (components, factors):
    only the last components holding or bordering a face whose factor changed are cut again. Elsewhere
    every face keeps its cell and every pair its equal or unequal cells, so those components neither split
    nor meet another (a pair joining one to a re-cut face would border a changed face or have joined it)."""
    old_component, old_factor = last
    changed = np.flatnonzero(factor[faces] != old_factor)
    if not len(changed):
        return old_component
    row = np.full(scene.face_count, -1, dtype=np.int64)
    row[faces] = np.arange(len(faces))
    is_changed = np.zeros(scene.face_count, dtype=bool)
    is_changed[faces[changed]] = True
    recut = np.zeros(int(old_component.max()) + 1, dtype=bool)
    recut[old_component[changed]] = True
    recut[old_component[row[pairs[is_changed[pairs].any(axis=1)]].reshape(-1)]] = True
    redo = np.flatnonzero(recut[old_component])
    component = old_component.copy()
    component[redo] = len(recut) + _initial_components(
        geometry.centroid[faces[redo]],
        kind[redo],
        factor[faces[redo]],
        patch_size,
        _pairs_among(pairs, faces[redo], scene.face_count),
        len(redo),
        np.arange(len(redo)),
    )
    return unique_ints(component, inverse=True)[1]


def _pairs_among(pairs, rows, count) -> np.ndarray:
    """The (E, 2) ``pairs`` (of indices below ``count``) between two of ``rows`` (ascending), renumbered to
    positions in ``rows``."""
    local = np.full(count, -1, dtype=np.int64)
    local[rows] = np.arange(len(rows))
    inner = local[pairs]
    return inner[(inner[:, 0] >= 0) & (inner[:, 1] >= 0)]


def _unchanged_components(component, old_component, factor_changed) -> np.ndarray:
    """(C,) bool per component of ``component`` (labels 0 .. C - 1 per eligible face): its faces are exactly
    one component of ``old_component`` (the last call's, row for row) and none changed its factor."""
    count = np.bincount(component)
    some_face = np.zeros(len(count), dtype=np.int64)
    some_face[component] = np.arange(len(component))  # any one face of each component
    old_of = old_component[some_face]
    elsewhere = old_component != old_of[component]
    old_count = np.bincount(old_component)
    # All faces in one old component of the same size: that component, face for face.
    return (np.bincount(component, weights=elsewhere | factor_changed, minlength=len(count)) == 0) & (
        old_count[old_of] == count
    )


def _split_rounds(labels, member: "_FaceGeometry", limit, pairs, cos_half) -> np.ndarray:
    """(N,) int64 final part of each of N faces (``labels``: connected parts, 0 .. L - 1; geometry and
    limits row for row; ``pairs`` (E, 2) rows sharing an edge): labels split (``_split``) and re-split
    into connected parts until no part breaks the cone or the extent rule, MAX_SPLITS rounds at most;
    faces no split separates, or still in a part breaking a rule after them, become parts of their own."""
    n = len(labels)
    for _ in range(MAX_SPLITS):
        side, bad = _split(labels, member, limit, cos_half)
        if not bad.any():
            break
        ones = np.bincount(labels, weights=side, minlength=len(bad))
        stuck = bad & ((ones == 0) | (ones == np.bincount(labels, minlength=len(bad))))
        alone = np.flatnonzero(stuck[labels])  # no split separates them (coincident centroids, equal normals)
        labels = 2 * labels + side
        labels[alone] = labels.max() + 1 + np.arange(len(alone))
        labels = _components(labels, pairs, n)
    else:  # still breaking a rule: those faces stay alone
        _, bad = _split(labels, member, limit, cos_half)
        alone = np.flatnonzero(bad[labels])
        labels[alone] = labels.max() + 1 + np.arange(len(alone))
    return labels


_last_partition: dict = {}  # the last cluster_faces call's components, factors and partition: one scene's

_last_face_data: dict = {}  # what clustering needs of the faces, whatever the refinement: one scene's, reused


def _face_data(scene: Scene, patch_size, device):
    """(eligible faces, their _FaceGeometry (F rows), (E, 2) pairs sharing an edge, (len(faces),) int64 kind:
    equal for faces of one mesh, material, texture binding, buried state and sidedness)."""
    key = (float(patch_size), str(device))
    cached = _recall(_last_face_data, scene, key)
    if cached is not None:
        return cached
    # Three chains of work that release the GIL overlap on the cores: the welded points and the edge
    # pairs; the BVH of the buried test; the geometry, then the buried test's rays. The BVH starts before
    # the eligible faces are known (it is the longest chain): where none is, it costs one BVH build of the
    # scene's triangles, as the bake's own ray surface then is.
    with ThreadPoolExecutor(max_workers=2) as pool:
        welded = pool.submit(scene.welded_point_ids)
        mesh = pool.submit(_scene_mesh, scene, device) if len(scene.triangles) else None
        geometry = _scene_geometry(scene, device)[0]
        eligible = eligible_faces(scene, patch_size, device)
        faces = np.flatnonzero(eligible)
        tri = np.flatnonzero(eligible[scene.triangle_face])

        def edge_pairs():
            welded.result()  # _face_pairs reads the welded points (cached): wait for them, not weld twice
            return _face_pairs(scene, tri)

        pairs = pool.submit(edge_pairs)
        buried = _buried(mesh, geometry.centroid[faces], geometry.normal[faces], device)
        pairs = pairs.result()
    columns = [_material_key(scene)[faces], buried]
    if scene.face_double_sided is not None and scene.face_double_sided[faces].any():
        # A doubleSided cluster gets a back twin (build_patches), a single-sided one none: never mixed.
        columns.append(scene.face_double_sided[faces].astype(np.int64))
    kind = row_ids(np.column_stack(columns))
    return _remember(_last_face_data, scene, (faces, geometry, pairs, kind), key)


def _scene_mesh(scene: Scene, device):
    """(wp.Mesh of every scene triangle, its points' centre, the scene diagonal), in coordinates centred on
    the scene's bounds (float32 keeps its precision there), for ``_buried``."""
    device = init_warp(device)
    lo, hi = scene.bounds()
    centre, diagonal = 0.5 * (lo + hi), float(np.linalg.norm(hi - lo)) or 1.0
    points = wp.array((scene.points - centre).astype(np.float32), dtype=wp.vec3, device=device)
    indices = wp.array(scene.triangles.astype(np.int32).reshape(-1), device=device)
    return wp.Mesh(points=points, indices=indices), centre, diagonal


def _buried(scene_mesh, centroid, normal, device) -> np.ndarray:
    """(len(centroid),) int64: 1 where a face centroid is buried (kernel buried_faces) among the scene's
    triangles (``scene_mesh``: a future of _scene_mesh's, or None where there are no centroids)."""
    if len(centroid) == 0:
        return np.zeros(0, dtype=np.int64)
    device = init_warp(device)
    mesh, centre, diagonal = scene_mesh.result()
    out = wp.zeros(len(centroid), dtype=wp.int32, device=device)
    centroid_wp = wp.array((centroid - centre).astype(np.float32), dtype=wp.vec3, device=device)
    normal_wp = wp.array(normal.astype(np.float32), dtype=wp.vec3, device=device)

    def launch(start, stop):
        # The ray offset of raytrace.RayScene: well above float32 rounding of centred coordinates.
        wp.launch(
            buried_faces,
            dim=stop - start,
            inputs=[mesh.id, centroid_wp, normal_wp, RAY_OFFSET_REL * diagonal, 4.0 * diagonal, start],
            outputs=[out],
            device=device,
        )

    threads = (os.cpu_count() or 1) if device.is_cpu else 1
    over_row_ranges(device, __name__, len(centroid), -(-len(centroid) // threads), launch)
    return out.numpy().astype(np.int64)


@dataclass
class _FaceGeometry:
    area: np.ndarray  # (F,)
    normal: np.ndarray  # (F, 3) unit, area-weighted over the face's triangles
    centroid: np.ndarray  # (F, 3) area centroid
    lo: np.ndarray  # (F, 3) bounding box
    hi: np.ndarray
    triangle_area: np.ndarray | None = None  # (T,) area of each triangle it was built from (_scene_geometry: every one)


def _bincount(index, weights=None, minlength=0):
    """np.bincount, float64 whenever weights are given (np.bincount of nothing is int64)."""
    counts = np.bincount(index, weights=weights, minlength=minlength)
    return counts.astype(np.float64) if weights is not None else counts


def _scene_geometry(scene: Scene, device="cpu"):
    """(_FaceGeometry of every face over all its triangles, ``triangle_area`` (T,) every triangle's; (F,) longest
    triangle edge of each face; (3, T) half the corner cross product of every triangle: area x unit normal),
    from one launch of ``face_triangle_sums``. A face's values are its own triangles' alone, so they serve any
    subset of whole faces. One scene's, reused (the clustering, every build_patches, the reconstruction)."""
    cached = _recall(_last_scene_geometry, scene)
    if cached is not None:
        return cached
    device = init_warp(device)
    count, faces = len(scene.triangles), scene.face_count
    half_cross = wp.zeros((3, count), dtype=wp.float64, device=device)
    triangle_area = wp.zeros(count, dtype=wp.float64, device=device)
    area = wp.zeros(faces, dtype=wp.float64, device=device)
    cross = wp.zeros(faces, dtype=wp.vec3d, device=device)
    moment = wp.zeros(faces, dtype=wp.vec3d, device=device)
    lo = wp.full(faces, wp.vec3d(np.inf, np.inf, np.inf), dtype=wp.vec3d, device=device)
    hi = wp.full(faces, wp.vec3d(-np.inf, -np.inf, -np.inf), dtype=wp.vec3d, device=device)
    edge = wp.zeros(faces, dtype=wp.float64, device=device)
    if count:
        wp.launch(
            face_triangle_sums,
            dim=count,
            inputs=[
                host_array(scene.points, wp.vec3d, device),
                host_array(scene.triangles, wp.int64, device),
                host_array(scene.triangle_face, wp.int64, device),
            ],
            outputs=[half_cross, triangle_area, area, cross, moment, lo, hi, edge],
            device=device,
        )
    face_area, summed = area.numpy(), cross.numpy()
    length = np.linalg.norm(summed, axis=1)
    normal = np.divide(summed, length[:, None], out=np.zeros_like(summed), where=length[:, None] > 0)
    centroid = moment.numpy() / np.maximum(face_area, 1e-300)[:, None]
    geometry = _FaceGeometry(face_area, normal, centroid, lo.numpy(), hi.numpy(), triangle_area.numpy())
    return _remember(_last_scene_geometry, scene, (geometry, edge.numpy(), half_cross.numpy()))


_last_scene_geometry: dict = {}


def _half_cross(scene: Scene) -> np.ndarray:
    """(3, T) half the corner cross product of every scene triangle (its area times its unit normal):
    ``_scene_geometry``'s; callers gather from it and never write to it."""
    return _scene_geometry(scene)[2]


def _scene_triangle_areas(scene: Scene) -> np.ndarray:
    """(T,) area of every scene triangle (the lengths of ``_half_cross``): ``_scene_geometry``'s; callers gather
    from it and never write to it."""
    return _scene_geometry(scene)[0].triangle_area


def _face_pairs(scene: Scene, tri) -> np.ndarray:
    """(E, 2) distinct faces whose triangles ``tri`` share an edge (welded), each pair once, lower face first."""
    if tri.size == 0:
        return np.zeros((0, 2), dtype=np.int64)
    welded = scene.welded_point_ids()[scene.triangles[tri]]
    a, b = welded.reshape(-1), welded[:, [1, 2, 0]].reshape(-1)
    width = int(welded.max()) + 1
    # edge = min(a, b) * width + max(a, b), in place: corner-sized temporaries are 92 MB at 3.8 M triangles.
    edge = np.minimum(a, b)
    np.maximum(a, b, out=b)
    del welded, a
    edge *= width
    edge += b
    del b
    face = np.repeat(scene.triangle_face[tri], 3)
    count = np.uint64(scene.face_count)
    if width * width * scene.face_count < 1 << 64:  # (edge, face) as one uint64 key: one sort, no gathers
        key = edge.view(np.uint64)  # in place: edge is this call's own
        key *= count
        key += face.view(np.uint64)
        key.sort()
        edge, face = (key // count).view(np.int64), (key % count).view(np.int64)
        del key
    else:
        order = np.lexsort((face, edge))
        edge, face = edge[order], face[order]
    same = (edge[1:] == edge[:-1]) & (face[1:] != face[:-1])
    pairs = np.stack([face[:-1][same], face[1:][same]], axis=1)
    pairs.sort(axis=1)
    if not len(pairs):
        return pairs.reshape(0, 2)
    key = unique_ints(pairs[:, 0] * scene.face_count + pairs[:, 1])  # lexicographic order of (lower, upper)
    return np.stack([key // scene.face_count, key % scene.face_count], axis=1)


def _material_key(scene: Scene) -> np.ndarray:
    """(F,) int64, equal for faces of one mesh with equal rho, emission and texture bindings."""
    mesh = np.repeat(np.arange(len(scene.meshes)), [m.face_count for m in scene.meshes])
    texture = np.zeros(scene.face_count, dtype=np.int64)
    for index, (_, faces, _) in enumerate(scene.textures):
        texture[faces] = texture[faces] * (len(scene.textures) + 1) + index + 1
    bits = lambda a: np.ascontiguousarray(a, dtype=np.float64).view(np.int64)  # noqa: E731  (exact equality)
    rows = np.column_stack([mesh, bits(scene.face_rho), bits(scene.face_emission), texture])
    return row_ids(rows)


def _components(labels, pairs, face_count) -> np.ndarray:
    """Labels split into their parts connected over ``pairs`` (faces labelled -1 stay -1)."""
    keep = (labels[pairs[:, 0]] == labels[pairs[:, 1]]) & (labels[pairs[:, 0]] >= 0)
    a, b = pairs[keep, 0], pairs[keep, 1]
    graph = scipy.sparse.coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(face_count, face_count))
    _, parts = connected_components(graph, directed=False)
    out = np.full(face_count, -1, dtype=np.int64)
    used = labels >= 0
    out[used] = unique_ints(parts[used], inverse=True)[1]
    return out


def _split(lab, g: _FaceGeometry, limit, cos_half):
    """((faces,) side 0/1 of each face, (L,) bool labels breaking the cone or the extent rule).

    ``lab``, ``g`` and ``limit``: the eligible faces' labels, geometry and size limits, row for row.
    A label whose normals spread too far splits at the area-weighted mean of its normals'
    components along the most deviating member's deviation from the mean normal; one too
    large splits at its area centroid across the axis along which its face centroids spread most.
    """
    count = _bincount(lab)
    n_labels = len(count)
    area = g.area
    normal_sum = np.stack([_bincount(lab, weights=area * g.normal[:, c], minlength=n_labels) for c in range(3)], axis=1)
    mean = normal_sum / np.maximum(np.linalg.norm(normal_sum, axis=1), 1e-300)[:, None]
    dot = (g.normal * mean[lab]).sum(axis=1)
    worst = np.full(n_labels, np.inf)
    np.minimum.at(worst, lab, dot)
    lo, hi = _label_extremes(lab, g.lo, np.minimum, n_labels), _label_extremes(lab, g.hi, np.maximum, n_labels)
    label_limit = np.zeros(n_labels)
    label_limit[lab] = limit
    wide = np.linalg.norm(hi - lo, axis=1) > label_limit
    spread = worst < cos_half
    bad = (count >= 2) & (wide | spread)
    side = np.zeros(len(lab), dtype=np.int64)
    if not bad.any():
        return side, bad
    # Spread: the most deviating member of each label, by the lowest dot product.
    order = np.lexsort((dot, lab))
    first = order[np.searchsorted(lab[order], np.arange(n_labels))]
    deviation = g.normal[first] - mean
    along = (g.normal * deviation[lab]).sum(axis=1)
    total = np.maximum(_bincount(lab, weights=area, minlength=n_labels), 1e-300)
    by_normal = along > (_bincount(lab, weights=area * along, minlength=n_labels) / total)[lab]
    # Extent: across the axis of the widest spread of face centroids, at the area centroid.
    c_lo = _label_extremes(lab, g.centroid, np.minimum, n_labels)
    c_hi = _label_extremes(lab, g.centroid, np.maximum, n_labels)
    axis = np.argmax(c_hi - c_lo, axis=1)
    centre = np.stack([_bincount(lab, weights=area * g.centroid[:, c], minlength=n_labels) for c in range(3)], axis=1)
    centre /= total[:, None]
    by_place = g.centroid[np.arange(len(lab)), axis[lab]] > centre[lab, axis[lab]]
    side[:] = np.where(spread[lab], by_normal, by_place)
    side[~bad[lab]] = 0
    return side, bad


def _label_extremes(lab, values, ufunc, n_labels):
    """(n_labels, 3) ``ufunc`` (np.minimum or np.maximum) of the (N, 3) ``values`` per label, one column at a
    time (1-D ufunc.at is the fast one); +-inf for a label without rows."""
    out = np.full((3, n_labels), np.inf if ufunc is np.minimum else -np.inf)
    for c in range(3):
        ufunc.at(out[c], lab, np.ascontiguousarray(values[:, c]))
    return out.T


def make_clustered_patches(
    scene: Scene,
    patch_size: float,
    cone_deg: float,
    crease_angle_deg: float,
    face_refinement=None,
    device="cpu",
    merge_coplanar_rays=True,
):
    """(Patches, rho (n, 3), emission (n, 3)): neighbouring small faces clustered, the other faces patched by
    warprad.patches as before (in the same order); None where no cluster forms, for the caller to patch as before.
    ``merge_coplanar_rays``: trace the planar regions of clustered faces through their union's triangles
    (warprad.ray_regions)."""
    face_cluster, pairs, face_refinement = final_face_clusters(scene, patch_size, cone_deg, face_refinement, device)
    if not (face_cluster >= 0).any():
        return None
    regions = scene_ray_regions(scene, patch_size, cone_deg, device) if merge_coplanar_rays else None
    return build_patches(scene, patch_size, crease_angle_deg, face_refinement, face_cluster, pairs, regions)


def scene_ray_regions(scene: Scene, patch_size: float, cone_deg: float, device="cpu"):
    """The planar regions (warprad.ray_regions.RayRegions, or None) of the faces the unrefined clustering puts in
    clusters, within ray_merge.MERGE_TOLERANCE_REL x the scene diagonal of their planes: one scene's, reused by
    the pilots and the bake (at any refinement those faces stay clustered or become one patch per triangle)."""
    from .ray_merge import MERGE_TOLERANCE_REL
    from .ray_regions import ray_regions

    tolerance = MERGE_TOLERANCE_REL * scene.diagonal()
    key = (float(patch_size), float(cone_deg), str(device), tolerance)
    cached = _recall(_last_regions, scene, key)
    if cached is not None:
        return cached[0]
    face_cluster, pairs = _cached_clusters(scene, patch_size, cone_deg, None, device)
    _, geometry, _, _ = _face_data(scene, patch_size, device)
    faces = np.flatnonzero(face_cluster >= 0)
    tri = np.flatnonzero(face_cluster[scene.triangle_face] >= 0)
    row = np.full(scene.face_count, -1, dtype=np.int64)
    row[faces] = np.arange(len(faces))
    corners = scene.triangles[tri]
    regions = ray_regions(
        scene.points[corners],
        scene.welded_point_ids()[corners],
        row[scene.triangle_face[tri]],
        geometry.area[faces],
        geometry.normal[faces],
        geometry.centroid[faces],
        _pairs_among(pairs, faces, scene.face_count),
        tri,
        tolerance,
    )
    return _remember(_last_regions, scene, (regions,), key)[0]


_last_regions: dict = {}  # the planar regions of the unrefined clusters' faces: one scene's, reused


def final_face_clusters(scene: Scene, patch_size: float, cone_deg: float, face_refinement=None, device="cpu"):
    """(face clusters (F,), face pairs (E, 2), refinement left for warprad.patches) of a bake at ``face_refinement``.

    Refinement of a face that clusters unrefined divides its cluster size limits instead of cutting its
    triangles (a refined small face becomes a smaller cluster, down to a single face).
    """
    face_cluster, pairs = _cached_clusters(scene, patch_size, cone_deg, None, device)
    if face_refinement is None or not (face_cluster >= 0).any():
        return face_cluster, pairs, face_refinement
    clustered = face_cluster >= 0
    face_cluster, pairs = _cached_clusters(scene, patch_size, cone_deg, np.where(clustered, face_refinement, 1), device)
    return face_cluster, pairs, np.where(clustered, 1, face_refinement)


_last_clusters: dict = {}  # the last clustering per (patch size, cone, refinement): the pilot's is the bake's


def _cached_clusters(scene, patch_size, cone_deg, face_refinement, device):
    key = (
        float(patch_size),
        float(cone_deg),
        None if face_refinement is None else np.asarray(face_refinement).tobytes(),
    )
    cached = _last_clusters.get(key)
    if cached is not None and cached[0]() is scene:
        return cached[1]
    result = cluster_faces(scene, patch_size, cone_deg, face_refinement, device)
    if len(_last_clusters) > 4:
        _last_clusters.clear()
    _last_clusters[key] = (weakref.ref(scene, _forget), result)
    return result


def _recall(cache, scene, key=None):
    """What ``_remember`` last kept in the one-entry ``cache`` for ``scene`` under ``key``, or None."""
    entry = cache.get("value")
    return entry[2] if entry is not None and entry[0]() is scene and entry[1] == key else None


def _remember(cache, scene, value, key=None):
    """``value``, kept as the one-entry ``cache``'s for ``scene`` under ``key`` (dropped with the scene: _forget)."""
    cache["value"] = (weakref.ref(scene, _forget), key, value)
    return value


def _forget(scene_ref):
    """Drop the caches' entries of a scene that is gone (their arrays are the size of its faces)."""
    for cache in (
        _last_clusters,
        _last_face_data,
        _last_partition,
        _last_regions,
        _last_scene_geometry,
        _last_member_materials,
    ):
        for key in [k for k, v in cache.items() if v[0] is scene_ref]:
            del cache[key]


def build_patches(scene: Scene, patch_size, crease_angle_deg, face_refinement, face_cluster, face_pairs, regions=None):
    """(Patches, rho, emission): the faces outside clusters patched by warprad.patches, then one patch per cluster.

    A cluster patch is traced through its member source triangles, appended to the ray surface, but where
    ``regions`` (warprad.ray_regions.RayRegions of this scene) stand for them: then the regions' triangles are
    appended once, and a hit there is located to the source triangle under it (``Patches.ray_located_patch``:
    its cluster, or the patch of its triangle where it has become a plain one). Its rho and emission are its
    faces' (one material), or its texture's area mean over the members.
    """
    from .materials import patch_materials
    from .patches import make_patches
    from .ray_regions import cell_patches, covered

    in_cluster = face_cluster[scene.triangle_face] >= 0
    outside = np.flatnonzero(~in_cluster)
    if outside.size:
        rest = replace(
            scene,
            triangles=scene.triangles[outside],
            triangle_face=scene.triangle_face[outside],
            triangle_uv=None if scene.triangle_uv is None else scene.triangle_uv[outside],
            triangle_normal=None if scene.triangle_normal is None else scene.triangle_normal[outside],
        )
        # Their triangles and seed keys the scene's: for UVs, normals and textures, and each its own rays.
        plain = make_patches(rest, patch_size, crease_angle_deg, face_refinement, whole=(scene, outside))
        rho, emission = patch_materials(scene, plain)
    else:
        plain, rho, emission = empty_patches(patch_size), np.zeros((0, 3)), np.zeros((0, 3))
    tris = np.flatnonzero(in_cluster)
    cluster = face_cluster[scene.triangle_face[tris]]
    order = np.argsort(cluster, kind="stable")
    tris, cluster = tris[order], cluster[order]
    n_clusters, n_plain = int(face_cluster.max()) + 1, plain.count
    cross = _half_cross(scene)[:, tris]
    area = _scene_triangle_areas(scene)[tris]
    cluster_area = _bincount(cluster, weights=area, minlength=n_clusters)
    normal = np.stack([_bincount(cluster, weights=cross[c], minlength=n_clusters) for c in range(3)], axis=1)
    del cross
    length = np.linalg.norm(normal, axis=1)
    normal = np.divide(normal, length[:, None], out=np.zeros_like(normal), where=length[:, None] > 0)
    starts = np.searchsorted(cluster, np.arange(n_clusters))
    largest = tris[_first_largest(area, cluster, starts)]  # stands in where a triangle is asked for
    seed_key = patch_seed_keys(scene, np.minimum.reduceat(tris, starts), np.zeros(n_clusters, dtype=np.int64))
    # Clusters of doubleSided faces (one sidedness per cluster: _face_data's kind) get a back twin each,
    # as patches._add_back_sides gives plain patches: after all the fronts, same members, reversed corners,
    # negated normal, its own seed key.
    double_sided = np.zeros(n_clusters, dtype=bool)
    if scene.face_double_sided is not None:
        double_sided[face_cluster[(face_cluster >= 0) & scene.face_double_sided]] = True
    back = np.flatnonzero(double_sided)  # the front clusters with a twin, in order
    n_back = len(back)
    front_twin = np.full(n_clusters, -1, dtype=np.int64)
    front_twin[back] = n_plain + n_clusters + np.arange(n_back)
    corner_points = scene.triangles[largest]
    first_vertex = len(plain.vertices)
    corners = first_vertex + np.arange(3 * (n_clusters + n_back)).reshape(-1, 3)
    patches = Patches(
        np.concatenate(
            [
                plain.vertices,
                scene.points[corner_points].reshape(-1, 3),
                scene.points[corner_points[back, ::-1]].reshape(-1, 3),
            ]
        ),
        np.concatenate([plain.corners, corners]),
        np.concatenate([plain.face, scene.triangle_face[largest], scene.triangle_face[largest[back]]]),
        np.concatenate([plain.area, cluster_area, cluster_area[back]]),
        np.concatenate([plain.normal, normal, -normal[back]]),
        np.concatenate([plain.vertex_source_point, corner_points.reshape(-1), corner_points[back, ::-1].reshape(-1)]),
        patch_size,
        np.concatenate([plain.seed_key, seed_key, seed_key[back] ^ BACK_SEED]),
        twin=np.concatenate([plain.twin, front_twin, n_plain + back]),
        triangle=np.concatenate([plain.triangle, largest, largest[back]]),
        bary=np.concatenate(
            [plain.bary, np.tile(np.eye(3), (n_clusters, 1, 1)), np.tile(np.eye(3)[::-1], (n_back, 1, 1))]
        ),
        vertex_more_points=plain.vertex_more_points,  # the plain vertices keep their indices
    )
    members = np.bincount(cluster, minlength=n_clusters)
    member_start = np.concatenate(
        [np.zeros(n_plain + 1, dtype=np.int64), np.cumsum(np.concatenate([members, members[back]]))]
    )
    # The ray surface: the plain patches' rows, the members' rows, the regions' triangles; a source triangle a
    # region stands for is traced there only (a one-triangle patch's row and a member's row are left out).
    located = covered(regions, len(scene.triangles))
    plain_rows = np.flatnonzero(~((plain.ray_subdivisions == 1) & located[plain.triangle[plain.ray_first_patch]]))
    member_rows = np.flatnonzero(~located[tris])
    row_parts = [plain.ray_triangles[plain_rows], scene.points[scene.triangles[tris[member_rows]]]]
    first_parts = [plain.ray_first_patch[plain_rows], n_plain + cluster[member_rows]]
    if regions is not None:
        row_parts.append(regions.triangles)
        first_parts.append(-1 - regions.triangle_region)
        # Each located triangle's patch: its cluster, or the one patch its triangle now is (a one-triangle face).
        triangle_patch = np.full(len(scene.triangles), -1, dtype=np.int64)
        single = np.flatnonzero(plain.ray_subdivisions == 1)
        triangle_patch[plain.triangle[plain.ray_first_patch[single]]] = plain.ray_first_patch[single]
        triangle_patch[tris] = n_plain + cluster
        patches.ray_regions = regions
        patches.ray_located_patch = triangle_patch[regions.located_triangle]
        patches.ray_cell_patch = cell_patches(regions, patches.ray_located_patch)
    patches.ray_triangles = np.concatenate(row_parts)
    patches.ray_first_patch = np.concatenate(first_parts).astype(np.int64)
    patches.ray_subdivisions = np.concatenate(
        [plain.ray_subdivisions[plain_rows], np.ones(len(patches.ray_triangles) - len(plain_rows), dtype=np.int64)]
    )
    patches.ray_source_triangle = np.full(len(patches.ray_triangles), -1, dtype=np.int64)
    patches.ray_source_triangle[len(plain_rows) : len(plain_rows) + len(member_rows)] = tris[member_rows]
    pair_cluster = face_cluster[face_pairs]
    pairs = face_pairs[
        (pair_cluster[:, 0] >= 0) & (pair_cluster[:, 1] >= 0) & (pair_cluster[:, 0] != pair_cluster[:, 1])
    ]
    del pair_cluster
    # A twin's members are its front's, rows again, in the twins' order (the list is sorted by cluster).
    back_rows = np.flatnonzero(double_sided[cluster])
    patches.clusters = FaceClusters(
        np.where(face_cluster >= 0, n_plain + face_cluster, -1),
        member_start,
        np.concatenate([tris, tris[back_rows]]),
        pairs,
        n_plain,
    )
    cluster_rho, cluster_emission = _cluster_materials(scene, tris, cluster, area, cluster_area, largest)
    return (
        patches,
        np.concatenate([rho, cluster_rho, cluster_rho[back]]),
        np.concatenate([emission, cluster_emission, cluster_emission[back]]),
    )


def _first_largest(area, group, starts):
    """(G,) index of each group's largest ``area``, the first of equals (``np.lexsort((-area, group))[starts]``)
    by a reduceat over the groups' runs (``group`` sorted, ``starts`` the runs' first rows, none empty)."""
    if not np.all(np.isfinite(area)) or np.any(np.diff(starts) <= 0):
        return np.lexsort((-area, group))[starts]
    top = np.maximum.reduceat(area, starts)
    candidate = np.flatnonzero(area == top[group])
    return candidate[np.searchsorted(group[candidate], np.arange(len(starts)))]


def patch_materials(scene: Scene, patches: Patches):
    """(rho (n, 3), emission (n, 3)) of a clustered Patches from ``scene``'s current materials, as build_patches
    gives them: plain patches by warprad.materials, each cluster its faces' or its texture's area mean over
    its members. For patches made earlier (a transport-cache entry) on a stage whose materials changed since."""
    from .materials import patch_materials as plain_materials

    fc = patches.clusters
    plain = plain_patches(patches)
    subset = replace(
        patches,
        corners=patches.corners[plain],
        face=patches.face[plain],
        triangle=patches.triangle[plain],
        bary=patches.bary[plain],
        clusters=None,
    )
    plain_rho, plain_emission = plain_materials(scene, subset)
    tris = fc.member_source_triangle
    cluster = np.repeat(np.arange(patches.count - fc.first_cluster), np.diff(fc.member_start[fc.first_cluster :]))
    pos = scene.points[scene.triangles[tris]]
    area = np.linalg.norm(0.5 * np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0]), axis=1)
    cluster_area = _bincount(cluster, weights=area, minlength=patches.count - fc.first_cluster)
    largest = patches.triangle[fc.first_cluster :]
    cluster_rho, cluster_emission = _cluster_materials(scene, tris, cluster, area, cluster_area, largest)
    rho, emission = np.zeros((patches.count, 3)), np.zeros((patches.count, 3))
    rho[plain], emission[plain] = plain_rho, plain_emission
    rho[fc.first_cluster :], emission[fc.first_cluster :] = cluster_rho, cluster_emission
    return rho, emission


def _cluster_materials(scene, tris, cluster, area, cluster_area, largest):
    """(K, 3) rho and emission per cluster: its faces' (equal by construction), or a bound texture's area mean."""
    face = scene.triangle_face[largest]
    rho, emission = scene.face_rho[face].copy(), scene.face_emission[face].copy()
    if not scene.textures:
        return rho, emission
    textured = np.isin(scene.triangle_face[tris], np.concatenate([faces for _, faces, _ in scene.textures]))
    member_rho, member_emission = _member_materials(scene, tris[textured])
    k = cluster[textured]
    for target, values in ((rho, member_rho), (emission, member_emission)):
        mean = np.stack(
            [_bincount(k, weights=area[textured] * values[:, c], minlength=len(rho)) for c in range(3)], axis=1
        )
        has = unique_ints(k)
        target[has] = mean[has] / cluster_area[has, None]
    return rho, emission


def _member_materials(scene, tris):
    """((m, 3) rho, (m, 3) emission) of the scene triangles ``tris``, each as a patch of its own (its face's,
    or its texture's mean over it: materials.patch_materials). One scene's, kept per triangle as asked for:
    the pilots and the bake ask again for most of the same members, and the texture lookups are the cost."""
    from .materials import patch_materials

    cached = _recall(_last_member_materials, scene)
    if cached is None:
        count = len(scene.triangles)
        cached = _remember(
            _last_member_materials, scene, (np.zeros(count, dtype=bool), np.zeros((count, 3)), np.zeros((count, 3)))
        )
    done, rho, emission = cached
    todo = unique_ints(tris[~done[tris]])
    if len(todo):
        members = Patches(
            np.zeros((0, 3)),
            np.zeros((0, 3), np.int64),
            scene.triangle_face[todo],
            np.zeros(len(todo)),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
            0.0,
            np.zeros(0, np.uint32),
            triangle=todo,
            bary=np.tile(np.eye(3), (len(todo), 1, 1)),
        )
        rho[todo], emission[todo] = patch_materials(scene, members)
        done[todo] = True
    return rho[tris], emission[tris]


_last_member_materials: dict = {}  # per scene triangle, its rho and emission as a member (textures' means)


def plain_patches(patches: Patches) -> np.ndarray:
    """Indices of the patches that are not clusters."""
    if patches.clusters is None:
        return np.arange(patches.count)
    return np.flatnonzero(np.diff(patches.clusters.member_start) == 0)


def cluster_twins(patches: Patches) -> np.ndarray:
    """(K,) the back twin of each cluster (cluster numbers: patch - first_cluster), -1 where it has none:
    a front of a doubleSided cluster names its twin, the twin its front (patches.twin)."""
    fc = patches.clusters
    twin = (
        patches.twin[fc.first_cluster :] if patches.twin is not None else np.full(patches.count - fc.first_cluster, -1)
    )
    return np.where(twin >= 0, twin - fc.first_cluster, -1)


def source_values(
    scene: Scene,
    patches: Patches,
    values: np.ndarray,
    cone_deg: float = CONE_DEG,
    face_channels=slice(None),
    point_channels=slice(None),
    sides=False,
    crease_angle_deg: float = 30.0,
):
    """Values (n, c) per patch carried onto the clustered source faces and points (see the module doc).

    Returns ((F, c_f) face values of the channels ``face_channels``, (P, c_p) point values of the channels
    ``point_channels``, (P,) weight of each point's value: the area of the clustered triangles around it,
    0 where it has none). Channels are independent: asking for fewer changes none of the values.

    A doubleSided cluster's back twin has its own L (the front's centroid, its own value, its gradient from
    the twins of the front's neighbours): a face or point reads the mean of its two sides, as the area-weighted
    mean over a doubleSided face's patches, both sides, is its value elsewhere (warprad.interpolate). With
    ``sides``, also ((2, F, c_f), (2, P, c_p)): each side's values, front then back (both the one value on
    single-sided faces and their points).
    """
    fc = patches.clusters
    first = fc.first_cluster
    cluster_of_face = fc.face_patch - first
    faces = np.flatnonzero(fc.face_patch >= 0)
    n_clusters = patches.count - first
    twin = cluster_twins(patches)
    n_fronts = int(np.count_nonzero((twin < 0) | (twin > np.arange(n_clusters))))  # twins follow all the fronts
    has_twin = np.flatnonzero(twin[:n_fronts] >= 0)
    tri = np.flatnonzero(fc.face_patch[scene.triangle_face] >= 0)
    g = _clustered_face_geometry(scene, tri)
    k_face = cluster_of_face[faces]
    area = g.area[faces]
    cluster_area = _bincount(k_face, weights=area, minlength=n_clusters)
    centre = np.stack(
        [_bincount(k_face, weights=area * g.centroid[faces, c], minlength=n_clusters) for c in range(3)], axis=1
    )
    centre[twin[has_twin]] = centre[has_twin]
    cluster_area[twin[has_twin]] = cluster_area[has_twin]
    centre /= np.maximum(cluster_area, 1e-300)[:, None]
    b = np.asarray(values, dtype=np.float64)[first:]
    normal = patches.normal[first:]
    # Neighbouring clusters of one material, normals within the cone: both directions; and the same
    # between their back twins.
    ka, kb = cluster_of_face[fc.face_pairs[:, 0]], cluster_of_face[fc.face_pairs[:, 1]]
    a_face, b_face = fc.face_pairs[:, 0], fc.face_pairs[:, 1]
    same = (
        np.all(scene.face_rho[a_face] == scene.face_rho[b_face], axis=1)
        & np.all(scene.face_emission[a_face] == scene.face_emission[b_face], axis=1)
        & ((normal[ka] * normal[kb]).sum(axis=1) >= math.cos(math.radians(cone_deg)))
    )
    ka, kb = ka[same], kb[same]
    if len(has_twin):
        backs = (twin[ka] >= 0) & (twin[kb] >= 0)
        ka, kb = np.concatenate([ka, twin[ka[backs]]]), np.concatenate([kb, twin[kb[backs]]])
    key = unique_ints(np.concatenate([ka * n_clusters + kb, kb * n_clusters + ka]))
    links = np.stack([key // n_clusters, key % n_clusters], axis=1)
    gradient = _gradients(links, centre, normal, b, n_clusters)
    low, high = _neighbour_range(links, b)
    tri_cluster = cluster_of_face[scene.triangle_face[tri]]
    by_cluster = np.argsort(tri_cluster, kind="stable")  # corners grouped by cluster
    tri, tri_area, tri_cluster = tri[by_cluster], g.triangle_area[by_cluster], tri_cluster[by_cluster]
    del by_cluster
    g.triangle_area = None  # this call's own copy (or array): the reordered tri_area replaces it
    # L depends on the corner only through its (cluster, point): evaluated once per distinct pair. A back
    # twin's pairs are its front's, with the twin's cluster: indexed through the fronts' (no second set of
    # per-corner arrays).
    point_count = len(scene.points)
    # Points by position: a mesh's faces need not share points, and what L reads at a corner is read at every
    # smooth copy of the point there (Scene.smooth_point_copies: gathered on the lowest, given to all at the end).
    canon = scene.smooth_point_copies(crease_angle_deg)
    corner_point = scene.triangles[tri].reshape(-1) if canon is None else canon[scene.triangles[tri].reshape(-1)]
    pair, corner_pair = _distinct_pairs(tri_cluster, corner_point, point_count)
    triangle_count = len(tri)
    del tri, tri_cluster
    # The per-corner index arrays are held to the end: int32 where the indices fit halves them.
    if point_count < 1 << 31:
        corner_point = corner_point.astype(np.int32)
    if len(pair) < 1 << 31:
        corner_pair = corner_pair.astype(np.int32)
    pair_k, pair_point = pair // point_count, pair % point_count
    twin_pairs = np.flatnonzero(twin[pair_k] >= 0) if len(has_twin) else np.zeros(0, dtype=np.int64)
    twin_pair_k, twin_pair_point = twin[pair_k[twin_pairs]], pair_point[twin_pairs]
    # Barth-Jespersen: L within the neighbours' range at every member corner. A corner stepping up by s > 0
    # leaves room (high - b) / s, which is smallest at the largest s (division rounds monotonically), so each
    # cluster's limiter needs only its largest step up and down. Values and steps are channel-major, (c, n):
    # a channel's work runs over contiguous rows.
    rise, fall = np.zeros(b.shape[::-1]), np.zeros(b.shape[::-1])
    for side_k, side_point in ((pair_k, pair_point), (twin_pair_k, twin_pair_point)):
        for part in _chunks(len(side_k)):
            k = side_k[part]
            step = _linear_step(scene.points[side_point[part]], centre, gradient, k)
            starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
            # fmax, fmin: a NaN step (no room to judge) is passed over, as the comparisons s > 0 and s < 0 pass it
            _combine_columns(np.fmax, rise, k[starts], np.fmax.reduceat(step, starts, axis=1))
            _combine_columns(np.fmin, fall, k[starts], np.fmin.reduceat(step, starts, axis=1))
    b = np.ascontiguousarray(b.T)
    limiter = np.ones_like(b)
    for bound, largest in ((high.T, rise), (low.T, fall)):
        room = np.full_like(b, np.inf)
        np.divide(bound - b, largest, out=room, where=largest != 0)
        np.minimum(limiter, np.clip(room, 0.0, 1.0), out=limiter)
    gradient *= limiter.T[:, None, :]
    b_face, gradient_face = b[face_channels], gradient[:, :, face_channels]
    face_out = np.zeros((b_face.shape[0], scene.face_count))
    for part in _chunks(len(faces)):  # in chunks: the (c, faces) temporaries stay tens of MB
        k = k_face[part]
        face_out[:, faces[part]] = b_face.take(k, axis=1) + _linear_step(
            g.centroid[faces[part]], centre, gradient_face, k
        )
    face_back = None
    if len(has_twin):  # the back side's L at the centroid of each doubleSided clustered face
        two = faces[twin[k_face] >= 0]
        face_back = face_out.copy()
        for part in _chunks(len(two)):
            k = twin[cluster_of_face[two[part]]]
            face_back[:, two[part]] = b_face.take(k, axis=1) + _linear_step(
                g.centroid[two[part]], centre, gradient_face, k
            )
    # Points: area-weighted mean over the clustered triangles around each of their cluster's L.
    b_point, gradient_point = b[point_channels], gradient[:, :, point_channels]

    def values_at(side_k, side_point):
        out = np.zeros((b_point.shape[0], len(side_k)))
        for part in _chunks(len(side_k)):
            k = side_k[part]
            out[:, part] = b_point.take(k, axis=1) + _linear_step(
                scene.points[side_point[part]], centre, gradient_point, k
            )
        return out

    def point_sums(pair_value, index_of_pair=None):
        """Per point: the clustered triangles' area around it and its (c, P) sum of area x their L there; with
        ``index_of_pair`` ((pairs,) column of each pair in ``pair_value``, -1: none) over those corners only."""
        weight = np.zeros(point_count)
        total = np.zeros((b_point.shape[0], point_count))
        for part in _chunks(triangle_count):
            corners = slice(3 * part.start, 3 * part.stop)
            index, point = corner_pair[corners], corner_point[corners].astype(np.intp)  # np.bincount's own type
            corner_area = np.repeat(tri_area[part], 3)
            if index_of_pair is not None:
                index = index_of_pair[index]
                keep = index >= 0
                index, point, corner_area = index[keep], point[keep], corner_area[keep]
            weight += _bincount(point, weights=corner_area, minlength=point_count)
            for c, channel in enumerate(pair_value):
                at_point = channel.take(index)
                at_point *= corner_area
                total[c] += _bincount(point, weights=at_point, minlength=point_count)
        return weight, total

    weight, point_out = point_sums(values_at(pair_k, pair_point))
    point_front = point_back = None
    if len(twin_pairs):
        index_of_pair = np.full(len(pair), -1, dtype=np.int64)
        index_of_pair[twin_pairs] = np.arange(len(twin_pairs))
        back_weight, back_total = point_sums(values_at(twin_pair_k, twin_pair_point), index_of_pair)
        del index_of_pair
        if sides:
            point_front = point_out / np.maximum(weight, 1e-300)
            point_back = np.where(back_weight > 0, back_total / np.maximum(back_weight, 1e-300), point_front)
        weight += back_weight
        point_out += back_total
        del back_weight, back_total
    point_out /= np.maximum(weight, 1e-300)
    if canon is not None:
        point_out, weight = point_out[:, canon], weight[canon]
        if point_front is not None:
            point_front, point_back = point_front[:, canon], point_back[:, canon]
    if face_back is not None:
        if sides:
            face_front = face_out.copy()
        face_out = 0.5 * (face_out + face_back)
    face_out, point_out = (np.ascontiguousarray(np.maximum(v, 0.0, out=v).T) for v in (face_out, point_out))
    out = face_out, point_out, weight
    if not sides:
        return out
    if face_back is None:
        return (*out, (np.stack([face_out, face_out]), np.stack([point_out, point_out])))
    face_sides, point_sides = (
        np.ascontiguousarray(np.maximum(np.stack(both), 0.0).transpose(0, 2, 1))
        for both in ((face_front, face_back), (point_front, point_back))
    )
    return (*out, (face_sides, point_sides))


def _distinct_pairs(triangle_cluster, corner_point, point_count):
    """(sorted distinct keys cluster x point_count + point, (3T,) index of each corner's key among them):
    ``unique_ints(key, inverse=True)`` with the key built in place and each corner-sized temporary freed
    as soon as it is used, so at most four of them are alive at once."""
    key = np.repeat(triangle_cluster, 3)
    key *= point_count
    key += corner_point
    order = np.argsort(key, kind="stable")  # the keys come in runs of one cluster, which a merge sort keeps
    ordered = key[order]
    del key
    new = np.empty(len(ordered), dtype=bool)
    new[:1] = True
    np.not_equal(ordered[1:], ordered[:-1], out=new[1:])
    distinct = ordered[new]
    rank = np.cumsum(new, out=ordered)  # the sorted keys are no longer needed: their buffer takes the ranks
    del new
    rank -= 1
    index = np.empty(len(order), dtype=np.int64)
    index[order] = rank
    return distinct, index


def _clustered_face_geometry(scene: Scene, tri) -> _FaceGeometry:
    """The scene's face geometry (``_scene_geometry``) with ``triangle_area`` the areas of the triangles ``tri``
    (whole faces: a face's values are its own triangles'), a copy of this call's own."""
    geometry = _scene_geometry(scene)[0]
    return replace(geometry, triangle_area=geometry.triangle_area[tri])


def _chunks(count, start=0, size=1 << 18):
    """Slices of ``size`` rows of ``start .. start + count``: per-corner temporaries stay tens of MB however
    large the mesh."""
    return [slice(lo, min(lo + size, start + count)) for lo in range(start, start + count, size)]


def _linear_step(x, centre, gradient, k):
    """(c, len(x)) g_k . (x - c_k), channel-major, one coordinate at a time (no (3, c, len(x)) temporary)."""
    out = np.zeros((gradient.shape[2], len(x)))
    for axis in range(3):
        term = np.ascontiguousarray(gradient[:, axis].T).take(k, axis=1)
        term *= x[:, axis] - centre[:, axis].take(k)
        out += term
    return out


def _combine_columns(ufunc, target, columns, values):
    """``ufunc.at(target, (slice(None), columns), values)`` for a C-contiguous (c, K) ``target``, through one
    ufunc.at on its flat view (1-D ufunc.at is the fast one)."""
    c, width = target.shape
    flat = (np.arange(c)[:, None] * width + columns).reshape(-1)
    ufunc.at(target.reshape(-1), flat, values.reshape(-1))


def _sum_rows(index, values, count):
    """(count, ...) the rows of ``values`` summed by ``index``, each sum in the rows' order from 0 (np.add.at
    into zeros, bit for bit), as one np.bincount over the flattened entries."""
    width = math.prod(values.shape[1:])
    flat = (np.asarray(index, dtype=np.int64)[:, None] * width + np.arange(width)).reshape(-1)
    return _bincount(flat, weights=values.reshape(-1), minlength=count * width).reshape(count, *values.shape[1:])


def _neighbour_range(links, b):
    """(K, c) lowest and highest value over each cluster and its linked clusters (``links`` sorted by their
    first column, as unique_ints leaves them)."""
    low, high = b.copy(), b.copy()
    if len(links):
        starts = np.flatnonzero(np.r_[True, links[1:, 0] != links[:-1, 0]])
        at, linked = links[starts, 0], b[links[:, 1]]
        low[at] = np.minimum(low[at], np.minimum.reduceat(linked, starts, axis=0))
        high[at] = np.maximum(high[at], np.maximum.reduceat(linked, starts, axis=0))
    return low, high


def _gradients(links, centre, normal, b, n_clusters):
    """(K, 3, c) least-squares gradients in each cluster's plane from its linked clusters' values."""
    d = centre[links[:, 1]] - centre[links[:, 0]]
    n = normal[links[:, 0]]
    d -= n * (d * n).sum(axis=1, keepdims=True)
    moment = _sum_rows(links[:, 0], d[:, :, None] * d[:, None, :], n_clusters)
    rhs = _sum_rows(links[:, 0], d[:, :, None] * (b[links[:, 1]] - b[links[:, 0]])[:, None, :], n_clusters)
    scale = np.trace(moment, axis1=1, axis2=2)[:, None, None]
    # The normal direction and a direction with one neighbour only get no slope (Tikhonov, 1e-3 of the trace).
    moment += scale * normal[:, :, None] * normal[:, None, :] + (1e-3 * scale + 1e-300) * np.eye(3)[None]
    return np.linalg.solve(moment, rhs)


def faces_to_refine(
    scene: Scene, patches: Patches, patch_b, patch_emission, level: float, threshold: float
) -> np.ndarray:
    """(F,) bool: warprad.refine's rule on a clustered bake. A cluster is steep where its value differs
    by more than threshold x level from a neighbouring cluster's (sharing an edge) or from a patch of its
    side with a vertex on one of its source points (welded positions); the plain patches keep
    refine.faces_to_refine. A doubleSided face is refined where either side's cluster is steep (its back
    twin against the twins of its front's neighbours)."""
    from dataclasses import replace

    from .refine import faces_to_refine as plain_faces_to_refine

    plain = plain_patches(patches)
    subset = replace(patches, corners=patches.corners[plain], face=patches.face[plain], clusters=None)
    refine = plain_faces_to_refine(subset, patch_b[plain], patch_emission[plain], level, threshold, scene.face_count)
    fc = patches.clusters
    value = np.where(
        np.any(patch_emission > 0, axis=1), np.nan, np.asarray(patch_b).max(axis=1)
    )  # emitters: no gradient
    steep = np.zeros(patches.count, dtype=bool)
    twin = patches.twin if patches.twin is not None else np.full(patches.count, -1)
    back = (twin >= 0) & (twin < np.arange(patches.count))  # the back side of a doubleSided patch or cluster
    a, b = fc.face_patch[fc.face_pairs[:, 0]], fc.face_patch[fc.face_pairs[:, 1]]
    if back.any():  # the back twins of neighbouring doubleSided clusters are neighbours too
        both = (twin[a] >= 0) & (twin[b] >= 0)
        a, b = np.concatenate([a, twin[a[both]]]), np.concatenate([b, twin[b[both]]])
    jump = np.abs(value[a] - value[b]) > threshold * level  # NaN (an emitter) compares False
    steep[a[jump]] = steep[b[jump]] = True
    # Against the plain patches, through the points they share (welded: a mesh's faces need not share
    # their points), on the same side (a front is not compared with the back of the sheet it lies on).
    welded = scene.welded_point_ids()
    sides, point_count = (2 if back.any() else 1), int(welded.max(initial=-1)) + 1
    lowest, highest = np.full((sides, point_count), np.inf), np.full((sides, point_count), -np.inf)
    corner_point = patches.vertex_source_point[patches.corners[plain]].reshape(-1)
    corner_side = np.repeat(back[plain], 3).astype(np.int64)
    corner_value = np.repeat(value[plain], 3)
    on = (corner_point >= 0) & np.isfinite(corner_value)
    corner_point = welded[corner_point[on]]
    np.minimum.at(lowest, (corner_side[on], corner_point), corner_value[on])
    np.maximum.at(highest, (corner_side[on], corner_point), corner_value[on])
    # Only members with a corner on a point some plain patch touches can differ from one.
    touched = np.isfinite(lowest).any(axis=0)[np.maximum(welded, 0)] & (welded >= 0)  # per scene point
    rows = np.flatnonzero(touched[scene.triangles].any(axis=1)[fc.member_source_triangle])
    owner = np.repeat(np.arange(patches.count), np.diff(fc.member_start))[rows]
    member_points = welded[scene.triangles[fc.member_source_triangle[rows]]]  # (M', 3)
    member_side = back[owner].astype(np.int64)[:, None]
    member_value = value[owner][:, None]
    far = np.isfinite(member_value) & (
        np.maximum(
            highest[member_side, member_points] - member_value, member_value - lowest[member_side, member_points]
        )
        > threshold * level
    )
    steep[owner[far.any(axis=1)]] = True
    clustered = np.flatnonzero(fc.face_patch >= 0)
    front = fc.face_patch[clustered]
    refine[clustered] |= steep[front] | ((twin[front] >= 0) & steep[np.maximum(twin[front], 0)])
    return refine


def patch_face_shares(scene: Scene, patches: Patches):
    """(n, F) scipy CSR: the fraction of each patch's area lying on each source face (1 on its face for a
    plain patch; a cluster's faces' areas over its area), for face-level sums of patch quantities."""
    fc = patches.clusters
    plain = plain_patches(patches)
    faces = np.flatnonzero(fc.face_patch >= 0)
    tri = np.flatnonzero(fc.face_patch[scene.triangle_face] >= 0)
    face_area = _bincount(
        scene.triangle_face[tri],
        weights=_scene_triangle_areas(scene)[tri],
        minlength=scene.face_count,
    )
    owner = fc.face_patch[faces]
    twin = patches.twin[owner] if patches.twin is not None else np.full(len(owner), -1)
    two = twin >= 0  # a doubleSided face's back twin covers it too
    rows = np.concatenate([plain, owner, twin[two]])
    cols = np.concatenate([patches.face[plain], faces, faces[two]])
    share = face_area[faces] / np.maximum(patches.area[owner], 1e-300)
    share = np.concatenate([np.ones(len(plain)), share, share[two]])
    return scipy.sparse.csr_matrix((share, (rows, cols)), shape=(patches.count, scene.face_count))


@dataclass
class RefinedElements:
    """What ``--refined-mesh`` writes: the plain patches, and each cluster as its member source triangles."""

    vertices: np.ndarray  # (V, 3) world positions
    corners: np.ndarray  # (m, 3) into vertices
    face: np.ndarray  # (m,) source face
    radiosity: np.ndarray  # (m, 3): a plain patch's B; a member triangle its face's value (source_values)
    noise: np.ndarray | None  # (m, 3) standard error: the patch's, or its cluster's
    vertex_values: np.ndarray  # (V, 3): the welded patch vertices' values, then the scene points'
    triangle: np.ndarray  # (m,) scene triangle, for UVs and normals (corner_attribute)
    bary: np.ndarray  # (m, 3, 3) corner weights on that triangle


def refined_elements(result) -> RefinedElements:
    """``result``: a BakeResult whose patches have clusters. A doubleSided cluster's back twin is written as
    its members reversed, on a second copy of the scene points, with the back side's values
    (``result.side_values``), as a plain doubleSided patch's twin is written with its own."""
    p, scene = result.patches, result.scene
    fc = p.clusters
    plain = plain_patches(p)
    tri = fc.member_source_triangle
    owner = np.repeat(np.arange(p.count), np.diff(fc.member_start))
    member_face = scene.triangle_face[tri]
    noise = (
        None if result.patch_noise is None else np.concatenate([result.patch_noise[plain], result.patch_noise[owner]])
    )
    member_corners = scene.triangles[tri]
    member_bary = np.tile(np.eye(3), (len(tri), 1, 1))
    vertices, vertex_values = [p.vertices, scene.points], [result.vertex_radiosity, result.point_radiosity]
    member_values = result.face_radiosity[member_face]
    if result.side_values is not None:
        face_sides, point_sides = result.side_values
        twin = p.twin[owner]
        back = (twin >= 0) & (twin < owner)
        member_values = np.where(back[:, None], face_sides[1][member_face], face_sides[0][member_face])
        member_corners = np.where(back[:, None], member_corners[:, ::-1] + len(scene.points), member_corners)
        member_bary[back] = member_bary[back][:, ::-1]
        vertices.append(scene.points)
        vertex_values = [result.vertex_radiosity, point_sides[0], point_sides[1]]
    return RefinedElements(
        np.concatenate(vertices),
        np.concatenate([p.corners[plain], len(p.vertices) + member_corners]),
        np.concatenate([p.face[plain], member_face]),
        np.concatenate([result.patch_radiosity[plain], member_values]),
        noise,
        np.concatenate(vertex_values),
        np.concatenate([p.triangle[plain], tri]),
        np.concatenate([p.bary[plain], member_bary]),
    )
