"""A large-deformation tissue simulator: heterogeneous neo-Hookean breast under gravity, plate compression and the
needle's push (a `TissueModel` for the simulated world).

Deliberately not the estimator's model (`tracking.fem`): its own mesh (built from the body's true geometry, not
from the segmentation: a grid in the hemi-ellipsoid's normalised coordinates, each cube split into five
tetrahedra with alternating parity, boundary nodes projected radially onto the skin), its own material
(compressible neo-Hookean, W = mu/2 (I1 - 3 - 2 ln J) + lambda/2 (ln J)^2, with stiffer fibroglandular regions
drawn per seed, stiff lesions and a stiff skin layer: the outer element layer), its own solver (Newton's method
with load stepping and a backtracking line search that keeps det F > 0, penalty contact for the plate), and
finite kinematics for the markers (a marker rides on its skin point and turns with the skin's rotation).

Loads (one room set-up per seed, `random_room`):
- gravity: the MRI is taken prone (gravity towards the nipple, the MRI shape is taken as the reference), the
  procedure is supine or tilted: the change of gravity (up to 2 g) acts as a body force on the tissue;
- a compression plate pressed into the breast from one side, or a hand (a 40 mm sphere: the palm) pressed into it
  (penalty contact, 5-20 mm beyond first contact);
- the chest wall is fixed; the whole patient is then moved rigidly (repositioning, up to 20 deg);
- the needle's push: skin nodes within `contact_radius_mm` of the entry point are displaced by the push.
Precomputed per room set-up (`HyperelasticTissue.simulate`, tens of seconds): the static room state, then the push
at a few magnitudes (the load steps), plus two sideways pushes; `deform` interpolates between them, so the demo
stays real-time (only the push changes during a procedure). The push sits where the needle enters the skin: given
where the needle comes from (the guide) and what it aims at, the skin point that the static state moved onto that
line (`tracking.sim.tissue.skin_entry`), not the planned entry of the undeformed MRI (up to 20 mm away).

What it leaves out: viscoelasticity and preconditioning, friction and the hand's own softness (plate and palm are
rigid and frictionless), the pectoral muscle's own deformation and sliding
(the chest wall is fixed), the stress in the prone MRI shape (taken as stress-free), friction and tissue cutting
by the needle (the push is a displacement of a skin disc), anisotropy (Cooper's ligaments), breathing.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu

from mri.tetmesh import TetMesh, _orient, boundary_nodes, chest_frame
from tracking.geometry import perpendicular_basis, unit
from tracking.sim.tissue import BreastBody, reposition, skin_entry, tissue_points

RHO_KG_MM3 = 1.0e-6  # soft tissue ~ 1000 kg/m^3
G_MM_S2 = 9810.0


class NotConverged(RuntimeError):
    """Newton's method did not reach the tolerance at some load step, even after splitting it."""


@dataclass(frozen=True)
class RoomSetup:
    """The static loads between the prone MRI and the procedure (MRI frame).

    Attributes:
        gravity_room: (3,) unit direction of gravity in the room, MRI frame (the MRI's is `body.anterior`).
        gravity_scale: multiplies the gravity change (0 = same as in the MRI).
        plate_normal: (3,) unit direction the compression plate pushes along (into the breast).
        plate_mm: how far the plate (or hand) is pressed in beyond first contact, mm (0 = no compression).
        indenter: "plate" (a plane) or "hand" (a sphere of `hand_radius_mm`, the palm) along `plate_normal`.
        rotation_deg: (3,) rigid rotation vector of the patient about the breast centre, degrees.
        translation_mm: (3,) rigid translation.
        fat_kpa: Young modulus of fat, kPa; gland_ratio, skin_ratio, lesion_ratio: other tissues relative to fat.
        material_seed: seed of the fibroglandular pattern.
    """

    gravity_room: np.ndarray
    gravity_scale: float = 1.0
    plate_normal: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    plate_mm: float = 0.0
    rotation_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))
    translation_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    fat_kpa: float = 3.0
    gland_ratio: float = 5.0
    skin_ratio: float = 12.0
    lesion_ratio: float = 10.0
    material_seed: int = 0
    indenter: str = "plate"
    hand_radius_mm: float = 40.0

    def __post_init__(self) -> None:
        if self.indenter not in ("plate", "hand"):
            raise ValueError(f"indenter: expected 'plate' or 'hand', got {self.indenter!r}")
        for name in ("gravity_room", "plate_normal", "rotation_deg", "translation_mm"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "gravity_room", unit(self.gravity_room))
        object.__setattr__(self, "plate_normal", unit(self.plate_normal))
        for name in ("gravity_scale", "plate_mm"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise ValueError(f"{name}: expected a number >= 0, got {getattr(self, name)!r}")
        for name in ("fat_kpa", "gland_ratio", "skin_ratio", "lesion_ratio"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected a positive number, got {getattr(self, name)!r}")


def random_room(rng: np.random.Generator, body: BreastBody, *, scale: float = 1.0) -> RoomSetup:
    """A plausible room set-up: supine to 60 deg tilted (gravity change 1-2 g), a plate or a hand pressed in 5-20 mm
    on two thirds of the set-ups (a 20 % compression of this breast is ~15-20 mm), a rigid repositioning up to
    20 deg, fat 0.5-1.5 kPa, glands 2-6x, skin layer 4-12x, lesions 5-15x stiffer.

    Args:
        rng: random generator. body: the breast. scale: multiplies gravity change, plate depth and rigid motion.
    """
    a = body.anterior
    side = unit(np.cross(a, rng.normal(size=3)))
    tilt = np.radians(rng.uniform(0.0, 60.0))
    g_room = unit(-np.cos(tilt) * a + np.sin(tilt) * side)  # supine: gravity towards the chest (-anterior)
    pn = unit(np.cross(a, rng.normal(size=3)))  # plates press from the side (medio-lateral-ish)
    kind = int(rng.integers(3))  # 0: no compression, 1: a plate, 2: a hand
    plate = float(rng.uniform(5.0, 20.0)) if kind else 0.0
    rot = rng.uniform(0.0, 20.0) * unit(rng.normal(size=3))
    trans = rng.uniform(0.0, 10.0) * unit(rng.normal(size=3))
    return RoomSetup(
        gravity_room=g_room,
        gravity_scale=float(scale * rng.uniform(0.5, 1.0)),
        plate_normal=pn,
        plate_mm=scale * plate,
        rotation_deg=scale * rot,
        translation_mm=scale * trans,
        fat_kpa=float(rng.uniform(0.5, 1.5)),
        gland_ratio=float(rng.uniform(2.0, 6.0)),
        skin_ratio=float(rng.uniform(4.0, 12.0)),
        lesion_ratio=float(rng.uniform(5.0, 15.0)),
        material_seed=int(rng.integers(2**31)),
        indenter="hand" if kind == 2 else "plate",
    )


# ------------------------------------------------------------------------------------------------------ mesh


def hemi_ellipsoid_mesh(body: BreastBody, *, cell_mm: float = 5.0) -> TetMesh:
    """The simulator's own mesh of the body: a grid in normalised coordinates q = local / semi-axes over the unit
    half-ball, five tetrahedra per cube (alternating parity), boundary nodes projected radially onto the skin.

    The semi-axes are read in the body's local frame (x, anterior, z) from `body.semi_axes_mm` projected on it.
    """
    R = chest_frame(body.anterior)  # noqa: N806  local (x, anterior, z) -> MRI
    axes = np.abs(R.T @ body.semi_axes_mm)  # semi-axes along local x, anterior, z
    n = np.maximum(2, np.round(axes / cell_mm)).astype(int)  # cells per unit of q along each axis
    gi = np.arange(-n[0], n[0])
    gj = np.arange(0, n[1])
    gk = np.arange(-n[2], n[2])
    cells = np.stack(np.meshgrid(gi, gj, gk, indexing="ij"), axis=-1).reshape(-1, 3)
    centre_q = (cells + 0.5) / n
    cells = cells[np.sum(centre_q**2, axis=1) < 1.0]
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    # five-tet split of a cube; the mirrored split on odd cubes keeps the faces conforming
    even = [[0, 3, 5, 6], [0, 1, 3, 5], [0, 2, 3, 6], [0, 4, 5, 6], [3, 5, 6, 7]]
    odd = [[1, 2, 4, 7], [1, 0, 2, 4], [1, 3, 2, 7], [1, 5, 4, 7], [2, 4, 7, 6]]
    cell_nodes = cells[:, None, :] + corners[None]
    keys, inverse = np.unique(cell_nodes.reshape(-1, 3), axis=0, return_inverse=True)
    inverse = inverse.reshape(len(cells), 8)
    parity = (cells.sum(axis=1) % 2).astype(bool)
    tets = np.concatenate([inverse[~parity][:, even].reshape(-1, 4), inverse[parity][:, odd].reshape(-1, 4)])
    q = keys / n
    # boundary nodes (on a face used once) not on the chest wall: radially onto the unit sphere
    bnd = boundary_nodes(tets, len(q))
    on_wall = keys[:, 1] == 0
    snap = bnd & (np.linalg.norm(q, axis=1) > 0.5)
    q_new = q.copy()
    q_new[snap] /= np.linalg.norm(q[snap], axis=1, keepdims=True)
    q_new[on_wall, 1] = 0.0
    x0 = body.centre_mm + (q * axes) @ R.T
    x = body.centre_mm + (q_new * axes) @ R.T
    tets = _orient(x0, tets)
    for _ in range(20):  # undo snaps that flatten tetrahedra
        e = x[tets[:, 1:]] - x[tets[:, :1]]
        bad = np.linalg.det(e) < 0.1 * cell_mm**3
        if not bad.any():
            break
        nb = np.unique(tets[bad])
        x[nb] = 0.5 * (x[nb] + x0[nb])
    return TetMesh(
        x, tets, on_wall, cell_mm=float(cell_mm), chest_point_mm=body.centre_mm, anterior=body.anterior
    )


# -------------------------------------------------------------------------------------------- the mechanics


class _Solid:
    """Neo-Hookean P1 tetrahedra: residual and tangent (vectorised over elements)."""

    def __init__(self, mesh: TetMesh, mu: np.ndarray, nu: float) -> None:
        self.mesh = mesh
        self.g, self.vol = mesh.shape_gradients()  # (T, 4, 3), (T,)
        self.mu = mu
        self.lam = 2.0 * mu * nu / (1.0 - 2.0 * nu)
        self.dof = (3 * mesh.tets[:, :, None] + np.arange(3)).reshape(len(mesh.tets), 12)
        rows = np.repeat(self.dof, 12, axis=1).ravel()
        cols = np.tile(self.dof, (1, 12)).ravel()
        self.n = 3 * len(mesh.nodes_mm)
        # the sparsity pattern once; each assembly is then one bincount into its data array
        pattern = sparse.csr_matrix(
            (np.arange(1, len(rows) + 1, dtype=np.float64), (rows, cols)), shape=(self.n, self.n)
        )
        pattern.sum_duplicates()
        pattern.sort_indices()
        self._indptr, self._indices = pattern.indptr, pattern.indices
        key = rows.astype(np.int64) * self.n + cols
        pkey = (
            np.repeat(np.arange(self.n), np.diff(pattern.indptr)).astype(np.int64) * self.n + pattern.indices
        )
        self._slot = np.searchsorted(pkey, key)
        self._gg = np.einsum("taJ,tbL->tabJL", self.g, self.g).reshape(len(mesh.tets), 16, 9)
        self._lap = np.einsum("taJ,tbJ->tab", self.g, self.g)

    def deformation_gradient(self, u: np.ndarray) -> np.ndarray:
        ue = u.reshape(-1, 3)[self.mesh.tets]  # (T, 4, 3)
        return np.eye(3) + np.einsum("tai,taj->tij", ue, self.g)

    def min_det(self, u: np.ndarray) -> float:
        return float(np.linalg.det(self.deformation_gradient(u)).min())

    def energy(self, u: np.ndarray) -> float:
        F = self.deformation_gradient(u)  # noqa: N806
        J = np.linalg.det(F)  # noqa: N806
        if np.any(J <= 0):
            return np.inf
        lnj = np.log(J)
        i1 = np.einsum("tij,tij->t", F, F)
        w = 0.5 * self.mu * (i1 - 3.0 - 2.0 * lnj) + 0.5 * self.lam * lnj**2
        return float(np.sum(w * self.vol))

    def forces(self, u: np.ndarray, *, tangent: bool = True) -> tuple[np.ndarray, sparse.csr_matrix | None]:
        F = self.deformation_gradient(u)  # noqa: N806
        J = np.linalg.det(F)  # noqa: N806
        Fi = np.linalg.inv(F)  # noqa: N806
        FiT = np.transpose(Fi, (0, 2, 1))  # noqa: N806
        lnj = np.log(J)
        mu = self.mu[:, None, None]
        lam = self.lam[:, None, None]
        P = mu * (F - FiT) + (lam * lnj[:, None, None]) * FiT  # noqa: N806
        fe = np.einsum("tiJ,taJ->tai", P, self.g) * self.vol[:, None, None]
        f = np.bincount(self.dof.ravel(), weights=fe.reshape(-1), minlength=self.n)
        if not tangent:
            return f, None
        # A_iJkL = mu d_ik d_JL + (mu - lam lnJ) Fi_Li Fi_Jk + lam Fi_Ji Fi_Lk
        # A[t, (i, k), (J, L)] without the mu d_ik d_JL term (added as mu (g_a . g_b) d_ik below)
        t = len(Fi)
        FT = Fi.transpose(0, 2, 1)  # noqa: N806  FT[i, L] = Fi[L, i]
        c = (self.mu - self.lam * lnj)[:, None, None, None, None]
        A = c * (FT[:, :, None, None, :] * FT[:, None, :, :, None])  # noqa: N806  Fi_Li Fi_Jk
        A += self.lam[:, None, None, None, None] * (
            FT[:, :, None, :, None] * FT[:, None, :, None, :]
        )  # Fi_Ji Fi_Lk
        ke = np.matmul(self._gg, A.reshape(t, 9, 9).transpose(0, 2, 1)).reshape(
            t, 4, 4, 3, 3
        )  # [t, a, b, i, k]
        ke += (self.mu[:, None, None] * self._lap)[:, :, :, None, None] * np.eye(3)
        ke *= self.vol[:, None, None, None, None]
        data = np.bincount(
            self._slot, weights=ke.transpose(0, 1, 3, 2, 4).reshape(-1), minlength=len(self._indices)
        )
        K = sparse.csr_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))  # noqa: N806
        return f, K


@dataclass(frozen=True)
class _Loads:
    body_force: np.ndarray  # (3N,) nodal gravity-change forces
    plate_point: np.ndarray  # (3,) plate plane point (moved in)
    plate_normal: np.ndarray  # (3,) pointing into the breast
    plate_on: bool
    hand_radius_mm: float  # 0: a plate (a plane through plate_point); > 0: a sphere, its centre plate_point
    dirichlet: np.ndarray  # (3N,) bool prescribed dofs (chest wall + push disc)
    prescribed: np.ndarray  # (3N,) prescribed values


def _contact(lo: _Loads, xs: np.ndarray, penalty: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Penalty contact of the plate (a plane) or the hand (a sphere) with skin nodes at positions xs (K, 3).

    Returns:
        (active (K,) bool: nodes inside the indenter, forces (A, 3) on the active nodes: -penalty gap n, their
        tangent (A, 3, 3) = -d force / d x = penalty (n n^T + gap/dist (I - n n^T))). The second term, the normal
        turning as a node slides over the sphere, is 0 for the plate; without it Newton converged only linearly
        (ratio ~0.8 per iteration with a palm pressed 17 mm in) and ran out of iterations. It is negative (inside
        the hand gap < 0: the penalty energy penalty/2 gap^2 is not convex across the sphere's normals), so while
        nodes are deep inside the hand it can make the whole tangent indefinite (a full Newton step then diverged):
        `_newton_step` then falls back to n n^T alone.
    """
    if lo.hand_radius_mm > 0:  # a sphere: the normal from its centre through each node
        rel = xs - lo.plate_point
        dist = np.maximum(np.linalg.norm(rel, axis=1), 1e-9)
        normal = rel / dist[:, None]
        gap = dist - lo.hand_radius_mm  # < 0: inside the hand
        curvature = 1.0 / dist
    else:
        normal = np.broadcast_to(lo.plate_normal, xs.shape)
        gap = (xs - lo.plate_point) @ lo.plate_normal  # < 0: behind the plate
        curvature = np.zeros(len(xs))
    act = gap < 0
    na = normal[act]
    fc = -penalty * gap[act, None] * na
    nn = np.einsum("ki,kj->kij", na, na)
    kc = penalty * (nn + (gap[act] * curvature[act])[:, None, None] * (np.eye(3) - nn))
    return act, fc, kc


@dataclass(frozen=True)
class _System:
    """The discrete problem at one load: residual r = -grad(potential), tangents, potential (for the line
    search), with the prescribed dofs."""

    solid: _Solid
    skin: np.ndarray
    penalty: float
    lo: _Loads

    def _contact_at(self, u: np.ndarray):
        xs = self.solid.mesh.nodes_mm[self.skin] + u.reshape(-1, 3)[self.skin]
        return _contact(self.lo, xs, self.penalty)

    def potential(self, u: np.ndarray) -> float:
        """Strain energy - gravity's work + the contact's penalty energy (inf when an element inverts); the
        prescribed dofs enter only through u."""
        e = self.solid.energy(u)
        if not np.isfinite(e):
            return np.inf
        e -= float(self.lo.body_force @ u)
        if self.lo.plate_on:
            fc = self._contact_at(u)[1]  # |force| = penalty |gap|
            e += 0.5 * float(np.sum(fc * fc)) / self.penalty
        return e

    def residual(self, u: np.ndarray, *, tangent: bool = True):
        """(r (3N,), K_exact, K_convex, contact force scale); K_convex drops the contact's negative normal-turning
        term (positive semi-definite contact part). The tangents are None with tangent=False."""
        f_int, K = self.solid.forces(u, tangent=tangent)  # noqa: N806
        r = self.lo.body_force - f_int
        K_exact = K_convex = K  # noqa: N806
        scale = 0.0
        if self.lo.plate_on:
            act, fc, kc = self._contact_at(u)
            if act.any():
                idx = self.skin[act]
                scale = float(np.linalg.norm(fc))
                dof = 3 * idx[:, None] + np.arange(3)
                for c in range(3):
                    r[dof[:, c]] += fc[:, c]
                if tangent:
                    rows = np.repeat(dof[:, :, None], 3, axis=2).ravel()
                    cols = np.repeat(dof[:, None, :], 3, axis=1).ravel()
                    na = fc / np.maximum(np.linalg.norm(fc, axis=1, keepdims=True), 1e-300)
                    kn = self.penalty * np.einsum("ki,kj->kij", na, na)
                    K_exact = K + sparse.csr_matrix((kc.ravel(), (rows, cols)), shape=K.shape)  # noqa: N806
                    K_convex = K + sparse.csr_matrix((kn.ravel(), (rows, cols)), shape=K.shape)  # noqa: N806
        return r, K_exact, K_convex, scale


def _solve(K, free: np.ndarray, fixed: np.ndarray, r: np.ndarray, du_fixed: np.ndarray) -> np.ndarray | None:  # noqa: N803
    """The Newton step on the free dofs (K_ff du_f = r_f - K_fd du_d); None when K_ff is singular."""
    du = np.zeros(len(r))
    du[fixed] = du_fixed
    Kff = K[free][:, free].tocsc()  # noqa: N806
    rhs = r[free] - K[free][:, fixed] @ du_fixed
    try:
        du[free] = splu(Kff, permc_spec="MMD_AT_PLUS_A").solve(rhs)
    except RuntimeError:  # exactly singular
        return None
    return du if np.all(np.isfinite(du)) else None


def _safeguarded_step(
    system: _System, u: np.ndarray, r: np.ndarray, tangents, free: np.ndarray, fixed: np.ndarray
) -> np.ndarray | None:
    """u after one safeguarded Newton step (the prescribed dofs already at their targets), or None.

    For each tangent in turn (the exact one, then the convex one), backtracking from the full step (halving, down
    to 1/1024) keeps det F > 0 and accepts the first step that decreases the residual's norm or, along a descent
    direction, the potential (Armijo). The exact Newton direction always decreases the residual for a small
    enough step, so the quadratic convergence near a solution is kept and a step that would diverge (an
    indefinite tangent far from equilibrium) is cut back.
    """
    res0 = float(np.linalg.norm(r[free]))
    p0 = None
    for K in tangents:  # noqa: N806
        du = _solve(K, free, fixed, r, np.zeros(int(fixed.sum())))
        if du is None:
            continue
        slope = float(r[free] @ du[free])  # = -d potential / d step at 0
        step = 1.0
        for _ in range(11):
            trial = u + step * du
            if system.solid.min_det(trial) > 0.02:
                r1 = system.residual(trial, tangent=False)[0]
                if float(np.linalg.norm(r1[free])) < (1.0 - 1e-4 * step) * res0:
                    return trial
                if slope > 0:
                    p0 = system.potential(u) if p0 is None else p0
                    if system.potential(trial) <= p0 - 1e-4 * step * slope:
                        return trial
            step *= 0.5
    return None


def _newton_step(
    solid: _Solid,
    skin: np.ndarray,
    penalty: float,
    loads_fn,
    u0: np.ndarray,
    steps: int,
    *,
    tol: float = 1e-6,
    max_iter: int = 30,
) -> np.ndarray:
    """Load stepping from u0 (load parameter t = 1/steps .. 1), Newton's method at each step (raises
    NotConverged when a step does not converge; `_newton` then splits it).

    Prescribed displacements enter through the linear system (K_ff du_f = r_f - K_fd du_d) in the first
    iteration(s) (with the convex tangent, backing off only to keep det F > 0). Then every step is safeguarded
    (`_safeguarded_step`): the exact tangent (quadratic convergence), cut back when a full step would increase
    both the residual and the potential (it can be indefinite while nodes are deep inside the hand: the full
    step then diverged to a residual of 8.8e3), the convex tangent as a fallback.
    """
    u = u0.copy()
    res = np.inf
    for s in range(1, steps + 1):
        lo: _Loads = loads_fn(s / steps)
        system = _System(solid, skin, penalty, lo)
        fixed = lo.dirichlet
        free = ~fixed
        ref = max(
            float(np.linalg.norm(lo.body_force)), float(np.max(np.abs(lo.prescribed))) * penalty * 1e-2, 1e-9
        )
        for _it in range(max_iter):
            r, K_exact, K_convex, contact_scale = system.residual(u)  # noqa: N806
            ref = max(ref, contact_scale)  # the contact's own force scale (no gravity)
            du_fixed = lo.prescribed[fixed] - u[fixed]
            res = float(np.linalg.norm(r[free]))
            moving = np.max(np.abs(du_fixed), initial=0.0) >= 1e-9
            if res <= tol * ref and not moving:
                break
            if moving:  # reach the prescribed displacements (backing off only to keep det F > 0)
                du = _solve(K_convex, free, fixed, r, du_fixed)
                if du is None:
                    break
                step = 1.0
                for _ls in range(30):
                    if solid.min_det(u + step * du) > 0.02:
                        break
                    step *= 0.5
                u = u + step * du
                continue
            nxt = _safeguarded_step(system, u, r, (K_exact, K_convex), free, fixed)
            if nxt is None:
                break  # no step decreases the residual or the potential: `_newton` splits this load step
            u = nxt
        if not (res <= tol * ref and np.max(np.abs(lo.prescribed[fixed] - u[fixed]), initial=0.0) < 1e-9):
            raise NotConverged(
                f"hyperelastic: Newton did not converge at load step {s}/{steps} (residual {res:.3g})"
            )
    return u


def _newton(solid, skin, penalty, loads_fn, u0, steps, *, t0: float = 0.0, t1: float = 1.0, depth: int = 0):
    """Load stepping from load parameter t0 to t1 in `steps` steps; a step that does not converge is split in
    two (down to 1/16 of it)."""
    u = u0
    for s in range(1, steps + 1):
        a = t0 + (t1 - t0) * (s - 1) / steps
        b = t0 + (t1 - t0) * s / steps
        try:
            u = _newton_step(solid, skin, penalty, lambda t, a=a, b=b: loads_fn(a + t * (b - a)), u, 1)
        except NotConverged:
            if depth >= 4:
                raise
            u = _newton(solid, skin, penalty, loads_fn, u, 2, t0=a, t1=b, depth=depth + 1)
    return u


# --------------------------------------------------------------------------------------------- the tissue


@dataclass(frozen=True)
class HyperelasticTissue:
    """The precomputed large-deformation model of one room set-up (implements `tracking.sim.tissue.TissueModel`).

    Build with `HyperelasticTissue.simulate(...)`; `save` / `load` cache it on disk (npz).

    Attributes:
        body: the breast.
        room: the static loads.
        mesh: the simulator's own mesh.
        entry_mm: (3,) the needle's entry (a skin point, MRI frame) the push cases were computed for.
        push_dir: (3,) unit push direction; push_max_mm its largest magnitude.
        push_levels: (K,) push magnitudes precomputed along push_dir (0 = the static room state).
        u_levels: (K, N, 3) nodal displacements at those levels (chest wall fixed, before the rigid motion).
        side_dirs: (2, 3) unit sideways directions; u_side: (2, N, 3) extra displacement per mm of sideways push
            at full push.
        solve_s: seconds the precomputation took.
    """

    body: BreastBody
    room: RoomSetup
    mesh: TetMesh
    entry_mm: np.ndarray
    push_dir: np.ndarray
    push_max_mm: float
    push_levels: np.ndarray
    u_levels: np.ndarray
    side_dirs: np.ndarray
    u_side: np.ndarray
    solve_s: float = 0.0
    name: str = "hyperelastic"

    # ---- the TissueModel protocol
    @property
    def push_magnitude_mm(self) -> float:
        """The largest push the cases were solved for (the world scales it with the tip's depth)."""
        return float(self.push_max_mm)

    def deform(
        self,
        points_mri: np.ndarray,
        *,
        contact_mm: np.ndarray | None = None,
        push_mm: np.ndarray | None = None,
    ) -> np.ndarray:
        p2, single = tissue_points(points_mri)
        u = self.nodal_displacement(contact_mm=contact_mm, push_mm=push_mm)
        out = reposition(self._move(p2, u), self.body, self.room.rotation_deg, self.room.translation_mm)
        return out[0] if single else out

    def nodal_displacement(
        self, *, contact_mm: np.ndarray | None = None, push_mm: np.ndarray | None = None
    ) -> np.ndarray:
        """(N, 3) nodal displacement for a push (interpolated between the precomputed load cases)."""
        if contact_mm is None or push_mm is None:
            return self.u_levels[0]
        c = np.asarray(contact_mm, dtype=np.float64)
        if np.linalg.norm(c - self.entry_mm) > 10.0:
            raise ValueError(
                f"contact_mm: the hyperelastic push cases were precomputed for the entry {np.round(self.entry_mm, 1).tolist()}, "
                f"got {np.round(c, 1).tolist()} (> 10 mm away): simulate again for this entry"
            )
        push = np.asarray(push_mm, dtype=np.float64)
        along = float(push @ self.push_dir)
        s = float(np.clip(along, 0.0, self.push_levels[-1]))
        k = int(np.clip(np.searchsorted(self.push_levels, s) - 1, 0, len(self.push_levels) - 2))
        w = (s - self.push_levels[k]) / max(self.push_levels[k + 1] - self.push_levels[k], 1e-12)
        u = (1.0 - w) * self.u_levels[k] + w * self.u_levels[k + 1]
        side = push - along * self.push_dir
        frac = s / max(self.push_levels[-1], 1e-9)
        for k in range(2):
            u = u + frac * float(side @ self.side_dirs[k]) * self.u_side[k]
        return u

    def local_rotation_deg(
        self,
        points_mri: np.ndarray,
        *,
        contact_mm: np.ndarray | None = None,
        push_mm: np.ndarray | None = None,
    ) -> np.ndarray:
        """(K,) angle of the tissue's local rotation at points (polar decomposition of F in their element),
        relative to the chest wall (the rigid repositioning excluded), degrees."""
        u = self.nodal_displacement(contact_mm=contact_mm, push_mm=push_mm)
        loc = self.mesh.locate(np.asarray(points_mri, dtype=np.float64).reshape(-1, 3))
        R = _rotations(self.mesh, loc.tet, u)  # noqa: N806
        return np.degrees(np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))

    def _move(self, pts: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Interior points by interpolation; points outside the body (markers) ride on their nearest skin point
        and turn with the skin (rotation from the polar decomposition of the skin element's F)."""
        loc = self.mesh.locate(pts)
        out = pts + np.einsum("kj,kjd->kd", loc.bary, u[self.mesh.tets[loc.tet]])
        outside = loc.distance_mm > 0.25
        if outside.any():
            q = pts[outside]
            f, tet, sp, w, _d = self.mesh.nearest_skin(q)
            su = np.einsum("kj,kjd->kd", w, u[f])
            Rm = _rotations(self.mesh, tet, u)  # noqa: N806
            out[outside] = sp + su + np.einsum("kij,kj->ki", Rm, q - sp)
        return out

    # ---- building
    @classmethod
    def simulate(
        cls,
        body: BreastBody,
        room: RoomSetup,
        *,
        entry_mm: np.ndarray,
        push_mm: np.ndarray,
        lesions_mm: np.ndarray | None = None,
        lesion_radius_mm: float = 6.0,
        cell_mm: float = 7.0,
        push_levels: int = 4,
        gravity_steps: int = 4,
        contact_radius_mm: float = 8.0,
        poisson_ratio: float = 0.45,
        needle_from_mm: np.ndarray | None = None,
        target_mm: np.ndarray | None = None,
    ) -> HyperelasticTissue:
        """Solve the room state and the push cases (tens of seconds; cache the result with `save`).

        Args:
            body: the breast geometry (e.g. `BreastBody.from_phantom(truth["body"])`).
            room: the static loads (`random_room`).
            entry_mm: (3,) needle entry point on the skin; push_mm: (3,) the largest push (direction x magnitude).
            lesions_mm: (L, 3) stiff inclusions (the phantom's lesions), radius `lesion_radius_mm`.
            cell_mm: simulator grid size. push_levels: push magnitudes solved along the push (load steps).
            gravity_steps: load steps of the static room state. contact_radius_mm: the needle's skin disc.
            poisson_ratio: tissue compressibility (0.45: P1 tetrahedra lock closer to 0.5).
            needle_from_mm, target_mm: (3,) each, or None: the needle comes from `needle_from_mm` (outside the
                breast, in the frame the tissue is deformed into) towards `target_mm` (a tissue point, MRI frame)
                as the room loads moved it. The push is then applied where that line enters the skin of the static
                state (`tracking.sim.tissue.skin_entry`; `entry_mm` is not used) and along it, with push_mm's
                magnitude: where the world's needle really crosses the skin, not the planned (MRI) entry.
        """
        t0 = time.perf_counter()
        mesh = hemi_ellipsoid_mesh(body, cell_mm=cell_mm)
        mu = _materials(mesh, body, room, lesions_mm, lesion_radius_mm)
        solid = _Solid(mesh, mu, poisson_ratio)
        n = len(mesh.nodes_mm)
        faces, _owner = mesh.skin_faces()
        skin = np.unique(faces)
        node_vol = np.bincount(mesh.tets.ravel(), weights=np.repeat(solid.vol / 4.0, 4), minlength=n)
        g_change = room.gravity_scale * G_MM_S2 * (room.gravity_room - body.anterior)  # mm/s^2
        # kg/mm^3 * mm/s^2 * mm^3 = kg mm / s^2 = 1e-3 N; moduli in kPa = 1e-3 N/mm^2: forces in mN, moduli in kPa
        f_body = (RHO_KG_MM3 * node_vol[:, None] * g_change[None, :]).reshape(-1)
        wall = np.repeat(mesh.fixed, 3)
        pn = room.plate_normal
        first = mesh.nodes_mm[skin][np.argmin(mesh.nodes_mm[skin] @ pn)]  # first skin point the plate touches
        # the hand presses on the side the plate would, halfway up the breast, along the skin's normal there
        hand = room.indenter == "hand"
        hand_point, hand_out = body.skin_point(unit(-pn + body.anterior))
        penalty = 50.0 * float(np.median(mu)) * cell_mm

        def loads(
            t_body: float, plate_t: float, push_vec: np.ndarray | None, base: np.ndarray | None
        ) -> _Loads:
            dirichlet = wall.copy()
            prescribed = np.zeros(3 * n)
            if push_vec is not None and base is not None:
                dirichlet |= disc_dof
                pres = base.reshape(-1, 3).copy()
                pres[disc] += push_vec
                prescribed = np.where(disc_dof, pres.reshape(-1), 0.0)
            point = first + plate_t * room.plate_mm * pn
            if hand:  # the palm's centre, moving in along the skin normal at the hand's point
                point = hand_point + (room.hand_radius_mm - plate_t * room.plate_mm) * hand_out
            return _Loads(
                body_force=t_body * f_body,
                plate_point=point,
                plate_normal=pn if not hand else -hand_out,
                plate_on=room.plate_mm > 0,
                hand_radius_mm=room.hand_radius_mm if hand else 0.0,
                dirichlet=dirichlet,
                prescribed=prescribed,
            )

        u0 = _newton(solid, skin, penalty, lambda t: loads(t, t, None, None), np.zeros(3 * n), gravity_steps)
        push = np.asarray(push_mm, dtype=np.float64)
        pmax = float(np.linalg.norm(push))
        pdir = push / pmax if pmax > 0 else -body.outward_normal(entry_mm)
        entry = np.asarray(entry_mm, dtype=np.float64)
        if needle_from_mm is not None and target_mm is not None:  # the needle's real crossing of the skin
            static = cls(
                body,
                room,
                mesh,
                entry,
                pdir,
                0.0,
                np.zeros(1),
                u0.reshape(1, n, 3),
                np.eye(3)[:2],
                np.zeros((2, n, 3)),
            )
            origin = np.asarray(needle_from_mm, dtype=np.float64)
            pdir = unit(static.deform(np.asarray(target_mm, dtype=np.float64)) - origin)
            entry = skin_entry(static.deform, body, origin, pdir)[0]
        disc = skin[np.linalg.norm(mesh.nodes_mm[skin] - entry, axis=1) <= contact_radius_mm]
        if len(disc) == 0:
            disc = skin[[int(np.argmin(np.linalg.norm(mesh.nodes_mm[skin] - entry, axis=1)))]]
        disc_dof = np.zeros(3 * n, dtype=bool)
        disc_dof[(3 * disc[:, None] + np.arange(3)).ravel()] = True
        levels = np.linspace(0.0, pmax, push_levels + 1)
        us = [u0]
        u = u0
        for k in range(1, push_levels + 1):
            lo, hi = levels[k - 1], levels[k]

            def step_loads(t: float, lo=lo, hi=hi) -> _Loads:
                return loads(1.0, 1.0, (lo + t * (hi - lo)) * pdir, u0)

            u = _newton(solid, skin, penalty, step_loads, u, 1)
            us.append(u)
        e1, e2 = perpendicular_basis(pdir)
        side_mm = max(0.25 * pmax, 1.0)
        u_side = []
        for e in (e1, e2):
            us_e = _newton(
                solid, skin, penalty, lambda t, e=e: loads(1.0, 1.0, pmax * pdir + t * side_mm * e, u0), u, 1
            )
            u_side.append(((us_e - u) / side_mm).reshape(n, 3))
        return cls(
            body=body,
            room=room,
            mesh=mesh,
            entry_mm=entry,
            push_dir=pdir,
            push_max_mm=pmax,
            push_levels=levels,
            u_levels=np.stack([x.reshape(n, 3) for x in us]),
            side_dirs=np.stack([e1, e2]),
            u_side=np.stack(u_side),
            solve_s=time.perf_counter() - t0,
        )

    # ---- cache
    def save(self, path: str | Path) -> Path:
        """Write the precomputed model as .npz (load with `HyperelasticTissue.load`)."""
        path = Path(path)
        r = self.room
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(
            tmp,
            format=np.array("breastnav-hyperelastic"),
            body=np.concatenate([self.body.centre_mm, self.body.semi_axes_mm, self.body.anterior]),
            body_nu=np.array([self.body.poisson_ratio, self.body.contact_radius_mm]),
            room_vec=np.stack([r.gravity_room, r.plate_normal, r.rotation_deg, r.translation_mm]),
            room_num=np.array(
                [
                    r.gravity_scale,
                    r.plate_mm,
                    r.fat_kpa,
                    r.gland_ratio,
                    r.skin_ratio,
                    r.lesion_ratio,
                    r.material_seed,
                    r.hand_radius_mm if r.indenter == "hand" else 0.0,
                ]
            ),
            nodes=self.mesh.nodes_mm,
            tets=self.mesh.tets.astype(np.int32),
            fixed=self.mesh.fixed,
            entry=self.entry_mm,
            push=np.concatenate([self.push_dir, [self.push_max_mm, self.solve_s]]),
            push_levels=self.push_levels,
            u_levels=self.u_levels,
            side_dirs=self.side_dirs,
            u_side=self.u_side,
        )
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> HyperelasticTissue:
        path = Path(path)
        try:
            z = dict(np.load(path, allow_pickle=False))
        except (OSError, EOFError, ValueError) as exc:
            raise ValueError(
                f"{path}: not a readable hyperelastic tissue file ({str(exc).split('.')[0]})"
            ) from None
        if str(z.get("format", "")) != "breastnav-hyperelastic":
            raise ValueError(f"{path}: not a breastnav hyperelastic tissue file")
        try:
            b = z["body"]
            body = BreastBody(
                centre_mm=b[:3],
                semi_axes_mm=b[3:6],
                anterior=b[6:9],
                poisson_ratio=float(z["body_nu"][0]),
                contact_radius_mm=float(z["body_nu"][1]),
            )
            rv, rn = z["room_vec"], z["room_num"]
            room = RoomSetup(
                gravity_room=rv[0],
                plate_normal=rv[1],
                rotation_deg=rv[2],
                translation_mm=rv[3],
                gravity_scale=float(rn[0]),
                plate_mm=float(rn[1]),
                fat_kpa=float(rn[2]),
                gland_ratio=float(rn[3]),
                skin_ratio=float(rn[4]),
                lesion_ratio=float(rn[5]),
                material_seed=int(rn[6]),
                **({"indenter": "hand", "hand_radius_mm": float(rn[7])} if len(rn) > 7 and rn[7] > 0 else {}),
            )
            mesh = TetMesh(
                z["nodes"],
                z["tets"].astype(np.int64),
                z["fixed"],
                chest_point_mm=body.centre_mm,
                anterior=body.anterior,
            )
            push = z["push"]
            return cls(
                body=body,
                room=room,
                mesh=mesh,
                entry_mm=z["entry"],
                push_dir=push[:3],
                push_max_mm=float(push[3]),
                push_levels=z["push_levels"],
                u_levels=z["u_levels"],
                side_dirs=z["side_dirs"],
                u_side=z["u_side"],
                solve_s=float(push[4]),
            )
        except KeyError as exc:
            raise ValueError(f"{path}: missing field {exc}") from None

    def without_rigid(self) -> HyperelasticTissue:
        """The same tissue without the rigid repositioning (to measure how far tissue moved in the breast)."""
        return replace(self, room=replace(self.room, rotation_deg=np.zeros(3), translation_mm=np.zeros(3)))


def _rotations(mesh: TetMesh, tet: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(K, 3, 3) the rotation (polar decomposition) of the deformation gradient in tetrahedra `tet` under nodal
    displacements u (N, 3)."""
    g, _vol = mesh.shape_gradients(tet)
    F = np.eye(3) + np.einsum("tai,taj->tij", u[mesh.tets[tet]], g)  # noqa: N806
    U_, _s, Vt = np.linalg.svd(F)  # noqa: N806
    return U_ @ Vt


def _materials(
    mesh: TetMesh, body: BreastBody, room: RoomSetup, lesions_mm: np.ndarray | None, lesion_radius_mm: float
) -> np.ndarray:
    """(T,) shear modulus per element, kPa: fat, fibroglandular blobs, the lesions, the outer (skin) layer."""
    nu = 0.45
    mu_fat = room.fat_kpa / (2.0 * (1.0 + nu))
    cent = mesh.nodes_mm[mesh.tets].mean(axis=1)
    rng = np.random.default_rng(room.material_seed)
    q = (cent - body.centre_mm) / body.semi_axes_mm
    field_ = np.zeros(len(cent))
    for _ in range(8):  # glandular tissue: smooth blobs in the central breast
        c = rng.normal(size=3) * 0.35
        c = c - 2.0 * min(0.0, float(c @ body.anterior)) * body.anterior  # anterior half
        w = rng.uniform(0.15, 0.3)
        field_ += np.exp(-0.5 * np.sum((q - c) ** 2, axis=1) / w**2)
    gland = field_ > np.quantile(field_, 0.7)  # ~30 % glandular
    mu = np.full(len(cent), mu_fat)
    mu[gland] *= room.gland_ratio
    if lesions_mm is not None:
        for les in np.asarray(lesions_mm, dtype=np.float64).reshape(-1, 3):
            mu[np.linalg.norm(cent - les, axis=1) < lesion_radius_mm] = mu_fat * room.lesion_ratio
    # skin: elements with a face on the skin (one element layer, its stiffness scaled for a ~1.5 mm skin)
    faces, owner = mesh.skin_faces()
    skin_el = np.unique(owner)
    mu[skin_el] = mu_fat * room.skin_ratio
    return mu
