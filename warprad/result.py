"""What a bake returns: the scene, its patches, form factors and solution, and their exports.

Radiosity arrays are RGB outgoing radiance, in the units of ``emissiveColor``.
"""

from dataclasses import dataclass, field

import numpy as np

from .errors import WarpradError
from .files import write_atomic
from .patches import Patches
from .raytrace import RayScene
from .scene import Scene
from .settings import BakeSettings
from .solver import SolveResult
from .sparse import FormFactors


@dataclass
class BakeResult:
    """Everything a bake produced. Radiosity arrays are RGB outgoing radiance."""

    scene: Scene
    patches: Patches
    form_factors: FormFactors
    solve: SolveResult
    settings: BakeSettings
    patch_radiosity: np.ndarray  # (n, 3)
    face_radiosity: np.ndarray  # (F, 3)
    vertex_radiosity: np.ndarray  # (V, 3) on the welded patch vertices
    point_radiosity: np.ndarray  # (P, 3) on the scene's source points
    display_scale: float  # displayColor = clip(radiosity * display_scale, 0, 1)
    ray_scene: RayScene
    external_incident: np.ndarray | None = None  # (n, 3) radiance arriving from the dome and suns
    # Sampling noise (warprad.noise): standard error of each patch's and face's radiosity from
    # its own rays, radiance; an upper estimate for the default Sobol rays.
    patch_noise: np.ndarray | None = None  # (n, 3)
    face_noise: np.ndarray | None = None  # (F, 3)
    patch_rho: np.ndarray | None = None  # (n, 3) reflectance per patch (textures averaged)
    patch_emission: np.ndarray | None = None  # (n, 3) emitted radiance per patch
    timings_s: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    # Where doubleSided faces cluster (warprad.clusters): ((2, F, 3) face values, (2, P, 3) point values),
    # front side then back (a doubleSided face's face_radiosity and point_radiosity are the mean of its two
    # sides; a single-sided face has its one value on both); for the preview and --refined-mesh, which
    # show each side. None elsewhere.
    side_values: tuple | None = None

    def write(self, output_path, preview_path=None, refined_mesh=False, resolution=512, form_factors_path=None) -> dict:
        """Write the USD layer (and the PNG preview, and the form factors as by :meth:`export_form_factors`):
        all of them, each whole, or none (warprad.files). Returns the seconds spent rendering the
        preview and writing (``preview``, ``write``)."""
        from .usd_out import write_outputs

        return write_outputs(self, output_path, preview_path, refined_mesh, resolution, form_factors_path)

    def face_form_factors(self):
        """Face-to-face view factors F_IJ = sum_{i in I} A_i F_ij / A_I as a scipy CSR matrix.

        Faces are numbered as in the scene (``scene.meshes`` gives each mesh's
        range); rows of emitter-only UsdLux lights are included. Areas are the
        visible ones (parts buried under other geometry left out).
        """
        import scipy.sparse

        self._require_traced()
        ff, p = self.form_factors, self.patches
        if p.clusters is not None:  # a cluster's row and column spread over its faces by area (warprad.clusters)
            return self._clustered_face_form_factors()
        rows = ff.row_index()
        n = self.scene.face_count
        visible = visible_area(p, ff)
        flow = scipy.sparse.coo_matrix(
            (visible[rows] * ff.values, (p.face[rows], p.face[ff.indices])), shape=(n, n)
        ).tocsr()
        area = np.bincount(p.face, weights=visible, minlength=n)
        return scipy.sparse.diags(np.divide(1.0, area, out=np.zeros(n), where=area > 0)) @ flow

    def _clustered_face_form_factors(self):
        """F_IJ = sum_ij A_iI F_ij S_jJ / A_I, S_jJ the share of patch j's area on face J, A_iI = S_iI x visible A_i."""
        import scipy.sparse

        from .clusters import patch_face_shares

        shares = patch_face_shares(self.scene, self.patches)
        visible = visible_area(self.patches, self.form_factors)
        weighted = shares.T @ scipy.sparse.diags(visible)  # (F, n): A_iI
        flow = weighted @ self.form_factors.to_scipy().astype(np.float64) @ shares
        area = np.asarray(weighted.sum(axis=1)).reshape(-1)
        return scipy.sparse.diags(np.divide(1.0, area, out=np.zeros(len(area)), where=area > 0)) @ flow.tocsr()

    def _require_traced(self):
        if self.patches.count == 0 and self.scene.face_count > 0:
            raise WarpradError(
                self.scene.source_path,
                "nothing emits, so no form factors were traced; bake with trace_without_light=True for view factors",
            )

    def export_form_factors(self, path):
        """Write the patch form factors (CSR), patch areas and the patch -> face map as .npz.

        Arrays: ``indptr``, ``indices``, ``values`` (F_ij, dimensionless, row i
        = fraction of patch i's emitted power reaching j), ``patch_area``
        (stage units^2), ``patch_face`` (global face index), ``mesh_paths`` and
        ``mesh_first_face`` (face ranges per mesh), ``escaped``, ``blocked`` and
        ``covered`` (buried fraction; rows are per visible area) per patch, and
        ``meters_per_unit``. With clusters (warprad.clusters) also ``face_patch``: the patch of each
        clustered face, -1 elsewhere (a cluster's ``patch_face`` is its largest member's). Written whole or not at all.
        """
        self._require_traced()
        npz = self.form_factors_npz()
        write_atomic(path, lambda f: f.write(npz), "form factors")

    def form_factors_npz(self) -> bytes:
        """The bytes :meth:`export_form_factors` writes."""
        import io

        ff, p = self.form_factors, self.patches
        arrays = {
            "indptr": ff.indptr,
            "indices": ff.indices,
            "values": ff.values,
            "patch_area": p.area,
            "patch_face": p.face,
            "mesh_paths": np.array([m.prim_path for m in self.scene.meshes]),
            "mesh_first_face": np.array([m.first_face for m in self.scene.meshes]),
            "escaped": ff.escaped,
            "blocked": ff.blocked,
            "covered": ff.covered,
            "meters_per_unit": np.float64(self.scene.meters_per_unit),
        }
        if p.clusters is not None:
            arrays["face_patch"] = p.clusters.face_patch
        buffer = io.BytesIO()
        np.savez_compressed(buffer, **arrays)
        return buffer.getvalue()


def visible_area(patches: Patches, ff: FormFactors) -> np.ndarray:
    """Patch areas less what lies buried under other geometry (stage units^2)."""
    return patches.area * (1.0 - ff.covered) if ff.covered is not None else patches.area
