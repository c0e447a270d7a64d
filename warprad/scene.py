"""Plain scene data that the USD reader produces and every later stage reads.

Conventions: positions are world-space stage units (float64); a face is one
polygon of a source ``UsdGeom.Mesh``; reflectance ``rho`` is the Lambertian
albedo per RGB channel in [0, 1); ``emission`` is the outgoing radiance the
face emits (the units of UsdPreviewSurface ``emissiveColor``).
"""

import weakref
from dataclasses import dataclass, field

import numpy as np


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
    # bounds() with weak references to the points and triangles arrays it was measured on (a dead reference
    # matches no array): not an init field, so a dataclasses.replace copy starts without it.
    _bounds: tuple | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def face_count(self) -> int:
        return int(self.face_rho.shape[0])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the points the triangles use, computed once per ``points`` and ``triangles`` array (a new
        array of either, assigned or through dataclasses.replace, is measured anew; neither is changed in place)."""
        cached = self._bounds
        if cached is None or cached[0]() is not self.points or cached[1]() is not self.triangles:
            used = np.zeros(len(self.points), dtype=bool)
            used[self.triangles] = True
            points = self.points if used.all() else self.points[used]  # no copy where every point is used
            lo, hi = points.min(axis=0), points.max(axis=0)
            cached = self._bounds = (weakref.ref(self.points), weakref.ref(self.triangles), lo, hi)
        return cached[2].copy(), cached[3].copy()

    def diagonal(self) -> float:
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))
