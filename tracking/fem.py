"""Finite-element registration: the breast as a linear-elastic body on its tetrahedral mesh, driven by the markers.

Why not impose the markers' displacements as point constraints: in 3-D the elastic energy of a point
displacement vanishes as the mesh is refined (a point load's field is ~1/r), so the minimum-energy field that
meets a few point constraints is a set of spikes at the markers that leaves the lesion almost unmoved. What moves a
breast between the MRI and the room are distributed loads: gravity (a body force), plates or hands and the needle
on patches of skin. So the model's prior is: unknown smooth loads f = F c on the mesh, the chest wall fixed, and
the resulting displacement u = K^-1 F c (K the stiffness of homogeneous linear-elastic tissue with Poisson ratio
nu). With c ~ N(0, s^2 I) the displacements are a Gaussian process whose covariance is the FE response,
cov(u) = s^2 K^-1 F F^T K^-1. The loads come in families, each with its own prior weight:
- "body": uniform and linearly varying body forces in every direction (gravity, inertia);
- "patches-12mm", "patches-30mm": Gaussian skin tractions (the needle, fingers, a hand or a plate);
- "strain": a global linear strain (the chest wall not quite held), a penalised field, not an FE response.
Registration is kriging with that covariance:
1. rigid pre-alignment on the markers (Kabsch: global rotations of any size are exact, the linear model only sees
   the residual, so no co-rotational correction is needed for the patient's rotation), residual marker
   displacements d in the MRI frame;
2. the family weights with the largest restricted likelihood of d on a simplex grid (which kind of load the
   markers show), searched with a nugget (`NUGGET_GRID`: the part of d no smooth load on this mesh explains,
   the model's misfit), plus the markers' noise relative to the residuals' amplitude, as the smoothing;
3. the bordered kernel system (`tracking.kernel`) with that covariance between the markers and an unpenalised
   linearised rigid motion (the chest wall's pose, left free by the pre-alignment's errors);
4. nodal displacements u = sum_f w_f G_f alpha + Phi beta, G_f = K^-1 F_f F_f^T K^-1 S^T the precomputed
   node-marker covariances; lesions (from their own precomputed covariances), the surface (one sparse product)
   and any point are moved by barycentric interpolation.
The "hybrid" registration adds a thin-plate kernel -|x - m_j| to that covariance, its weight chosen with the
others (`TPS_WEIGHT_GRID`, 0 = the FE prior alone): a TPS on what the FE prior leaves at the markers, in one
kriging system (the rigid part holds the translations, on whose complement -r is positive definite).
Why the nugget: replaying the study's final frames with the true marker positions, the interpolating FE fit lost
to the TPS (small regime 1.33 vs 0.96 mm): not marker noise but misfit it interpolated (a marker's own motion on
the skin, a mesh and a boundary that are not the breast's).
Everything that depends on the mesh is precomputed once (`fem_basis`: assembly and factorisation, seconds;
`build_fem_model`: two block solves with 3n right-hand sides per family), and per set of visible markers, on
its first frame, the projections and eigendecompositions of every candidate of the weight search (cached on the
model, `FemModel.visible_cache`). Per frame: the search's likelihoods (one (C, k, k) product with the
residuals), one (3n + 6) dense solve, a (3N, 3n) product for the surface. For fixed family weights the estimate is linear in the marker displacements.

The tracked needle's push (`FemModel.needle_load(push_mm=NEEDLE_PUSH_MM)`, used by "fem" with
`PipelineConfig.fem_needle`, off by default): the skin disc at the needle's entry moved along the needle by an
expected amount that grows with the tip's depth up to the target's; its field is taken off the markers' residuals and added to the lesion's and the surface's. What the study's
large regime showed (seed 0, 15 trials, the simulated world's truth): the push moved the lesion 3.25 (max 6.75) mm
that the markers, 25-66 mm away, barely see; with true markers FE was 2.71 mm with the push and 1.44 without it,
and the markers' own restricted likelihood could not weigh the push (weight 0 in 9 of 15 trials, 3-4x in others).
The push measured instead (`measure_push`, `PipelineConfig.fem_push="measured"`): what moved the markers before
the needle went in does not change while it goes in, so their motion since the tip entered the skin (against
`PushReference`, kept by the pipeline while the tip was outside) is the push's alone, plus rigid motion and noise:
one least-squares number along the disc's field. On the study it did as well as the prior without assuming a size
(large regime, seeds 0-3: 0.68-0.79x TPS's mean error, against the prior's 0.65-0.78x). Where the markers are
60-80 mm from the entry (small regime, seed 1) the push moves them 0.1-0.4 mm, at the tracking noise, and nothing
the tracker sees sizes it there.

Where the remaining error came from (issue 15, session 8; the study's final frames replayed with the world's true
markers, with and without the world's push): on the small (analytic) regime the FE prior fits the markers' static
deformation (the push taken off) 2-10x worse than a TPS (seed 3: lesion 0.02-0.5 mm by the TPS against 0.2-3.6 by
the FE prior): a field that moves the chest wall region too, which this fixed-chest-wall mesh cannot make and the
TPS's affine part can; on the large (hyperelastic) regime the FE prior is the better static field in most trials.
The largest errors of held-out large seeds were not the FE's alone: 5 of 9 visible markers used (seed 2, trial 9:
a 28 mm displacement, 15 mm of it non-rigid; TPS 17 mm, FE 19 mm), or a static field that the markers seen cannot tell (seed 3, trial 2: rigid on the 8 markers used 11.5 mm, on all 10 3.4 mm). So "select"
(`fit_fem(static="loo")`): per frame, the FE prior or a TPS with its affine part for the static deformation,
whichever predicts each marker from the others better (the smaller RMS leave-one-out residual; both fitted to the
markers less the needle's push), with the push's own field added in both; the estimate, its expected error (the
chosen field's leave-one-out amplitude times its kriging variance) and the surface follow the chosen field.
Measured (`breastnav experiment --trials 15 --registrations tps,fem,select --fem-needle`, "select+push" against
"fem+push", both with the measured push, mean (max) / TPS's): small regime, seeds 0-4, 0.49-0.88x (0.73-0.96x) against
0.65-1.00x (0.80-1.42x); large regime, seeds 0-4, 0.72-0.89x (0.70-1.14x) against 0.68-0.80x (0.70-1.14x). The TPS
is chosen in 5-13 of 15 small trials and 2-5 of 15 large ones (seeds 1-4 and 0, 1, 3, 4: recorded from then on); where the two leave-one-out residuals are within a
few percent the choice is a coin toss, which costs the large regime (a 2-standard-error paired test instead kept
the FE prior nearly always and lost the small regime's gain). "fem" itself is unchanged.

The markers sit on the skin (their centres a few mm outside it): each moves with its nearest skin point.
Choices measured on both tissue models (`tracking.registration_eval`), not on one: attaching the markers to their
skin points beat extrapolating the field out to their centres, and a free rigid part with the strain family beat
a free affine part (which let the chest wall shear) and no free part.
"""

from __future__ import annotations

import functools
import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial.distance import cdist

from mri.tetmesh import PointLocation, TetMesh
from tracking.geometry import apply_transform, invert_transform
from tracking.kernel import KernelSolution, affine_basis, rigid_basis, solve_kernel

DEFAULT_POISSON = 0.45
# The nuggets searched per frame with the family weights (restricted likelihood), relative to the unit mean marker
# variance: the part of the markers' residuals that no smooth load on this mesh explains (the markers' own motion
# on the skin, a mesh that is not the breast, a boundary that is not held). Without one the fit interpolates that
# misfit and the lesion pays for it (`tracking.registration_eval`, both tissue models).
NUGGET_GRID = (0.0, 0.03, 0.1, 0.3, 1.0)
# The thin-plate kernel's weights searched per frame by the "hybrid" registration (FE prior plus a TPS on what the
# FE prior leaves), relative to the FE prior's amplitude at the markers; 0 = the FE prior alone.
TPS_WEIGHT_GRID = (0.0, 0.1, 0.3, 1.0, 3.0)
# The needle's load (`NeedleLoad`: a skin traction at the tracked needle's entry point, along the needle): its prior
# weights searched per frame with the others, relative to the families' (whose weights sum to 1); 0 = no needle
# term. The tracking says where and in which direction the needle presses, not how hard: the markers decide.
NEEDLE_WEIGHT_GRID = (0.0, 1.0, 3.0, 10.0, 30.0)
NEEDLE_RADIUS_MM = 10.0  # the needle load's Gaussian skin patch (the skin around the puncture carries it)
# The needle's expected push: how far the skin at the entry is carried along the needle once the tip is at the
# target's depth (growing with the inserted length before: the shaft's drag grows with its length in tissue).
# Why a prior and not the markers: on the study's large regime (seed 0, 15 trials) the push moved the lesion 3.25
# (max 6.75) mm, and the markers, 25-66 mm from it, barely see it: their restricted likelihood gave the needle term
# weight 0 in 9 of 15 trials and 3-4x the true push in others (the markers' change since the entry does size it:
# `measure_push`, `PipelineConfig.fem_push="measured"`). A real system would take it from insertion
# studies or calibrate it on phantoms of the breast's stiffness (needle insertion displaces breast tissue
# several mm to ~15 mm); 10 mm lies inside both simulated tissues' ranges (analytic 8-17 mm, hyperelastic 12 mm).
NEEDLE_PUSH_MM = 10.0
# K^-1 columns kept per FE basis (`FemBasis.node_columns`): ~0.27 MB per node on the study's 3786-node mesh; a
# disc is ~30 nodes, so this holds the discs of several entries around the one in use
NODE_COLUMNS_CACHE = 160
NEEDLE_DISC_MM = 8.0  # the skin disc the needle carries with it (the skin tented around the puncture)
NEEDLE_RAMP_MM = (
    40.0  # the inserted length over which the push grows when the model has no lesion on the needle
)


def linear_stiffness(
    mesh: TetMesh, *, young: float = 1.0, poisson_ratio: float = DEFAULT_POISSON
) -> sparse.csr_matrix:
    """(3N, 3N) stiffness of isotropic linear elasticity on linear tetrahedra (dof 3 * node + component)."""
    if not 0.0 <= poisson_ratio < 0.5:
        raise ValueError(f"poisson_ratio: expected 0 <= nu < 0.5, got {poisson_ratio!r}")
    lam = young * poisson_ratio / ((1 + poisson_ratio) * (1 - 2 * poisson_ratio))
    mu = young / (2 * (1 + poisson_ratio))
    g, vol = mesh.shape_gradients()
    eye = np.eye(3)
    # K[a i, b k] = V (lam g_ai g_bk + mu (g_ak g_bi + delta_ik g_a . g_b))
    ke = lam * np.einsum("tai,tbk->taibk", g, g)
    ke += mu * np.einsum("tak,tbi->taibk", g, g)
    ke += mu * np.einsum("tab,ik->taibk", np.einsum("taj,tbj->tab", g, g), eye)
    ke *= vol[:, None, None, None, None]
    dof = (3 * mesh.tets[:, :, None] + np.arange(3)).reshape(len(mesh.tets), 12)
    rows = np.repeat(dof, 12, axis=1).ravel()
    cols = np.tile(dof, (1, 12)).ravel()
    n = 3 * len(mesh.nodes_mm)
    return sparse.csr_matrix((ke.reshape(-1), (rows, cols)), shape=(n, n))


def interpolation_matrix(mesh: TetMesh, location: PointLocation) -> sparse.csr_matrix:
    """(3K, 3N) sparse: displacement at K located points from nodal displacements."""
    k = len(location.tet)
    nodes = mesh.tets[location.tet]  # (K, 4)
    rows = (3 * np.arange(k)[:, None, None] + np.arange(3)[None, None, :]).repeat(4, axis=1)  # (K, 4, 3)
    cols = 3 * nodes[:, :, None] + np.arange(3)[None, None, :]
    vals = np.repeat(location.bary[:, :, None], 3, axis=2)
    return sparse.csr_matrix(
        (vals.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * k, 3 * len(mesh.nodes_mm))
    )


def _skin_node_areas(mesh: TetMesh) -> tuple[np.ndarray, np.ndarray]:
    """(skin node indices (S,), their lumped skin areas (S,) mm^2)."""
    faces, _owner = mesh.skin_faces()
    tri = mesh.nodes_mm[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    node_area = np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(mesh.nodes_mm))
    skin = np.nonzero(node_area > 0)[0]
    return skin, node_area[skin]


def _skin_patch_loads(mesh: TetMesh, spacing_mm: float, radius_mm: float) -> np.ndarray:
    """(3N, 3 P) Gaussian traction patches over the skin (unit total force each, in x, y, z), their centres
    spread by farthest-point sampling until every skin node is within `spacing_mm` of one."""
    skin, skin_area = _skin_node_areas(mesh)
    pts = mesh.nodes_mm[skin]
    # farthest-point sampling of the patch centres (deterministic: start at the most anterior skin node)
    h = (pts - mesh.chest_point_mm) @ mesh.anterior
    chosen = [int(np.argmax(h))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while d.max() > spacing_mm and len(chosen) < len(skin):
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(pts - pts[j], axis=1))
    centres = pts[chosen]
    w = np.exp(-0.5 * (np.linalg.norm(pts[:, None, :] - centres[None, :, :], axis=2) / radius_mm) ** 2)
    w *= skin_area[:, None]
    w /= np.maximum(w.sum(axis=0, keepdims=True), 1e-12)
    out = np.zeros((3 * len(mesh.nodes_mm), 3 * len(centres)))
    for c in range(3):
        out[3 * skin + c, c::3] = w
    return out


def _body_loads(mesh: TetMesh, order: int = 1) -> np.ndarray:
    """(3N, 3 m) body forces: uniform in x, y, z, and varying with position up to `order` (lumped)."""
    _g, vol = mesh.shape_gradients()
    node_vol = np.bincount(mesh.tets.ravel(), weights=np.repeat(vol / 4.0, 4), minlength=len(mesh.nodes_mm))
    x = mesh.nodes_mm - np.average(mesh.nodes_mm, axis=0, weights=node_vol)
    x /= np.sqrt(np.average(np.sum(x * x, axis=1), weights=node_vol))
    monomials = [np.ones(len(x))]
    if order >= 1:
        monomials += [x[:, j] for j in range(3)]
    if order >= 2:
        monomials += [x[:, i] * x[:, j] for i in range(3) for j in range(i, 3)]
    cols = []
    for s in monomials:
        for c in range(3):
            f = np.zeros(3 * len(mesh.nodes_mm))
            f[c::3] = node_vol * s / node_vol.sum()
            cols.append(f)
    return np.stack(cols, axis=1)


@dataclass(frozen=True)
class FemBasis:
    """The marker-independent part of the FE model: the factorised stiffness and the prior's load families.

    Attributes:
        mesh: the tetrahedral mesh. poisson_ratio: of the tissue.
        families: names of the load families ("body" forces, skin "patches-<radius>mm", global "strain").
        loads: per family (3N, q_f): nodal load patterns (FE families: the displacement is K^-1 F) or, for
            "strain", the displacement fields themselves.
        direct: per family, True when `loads` are displacements (not loads).
        polynomial: "rigid" (6 linearised rigid motions), "affine" (12 modes) or "none": the unpenalised part.
        solve: K^-1 on (3N, k) arrays (zero at the fixed chest-wall nodes); the factorisation lives in it.
        build_s: seconds the assembly and factorisation took.
        columns_cache: `node_columns`' memo (node -> its (3N, 3) columns of K^-1), shared by every model on
            this basis.
    """

    mesh: TetMesh
    poisson_ratio: float
    families: tuple[str, ...]
    loads: tuple[np.ndarray, ...] = field(repr=False)
    direct: tuple[bool, ...] = ()
    polynomial: str = "rigid"
    solve: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False, compare=False)
    build_s: float = 0.0
    columns_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def node_columns(self, nodes: np.ndarray) -> list[np.ndarray]:
        """Per node of `nodes` (k,), its (3N, 3) columns of K^-1 (at its dofs), as `solve` gives them; each
        node's solved once and kept (up to `NODE_COLUMNS_CACHE` nodes, the oldest dropped first): a needle
        entry that moves by a quantum shares most of its disc's nodes with the last one, so its disc costs the
        solves of the few new nodes, not of the whole disc (`FemModel._needle_disc`)."""
        nodes = [int(n) for n in np.asarray(nodes).reshape(-1)]
        missing = list(dict.fromkeys(n for n in nodes if n not in self.columns_cache))
        if missing:
            e = np.zeros((3 * len(self.mesh.nodes_mm), 3 * len(missing)))
            dofs = (3 * np.asarray(missing)[:, None] + np.arange(3)).ravel()
            e[dofs, np.arange(len(dofs))] = 1.0
            g = self.solve(e)
            for i, n in enumerate(missing):
                self.columns_cache[n] = np.ascontiguousarray(g[:, 3 * i : 3 * i + 3])
        cols = [self.columns_cache[n] for n in nodes]
        keep = set(nodes)
        for n in list(self.columns_cache):
            if len(self.columns_cache) <= NODE_COLUMNS_CACHE:
                break
            if n not in keep:
                del self.columns_cache[n]
        return cols


def fem_basis(
    mesh: TetMesh,
    *,
    poisson_ratio: float = DEFAULT_POISSON,
    patch_radii_mm: tuple[float, ...] = (12.0, 30.0),
    patch_spacing_mm: float = 18.0,
    body_order: int = 1,
    polynomial: str = "rigid",
    strain_family: bool = True,
) -> FemBasis:
    """Assemble and factorise the stiffness and lay out the prior's load patterns.

    Args:
        mesh: tetrahedral mesh (chest wall fixed).
        poisson_ratio: of the tissue (the Young modulus cancels: only the shape of the responses matters).
        patch_radii_mm: one family of Gaussian skin-traction patches per radius (hands, plates, the needle).
        patch_spacing_mm: spacing of the patch centres over the skin.
        body_order: body forces up to this polynomial order in position (0: uniform, 1: + linear, 2: + quadratic).
        polynomial: the unpenalised part: "rigid" (the chest wall's pose, linearised), "affine" (also a global
            linear deformation) or "none" (the chest wall fixed where the rigid pre-alignment put it).
        strain_family: add a global linear strain (the chest wall not held) as a penalised family, so the
            markers decide how much of it they need.
    """
    if polynomial not in ("affine", "rigid", "none"):
        raise ValueError(f"polynomial: expected 'affine', 'rigid' or 'none', got {polynomial!r}")
    if not patch_spacing_mm > 0 or any(not r > 0 for r in patch_radii_mm):
        raise ValueError(
            f"patch_radii_mm, patch_spacing_mm: expected positive sizes, got {patch_radii_mm!r}, {patch_spacing_mm!r}"
        )
    t0 = time.perf_counter()
    K = linear_stiffness(mesh, poisson_ratio=poisson_ratio)  # noqa: N806
    free = np.repeat(~mesh.fixed, 3)
    lu = splu(K[free][:, free].tocsc(), permc_spec="MMD_AT_PLUS_A")

    def solve(rhs: np.ndarray) -> np.ndarray:
        r = np.asarray(rhs, dtype=np.float64)
        out = np.zeros_like(r)
        out[free] = lu.solve(np.ascontiguousarray(r[free]))
        return out

    names = ["body"]
    loads = [_body_loads(mesh, body_order)]
    direct = [False]
    for r in patch_radii_mm:
        names.append(f"patches-{r:g}mm")
        loads.append(_skin_patch_loads(mesh, patch_spacing_mm, r))
        direct.append(False)
    if strain_family:  # a global linear strain u = E (x - c), E symmetric: the chest wall not held
        names.append("strain")
        x = mesh.nodes_mm - mesh.nodes_mm.mean(axis=0)
        cols = []
        for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)):
            u = np.zeros_like(x)
            u[:, i] += x[:, j]
            if i != j:
                u[:, j] += x[:, i]
            cols.append(u.reshape(-1))
        loads.append(np.stack(cols, axis=1))
        direct.append(True)
    return FemBasis(
        mesh,
        float(poisson_ratio),
        tuple(names),
        tuple(loads),
        tuple(direct),
        polynomial,
        solve,
        time.perf_counter() - t0,
    )


def weight_grid(n_families: int, steps: int = 4) -> np.ndarray:
    """(W, F) family weights on a simplex grid (rows sum to 1; every family keeps at least 0.1 / F)."""
    pts = [c for c in itertools.product(range(steps + 1), repeat=n_families) if sum(c) == steps]
    w = np.array(pts, dtype=np.float64) / steps
    return 0.9 * w + 0.1 / n_families


@dataclass(frozen=True)
class NeedleLoad:
    """The tracked needle's load on the breast, up to its magnitude: a Gaussian skin traction (`NEEDLE_RADIUS_MM`)
    at the needle's entry point, along the needle (MRI frame, after the rigid pre-alignment).

    Attributes:
        entry_mm: (3,) where the needle line crosses the skin; direction: (3,) unit, along the needle (into the
            breast); depth_mm: the tip's distance past the entry along the needle.
        markers: (3n,) the displacement of every model marker under the load (scaled: unit mean marker variance).
        lesions: (3L,) of the model's precomputed lesions (same scale).
        load: (3N,) the nodal load pattern (same scale): `FemModel.needle_nodal` solves for its field.
        expected: the load's expected amount (same scale): the push `push_mm` (`FemModel.needle_load`) carried
            to the skin at the entry, along the needle; 0 = no expected push (the markers alone weigh the term).
        push_mm: the push at the entry that `expected` stands for, mm (0 without one).
    """

    entry_mm: np.ndarray
    direction: np.ndarray
    depth_mm: float
    markers: np.ndarray = field(repr=False)
    lesions: np.ndarray = field(repr=False)
    load: np.ndarray = field(repr=False)
    expected: float = 0.0
    push_mm: float = 0.0


_NEEDLE_CACHE_SIZE = 32  # needle loads (and their nodal fields) kept per FE model


def _cache_put(cache: dict, key: object, value: object, size: int) -> None:
    """`cache[key] = value` in a dict kept as a first-in first-out cache: the oldest entries go first so that it
    holds at most `size` with the new one."""
    while len(cache) >= size:
        cache.pop(next(iter(cache)))
    cache[key] = value


NEEDLE_QUANTUM_MM = (
    0.5  # the entry point and the direction (x 100 mm) are rounded to this: a hand's tremor reuses a load
)


@dataclass(frozen=True)
class FemModel:
    """Everything precomputed for FE registration of one patient model (MRI frame, mm).

    Attributes:
        mesh: the tetrahedral mesh.
        markers_mm: (n, 3) the model's markers (MODEL.json order).
        poisson_ratio: of the homogeneous linear-elastic tissue.
        families: the prior's load families.
        centre_mm: (3,) the centre of the polynomial part (the markers' centroid).
        node_cov: (F, 3N, 3n) per family, the covariance between nodal and marker displacements.
        marker_cov: (F, 3n, 3n) per family, between the markers (scaled: unit mean marker variance).
        node_poly: (3N, p) nodal displacements of the unpenalised part (affine: 12, rigid: 6, none: 0).
        marker_poly: (3n, p) the same at the markers.
        lesions_mm: (L, 3) lesions precomputed for the expected error; lesion_cov (F, 3L, 3n), lesion_poly
            (3L, p), lesion_var (F, L, 3, 3) their covariance with the markers and their own.
        lesion_location, surface_location: where the lesions and the surface vertices sit in the mesh (or None);
            surface_interp (3V, 3N) the surface's sparse interpolation from the nodes; surface_distances_mm
            (V, n) its distances to the markers (the hybrid's thin-plate part).
        basis: the FemBasis (for points not precomputed). family_scale: (F,) each family's normalisation.
        weight_grid: (W, F) the family weights tried per frame (the data choose by restricted likelihood).
        attach: how the markers (and other points outside the mesh) follow the skin ("skin" / "extrapolate").
        visible_cache: `fit_fem`'s per-visible-set precomputation (a memo: filled on first use of a set).
        build_s: seconds this model took to build (with its basis when built together).
    """

    mesh: TetMesh
    markers_mm: np.ndarray
    poisson_ratio: float
    families: tuple[str, ...]
    centre_mm: np.ndarray
    node_cov: np.ndarray
    marker_cov: np.ndarray
    node_poly: np.ndarray
    marker_poly: np.ndarray
    lesions_mm: np.ndarray
    lesion_cov: np.ndarray
    lesion_poly: np.ndarray
    lesion_var: np.ndarray
    lesion_location: PointLocation | None
    surface_location: PointLocation | None
    basis: FemBasis = field(repr=False)
    family_scale: np.ndarray = field(repr=False, default_factory=lambda: np.ones(1))
    weight_grid: np.ndarray = field(repr=False, default_factory=lambda: np.ones((1, 1)))
    attach: str = "skin"
    surface_interp: sparse.csr_matrix | None = field(default=None, repr=False)
    surface_distances_mm: np.ndarray | None = field(default=None, repr=False)
    build_s: float = 0.0
    nugget_grid: tuple[float, ...] = NUGGET_GRID
    marker_green: np.ndarray | None = field(default=None, repr=False)
    lesion_green: np.ndarray | None = field(default=None, repr=False)
    visible_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    needle_cache: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def needle_load(
        self, tip_mm: np.ndarray, axis: np.ndarray, *, push_mm: float = 0.0, ramp: bool = True
    ) -> NeedleLoad | None:
        """The load of a needle whose tip is at `tip_mm` pointing along unit `axis` (MRI frame), or None when its
        line misses the skin or its tip is not past the skin (no push). The entry and direction are rounded to
        `NEEDLE_QUANTUM_MM` (so a tremor reuses the cached load); a miss costs two products with the precomputed
        Green's functions of the markers and lesions (no solve).

        push_mm: the skin's expected displacement at the entry along the needle once the tip reaches the target
        (the model's lesion nearest the needle's line, or `NEEDLE_RAMP_MM` deep without one), in proportion to
        the tip's depth before: `NeedleLoad.expected` (one solve per new entry, for the load's field there);
        0 = no expected push. ramp=False: the push is `push_mm` whatever the depth (a push measured now,
        `measure_push`)."""
        tip = np.asarray(tip_mm, dtype=np.float64).reshape(3)
        ax = np.asarray(axis, dtype=np.float64).reshape(3)
        n = float(np.linalg.norm(ax))
        if not (np.all(np.isfinite(tip)) and np.isfinite(n) and n > 0):
            raise ValueError(f"needle: expected a finite tip and a non-zero axis, got {tip!r}, {axis!r}")
        if self.marker_green is None:
            raise ValueError("FE model built without the markers' Green's functions: build it again")
        ax = ax / n
        hit = self.mesh.skin_crossing(tip, ax)
        if hit is None or hit[1] <= 0.0:
            return None
        q = NEEDLE_QUANTUM_MM
        entry = np.round(hit[0] / q) * q
        dq = np.round(ax * 100.0 / q) * q / 100.0
        direction = dq / np.linalg.norm(dq)
        depth = float(hit[1])
        if push_mm:  # the displaced disc (`_needle_disc`), not the traction patch below
            if not (np.isfinite(push_mm) and push_mm > 0):
                raise ValueError(f"push_mm: expected a number >= 0, got {push_mm!r}")
            gm, gl, load, unit_push = self._needle_disc(entry, direction)
            target = NEEDLE_RAMP_MM
            if len(self.lesions_mm):
                rel = self.lesions_mm - entry
                along = rel @ direction
                off = np.linalg.norm(rel - along[:, None] * direction, axis=1)
                i = int(np.argmin(np.where(along > 0, off, np.inf)))
                if along[i] > 0:
                    target = float(along[i])
            frac = min(depth / max(target, 1.0), 1.0) if ramp else 1.0
            expected = push_mm * frac / unit_push
            return NeedleLoad(entry, direction, depth, gm, gl, load, expected, push_mm * frac)
        key = (entry.tobytes(), direction.tobytes())
        cached = self.needle_cache.get(key)
        if cached is None:
            skin, area = self._skin_nodes
            w = np.exp(
                -0.5 * (np.linalg.norm(self.mesh.nodes_mm[skin] - entry, axis=1) / NEEDLE_RADIUS_MM) ** 2
            )
            w *= area
            near = w > 1e-6 * w.max()
            w, nodes = w[near] / w[near].sum(), skin[near]
            dofs = (3 * nodes[:, None] + np.arange(3)).ravel()
            vals = (w[:, None] * direction[None, :]).ravel()
            gm = vals @ self.marker_green[dofs]  # (3n,) K^-1 is symmetric: S K^-1 f from K^-1 S^T
            sc = max(float(np.mean(gm * gm)), 1e-300)
            load = np.zeros(3 * len(self.mesh.nodes_mm))
            load[dofs] = vals / np.sqrt(sc)
            gl = (
                vals @ self.lesion_green[dofs] / np.sqrt(sc)
                if self.lesion_green is not None and self.lesion_green.shape[1]
                else np.zeros(3 * len(self.lesions_mm))
            )
            cached = (gm / np.sqrt(sc), gl, load)
            _cache_put(self.needle_cache, key, cached, _NEEDLE_CACHE_SIZE)
        gm, gl, load = cached[:3]
        return NeedleLoad(entry, direction, depth, gm, gl, load)

    def tip_past_skin(self, tip_mm: np.ndarray, axis: np.ndarray) -> bool:
        """Whether a needle tip at `tip_mm` pointing along `axis` (MRI frame) is past the skin (the line from
        outside along the needle crosses the skin behind the tip)."""
        ax = np.asarray(axis, dtype=np.float64).reshape(3)
        hit = self.mesh.skin_crossing(
            np.asarray(tip_mm, dtype=np.float64).reshape(3), ax / np.linalg.norm(ax)
        )
        return hit is not None and hit[1] > 0.0

    def _needle_disc(self, entry: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, ...]:
        """The needle's push as a displacement of the skin disc it carries (`NEEDLE_DISC_MM` around the entry,
        moved along the needle; the rest of the skin free): (markers (3n,), lesions (3L,), nodal forces (3N,),
        the disc's displacement per unit of the load) in the `NeedleLoad` scale (unit mean marker variance). One
        block solve with 3 right-hand sides per disc node, cached per entry and direction with its nodal field.
        Why a displaced disc rather than a traction patch: the skin at a needle's entry goes where the needle
        takes it (a prescribed displacement), and a traction of the same amplitude spreads wider (on the study's
        captured frames, seed 0: small regime 1.15 mm with a 10 mm traction patch, 0.98 with the disc)."""
        key = ("disc", entry.tobytes(), direction.tobytes())
        cached = self.needle_cache.get(key)
        if cached is not None:
            return cached
        skin, _area = self._skin_nodes
        dist = np.linalg.norm(self.mesh.nodes_mm[skin] - entry, axis=1)
        disc = skin[(dist <= NEEDLE_DISC_MM) & ~self.mesh.fixed[skin]]
        if not len(disc):
            disc = skin[[int(np.argmin(np.where(self.mesh.fixed[skin], np.inf, dist)))]]
        dofs = (3 * disc[:, None] + np.arange(3)).ravel()
        cols = self.basis.node_columns(disc)  # K^-1 at the disc's dofs (each node's columns solved once)
        forces = np.linalg.solve(
            np.hstack([c[dofs] for c in cols]), np.tile(direction, len(disc))
        )  # the disc moved 1 mm along the needle
        gm = self.marker_green[dofs].T @ forces
        gl = (
            self.lesion_green[dofs].T @ forces
            if self.lesion_green is not None and self.lesion_green.shape[1]
            else np.zeros(3 * len(self.lesions_mm))
        )
        sc = np.sqrt(max(float(np.mean(gm * gm)), 1e-300))
        load = np.zeros(3 * len(self.mesh.nodes_mm))
        load[dofs] = forces / sc
        out = (gm / sc, gl / sc, load, 1.0 / sc)
        _cache_put(self.needle_cache, key, out, _NEEDLE_CACHE_SIZE - 1)  # room left for its nodal field
        nodal = sum(c @ forces[3 * i : 3 * i + 3] for i, c in enumerate(cols))
        _cache_put(
            self.needle_cache,
            (entry.tobytes(), direction.tobytes(), "disc-nodal"),
            nodal / sc,
            _NEEDLE_CACHE_SIZE,
        )
        return out

    @functools.cached_property
    def _skin_nodes(self) -> tuple[np.ndarray, np.ndarray]:
        return _skin_node_areas(self.mesh)

    def needle_nodal(self, needle: NeedleLoad) -> np.ndarray:
        """(3N,) the nodal field of the needle's (scaled) load: one solve, cached with the load."""
        if needle.expected:  # the displaced disc's field, solved with it
            disc = self.needle_cache.get(
                (needle.entry_mm.tobytes(), needle.direction.tobytes(), "disc-nodal")
            )
            if disc is not None:
                return disc
            return self.basis.solve(needle.load[:, None])[:, 0]
        key = (needle.entry_mm.tobytes(), needle.direction.tobytes())
        cached = self.needle_cache.get(key)
        if cached is not None and len(cached) == 4:
            return cached[3]
        u = self.basis.solve(needle.load[:, None])[:, 0]
        if cached is not None:
            self.needle_cache[key] = (*cached[:3], u)
        return u

    @property
    def n_markers(self) -> int:
        return len(self.markers_mm)

    def interpolate(self, nodal_u: np.ndarray, location: PointLocation) -> np.ndarray:
        """(K, 3) displacement at located points from nodal displacements (3N,)."""
        u = nodal_u.reshape(-1, 3)[self.mesh.tets[location.tet]]  # (K, 4, 3)
        return np.einsum("kj,kjd->kd", location.bary, u)

    def locate(self, points_mm: np.ndarray) -> PointLocation:
        """Where points sit in the mesh; points more than 0.5 mm outside it (markers, things on the skin) are
        attached like the markers (`attach`), so an interpolating fit maps the markers exactly."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if (
            self.lesion_location is not None
            and p.shape == self.lesions_mm.shape
            and np.array_equal(p, self.lesions_mm)
        ):
            return self.lesion_location  # the per-frame lesion map: located once
        if self.lesion_location is not None and len(p) == 1:
            hit = np.nonzero(np.all(self.lesions_mm == p[0], axis=1))[0]
            if len(hit):
                i = int(hit[0])
                loc = self.lesion_location
                return PointLocation(loc.tet[i : i + 1], loc.bary[i : i + 1], loc.distance_mm[i : i + 1])
        loc = self.mesh.locate(p)
        out = loc.distance_mm > 0.5
        if out.any():
            skin, _pts = self.mesh.skin_attachment(p[out], extrapolate=self.attach == "extrapolate")
            tet, bary = loc.tet.copy(), loc.bary.copy()
            tet[out], bary[out] = skin.tet, skin.bary
            loc = PointLocation(tet=tet, bary=bary, distance_mm=loc.distance_mm)
        return loc

    def point_terms(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, PointLocation]:
        """For K points: (F, 3K, 3n) covariance with the markers, (3K, p) polynomial part, (F, K, 3, 3) own."""
        loc = self.locate(points_mm)
        S = interpolation_matrix(self.mesh, loc)  # noqa: N806
        cov = np.stack([S @ c for c in self.node_cov])
        return cov, S @ self.node_poly, _own_covariance(self.basis, S, self.family_scale), loc


def _own_covariance(basis: FemBasis, S: sparse.csr_matrix, scale: np.ndarray) -> np.ndarray:  # noqa: N803
    """(F, K, 3, 3) prior covariance of the displacement at K located points (S (3K, 3N)), per family."""
    k = S.shape[0] // 3
    g = basis.solve(S.T.toarray())  # K^-1 S^T (3N, 3K)
    out = []
    for F, direct, sc in zip(basis.loads, basis.direct, scale, strict=True):  # noqa: N806
        b = (S @ F).T if direct else F.T @ g  # (q, 3K): S U^T
        full = b.T @ b / sc
        out.append(np.stack([full[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(k)]))
    return np.stack(out)


def build_fem_model(
    basis: FemBasis | TetMesh,
    markers_mm: np.ndarray,
    *,
    lesions_mm: np.ndarray | None = None,
    surface_mm: np.ndarray | None = None,
    grid_steps: int = 3,
    attach: str = "skin",
    **basis_kwargs,
) -> FemModel:
    """The FE registration model for one patient model: the basis (built here from a mesh when given one)
    attached to its markers, lesions and surface.

    The covariance between nodes and markers is U (S U)^T = K^-1 F F^T K^-1 S^T per family: two block solves
    with 3n right-hand sides (n markers), whatever the number of load patterns.

    Args:
        basis: `fem_basis(mesh)` (or a TetMesh: the basis is built with `basis_kwargs`).
        markers_mm: (n, 3) model markers, MRI frame (attached under their nearest skin points).
        lesions_mm: (L, 3) lesion centroids to precompute the expected error for (optional).
        surface_mm: (V, 3) surface vertices to precompute the warp for (optional).
        grid_steps: resolution of the family-weight grid searched per frame (0: equal weights only).
        attach: "skin" (a marker moves with its nearest skin point) or "extrapolate" (with the linear field of
            the tetrahedron under that point, extrapolated to its centre: exact for affine motions, but it
            amplifies the field's gradient in one thin boundary element).
    Returns:
        FemModel (build_s includes the basis when it was built here).
    """
    t0 = time.perf_counter()
    if isinstance(basis, TetMesh):
        basis = fem_basis(basis, **basis_kwargs)
    elif basis_kwargs:
        raise ValueError(f"basis options {sorted(basis_kwargs)} only apply when a TetMesh is given")
    mesh = basis.mesh
    markers = np.asarray(markers_mm, dtype=np.float64).reshape(-1, 3)
    if len(markers) < 3:
        raise ValueError(f"markers_mm: expected at least 3 markers, got {len(markers)}")
    if attach not in ("extrapolate", "skin"):
        raise ValueError(f"attach: expected 'extrapolate' or 'skin', got {attach!r}")
    loc = mesh.skin_attachment(markers, extrapolate=attach == "extrapolate")[0]
    Sm = interpolation_matrix(mesh, loc)  # noqa: N806
    centre = markers.mean(axis=0)
    if basis.polynomial == "rigid":
        node_poly = rigid_basis(mesh.nodes_mm, centre)
    elif basis.polynomial == "affine":
        node_poly = affine_basis(mesh.nodes_mm - centre)
    else:
        node_poly = np.zeros((3 * len(mesh.nodes_mm), 0))
    gm = basis.solve(
        Sm.T.toarray()
    )  # K^-1 S^T (3N, 3n): also the markers' response to any load (the needle's)
    node_cov, marker_cov, scales = [], [], []
    for F, direct in zip(basis.loads, basis.direct, strict=True):  # noqa: N806
        if direct:
            su = Sm @ F  # (3n, q)
            nc = F @ su.T
        else:
            su = (F.T @ gm).T  # S K^-1 F (3n, q)
            nc = basis.solve(F @ su.T)  # K^-1 F F^T K^-1 S^T (3N, 3n)
        mc = su @ su.T
        sc = float(np.mean(np.diag(mc)))  # unit mean marker variance: lambda is relative
        node_cov.append(nc / sc)
        marker_cov.append(mc / sc)
        scales.append(sc)
    nf = len(node_cov)
    lesions = (
        np.zeros((0, 3)) if lesions_mm is None else np.asarray(lesions_mm, dtype=np.float64).reshape(-1, 3)
    )
    model = FemModel(
        mesh=mesh,
        markers_mm=markers,
        poisson_ratio=basis.poisson_ratio,
        families=basis.families,
        centre_mm=centre,
        node_cov=np.stack(node_cov),
        marker_cov=np.stack(marker_cov),
        node_poly=node_poly,
        marker_poly=Sm @ node_poly,
        lesions_mm=lesions,
        lesion_cov=np.zeros((nf, 0, 3 * len(markers))),
        lesion_poly=np.zeros((0, node_poly.shape[1])),
        lesion_var=np.zeros((nf, 0, 3, 3)),
        lesion_location=None,
        surface_location=None,
        basis=basis,
        family_scale=np.array(scales),
        weight_grid=weight_grid(nf, grid_steps) if grid_steps > 0 else np.full((1, nf), 1.0 / nf),
        attach=attach,
        marker_green=gm,
    )
    if surface_mm is not None:
        sloc = model.locate(surface_mm)
        object.__setattr__(model, "surface_location", sloc)
        object.__setattr__(model, "surface_interp", interpolation_matrix(mesh, sloc))
        # the surface's distances to the markers: the hybrid's thin-plate part per frame is one product
        surface = np.asarray(surface_mm, dtype=np.float64).reshape(-1, 3)
        object.__setattr__(model, "surface_distances_mm", cdist(surface, markers))
    if len(lesions):
        cov, poly, own, lloc = model.point_terms(lesions)
        object.__setattr__(model, "lesion_cov", cov)
        object.__setattr__(model, "lesion_poly", poly)
        object.__setattr__(model, "lesion_var", own)
        object.__setattr__(model, "lesion_location", lloc)
        object.__setattr__(model, "lesion_green", basis.solve(interpolation_matrix(mesh, lloc).T.toarray()))
    object.__setattr__(model, "build_s", time.perf_counter() - t0)
    return model


@dataclass(frozen=True)
class FemFit:
    """One frame's FE registration (MRI frame residual field after the rigid pre-alignment).

    Attributes:
        model: the FemModel.
        used: (n,) bool markers used.
        weights: (F,) the load families' prior weights chosen for this frame.
        solution: the kernel system's solution (alpha: 3 per used marker, beta: the polynomial part).
        smoothing: the lambda used (the requested one, the nugget, and the markers' noise relative to the prior
            amplitude).
        nugget: the model-misfit nugget chosen by restricted likelihood (part of `smoothing`).
        tps_weight: the thin-plate kernel's weight in the prior ("hybrid"; 0 = the FE prior alone), in units of
            `tps_scale`: the kernel is -|x - m_j| tps_weight / tps_scale between a point x and the marker m_j.
        tps_scale: the thin-plate kernel's normalisation for the markers used (mm).
        needle: the tracked needle's load (None: no needle past the skin); needle_weight: its prior weight chosen
            by restricted likelihood (0: the needle term left out).
        static: which field fits the markers' static deformation (what is left after the needle's push): "fe"
            (the FE prior; `solution.beta` the rigid part) or "tps" (a thin-plate spline on the residuals, the FE
            families' weights 0: `solution.beta` its affine part [1, x, y, z] about `model.centre_mm`).
        loo_mm: (fe, tps) RMS leave-one-marker-out residuals of the two static fields, mm, when both were tried
            (`fit_fem(static="loo")`), else None.
    """

    model: FemModel
    used: np.ndarray
    weights: np.ndarray
    solution: KernelSolution
    smoothing: float = 0.0
    nugget: float = 0.0
    tps_weight: float = 0.0
    tps_scale: float = 1.0
    needle: NeedleLoad | None = None
    needle_weight: float = 0.0
    static: str = "fe"
    loo_mm: tuple[float, float] | None = None

    def _poly(self, points_mm: np.ndarray) -> np.ndarray:
        """(3K, p) the unpenalised part's basis at K points (the model's rigid part, or the TPS's affine part)."""
        return affine_basis(np.asarray(points_mm, dtype=np.float64).reshape(-1, 3) - self.model.centre_mm)

    def _cols(self) -> np.ndarray:
        return np.nonzero(np.repeat(self.used, 3))[0]

    @functools.cached_property
    def _alpha_full(self) -> np.ndarray:
        a = np.zeros(3 * self.model.n_markers)
        a[self._cols()] = self.solution.alpha
        return a

    @functools.cached_property
    def _needle_amount(self) -> float:
        """The needle load's fitted amount (scaled units): weight x its covariance with the markers x alpha."""
        if self.needle is None:
            return 0.0
        return self.needle.expected + self.needle_weight * float(self.needle.markers @ self._alpha_full)

    @functools.cached_property
    def _fe_nodal(self) -> np.ndarray:
        if self.static == "tps":
            u = self._poly(self.model.mesh.nodes_mm) @ self.solution.beta
        else:
            u = self.model.node_poly @ self.solution.beta
            for w, c in zip(self.weights, self.model.node_cov, strict=True):
                u += w * (c @ self._alpha_full)
        if self._needle_amount:
            u = u + self._needle_amount * self.model.needle_nodal(self.needle)
        return u

    def _tps(self, points_mm: np.ndarray, distances_mm: np.ndarray | None = None) -> np.ndarray:
        """(K, 3) the thin-plate part of the displacement at points (zero unless "hybrid"); `distances_mm`
        (K, n): the points' precomputed distances to every model marker."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if self.tps_weight == 0.0:
            return np.zeros_like(p)
        a = self.solution.alpha.reshape(-1, 3)
        r = cdist(p, self.model.markers_mm[self.used]) if distances_mm is None else distances_mm[:, self.used]
        return -(self.tps_weight / self.tps_scale) * (r @ a)

    @functools.cached_property
    def _nodal(self) -> np.ndarray:
        return self._fe_nodal + self._tps(self.model.mesh.nodes_mm).reshape(-1)

    def nodal(self) -> np.ndarray:
        """(3N,) nodal displacements (computed once per fit)."""
        return self._nodal

    def lesion_displacements(self) -> np.ndarray:
        """(L, 3) displacement of the model's precomputed lesions (no nodal field needed)."""
        m = self.model
        if self.static == "tps":
            u = self._poly(m.lesions_mm) @ self.solution.beta
        else:
            u = m.lesion_poly @ self.solution.beta
            for w, c in zip(self.weights, m.lesion_cov, strict=True):
                u = u + w * (c @ self._alpha_full)
        if self._needle_amount:
            u = u + self._needle_amount * self.needle.lesions
        return u.reshape(-1, 3) + self._tps(m.lesions_mm)

    def displacement(self, points_mm: np.ndarray, *, location: PointLocation | None = None) -> np.ndarray:
        """(K, 3) displacement at points (MRI frame) or at a precomputed location of those points."""
        m = self.model
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        if location is None and len(m.lesions_mm):
            hit = [np.nonzero(np.all(m.lesions_mm == q, axis=1))[0] for q in p]
            if all(len(h) for h in hit):  # the model's lesions: from their precomputed covariances
                return self.lesion_displacements()[[int(h[0]) for h in hit]]
        if location is not None and location is m.surface_location and m.surface_interp is not None:
            fe = (m.surface_interp @ self._fe_nodal).reshape(-1, 3)
            if m.surface_distances_mm is not None and len(p) == len(m.surface_distances_mm):
                return fe + self._tps(p, m.surface_distances_mm)
        else:
            loc = m.locate(p) if location is None else location
            fe = m.interpolate(self._fe_nodal, loc)
        return fe + self._tps(p)

    def point_terms(self, point_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(kx (3, 3n_used), px (3, p), kxx (3, 3)) at one point (precomputed lesions are looked up)."""
        cols = self._cols()
        p = np.asarray(point_mm, dtype=np.float64).reshape(3)
        m = self.model
        w = self.weights
        tps = 0.0
        if self.tps_weight:
            r = cdist(p.reshape(1, 3), m.markers_mm[self.used])
            tps = np.kron(
                -(self.tps_weight / self.tps_scale) * r, np.eye(3)
            )  # the kernel at zero distance: 0
        if len(m.lesions_mm):
            d = np.linalg.norm(m.lesions_mm - p, axis=1)
            i = int(np.argmin(d))
            if d[i] < 1e-6:
                s = slice(3 * i, 3 * i + 3)
                kx = np.einsum("f,fij->ij", w, m.lesion_cov[:, s][:, :, cols]) + tps
                kxx = np.einsum("f,fij->ij", w, m.lesion_var[:, i])
                if self.needle is not None and self.needle_weight:
                    g = self.needle.lesions[s]
                    kx = kx + self.needle_weight * np.outer(g, self.needle.markers[cols])
                    kxx = kxx + self.needle_weight * np.outer(g, g)
                return kx, self._poly(p) if self.static == "tps" else m.lesion_poly[s], kxx
        cov, poly, own, loc = m.point_terms(p.reshape(1, 3))
        if self.static == "tps":
            poly = self._poly(p)
        kx = np.einsum("f,fij->ij", w, cov[:, :, cols]) + tps
        kxx = np.einsum("f,fij->ij", w, own[:, 0])
        if self.needle is not None and self.needle_weight:
            g = m.interpolate(m.needle_nodal(self.needle), loc)[0]
            kx = kx + self.needle_weight * np.outer(g, self.needle.markers[cols])
            kxx = kxx + self.needle_weight * np.outer(g, g)
        return kx, poly, kxx


@dataclass(frozen=True)
class _VisibleSet:
    """What `fit_fem` precomputes for one set of visible markers and one search (grid of family weights, nuggets
    and thin-plate weights): everything but the markers' displacements, so a frame costs a few small products.

    cols: the used markers' dofs. covs (F, m, m), P (m, p): their prior covariances and polynomial part.
    Wp (m, k) or None: orthonormal basis of the complement of P (None: too few markers for the search).
    kt (m, m): the thin-plate kernel between them (scaled by tps_scale). candidates: (C, 3) rows (weight index,
    tau index) of the (weights x taus) search, with eig (C, k), vec (C, k, k) the eigendecompositions of the
    projected covariances. grid (W, F), taus (T,), nuggets (U,): the search."""

    cols: np.ndarray
    covs: np.ndarray
    P: np.ndarray  # noqa: N815
    Wp: np.ndarray | None  # noqa: N815
    kt: np.ndarray
    tps_scale: float
    grid: np.ndarray
    taus: np.ndarray
    nuggets: np.ndarray
    eig: np.ndarray
    vec: np.ndarray


# markers below which fit_fem(static="loo" or "tps") keeps the FE prior: leaving one of 5 out leaves 4, which the
# thin-plate spline's affine part interpolates exactly (no smoothing of what they measure)
MIN_LOO_MARKERS = 6
_VISIBLE_CACHE_SIZE = 64  # visible sets kept per FE model (a session sees a handful)


def _visible_set(
    model: FemModel,
    used: np.ndarray,
    weights: np.ndarray | None,
    nugget: float | None,
    tps_weight: float | None,
) -> _VisibleSet:
    """The cached `_VisibleSet` of these visible markers and this search (built on first use)."""
    key = (
        used.tobytes(),
        None if weights is None else weights.tobytes(),
        nugget,
        tps_weight,
    )
    cache = model.visible_cache
    hit = cache.get(key)
    if hit is not None:
        return hit
    cols = np.nonzero(np.repeat(used, 3))[0]
    covs = model.marker_cov[:, cols][:, :, cols]
    P = model.marker_poly[cols]  # noqa: N806
    m = len(cols)
    src = model.markers_mm[used]
    kt = np.kron(-cdist(src, src), np.eye(3))  # the thin-plate kernel between the used markers
    grid = model.weight_grid if weights is None else weights[None]
    nuggets = np.asarray(model.nugget_grid if nugget is None else (nugget,), dtype=np.float64)
    taus = np.asarray(TPS_WEIGHT_GRID if tps_weight is None else (tps_weight,), dtype=np.float64)
    Wp = None  # noqa: N806
    tps_scale = 1.0
    eig = vec = np.zeros((0, 0))
    if m > P.shape[1] + 1:
        q, _r = np.linalg.qr(np.hstack([P, np.eye(m)]))
        Wp = q[:, P.shape[1] : m]  # noqa: N806
        cw = Wp.T @ covs @ Wp  # (F, k, k): per family, projected once
        kw = (
            Wp.T @ kt @ Wp
        )  # positive definite: -r is conditionally positive definite, P holds the translations
        # the thin-plate kernel normalised like the FE families: the same mean variance of the projected residuals
        tps_scale = max(
            float(np.trace(kw)) / max(float(np.mean(np.trace(cw, axis1=1, axis2=2))), 1e-12), 1e-12
        )
        kw = kw / tps_scale
        fam = np.einsum("gf,fij->gij", grid, cw)  # (W, k, k)
        stack = (fam[None] + taus[:, None, None, None] * kw[None]).reshape(-1, *fam.shape[1:])  # (T W, k, k)
        eig, vec = np.linalg.eigh(stack)
    vs = _VisibleSet(cols, covs, P, Wp, kt / tps_scale, tps_scale, grid, taus, nuggets, eig, vec)
    _cache_put(cache, key, vs, _VISIBLE_CACHE_SIZE)
    return vs


def _restricted_loglik_eig(
    eig: np.ndarray,
    vec: np.ndarray,
    z: np.ndarray,
    nuggets: np.ndarray,
    b: np.ndarray | None = None,
    b_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Restricted (REML) log-likelihood of residuals whose projection z = Wp^T d (Wp an orthonormal basis of the
    complement of the polynomial part) has covariance s^2 (Cw + nu I + v b b^T), s^2 profiled out, from the
    eigendecompositions (eig (G, k), vec (G, k, k)) of the candidate Cw; b (k,) a rank-one term (the needle's load,
    projected) with the weights v in `b_weights` (V,), by the matrix determinant lemma and Sherman-Morrison (no
    decomposition per weight). Without b: one weight, 0.

    Returns ((G, U, V) log-likelihoods, -inf where the covariance is not positive definite; (G, U, V) the
    quadratic forms z^T (Cw + nu I + v b b^T)^-1 z)."""
    zt = np.einsum("gki,k->gi", vec, z)  # (G, k)
    ev = eig[:, None, :] + np.asarray(nuggets, dtype=np.float64)[None, :, None]  # (G, U, k)
    ok = np.all(ev > 1e-12 * np.maximum(np.max(np.abs(ev), axis=2, keepdims=True), 1e-300), axis=2)
    ev = np.where(ok[..., None], ev, 1.0)
    q = np.sum(zt[:, None, :] ** 2 / ev, axis=2)[..., None]  # (G, U, 1)
    logdet = np.sum(np.log(ev), axis=2)[..., None]
    if b is not None and b_weights is not None:
        v = np.asarray(b_weights, dtype=np.float64)[None, None, :]
        bt = np.einsum("gki,k->gi", vec, b)[:, None, :]  # (G, 1, k)
        azb = np.sum(zt[:, None, :] * bt / ev, axis=2)[..., None]
        abb = np.sum(bt * bt / ev, axis=2)[..., None]
        q = q - v * azb**2 / (1.0 + v * abb)
        logdet = logdet + np.log1p(v * abb)
    ll = -0.5 * len(z) * np.log(np.maximum(q, 1e-300)) - 0.5 * logdet
    return np.where(ok[..., None] & (q > 0), ll, -np.inf), q


def fit_fem(
    model: FemModel,
    residuals_mm: np.ndarray,
    used: np.ndarray,
    *,
    smoothing: float = 0.0,
    weights: np.ndarray | None = None,
    noise_mm: float = 0.0,
    nugget: float | None = None,
    tps_weight: float | None = 0.0,
    needle: NeedleLoad | None = None,
    needle_weight: float | None = None,
    static: str = "fe",
) -> FemFit:
    """Fit the FE field to the used markers' residual displacements.

    Everything that does not depend on the displacements (the used markers' covariances, the projection on the
    complement of the polynomial part, the eigendecompositions of every candidate of the weight search) is
    cached per visible set on the model (`FemModel.visible_cache`): a frame with a visible set seen before costs
    a few small products, the likelihoods of the search and one bordered solve.

    Args:
        model: FemModel for this patient.
        residuals_mm: (n_used, 3) marker displacements after the rigid pre-alignment, MRI frame.
        used: (n,) bool which model markers these are.
        smoothing: lambda >= 0 added to the (unit mean) marker covariance (0 with nugget 0 interpolates the
            markers).
        weights: (F,) the load families' prior weights; None: the point of `model.weight_grid` with the largest
            restricted likelihood of these residuals (the kind of load that explains the markers best).
        noise_mm: per-axis standard deviation of the markers' localisation noise, mm: added to the marker
            covariance relative to the prior amplitude that the residuals show (so noisy markers are smoothed,
            not interpolated); 0 = exact markers.
        nugget: the model-misfit nugget (relative to the unit mean marker variance); None: the value of
            `NUGGET_GRID` with the largest restricted likelihood, searched with the weights.
        tps_weight: weight of a thin-plate kernel added to the FE prior (the "hybrid" registration: a TPS on what
            the FE prior leaves at the markers); None: the value of `TPS_WEIGHT_GRID` with the largest restricted
            likelihood; 0: the FE prior alone ("fem").
        needle: the tracked needle's load (`FemModel.needle_load`): its expected push (`NeedleLoad.expected`)
            taken off the residuals first and added to the field, and a rank-one term around it added to the
            prior with the weight `needle_weight`; None: no needle term.
        needle_weight: the needle term's prior weight (relative to the families'); None: the value of
            `NEEDLE_WEIGHT_GRID` with the largest restricted likelihood, searched with the others.
        static: the field for what the needle's push leaves at the markers (`FemFit.static`): "fe" (the FE
            prior), "tps" (a thin-plate spline with its affine part, lambda `smoothing` in mm; the FE prior when
            fewer than `MIN_LOO_MARKERS` markers are used) or "loo" (whichever of the two predicts each marker from
            the others better: the smaller RMS leave-one-out residual).
    """
    if static not in ("fe", "tps", "loo"):
        raise ValueError(f"static: expected 'fe', 'tps' or 'loo', got {static!r}")
    u = np.asarray(used, dtype=bool)
    if u.shape != (model.n_markers,):
        raise ValueError(
            f"used: expected {model.n_markers} flags like the FE model's markers, got shape {u.shape}"
        )
    d = np.asarray(residuals_mm, dtype=np.float64).reshape(-1)
    if not np.isfinite(noise_mm) or noise_mm < 0:
        raise ValueError(f"noise_mm: expected a number >= 0, got {noise_mm!r}")
    for name, v in (("nugget", nugget), ("tps_weight", tps_weight), ("needle_weight", needle_weight)):
        if v is not None and not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected a number >= 0 or None, got {v!r}")
    w_given = None
    if weights is not None:
        w_given = np.asarray(weights, dtype=np.float64)
        if w_given.shape != (len(model.families),) or np.any(w_given < 0) or not w_given.sum() > 0:
            raise ValueError(f"weights: expected {len(model.families)} non-negative weights, got {weights!r}")
    vs = _visible_set(
        model,
        u,
        w_given,
        None if nugget is None else float(nugget),
        None if tps_weight is None else float(tps_weight),
    )
    if len(d) != len(vs.cols):
        raise ValueError(
            f"residuals_mm: expected {len(vs.cols) // 3} rows (the used markers), got {len(d) // 3}"
        )
    if needle is not None and (needle.markers.shape != (3 * model.n_markers,)):
        raise ValueError(f"needle: expected a load of this FE model's {model.n_markers} markers")
    lam = float(smoothing)
    grid, nuggets, taus = vs.grid, vs.nuggets, vs.taus
    b_used = None if needle is None else needle.markers[vs.cols]
    if b_used is not None and needle.expected:
        d = d - needle.expected * b_used  # the expected push explained first; the field fits what is left
    if b_used is None:
        needles = np.zeros(1)
    else:
        needles = np.asarray(
            NEEDLE_WEIGHT_GRID if needle_weight is None else (needle_weight,), dtype=np.float64
        )
    w, nug, tau, wn = grid[0], float(nuggets[0]), float(taus[0]), float(needles[0])
    qform = None
    if vs.Wp is not None:
        z = vs.Wp.T @ d  # the residuals on the complement of the polynomial part
        ll, qform = _restricted_loglik_eig(
            vs.eig,
            vs.vec,
            z,
            lam + nuggets + 1e-9,
            None if b_used is None else vs.Wp.T @ b_used,
            needles,
        )  # (T W, U, V)
        g_best, j, v = np.unravel_index(int(np.argmax(ll)), ll.shape)
        qform = float(qform[g_best, j, v]) / len(z)
        tau, w = float(taus[g_best // len(grid)]), grid[g_best % len(grid)]
        nug, wn = float(nuggets[j]), float(needles[v])
    else:  # too few markers to tell the misfit from the field: the FE prior alone, no nugget
        nug, tau, wn = (
            (0.0 if nugget is None else float(nugget)),
            (0.0 if tps_weight is None else float(tps_weight)),
            (0.0 if needle_weight is None else float(needle_weight)),
        )
    lam += nug
    C = np.einsum("f,fij->ij", w, vs.covs) + tau * vs.kt  # noqa: N806
    if wn and b_used is not None:
        C = C + wn * np.outer(b_used, b_used)  # noqa: N806
    if noise_mm > 0 and qform is not None:
        # the prior amplitude the residuals show (profiled REML estimate), then noise relative to it
        lam += noise_mm**2 / max(qform, 1e-12)
    sol = solve_kernel(C, vs.P, d, smoothing=lam)
    if static != "fe" and int(u.sum()) >= MIN_LOO_MARKERS:
        # the thin-plate spline on the same residuals (the push taken off): -|m_i - m_j| (x) I3, affine part
        tps = _tps_static(model, vs, u, float(smoothing), d)
        # plain cross-validation: the smaller RMS leave-one-out residual (a paired test that asked the TPS to win by
        # 2 standard errors kept the FE prior nearly always: small regime, seed 0, 0.92 (max 2.05) mm against the
        # plain rule's 0.70 (1.36); TPS 0.98 (1.53))
        loo = (_rms_rows(sol.loo_residuals()), _rms_rows(tps.loo_residuals()))
        if static == "tps" or loo[1] < loo[0]:
            return FemFit(
                model=model,
                used=u,
                weights=np.zeros_like(w),
                solution=tps,
                smoothing=float(smoothing),
                tps_weight=1.0,
                tps_scale=1.0,
                needle=needle if (needle is not None and needle.expected) else None,
                static="tps",
                loo_mm=loo,
            )
    else:
        loo = None
    return FemFit(
        model=model,
        used=u,
        weights=w,
        solution=sol,
        smoothing=lam,
        nugget=nug,
        tps_weight=tau,
        tps_scale=vs.tps_scale,
        needle=needle if (wn or (needle is not None and needle.expected)) else None,
        needle_weight=wn if needle is not None else 0.0,
        loo_mm=loo,
    )


def _tps_static(
    model: FemModel, vs: _VisibleSet, used: np.ndarray, smoothing: float, d: np.ndarray
) -> KernelSolution:
    """The thin-plate spline (-|m_i - m_j| (x) I3 with its affine part about the model's centre) fitted to the used
    markers' residuals d: its bordered system's inverse depends only on the visible set and lambda, so it is solved
    once per set (kept in `FemModel.visible_cache`) and a frame costs one product."""
    key = ("tps-static", used.tobytes(), smoothing)
    cache = model.visible_cache
    empty = cache.get(key)
    if empty is None:
        empty = solve_kernel(
            vs.kt * vs.tps_scale,
            affine_basis(model.markers_mm[used] - model.centre_mm),
            np.zeros(len(vs.cols)),
            smoothing=smoothing,
        )
        _cache_put(cache, key, empty, _VISIBLE_CACHE_SIZE)
    sol = empty.minv[:, : len(d)] @ d
    return KernelSolution(minv=empty.minv, alpha=sol[: len(d)], beta=sol[len(d) :])


def _rms_rows(v: np.ndarray) -> float:
    """RMS length of the rows of v (n, 3)."""
    return float(np.sqrt(np.mean(np.sum(np.asarray(v) ** 2, axis=1))))


PUSH_REFERENCE_FRAMES = (
    10  # the push reference averages the markers over up to this many frames before the entry
)
MIN_PUSH_MARKERS = 4  # markers seen both before the entry and now, below which the push is not measured


@dataclass(frozen=True)
class PushReference:
    """The markers' residual displacements (after the rigid pre-alignment, MRI frame) while the tracked needle's
    tip was outside the skin: where they sat before the needle pushed (`update_push_reference`).

    Attributes:
        residuals_mm: (n, 3) per model marker, the running mean over the last frames it was seen in (up to
            `PUSH_REFERENCE_FRAMES`); NaN rows: not seen before the entry.
        frames: (n,) how many frames each row averages.
    """

    residuals_mm: np.ndarray
    frames: np.ndarray


def update_push_reference(
    previous: PushReference | None, residuals_mm: np.ndarray, *, tip_outside: bool
) -> PushReference | None:
    """The push reference after this frame: this frame's marker residuals `residuals_mm` ((n, 3), NaN rows = not
    found) averaged in while the needle's tip is outside the skin; unchanged once it is in (the markers then
    move with the push, which `measure_push` sizes against the reference)."""
    r = np.asarray(residuals_mm, dtype=np.float64)
    if not tip_outside:
        return previous
    seen = np.all(np.isfinite(r), axis=1)
    if previous is None or previous.residuals_mm.shape != r.shape:
        ref, frames = np.full(r.shape, np.nan), np.zeros(len(r), dtype=np.int64)
    else:
        ref, frames = previous.residuals_mm.copy(), previous.frames.copy()
    frames[seen] = np.minimum(frames[seen] + 1, PUSH_REFERENCE_FRAMES)
    new = seen & ~np.all(np.isfinite(ref), axis=1)
    ref[new] = r[new]
    old = seen & ~new
    ref[old] += (r[old] - ref[old]) / frames[old, None]
    return PushReference(ref, frames)


def measure_push(
    model: FemModel, needle: NeedleLoad, residuals_mm: np.ndarray, reference: PushReference | None
) -> float | None:
    """The needle's push measured now, mm along the needle at its skin entry: how far the markers moved since the
    tip entered the skin (their residuals now minus the reference's, both after their frame's rigid
    pre-alignment), fitted by least squares as the push's marker field (`needle`, a `FemModel.needle_load` with
    push_mm=1 and ramp=False: its disc displaced 1 mm) plus a linearised rigid motion. None when fewer than
    `MIN_PUSH_MARKERS` markers were seen both before the entry and now, or the push's field does not reach them.

    Why the change since the entry and not the markers themselves: what moved the markers between the MRI and
    the room (gravity, positioning, compression) does not change while the needle goes in; the change is the
    push's alone (plus rigid motion and noise), so one number fits it. The markers themselves mix the push with
    those loads, and their restricted likelihood could not weigh it (see `NEEDLE_PUSH_MM`). No law of how the push
    grows with depth is assumed: each frame measures the push it sees. Negative fits (the markers moved against
    the needle) give 0."""
    r = np.asarray(residuals_mm, dtype=np.float64)
    if reference is None or reference.residuals_mm.shape != r.shape or not needle.expected:
        return None
    both = np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(reference.residuals_mm), axis=1)
    if int(both.sum()) < MIN_PUSH_MARKERS:
        return None
    change = (r[both] - reference.residuals_mm[both]).reshape(-1)
    field_mm = (needle.expected * needle.markers).reshape(-1, 3)[both].reshape(-1)  # per mm of push
    rigid = rigid_basis(model.markers_mm[both], model.markers_mm[both].mean(axis=0))
    A = np.column_stack([field_mm, rigid])  # noqa: N806
    coef, *_ = np.linalg.lstsq(A, change, rcond=None)
    if not np.isfinite(coef[0]):
        return None
    return max(float(coef[0]), 0.0)


def push_reference_step(
    model: FemModel,
    previous: PushReference | None,
    T_camera_mri: np.ndarray,  # noqa: N803
    markers_camera: np.ndarray,
    tip_camera: np.ndarray,
    axis_camera: np.ndarray,
) -> PushReference | None:
    """One tracked frame's update of the push reference (`update_push_reference`): the markers `markers_camera`
    ((n, 3) camera frame, NaN rows = not found) brought into the MRI frame by the frame's rigid pre-alignment
    `T_camera_mri`, their residuals from the model's markers, averaged in while the tracked tip is outside the
    skin."""
    T_mri_camera = invert_transform(T_camera_mri)  # noqa: N806
    residuals = apply_transform(T_mri_camera, markers_camera) - model.markers_mm
    tip = apply_transform(T_mri_camera, np.asarray(tip_camera, dtype=np.float64).reshape(3))
    axis = T_mri_camera[:3, :3] @ np.asarray(axis_camera, dtype=np.float64).reshape(3)
    outside = not model.tip_past_skin(tip, axis)
    return update_push_reference(previous, residuals, tip_outside=outside)


def fem_model_for(model, *, basis: FemBasis | None = None, **basis_kwargs) -> FemModel:
    """The FE registration model of a `mri.model.PatientModel` (its tetmesh, markers, lesions and surface).

    `basis`: a prebuilt `fem_basis` of the model's tetmesh (several marker layouts on one mesh share it).

    Raises:
        ValueError when the patient model has no tetrahedral mesh (a MODEL.json made before it: segment again).
    """
    if getattr(model, "tetmesh", None) is None:
        raise ValueError("patient model has no tetrahedral mesh (segment the scan again to add one)")
    if basis is not None and basis.mesh is not model.tetmesh:
        raise ValueError("basis: built for another mesh than the patient model's tetmesh")
    return build_fem_model(
        model.tetmesh if basis is None else basis,
        model.markers_mm,
        lesions_mm=np.array([les.centroid_mm for les in model.lesions]).reshape(-1, 3),
        surface_mm=None if model.surface is None else model.surface.vertices_mm,
        **basis_kwargs,
    )
