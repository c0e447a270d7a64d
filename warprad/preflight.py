"""Checks that fail a bake early: before any allocation that scales with the stage or the settings.

Memory: a bake is refused when its estimate exceeds the budget (``BakeSettings.max_memory_gb``,
default 80 % of the machine's available memory). The estimate is a linear model in bytes,

- reading: ``READ_BYTES_PER_TRIANGLE`` x triangles (points included, as a welded mesh has
  about one point per two triangles), the triangles counted from ``faceVertexCounts`` alone
  (sum of max(count - 2, 0)) before the points and indices are read; the stage is refused
  then if reading plus a bake of one patch per triangle (the fewest there can be) would
  not fit;
- baking: ``BYTES_PER_PATCH`` x patches + ``BYTES_PER_LINK`` x links, the patches counted as
  make_patches grids them (each face's subdivision count k from its longest edge,
  k^2 patches per triangle, twice for doubleSided faces; an upper estimate, as faces meshed
  anew get fewer) and the links bounded by
  patches x min(rays per patch, patches) (a row holds at most one link per ray).

The coefficients are measured peak resident sizes above the interpreter's own, rounded
up (docs/input-errors.md); the model is an upper estimate for the ray estimator, not for
``form_factors="analytic"`` on huge scenes.

Float32 range: the kernels trace rays in float32 on coordinates centred on the scene, so
the scene's size must keep products of three lengths (the ray-triangle determinants, the
form-factor terms) inside float32's normal range. A diagonal d with d^3 above float32's
largest value or below its smallest normal / 16 is refused; within a factor 1e3 of either
limit it is a warning. Each mesh's authored (float32) points resolve positions to one
unit in the last place of their largest coordinate; where that step exceeds an eighth of
the ray offset (``RAY_OFFSET_REL`` x diagonal) the geometry's own rounding is as large as
the gap rays start from, and a warning says so.
"""

import os

import numpy as np

from .errors import WarpradError
from .patches import face_grid_sizes

GB = 1e9
DEFAULT_BUDGET_FRACTION = 0.8
READ_BYTES_PER_TRIANGLE = 1000
BYTES_PER_PATCH = 1500
BYTES_PER_LINK = 12
FLOAT32_MAX = float(np.finfo(np.float32).max)
FLOAT32_MIN_NORMAL = float(np.finfo(np.float32).tiny)
FLOAT32_EPS = float(np.finfo(np.float32).eps)
RANGE_WARNING_MARGIN = 1e3


def available_memory_bytes() -> float | None:
    """MemAvailable from /proc/meminfo, else the physical memory, else None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def memory_budget_bytes(max_memory_gb: float | None) -> float | None:
    """The budget in bytes: the setting, or 80 % of the available memory (None: unknown, no check)."""
    if max_memory_gb is not None:
        return float(max_memory_gb) * GB
    available = available_memory_bytes()
    return None if available is None else DEFAULT_BUDGET_FRACTION * available


def check_memory(source, what: str, needed_bytes: float, budget_bytes: float | None, hint: str):
    if budget_bytes is not None and needed_bytes > budget_bytes:
        raise WarpradError(
            source,
            f"{what} would need about {needed_bytes / GB:.3g} GB of memory, over the "
            f"{budget_bytes / GB:.3g} GB budget (--max-memory); {hint}",
        )


def read_bytes(triangles: int) -> float:
    return READ_BYTES_PER_TRIANGLE * float(triangles)


def bake_bytes(patches: float, rays_per_patch: int) -> float:
    return BYTES_PER_PATCH * patches + BYTES_PER_LINK * patches * min(float(rays_per_patch), patches)


def patch_count(scene, patch_size: float, refinement=None, face_cluster=None) -> float:
    """An upper estimate of the patches make_patches cuts at ``patch_size``: each triangle's k^2 grid
    (faces warprad.polygons meshes anew get fewer). A float: it may exceed int64 for absurd sizes.
    ``face_cluster``: (F,) cluster of each face or -1 (warprad.clusters): a cluster is one patch, a
    doubleSided one two (its back twin)."""
    # Only the triangles outside clusters are cut into grids: the others' edges are never read.
    corners, tri_face = scene.triangles, scene.triangle_face
    if face_cluster is not None:
        outside = np.flatnonzero(face_cluster[tri_face] < 0)
        corners, tri_face = corners[outside], tri_face[outside]
    k = face_grid_sizes(scene.points[corners], tri_face, scene.face_count, patch_size)
    if refinement is not None:
        k = k * np.asarray(refinement, dtype=np.float64)
    per_triangle = k[tri_face] ** 2
    if scene.face_double_sided is not None:
        per_triangle = per_triangle * np.where(scene.face_double_sided[tri_face], 2.0, 1.0)
    if face_cluster is None:
        return float(per_triangle.sum())
    clusters = float(np.max(face_cluster, initial=-1) + 1)
    if scene.face_double_sided is not None:
        clusters += len(np.unique(face_cluster[(face_cluster >= 0) & scene.face_double_sided]))
    return float(per_triangle.sum()) + clusters


def check_stage_memory(source, triangles: int, rays_per_patch: int, budget_bytes: float | None, clustered=False):
    """Refuse, before reading it, a stage whose triangles alone (one patch each at least) would not fit.

    ``clustered``: small faces may share patches (warprad.clusters), so only reading them is counted here.
    """
    needed = read_bytes(triangles) + (0.0 if clustered else bake_bytes(float(triangles), rays_per_patch))
    check_memory(
        source,
        f"{triangles} triangles"
        + ("" if clustered else f" (one patch each at least, {rays_per_patch} rays per patch)"),
        needed,
        budget_bytes,
        "bake a part of the stage (a smaller asset, a variant, a purpose) or use fewer --rays-per-patch",
    )


def check_bake_memory(
    scene, settings, patch_size: float, budget_bytes: float | None, refinement=None, face_cluster=None
) -> float:
    """Refuse a bake whose patches and links would not fit; returns the estimated patch count."""
    patches = patch_count(scene, patch_size, refinement, face_cluster)
    needed = bake_bytes(patches, settings.rays_per_patch)
    check_memory(
        scene.source_path,
        f"{patches:.3g} patches at patch size {patch_size:.3g} with {settings.rays_per_patch} rays per patch",
        needed,
        budget_bytes,
        "use a larger --patch-size or --patch-size-rel, or fewer --rays-per-patch",
    )
    return patches


def check_float32_range(scene, ray_offset_rel: float):
    """Refuse a scene too large or too small for the float32 kernels; warn near the limits and where the
    authored points' float32 rounding reaches the ray offset."""
    diagonal = scene.diagonal()
    cube = diagonal**3
    if cube > FLOAT32_MAX or cube < FLOAT32_MIN_NORMAL / 16:
        raise WarpradError(
            scene.source_path,
            f"the scene's size ({diagonal:.3g} stage units across) is outside what "
            f"float32 ray tracing can resolve ({_size_limits()}); rescale the stage "
            "(metersPerUnit) or a transform above the meshes",
        )
    if cube > FLOAT32_MAX / RANGE_WARNING_MARGIN or cube < FLOAT32_MIN_NORMAL * RANGE_WARNING_MARGIN / 16:
        scene.warnings.append(
            f"the scene's size ({diagonal:.3g} stage units across) is near the limits of float32 "
            f"ray tracing ({_size_limits()}); results may lose precision"
        )
    ray_offset = ray_offset_rel * diagonal
    for mesh in scene.meshes:
        step = mesh.authored_coordinate_max * FLOAT32_EPS
        if step > ray_offset / 8:
            scene.warnings.append(
                f"{mesh.prim_path}: points authored at up to {mesh.authored_coordinate_max:.3g} from their origin are "
                f"rounded to {step:.2g} in float32, {step / ray_offset:.2g} x the ray offset ({ray_offset:.2g}); "
                "move the offset into a transform (xformOp:translate) to keep the geometry's precision"
            )


def _size_limits() -> str:
    return f"{(FLOAT32_MIN_NORMAL / 16) ** (1 / 3):.2g} to {FLOAT32_MAX ** (1 / 3):.2g} across"


def triangle_count(meshes) -> int:
    """Triangles of ``(UsdGeom.Mesh, time code, copies)``, from faceVertexCounts alone (points and indices unread)."""
    triangles = 0
    for mesh, time_code, copies in meshes:
        counts = mesh.GetFaceVertexCountsAttr().Get(time_code)
        if counts is not None and len(counts):
            triangles += copies * int(np.maximum(np.asarray(counts, dtype=np.int64) - 2, 0).sum())
    return triangles
