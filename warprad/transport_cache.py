"""Transport cache: keep what the rays found, re-solve when only light and colour change.

B = E + rho (D + H_ext + F B) is linear in the emitters, and what the rays find
is geometry alone: the patch form factors F, the small emitters' direct-light
coefficients per emitter group (warprad.direct: D_i = sum_g C_ig E_g), each
sun's exposure per patch and the sky's escape fraction per patch (warprad.sky:
H_ext is linear in their colour), with the patches (and the refinement) they
were traced on. A cache folder holds one entry per key: a hash of everything
those rays depend on (``key_components``). A bake whose key matches an entry
skips patching, the pilot and every ray, reads the stage's current emission,
lights and reflectance, and runs the same shading a full bake runs
(pipeline.shade_solve and its finish), so it writes the layer a full bake with the
same patches writes.

Two things follow the light rather than the geometry:

- the refinement (the pilot bake's choice of faces to cut finer): a relight
  keeps the entry's. The summary says it was reused and how many faces the same
  test (warprad.refine) flags differently on the new solution than on the old one;
- the small emitters' sampling (each is picked in proportion to its power, area
  x brightest channel, and the MIS weights follow). While each keeps its share,
  the stored samples hold; when the shares move, a full bake would draw other
  samples, so the relight draws them too (``resampled``): the hemisphere rays'
  weights from their stored geometry, the shadow rays cast anew.

A textured dome's light is traced through its map, so the map is in the key.

Entry file (``<key>.wrtc``): MAGIC, an 8-byte little-endian header length, a
JSON header (format version, warprad version, key, the per-component hashes,
each array's dtype, shape, offset and checksum, scalars), then the raw arrays,
64-byte aligned, read back through a memory map. Written to a temporary file in
the folder and renamed: whole or not at all, and two bakes writing one key at
once leave one of their entries. A bad entry (corrupt, truncated, another format
version or key) is a warning and a full bake that replaces it.
"""

import hashlib
import json
import os
import tempfile
import time
import zlib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from . import __version__
from .errors import WarpradError

FORMAT_VERSION = 11  # 3: clustered patches kept in the entry; 4: their ray members apart; 5: doubleSided clusters;
# 6: a cluster's rays in one tangent frame and the coarser merge tolerance (the same key traces other rays);
# 7: planar regions on the ray surface (warprad.ray_regions) in place of the clusters' ray members;
# 8: the seed keys of the patches beside clusters are the whole scene's (the same key traces other rays);
# 9: a triangle's sub-triangles past 4096 keyed apart from the next triangles' (the same);
# 10: a clustered face that refinement leaves alone is one patch, not one per triangle
# 11: smoothing groups (and the plain refinement rule) join faces over welded points, not shared point indices
MAGIC = b"WARPRAD-TRANSPORT\n"
SUFFIX = ".wrtc"
ALIGN = 64
STALE_TEMP_S = 3600.0  # a temporary file this old is a dead writer's: removed when pruning


@dataclass
class Transport:
    """What the rays found on one set of patches; nothing here depends on emission values or reflectance.

    ``plan`` is a direct.EmitterSampling (its kernel_view is None when read back
    from a cache entry), ``direct`` its direct.DirectCoefficients, ``sun_exposures``
    per sun of the scene ((n,) mean cos x visibility, (n,) its mean square),
    ``refinement`` the (F,) subdivision factor per face the patches were made with, or None.
    """

    patches: object
    form_factors: object
    plan: object | None
    direct: object | None
    sun_exposures: list
    refinement: np.ndarray | None
    vertex_stencil: tuple | None = None  # interpolate.vertex_stencil of the patches, once computed
    # Per textured dome (warprad.dome): ((n, 3) its incident radiance, (n, 3) the variance); the key holds its map.
    dome_light: list = field(default_factory=list)


# ---------------------------------------------------------------- the key

RAY_SETTINGS = (
    "patch_size",
    "crease_angle_deg",
    "rays_per_patch",
    "form_factors",
    "sampler",
    "seed",
    "emitter_samples_per_patch",
    "sun_rays_per_patch",
    "dome_rays_per_patch",
    "link_threshold",
    "refine_threshold",
    "refine_factor",
    "refine_depth",
    "cluster_cone_deg",  # None: clustering off (one patch per triangle); else the clusters' normal cone
    "merge_coplanar_rays",  # the ray surface of clustered faces: their source triangles or their planar regions
    "device",
)


def _digest(*parts) -> str:
    h = hashlib.blake2b(digest_size=16)
    for part in parts:
        if isinstance(part, np.ndarray):
            a = np.ascontiguousarray(part)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        else:
            h.update(repr(part).encode())
        h.update(b"\0")
    return h.hexdigest()


def key_components(scene, settings, patch_size: float) -> dict:
    """Per-part hashes of everything the rays depend on, named for the one-line miss reason.

    Names: ``settings:<field>``, ``meshes`` (which prims, in order), ``points:`` /
    ``topology:`` / ``doubleSided:`` / ``emitting:`` ``<mesh path>`` (world-space
    points, so transforms count; which faces emit, and the emission textures'
    texels, which decide where a textured face emits), ``light:<path>`` (a UsdLux
    light's shape and placement), ``sun:<path>`` (a DistantLight's direction
    and angle). Visibility and purpose decide which prims are read: ``meshes``.
    """
    values = {name: getattr(settings, name) for name in RAY_SETTINGS}
    values["patch_size"] = float(patch_size)
    values["emitter_samples_per_patch"] = settings.emitter_samples()
    components = {f"settings:{name}": _digest(value) for name, value in values.items()}
    components["meshes"] = _digest([(m.prim_path, m.output) for m in scene.meshes])
    emitting = np.any(scene.face_emission > 0, axis=1)
    first_faces = np.array([m.first_face for m in scene.meshes])
    emission_textures = {}  # mesh index -> its emission textures' texels
    for kind, faces, texture in scene.textures:
        if kind == "emission" and len(faces):
            emitting[faces] = True
            owner = int(np.searchsorted(first_faces, faces.min(), side="right") - 1)
            emission_textures.setdefault(owner, []).append(texture.image)
    double_sided = scene.face_double_sided if scene.face_double_sided is not None else np.zeros(scene.face_count, bool)
    tri_mesh = np.searchsorted(first_faces, scene.triangle_face, side="right") - 1
    order = np.argsort(tri_mesh, kind="stable")
    starts = np.searchsorted(tri_mesh[order], np.arange(len(scene.meshes) + 1))
    for index, m in enumerate(scene.meshes):
        tris = order[starts[index] : starts[index + 1]]
        faces = slice(m.first_face, m.first_face + m.face_count)
        points = scene.points[m.first_point : m.first_point + m.point_count]
        topology = (scene.triangles[tris] - m.first_point, scene.triangle_face[tris] - m.first_face, m.face_count)
        textures = emission_textures.get(index, [])
        if m.output == "light":
            components[f"light:{m.prim_path}"] = _digest(points, *topology, emitting[faces])
            continue
        components[f"points:{m.prim_path}"] = _digest(points)
        components[f"topology:{m.prim_path}"] = _digest(*topology)
        components[f"doubleSided:{m.prim_path}"] = _digest(double_sided[faces])
        components[f"emitting:{m.prim_path}"] = _digest(emitting[faces], *textures)
    for sun in scene.distant_lights:
        components[f"sun:{sun.prim_path}"] = _digest(
            np.asarray(sun.to_light, dtype=np.float64), float(sun.cos_half_angle)
        )
    if scene.textured_domes:
        from . import dome as dome_light  # brings in Warp: only where a dome was traced

        lookup = "filtered" if dome_light.MAP_FILTERING else "nearest"  # how its rays read the map
    for dome in scene.textured_domes:  # traced through its map: its colour and intensity are in the key too
        components[f"dome:{dome.prim_path}"] = _digest(np.asarray(dome.radiance), np.asarray(dome.to_world), lookup)
    return components


def entry_key(components: dict) -> str:
    return _digest(sorted(components.items()))


def miss_reason(components: dict, previous: dict | None) -> str:
    """One line: what differs between this bake's components and the nearest entry's."""
    if previous is None:
        return "no entry for this stage and these settings yet"
    changed = [name for name in components if previous.get(name) != components[name]]
    gone = [name for name in previous if name not in components]
    for name in changed:
        if name.startswith("settings:"):
            return f"settings changed: {name.split(':', 1)[1]}"
    if "meshes" in changed or gone or any(n not in previous for n in changed):
        added = sorted(
            n.split(":", 1)[1]
            for n in changed
            if n.split(":", 1)[0] in ("points", "light", "sun", "dome") and n not in previous
        )
        removed = sorted(n.split(":", 1)[1] for n in gone if n.split(":", 1)[0] in ("points", "light", "sun", "dome"))
        what = (
            ", ".join([f"+{p}" for p in added] + [f"-{p}" for p in removed]) or "the prims read changed order or kind"
        )
        return f"geometry changed: prims added or removed ({what})"
    for name in changed:
        kind, path = name.split(":", 1)
        if kind in ("light", "sun"):
            return f"a light moved: {path}"
        if kind == "dome":
            return f"a textured dome changed: {path}"
        if kind == "emitting":
            return f"emitters changed: {path} (which faces emit, or an emission texture)"
        return f"geometry changed: {path} {kind}"
    return "the entry's key differs"


# ---------------------------------------------------------------- the light basis

MAX_BASIS_TERMS = 4  # light terms whose iterates an entry keeps (their pairs' F B^2 grow as terms^2)
EXTRA_SWEEPS = 3  # iterates kept beyond the sweeps the storing bake's own solve took
# The noise's F products are kept from this many sweeps before the storing bake's last to EXTRA_SWEEPS after.
MOMENT_SWEEPS_BEFORE = 3


def source_terms(scene, transport: Transport, patch_rho, patch_emission):
    """The solver's source E_solve + rho (H_ext + D) as sum_m a_m (x) v_m: ((M, n, 3) v_m, (M, 3) a_m, signature),
    or None beyond MAX_BASIS_TERMS.

    Terms: each group of large emitters (v = 1 on its patches, a = its radiance),
    each small-emitter group (v = rho x its direct-light coefficients per visible
    area, a = its radiance), the dome (v = rho x escaped fraction, a = its
    radiance), each textured dome (v = rho x its traced light, a = 1) and each sun (v = rho x exposure / pi,
    a = its irradiance).
    """
    from .direct import emitter_groups, group_radiance

    p, ff, plan = transport.patches, transport.form_factors, transport.plan
    small = plan.small if plan is not None else np.zeros(p.count, dtype=bool)
    large, large_count = emitter_groups(scene, p, np.any(patch_emission > 0, axis=1) & ~small)
    count = (
        large_count
        + (plan.group_count if plan is not None else 0)
        + (scene.dome_radiance is not None)
        + len(scene.distant_lights)
        + len(transport.dome_light)
    )
    if count > MAX_BASIS_TERMS:
        return None
    rho = np.asarray(patch_rho, dtype=np.float64)
    vectors, coefficients = [], []
    if large_count:
        radiance = group_radiance(large, large_count, patch_emission)
        for g in range(large_count):
            vectors.append(np.repeat((large == g).astype(np.float64)[:, None], 3, axis=1))
            coefficients.append(radiance[g])
    if plan is not None:
        c = transport.direct
        n = len(c.indptr) - 1
        row = np.repeat(np.arange(n), np.diff(c.indptr))
        visible = 1.0 - ff.covered.astype(np.float64) if ff.covered is not None else np.ones(n)
        per_visible = (visible > 0) / np.maximum(visible, 1e-12)
        radiance = group_radiance(plan.group, plan.group_count, patch_emission)
        for g in range(plan.group_count):
            mine = c.group == g
            weights = np.bincount(row[mine], weights=c.light[mine] + c.hemisphere[mine], minlength=n)
            vectors.append(rho * (weights * per_visible)[:, None])
            coefficients.append(radiance[g])
    if scene.dome_radiance is not None:
        vectors.append(rho * ff.escaped.astype(np.float64)[:, None])
        coefficients.append(np.asarray(scene.dome_radiance, dtype=np.float64))
    for light, _ in transport.dome_light:  # a textured dome's light is fixed by the key
        vectors.append(rho * light)
        coefficients.append(np.ones(3))
    for sun, (exposure, _) in zip(scene.distant_lights, transport.sun_exposures):
        vectors.append(rho * (exposure / np.pi)[:, None])
        coefficients.append(np.asarray(sun.irradiance, dtype=np.float64))
    signature = _digest(
        large,
        large_count,
        scene.dome_radiance is not None,
        [s.prim_path for s in scene.distant_lights],
        [d.prim_path for d in scene.textured_domes],
    )
    return np.array(vectors).reshape(-1, p.count, 3), np.array(coefficients).reshape(-1, 3), signature


def solver_identity(settings) -> str:
    return _digest(settings.solver, float(settings.sor_omega), bool(settings.coarse_correction))


def build_basis(scene, transport: Transport, result, settings) -> dict | None:
    """The arrays a relight re-solves from: per light term, B and the residual after each sweep of the
    solve (warprad.solver.sweep_history) with F B and F (B_m B_m') for the noise; None where not kept."""
    from .result import visible_area
    from .solver import sweep_history
    from .sparse import form_factor_product

    if settings.solver_precision != "float64" or result.solve.iterations == 0:
        return None
    terms = source_terms(scene, transport, result.patch_rho, result.patch_emission)
    if terms is None:
        return None
    vectors, _, signature = terms
    ff, device = transport.form_factors, result.ray_scene.device
    sweeps = result.solve.iterations + EXTRA_SWEEPS
    area = visible_area(transport.patches, ff)
    histories = [sweep_history(ff, result.patch_rho, v, sweeps, settings, area) for v in vectors]
    values = np.array([h[0] for h in histories])  # (M, K, n, 3)
    pairs = [(m, k) for m in range(len(vectors)) for k in range(m, len(vectors))]
    first = max(0, result.solve.iterations - 1 - MOMENT_SWEEPS_BEFORE)  # a relight stops near where the bake did
    window = range(first, sweeps)
    gather = np.array([[form_factor_product(ff, values[m, k], device) for k in window] for m in range(len(vectors))])
    gather_square = np.array(
        [[form_factor_product(ff, values[m, k] * values[q, k], device) for k in window] for m, q in pairs]
    )
    return {
        "basis.values": values,
        "basis.residuals": np.array([h[1] for h in histories]),
        "basis.gather": gather,
        "basis.first_moment": np.array([first], dtype=np.int64),
        "basis.gather_square": gather_square,
        "basis.rho": np.asarray(result.patch_rho, dtype=np.float64),
        "basis.row_sums": ff.row_sums(),
        "basis.absorption": form_factor_product(ff, 1.0 - result.patch_rho, device),
        "basis.signature": np.frombuffer(bytes.fromhex(signature + solver_identity(settings)), dtype=np.uint8),
    }


BASIS_ARRAYS = {
    f"basis.{name}"
    for name in (
        "values",
        "residuals",
        "gather",
        "gather_square",
        "rho",
        "row_sums",
        "absorption",
        "signature",
        "first_moment",
    )
}


def relit_solver(basis: dict, scene, transport: Transport, patch_rho, patch_emission, settings):
    """shade_solve()'s ``relit_solve``: the new source's iterates as sums of the stored ones, stopped where the
    solve would stop, with the noise's moments and F (1 - rho) from the same store; None (a full solve)
    when the reflectance, the light terms or the solver differ."""
    from .solver import SolveResult, error_bound

    if not BASIS_ARRAYS <= basis.keys() or not np.array_equal(
        np.asarray(patch_rho, dtype=np.float64), basis["basis.rho"]
    ):
        return None
    terms = source_terms(scene, transport, patch_rho, patch_emission)
    if terms is None or bytes(basis["basis.signature"]).hex() != terms[2] + solver_identity(settings):
        return None
    coefficients = terms[1]
    values, residuals = basis["basis.values"], basis["basis.residuals"]
    count = len(coefficients)
    pairs = [(m, k) for m in range(count) for k in range(m, count)]
    row_sums = basis["basis.row_sums"]
    if values.shape[0] != count:
        return None

    def solve(rho, emission):
        channels = emission.shape[1]
        scale = float(np.abs(emission).max(initial=0.0))
        contraction = float(np.max(rho.max(axis=1) * row_sums, initial=0.0))
        if scale == 0.0:
            return None  # the full solve's zero answer is immediate
        combine = lambda stored, k: np.einsum("mc,mnc->nc", coefficients, stored[:, k])  # noqa: E731
        for k in range(values.shape[1]):
            relative = float(np.abs(combine(residuals, k)).max()) / scale
            if relative <= settings.tolerance:
                moment = k - int(basis["basis.first_moment"][0])
                if not 0 <= moment < basis["basis.gather"].shape[1]:
                    return None  # the noise's products were not kept for this sweep
                b = combine(values, k)
                first = combine(basis["basis.gather"], moment)
                second = sum(
                    (1.0 if m == q else 2.0)
                    * coefficients[m]
                    * coefficients[q]
                    * basis["basis.gather_square"][p, moment]
                    for p, (m, q) in enumerate(pairs)
                )
                b, first, second = b[:, :channels], first[:, :channels], second[:, :channels]
                return (
                    SolveResult(
                        b, k + 1, relative, error_bound(relative, scale, contraction, b), contraction, settings.solver
                    ),
                    (first, second),
                    basis["basis.absorption"],
                )
        return None

    return solve


def resampled(transport: Transport, ray_scene, patch_emission, scene, settings) -> Transport:
    """``transport`` with the small emitters sampled for their new power balance: a new plan, the
    hemisphere rays' MIS weights recomputed from their stored geometry, the shadow rays cast anew:
    what a full bake with this light draws."""
    from dataclasses import replace

    from . import direct

    p, ff = transport.patches, transport.form_factors
    plan = direct.plan_emitter_sampling(
        scene, p, patch_emission, settings.emitter_samples(), settings.rays_per_patch, ray_scene.device
    )
    ff = replace(ff, emitter_hits=direct.reweighted_hits(plan, ff.emitter_hits))
    return replace(
        transport, form_factors=ff, plan=plan, direct=direct.direct_coefficients(plan, ff, ray_scene, settings)
    )


# ---------------------------------------------------------------- the entry file


STENCIL_NAMES = ("flat", "counts", "boundary", "neighbour", "extrapolation")


def _arrays_of(transport: Transport, refine_flags) -> tuple[dict, dict]:
    """(name -> array, scalars) of a Transport, for the entry."""
    p, ff = transport.patches, transport.form_factors
    arrays, scalars = {}, {}
    for f in fields(p):
        value = getattr(p, f.name)
        if isinstance(value, np.ndarray):
            arrays[f"patches.{f.name}"] = value
    scalars["patches.patch_size"] = float(p.patch_size)
    if p.clusters is not None:
        for f in fields(p.clusters):
            value = getattr(p.clusters, f.name)
            if isinstance(value, np.ndarray):
                arrays[f"clusters.{f.name}"] = value
        scalars["clusters.first_cluster"] = int(p.clusters.first_cluster)
    if p.ray_regions is not None:
        for f in fields(p.ray_regions):
            arrays[f"regions.{f.name}"] = getattr(p.ray_regions, f.name)
    for name in ("indptr", "indices", "values", "escaped", "blocked", "covered", "dropped", "analytic"):
        if getattr(ff, name) is not None:
            arrays[f"ff.{name}"] = getattr(ff, name)
    scalars["ff.rays_per_patch"], scalars["ff.rays_cast"] = int(ff.rays_per_patch), int(ff.rays_cast)
    if ff.emitter_hits is not None:
        for name, value in ff.emitter_hits._asdict().items():
            arrays[f"hits.{name}"] = value
    if transport.plan is not None:
        plan = transport.plan
        for name in ("small", "emitters", "probability", "group", "area_pdf", "cdf"):
            arrays[f"plan.{name}"] = getattr(plan, name)
        scalars["plan.group_count"] = int(plan.group_count)
        c = transport.direct
        for name in ("indptr", "group", "light", "light_square", "hemisphere", "hemisphere_square"):
            arrays[f"direct.{name}"] = getattr(c, name)
        scalars["direct.light_samples"], scalars["direct.hemisphere_rays"] = (
            int(c.light_samples),
            int(c.hemisphere_rays),
        )
    scalars["suns"] = len(transport.sun_exposures)
    scalars["domes"] = len(transport.dome_light)
    for index, (light, variance) in enumerate(transport.dome_light):
        arrays[f"dome{index}.light"], arrays[f"dome{index}.variance"] = light, variance
    for index, (exposure, square) in enumerate(transport.sun_exposures):
        arrays[f"sun{index}.exposure"], arrays[f"sun{index}.square"] = exposure, square
    if transport.refinement is not None:
        arrays["refinement"] = np.asarray(transport.refinement)
    if refine_flags is not None:
        arrays["refine_flags"] = refine_flags
    if transport.vertex_stencil is not None:
        for name, value in zip(STENCIL_NAMES, transport.vertex_stencil):
            arrays[f"stencil.{name}"] = value
    return arrays, scalars


CHECKSUM_BLOCK = 1 << 16  # 64-bit words per block of the position-weighted sum


def checksum(raw: np.ndarray) -> str:
    """A 128-bit checksum of bytes at memory speed: the wrapping sum of their 64-bit words, and the sum of
    each 512 KiB block's word sum times its position (so moved or swapped blocks show). Not a
    cryptographic hash: it finds corruption and truncation, not tampering."""
    whole = raw.size // 8 * 8
    words = np.asarray(raw[:whole]).view(np.uint64)
    tail = int.from_bytes(bytes(raw[whole:]), "little")
    if words.size == 0:
        return f"0-0-{tail:x}"
    starts = np.arange(0, words.size, CHECKSUM_BLOCK)
    with np.errstate(over="ignore"):
        blocks = np.add.reduceat(words, starts)
        total = int(blocks.sum(dtype=np.uint64))
        weighted = int((blocks * np.arange(1, blocks.size + 1, dtype=np.uint64)).sum(dtype=np.uint64))
    return f"{total:x}-{weighted:x}-{tail:x}"


def write_entry(path: Path, key: str, components: dict, arrays: dict, scalars: dict):
    """Write the entry whole or not at all (a temporary file in the folder, renamed)."""
    table, offset = {}, 0
    contiguous = {name: np.ascontiguousarray(a) for name, a in arrays.items()}
    for name, a in contiguous.items():
        table[name] = [a.dtype.str, list(a.shape), offset, a.nbytes, checksum(a.reshape(-1).view(np.uint8))]
        offset += -(-a.nbytes // ALIGN) * ALIGN
    header = json.dumps(
        {
            "format": FORMAT_VERSION,
            "warprad": __version__,
            "key": key,
            "components": components,
            "arrays": table,
            "scalars": scalars,
        }
    ).encode()
    start = -(-(len(MAGIC) + 8 + len(header) + 4) // ALIGN) * ALIGN
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(MAGIC + len(header).to_bytes(8, "little") + header + zlib.crc32(header).to_bytes(4, "little"))
            for name, a in contiguous.items():
                f.seek(start + table[name][2])
                f.write(memoryview(a).cast("B"))
            f.truncate(start + offset)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


class BadEntry(Exception):
    """An entry that cannot be trusted; the message says why."""


def read_header(path: Path) -> tuple[dict, int]:
    """(header, offset of the arrays); raises BadEntry."""
    try:
        with open(path, "rb") as f:
            lead = f.read(len(MAGIC) + 8)
            if len(lead) < len(MAGIC) + 8 or lead[: len(MAGIC)] != MAGIC:
                raise BadEntry("not a warprad transport-cache entry")
            length = int.from_bytes(lead[len(MAGIC) :], "little")
            if length > 1 << 30:
                raise BadEntry("corrupt header")
            raw = f.read(length + 4)
    except OSError as exc:
        raise BadEntry(f"cannot read: {exc.strerror}") from None
    if len(raw) < length + 4:
        raise BadEntry("truncated")
    if zlib.crc32(raw[:length]) != int.from_bytes(raw[length:], "little"):
        raise BadEntry("corrupt header (checksum mismatch)")
    header = json.loads(raw[:length])
    return header, -(-(len(MAGIC) + 8 + length + 4) // ALIGN) * ALIGN


def read_arrays(path: Path, header: dict, start: int) -> dict:
    """The entry's arrays, memory-mapped copy-on-write, each checked against its checksum; raises BadEntry."""
    size = path.stat().st_size
    table = header["arrays"]
    end = max((start + offset + nbytes for _, _, offset, nbytes, _ in table.values()), default=start)
    if size < end:
        raise BadEntry("truncated")
    mapped = np.memmap(path, dtype=np.uint8, mode="c") if size else np.zeros(0, np.uint8)
    arrays = {}
    for name, (dtype, shape, offset, nbytes, crc) in table.items():
        raw = mapped[start + offset : start + offset + nbytes]
        if checksum(raw) != crc:
            raise BadEntry(f"corrupt ({name}: checksum mismatch)")
        arrays[name] = raw.view(np.dtype(dtype)).reshape(shape)
    return arrays


def transport_from(arrays: dict, scalars: dict) -> Transport:
    from .clusters import FaceClusters
    from .direct import DirectCoefficients, EmitterSampling
    from .patches import Patches
    from .ray_regions import RayRegions
    from .sparse import EmitterHits, FormFactors

    def group(prefix):
        return {name.split(".", 1)[1]: a for name, a in arrays.items() if name.startswith(prefix + ".")}

    patches = Patches(patch_size=scalars["patches.patch_size"], **group("patches"))
    if "clusters.first_cluster" in scalars:
        patches.clusters = FaceClusters(first_cluster=scalars["clusters.first_cluster"], **group("clusters"))
    regions = group("regions")
    if regions:
        patches.ray_regions = RayRegions(**regions)
    hits = group("hits")
    ff = FormFactors(
        rays_per_patch=scalars["ff.rays_per_patch"],
        rays_cast=scalars["ff.rays_cast"],
        **group("ff"),
        emitter_hits=EmitterHits(**hits) if hits else None,
    )
    plan = direct = None
    if "plan.small" in arrays:
        plan = EmitterSampling(kernel_view=None, group_count=scalars["plan.group_count"], **group("plan"))
        direct = DirectCoefficients(
            light_samples=scalars["direct.light_samples"],
            hemisphere_rays=scalars["direct.hemisphere_rays"],
            **group("direct"),
        )
    suns = [(arrays[f"sun{i}.exposure"], arrays[f"sun{i}.square"]) for i in range(scalars["suns"])]
    stencil = tuple(arrays[f"stencil.{name}"] for name in STENCIL_NAMES) if "stencil.flat" in arrays else None
    domes = [(arrays[f"dome{i}.light"], arrays[f"dome{i}.variance"]) for i in range(scalars.get("domes", 0))]
    return Transport(patches, ff, plan, direct, suns, arrays.get("refinement"), stencil, domes)


# ---------------------------------------------------------------- the cache


@dataclass
class Hit:
    path: Path
    transport: Transport
    patch_rho: np.ndarray
    patch_emission: np.ndarray
    refine_flags: np.ndarray | None
    basis: dict
    resample: str = ""  # the small emitters whose share of power changed: their shadow rays are cast anew

    def face_cluster(self) -> np.ndarray | None:
        """(F,) cluster of each face in the entry's patches, -1 outside clusters (as clusters.cluster_faces
        numbers them), or None without clusters: for preflight's patch count."""
        fc = self.transport.patches.clusters
        if fc is None:
            return None
        return np.where(fc.face_patch >= 0, fc.face_patch - fc.first_cluster, -1)


class TransportCache:
    """A folder of entries, one per key; ``max_gb`` prunes the least recently used beyond that size."""

    def __init__(self, folder, max_gb: float | None = None):
        self.folder = Path(folder)
        self.max_gb = max_gb
        self.status = {}  # goes to the bake's summary["transport_cache"]
        if self.folder.exists() and not self.folder.is_dir():
            raise WarpradError(self.folder, "the transport cache is not a folder")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise WarpradError(self.folder, f"cannot create the transport cache folder: {exc.strerror}") from None
        if max_gb is not None and not max_gb > 0:
            raise WarpradError(self.folder, "the cache size limit must be > 0 GB")

    def lookup(self, scene, settings, patch_size: float) -> Hit | None:
        """The entry for this scene and these settings, checked and read back, or None (status says why)."""
        from . import clusters
        from .materials import patch_materials

        self.components = key_components(scene, settings, patch_size)
        self.key = entry_key(self.components)
        path = self.folder / f"{self.key}{SUFFIX}"
        if not path.exists():
            self.status = {"hit": False, "reason": miss_reason(self.components, self._nearest())}
            return None
        try:
            header, start = read_header(path)
            if header.get("format") != FORMAT_VERSION or header.get("warprad") != __version__:
                raise BadEntry(
                    f"written by another version (format {header.get('format')}, warprad {header.get('warprad')})"
                )
            if header.get("key") != self.key or header.get("components") != self.components:
                raise BadEntry("holds another key")
            arrays = read_arrays(path, header, start)
            transport = transport_from(arrays, header["scalars"])
        except (BadEntry, ValueError, KeyError, TypeError) as exc:
            scene.warnings.append(f"transport cache {path}: {exc}; traced anew")
            self.status = {"hit": False, "reason": f"bad entry: {exc}"}
            return None
        if transport.patches.clusters is not None:
            patch_rho, patch_emission = clusters.patch_materials(scene, transport.patches)
        else:
            patch_rho, patch_emission = patch_materials(scene, transport.patches)
        changed, balance = self._emitters_changed(scene, transport, patch_emission)
        if changed:
            self.status = {"hit": False, "reason": f"the small emitters changed: {changed}"}
            return None
        _touch(path)
        basis = {name: a for name, a in arrays.items() if name.startswith("basis.")}
        return Hit(path, transport, patch_rho, patch_emission, arrays.get("refine_flags"), basis, balance)

    def _emitters_changed(self, scene, transport, patch_emission) -> tuple[str, str]:
        """(why the small emitters cannot be relit, or ''; the lights whose share of their power changed, or ''):
        with the same shares they are sampled exactly as in the entry, else their shadow rays are cast anew."""
        from .direct import small_emitter_patches

        plan, p = transport.plan, transport.patches
        small = small_emitter_patches(scene, p, patch_emission)
        if plan is None:
            return ("" if not small.any() else "small emitters appeared"), ""
        if not np.array_equal(small, plan.small):
            return "which patches emit", ""
        emitters = np.flatnonzero(small)
        power = p.area[emitters] * patch_emission[emitters].max(axis=1)
        probability = power / power.sum()
        area_pdf = np.zeros(p.count)
        area_pdf[emitters] = probability / p.area[emitters]
        differs = area_pdf.astype(np.float32) != plan.area_pdf
        if not differs.any():
            return "", ""
        faces = np.unique(p.face[differs])
        names = sorted(
            {m.prim_path for m in scene.meshes for f in faces if m.first_face <= f < m.first_face + m.face_count}
        )
        return "", ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")

    def relight_inputs(self, hit: Hit, ray_scene, scene, settings, timer):
        """What a relight of ``scene`` from the entry needs (warprad.pipeline runs it): the transport (its
        small emitters resampled if their power balance changed), the solve from stored iterates (None:
        a full solve), and ``report(result)``, which writes the cache's status into the result's summary."""
        transport, basis, rays = hit.transport, hit.basis, 0
        if hit.resample:
            with timer.stage("direct_light"):
                transport = resampled(transport, ray_scene, hit.patch_emission, scene, settings)
            basis, rays = {}, transport.patches.count * transport.direct.light_samples  # the iterates used the old D
        solver = relit_solver(basis, scene, transport, hit.patch_rho, hit.patch_emission, settings)
        used = []
        relit = None if solver is None else (lambda rho, emission: used.append(solver(rho, emission)) or used[-1])

        def report(result):
            refinement = hit.transport.refinement
            result.summary["refined_faces"] = 0 if refinement is None else int((np.asarray(refinement) > 1).sum())
            result.summary["rays_cast"] = rays  # the entry's form factors were traced by the bake that stored them
            status = {
                "hit": True,
                "entry": hit.path.name,
                "refinement_reused": refinement is not None,
                "solve": "from stored iterates" if used and used[-1] is not None else "full",
            }
            if hit.resample:
                status["emitters_resampled"] = hit.resample
            if settings.refine_threshold and hit.refine_flags is not None:
                flags = self._refine_flags(result, settings)
                status["refine_test_changed_faces"] = int((flags != hit.refine_flags).sum())
            self.status = status
            result.summary["transport_cache"] = status

        return transport, relit, report

    @staticmethod
    def _refine_flags(result, settings):
        """The refinement test on the bake's own solution, the one its pilot ran (clusters.faces_to_refine
        where clusters exist, else warprad.refine): which faces show steep steps."""
        from . import clusters
        from .refine import faces_to_refine

        if result.patches.clusters is not None:
            return clusters.faces_to_refine(
                result.scene,
                result.patches,
                result.patch_radiosity,
                result.patch_emission,
                1.0 / result.display_scale,
                settings.refine_threshold,
            )
        return faces_to_refine(
            result.patches,
            result.patch_radiosity,
            result.patch_emission,
            1.0 / result.display_scale,
            settings.refine_threshold,
            result.scene.face_count,
        )

    def store(self, transport: Transport, scene, settings, patch_size: float, result):
        """Keep ``transport`` under this bake's key (the key lookup computed); then prune."""
        flags = self._refine_flags(result, settings) if settings.refine_threshold else None
        arrays, scalars = _arrays_of(transport, flags)
        arrays.update(build_basis(scene, transport, result, settings) or {})
        path = self.folder / f"{self.key}{SUFFIX}"
        try:
            write_entry(path, self.key, self.components, arrays, scalars)
        except OSError as exc:
            scene.warnings.append(
                f"transport cache {self.folder}: cannot write an entry ({exc.strerror}); the bake is not cached"
            )
        self.prune()
        result.summary["transport_cache"] = dict(self.status, stored=path.name)

    def _nearest(self) -> dict | None:
        """The components of the entry sharing the most with this bake's (newest first on ties), or None."""
        best, best_score = None, -1
        for path in sorted(self.folder.glob(f"*{SUFFIX}"), key=_mtime, reverse=True):
            if path.name.startswith("."):
                continue
            try:
                components = read_header(path)[0].get("components") or {}
            except (BadEntry, ValueError):
                continue
            score = sum(components.get(name) == value for name, value in self.components.items())
            if score > best_score:
                best, best_score = components, score
        return best

    def prune(self):
        """Remove the least recently used entries (by mtime; a hit touches its entry) beyond max_gb,
        and temporary files a dead writer left."""
        now = time.time()
        for tmp in self.folder.glob(f".tmp-*{SUFFIX}"):
            if now - _mtime(tmp) > STALE_TEMP_S:
                _unlink(tmp)
        if self.max_gb is None:
            return
        entries = sorted(
            (p for p in self.folder.glob(f"*{SUFFIX}") if not p.name.startswith(".")), key=_mtime, reverse=True
        )
        total, limit = 0, self.max_gb * 1e9
        for index, path in enumerate(entries):
            try:
                total += path.stat().st_size
            except OSError:
                continue
            if total > limit and index > 0:  # the newest entry stays, whatever its size
                _unlink(path)


def _mtime(path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


def _touch(path):
    try:
        os.utime(path)
    except OSError:
        pass


def _unlink(path):
    try:
        path.unlink()
    except OSError:
        pass
