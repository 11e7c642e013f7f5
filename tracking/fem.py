"""Finite-element registration: the breast as a linear-elastic body on its tetrahedral mesh, driven by the markers.

Why not impose the markers' displacements as point constraints: in 3-D the elastic energy of a point
displacement vanishes as the mesh is refined (a point load's field is ~1/r), so the minimum-energy field that
meets a few point constraints is a set of spikes at the markers that leaves the lesion almost unmoved. What moves a
breast between the MRI and the room are distributed loads: gravity (a body force), plates or hands and the needle
on patches of skin. So the model's prior is: unknown smooth loads f = F c on the mesh (a uniform and a linearly
varying body force in every direction, and Gaussian traction patches over the skin), the chest wall fixed, and the
resulting displacement u = K^-1 F c (K the stiffness of homogeneous linear-elastic tissue with Poisson ratio nu).
With c ~ N(0, s^2 I) the displacements are a Gaussian process whose covariance is the FE response,
cov(u) = s^2 U U^T, U = K^-1 F. Registration is then kriging with that covariance:
1. rigid pre-alignment on the markers (Kabsch: global rotations of any size are exact, the linear model only sees
   the residual), residual marker displacements d in the MRI frame;
2. the bordered kernel system (`tracking.kernel`) with the FE covariance between the markers and an unpenalised
   affine part (the chest wall's pose, left free by the pre-alignment's errors, and a global linear strain: on
   12 analytic-tissue trials its mean lesion error was 1.4 mm against 2.6 mm with a linearised-rigid part);
3. nodal displacements u = G[:, visible] alpha + Phi beta, G = U (S U)^T the precomputed node-marker covariance;
   lesions, surface vertices and any point are moved by barycentric interpolation.
Everything that depends on the mesh is precomputed once (`build_fem_model`, seconds); per frame the work is one
(3n + 6) dense solve and a (3N, 3n) product, well under a millisecond. The lesion estimate is linear in the
marker displacements for a fixed visible set.

The markers sit on the skin (their centres a few mm outside it): each is attached to the boundary tetrahedron
under its nearest skin point, whose linear field is extrapolated out to the marker's centre.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from mri.tetmesh import PointLocation, TetMesh
from tracking.kernel import KernelSolution, affine_basis, rigid_basis, solve_kernel

DEFAULT_POISSON = 0.45


def shape_gradients(mesh: TetMesh) -> tuple[np.ndarray, np.ndarray]:
    """(T, 4, 3) gradients of the four linear shape functions per tetrahedron, and (T,) volumes (mm^3)."""
    x = mesh.nodes_mm[mesh.tets]  # (T, 4, 3)
    e = x[:, 1:] - x[:, :1]
    inv = np.linalg.inv(e)  # rows of inv(E)^T are the gradients of bary 1..3: grad = inv(E) columns
    g123 = np.transpose(inv, (0, 2, 1))
    g = np.concatenate([-g123.sum(axis=1, keepdims=True), g123], axis=1)
    return g, np.linalg.det(e) / 6.0


def linear_stiffness(
    mesh: TetMesh, *, young: float = 1.0, poisson_ratio: float = DEFAULT_POISSON
) -> sparse.csr_matrix:
    """(3N, 3N) stiffness of isotropic linear elasticity on linear tetrahedra (dof 3 * node + component)."""
    if not 0.0 <= poisson_ratio < 0.5:
        raise ValueError(f"poisson_ratio: expected 0 <= nu < 0.5, got {poisson_ratio!r}")
    lam = young * poisson_ratio / ((1 + poisson_ratio) * (1 - 2 * poisson_ratio))
    mu = young / (2 * (1 + poisson_ratio))
    g, vol = shape_gradients(mesh)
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


def _skin_patch_loads(mesh: TetMesh, n_patches: int, radius_mm: float) -> np.ndarray:
    """(3N, 3 P) Gaussian traction patches over the skin (unit total force each, in x, y, z)."""
    faces, _owner = mesh.skin_faces()
    tri = mesh.nodes_mm[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    node_area = np.bincount(faces.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(mesh.nodes_mm))
    skin = np.nonzero(node_area > 0)[0]
    pts = mesh.nodes_mm[skin]
    # farthest-point sampling of the patch centres (deterministic: start at the most anterior skin node)
    h = (pts - mesh.chest_point_mm) @ mesh.anterior
    chosen = [int(np.argmax(h))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < min(n_patches, len(skin)):
        j = int(np.argmax(d))
        chosen.append(j)
        d = np.minimum(d, np.linalg.norm(pts - pts[j], axis=1))
    centres = pts[chosen]
    w = np.exp(-0.5 * (np.linalg.norm(pts[:, None, :] - centres[None, :, :], axis=2) / radius_mm) ** 2)
    w *= node_area[skin, None]
    w /= np.maximum(w.sum(axis=0, keepdims=True), 1e-12)
    out = np.zeros((3 * len(mesh.nodes_mm), 3 * len(centres)))
    for c in range(3):
        out[3 * skin + c, c::3] = w
    return out


def _body_loads(mesh: TetMesh, order: int = 1) -> np.ndarray:
    """(3N, 3 m) body forces: uniform in x, y, z, and varying with position up to `order` (lumped)."""
    _g, vol = shape_gradients(mesh)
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
class FemModel:
    """Everything precomputed for FE registration of one patient model (MRI frame, mm).

    Attributes:
        mesh: the tetrahedral mesh.
        markers_mm: (n, 3) the model's markers (MODEL.json order).
        poisson_ratio: of the homogeneous linear-elastic tissue.
        centre_mm: (3,) the centre of the linearised rigid motions (the markers' centroid).
        node_cov: (3N, 3n) covariance between nodal displacements and marker displacements (unit amplitude).
        marker_cov: (3n, 3n) covariance between the markers' displacements.
        node_rigid: (3N, p) nodal displacements of the unpenalised part (affine: 12, rigid: 6, none: 0).
        marker_rigid: (3n, p) the same at the markers.
        lesions_mm: (L, 3) lesions precomputed for the expected error; lesion_cov (3L, 3n), lesion_rigid (3L, p),
            lesion_var (L, 3, 3) their covariance with the markers and their own.
        lesion_location, surface_location: where the lesions and the surface vertices sit in the mesh (or None).
        build_s: seconds this model took to build (with its basis when built together).
    """

    mesh: TetMesh
    markers_mm: np.ndarray
    poisson_ratio: float
    centre_mm: np.ndarray
    node_cov: np.ndarray
    marker_cov: np.ndarray
    node_rigid: np.ndarray
    marker_rigid: np.ndarray
    lesions_mm: np.ndarray
    lesion_cov: np.ndarray
    lesion_rigid: np.ndarray
    lesion_var: np.ndarray
    lesion_location: PointLocation | None
    surface_location: PointLocation | None
    node_basis: np.ndarray = field(repr=False)  # (3N, q) the load responses U (scaled): cov = U U^T
    build_s: float = 0.0

    @property
    def n_markers(self) -> int:
        return len(self.markers_mm)

    def interpolate(self, nodal_u: np.ndarray, location: PointLocation) -> np.ndarray:
        """(K, 3) displacement at located points from nodal displacements (3N,)."""
        u = nodal_u.reshape(-1, 3)[self.mesh.tets[location.tet]]  # (K, 4, 3)
        return np.einsum("kj,kjd->kd", location.bary, u)

    def locate(self, points_mm: np.ndarray) -> PointLocation:
        """Where points sit in the mesh; points more than 0.5 mm outside it (markers, things on the skin) are
        attached like the markers: to the tetrahedron under their nearest skin point, its linear field
        extrapolated out to them (so an interpolating fit maps the markers exactly, and affine motions exactly)."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        loc = self.mesh.locate(p)
        out = loc.distance_mm > 0.5
        if out.any():
            skin, _pts = self.mesh.skin_attachment(p[out], extrapolate=True)
            tet, bary = loc.tet.copy(), loc.bary.copy()
            tet[out], bary[out] = skin.tet, skin.bary
            loc = PointLocation(tet=tet, bary=bary, distance_mm=loc.distance_mm)
        return loc

    def point_covariance(
        self, points_mm: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, PointLocation]:
        """For K points: (3K, 3n) covariance with the markers, (3K, p) polynomial part, (K, 3, 3) own covariance."""
        loc = self.locate(points_mm)
        S = interpolation_matrix(self.mesh, loc)  # noqa: N806
        ub = S @ self.node_basis  # (3K, q)
        cov = S @ self.node_cov
        own = np.einsum("kiq,kjq->kij", ub.reshape(-1, 3, ub.shape[1]), ub.reshape(-1, 3, ub.shape[1]))
        return cov, S @ self.node_rigid, own, loc


@dataclass(frozen=True)
class FemBasis:
    """The marker-independent part of the FE model: load responses of the mesh (one factorisation).

    Attributes:
        mesh: the tetrahedral mesh. poisson_ratio: of the tissue.
        node_basis: (3N, q) nodal displacements of the prior's load patterns, scaled so the displacement
            covariance is node_basis @ node_basis.T (unit mean variance over the skin nodes).
        polynomial: "affine" (12 modes), "rigid" (6 linearised rigid motions) or "none": the unpenalised part.
        build_s: seconds the assembly, factorisation and solves took.
    """

    mesh: TetMesh
    poisson_ratio: float
    node_basis: np.ndarray = field(repr=False)
    polynomial: str = "affine"
    build_s: float = 0.0


def fem_basis(
    mesh: TetMesh,
    *,
    poisson_ratio: float = DEFAULT_POISSON,
    n_patches: int = 48,
    patch_radius_mm: float = 15.0,
    body_share: float = 0.5,
    body_order: int = 1,
    polynomial: str = "affine",
) -> FemBasis:
    """Assemble and factorise the stiffness, solve for the prior's load patterns (the seconds-long part).

    Args:
        mesh: tetrahedral mesh (chest wall fixed).
        poisson_ratio: of the tissue (the Young modulus cancels: only the shape of the responses matters).
        n_patches, patch_radius_mm: skin traction patches of the load prior.
        body_share: fraction of the prior variance (mean over the skin) given to body forces (rest: patches).
        body_order: body forces up to this polynomial order in position (0: uniform, 1: + linear, 2: + quadratic).
        polynomial: the unpenalised part: "affine" (the chest wall's pose and a global linear deformation are
            free), "rigid" (only its pose) or "none" (the chest wall fixed where the rigid pre-alignment put it).
    """
    if not 0.0 < body_share < 1.0:
        raise ValueError(f"body_share: expected 0 < share < 1, got {body_share!r}")
    if polynomial not in ("affine", "rigid", "none"):
        raise ValueError(f"polynomial: expected 'affine', 'rigid' or 'none', got {polynomial!r}")
    t0 = time.perf_counter()
    K = linear_stiffness(mesh, poisson_ratio=poisson_ratio)  # noqa: N806
    free = np.repeat(~mesh.fixed, 3)
    lu = splu(K[free][:, free].tocsc(), permc_spec="COLAMD")
    faces, _owner = mesh.skin_faces()
    skin_dof = (3 * np.unique(faces)[:, None] + np.arange(3)).ravel()
    bases = []
    for F in (_body_loads(mesh, body_order), _skin_patch_loads(mesh, n_patches, patch_radius_mm)):  # noqa: N806
        U = np.zeros((K.shape[0], F.shape[1]))  # noqa: N806
        U[free] = lu.solve(np.asarray(F[free]))
        mv = 3.0 * float(np.mean(np.sum(U[skin_dof] ** 2, axis=1)))  # mean 3-D variance over the skin
        bases.append(U / np.sqrt(max(mv, 1e-300)))
    basis = np.hstack([np.sqrt(body_share) * bases[0], np.sqrt(1.0 - body_share) * bases[1]])
    return FemBasis(mesh, float(poisson_ratio), basis, polynomial, time.perf_counter() - t0)


def build_fem_model(
    basis: FemBasis | TetMesh,
    markers_mm: np.ndarray,
    *,
    lesions_mm: np.ndarray | None = None,
    surface_mm: np.ndarray | None = None,
    **basis_kwargs,
) -> FemModel:
    """The FE registration model for one patient model: the basis (built here from a mesh when given one)
    attached to its markers, lesions and surface.

    Args:
        basis: `fem_basis(mesh)` (or a TetMesh: the basis is built with `basis_kwargs`).
        markers_mm: (n, 3) model markers, MRI frame (attached to their nearest skin points).
        lesions_mm: (L, 3) lesion centroids to precompute the expected error for (optional).
        surface_mm: (V, 3) surface vertices to precompute the warp for (optional).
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
    Sm = interpolation_matrix(mesh, mesh.skin_attachment(markers, extrapolate=True)[0])  # noqa: N806
    sb = Sm @ basis.node_basis
    centre = markers.mean(axis=0)
    if basis.polynomial == "rigid":
        node_rigid = rigid_basis(mesh.nodes_mm, centre)
    elif basis.polynomial == "affine":
        node_rigid = affine_basis(mesh.nodes_mm - centre)
    else:
        node_rigid = np.zeros((3 * len(mesh.nodes_mm), 0))
    scale = float(np.mean(np.einsum("ij,ij->i", sb, sb)))  # unit mean marker variance: lambda is relative
    nb = basis.node_basis / np.sqrt(scale)
    sb = sb / np.sqrt(scale)
    lesions = (
        np.zeros((0, 3)) if lesions_mm is None else np.asarray(lesions_mm, dtype=np.float64).reshape(-1, 3)
    )
    model = FemModel(
        mesh=mesh,
        markers_mm=markers,
        poisson_ratio=basis.poisson_ratio,
        centre_mm=centre,
        node_cov=nb @ sb.T,
        marker_cov=sb @ sb.T,
        node_rigid=node_rigid,
        marker_rigid=Sm @ node_rigid,
        lesions_mm=lesions,
        lesion_cov=np.zeros((0, 3 * len(markers))),
        lesion_rigid=np.zeros((0, node_rigid.shape[1])),
        lesion_var=np.zeros((0, 3, 3)),
        lesion_location=None,
        surface_location=None,
        node_basis=nb,
    )
    if surface_mm is not None:
        object.__setattr__(model, "surface_location", model.locate(surface_mm))
    if len(lesions):
        cov, rig, own, loc = model.point_covariance(lesions)
        object.__setattr__(model, "lesion_cov", cov)
        object.__setattr__(model, "lesion_rigid", rig)
        object.__setattr__(model, "lesion_var", own)
        object.__setattr__(model, "lesion_location", loc)
    object.__setattr__(model, "build_s", time.perf_counter() - t0)
    return model


@dataclass(frozen=True)
class FemFit:
    """One frame's FE registration (MRI frame residual field after the rigid pre-alignment).

    Attributes:
        model: the FemModel.
        used: (n,) bool markers used.
        solution: the kernel system's solution (alpha: 3 per used marker, beta: the polynomial part).
    """

    model: FemModel
    used: np.ndarray
    solution: KernelSolution

    def nodal(self) -> np.ndarray:
        """(3N,) nodal displacements."""
        cols = np.nonzero(np.repeat(self.used, 3))[0]
        return self.model.node_cov[:, cols] @ self.solution.alpha + self.model.node_rigid @ self.solution.beta

    def displacement(self, points_mm: np.ndarray, *, location: PointLocation | None = None) -> np.ndarray:
        """(K, 3) displacement at points (MRI frame) or at a precomputed location."""
        loc = self.model.locate(points_mm) if location is None else location
        return self.model.interpolate(self.nodal(), loc)

    def point_terms(self, point_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(kx (3, 3n_used), px (3, p), kxx (3, 3)) at one point (precomputed lesions are looked up)."""
        cols = np.nonzero(np.repeat(self.used, 3))[0]
        p = np.asarray(point_mm, dtype=np.float64).reshape(3)
        m = self.model
        if len(m.lesions_mm):
            d = np.linalg.norm(m.lesions_mm - p, axis=1)
            i = int(np.argmin(d))
            if d[i] < 1e-6:
                s = slice(3 * i, 3 * i + 3)
                return m.lesion_cov[s][:, cols], m.lesion_rigid[s], m.lesion_var[i]
        cov, rig, own, _loc = m.point_covariance(p.reshape(1, 3))
        return cov[:, cols], rig, own[0]


def fit_fem(model: FemModel, residuals_mm: np.ndarray, used: np.ndarray, *, smoothing: float = 0.0) -> FemFit:
    """Fit the FE field to the used markers' residual displacements.

    Args:
        model: FemModel for this patient.
        residuals_mm: (n_used, 3) marker displacements after the rigid pre-alignment, MRI frame.
        used: (n,) bool which model markers these are.
        smoothing: lambda >= 0 added to the (unit mean) marker covariance (0 interpolates the markers).
    """
    u = np.asarray(used, dtype=bool)
    if u.shape != (model.n_markers,):
        raise ValueError(
            f"used: expected {model.n_markers} flags like the FE model's markers, got shape {u.shape}"
        )
    cols = np.nonzero(np.repeat(u, 3))[0]
    sol = solve_kernel(
        model.marker_cov[np.ix_(cols, cols)], model.marker_rigid[cols], residuals_mm, smoothing=smoothing
    )
    return FemFit(model=model, used=u, solution=sol)


def fem_model_for(model, **basis_kwargs) -> FemModel:
    """The FE registration model of a `mri.model.PatientModel` (its tetmesh, markers, lesions and surface).

    Raises:
        ValueError when the patient model has no tetrahedral mesh (a MODEL.json made before it: segment again).
    """
    if getattr(model, "tetmesh", None) is None:
        raise ValueError("patient model has no tetrahedral mesh (segment the scan again to add one)")
    return build_fem_model(
        model.tetmesh,
        model.markers_mm,
        lesions_mm=np.array([les.centroid_mm for les in model.lesions]).reshape(-1, 3),
        surface_mm=None if model.surface is None else model.surface.vertices_mm,
        **basis_kwargs,
    )
