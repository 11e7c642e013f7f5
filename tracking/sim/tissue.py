"""Simulated breast-tissue deformation between the MRI and the procedure (deliberately NOT a thin-plate spline).

The displacement of a tissue point p (MRI frame, mm) is the sum of
1. the needle's push at the skin entry point: the elastic half-space response to a point load, Boussinesq
   (normal load) plus Cerruti (tangential load), in the local frame of the skin at the contact (z = depth along
   the inward normal). The load is moved `contact_radius_mm` outside the skin, which regularises the 1/r
   singularity at the contact (like a load spread over a disc of that radius), and the loads are scaled so that
   the contact point itself moves by exactly `push_mm`. The field decays ~ 1/r with distance.
2. gravity sag: tissue far from the chest wall moves most, u = sag_mm * g * clip(h / depth, 0, 1.2)^2 with h the
   height above the chest wall;
3. both tapered to zero at the chest wall (the breast is anchored on the pectoral muscle),
then a small rigid motion (patient repositioning) about the breast centre.
None of these is a TPS, so a TPS fitted to the skin markers is only an approximation, as in a real breast.

The body is a hemi-ellipsoid on a chest-wall plane (the `mri.phantom` geometry); `BreastBody.from_phantom`
reads it from the phantom truth. The default body matches the default 256 x 256 x 160 mm phantom.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from tracking.geometry import perpendicular_basis, unit


@dataclass(frozen=True)
class BreastBody:
    """The breast shape the loads act on (MRI frame, mm).

    Attributes:
        centre_mm: (3,) centre of the hemi-ellipsoid, on the chest-wall plane.
        semi_axes_mm: (3,) semi-axes along MRI x, y, z.
        anterior: (3,) unit outward normal of the chest wall (towards the nipple), MRI frame.
        poisson_ratio: tissue Poisson ratio nu (0.45-0.49 for soft tissue).
        contact_radius_mm: regularisation radius of the needle load.
    """

    centre_mm: np.ndarray = field(default_factory=lambda: np.array([0.0, -61.4, 0.0]))
    semi_axes_mm: np.ndarray = field(default_factory=lambda: np.array([81.0, 66.0, 63.0]))
    anterior: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0, 0.0]))
    poisson_ratio: float = 0.45
    contact_radius_mm: float = 8.0

    def __post_init__(self) -> None:
        c = np.asarray(self.centre_mm, dtype=np.float64)
        a = np.asarray(self.semi_axes_mm, dtype=np.float64)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ValueError(f"centre_mm: expected 3 finite numbers, got {self.centre_mm!r}")
        if a.shape != (3,) or not np.all(a > 0):
            raise ValueError(f"semi_axes_mm: expected 3 positive numbers, got {self.semi_axes_mm!r}")
        if not 0.0 <= self.poisson_ratio < 0.5:
            raise ValueError(f"poisson_ratio: expected 0 <= nu < 0.5, got {self.poisson_ratio!r}")
        if not self.contact_radius_mm > 0:
            raise ValueError(f"contact_radius_mm: expected a positive number, got {self.contact_radius_mm!r}")
        object.__setattr__(self, "centre_mm", c)
        object.__setattr__(self, "semi_axes_mm", a)
        object.__setattr__(self, "anterior", unit(np.asarray(self.anterior, dtype=np.float64)))

    @classmethod
    def from_phantom(cls, body: dict[str, Any], **kwargs: Any) -> BreastBody:
        """From `mri.phantom` truth["body"] (centre_mm, semi_axes_mm, anterior_axis)."""
        return cls(
            centre_mm=np.asarray(body["centre_mm"], dtype=np.float64),
            semi_axes_mm=np.asarray(body["semi_axes_mm"], dtype=np.float64),
            anterior=np.asarray(body.get("anterior_axis", [0.0, 1.0, 0.0]), dtype=np.float64),
            **kwargs,
        )

    @property
    def depth_mm(self) -> float:
        """Breast height above the chest wall along `anterior`."""
        return float(np.abs(self.semi_axes_mm @ self.anterior))

    def skin_point(self, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Skin point of the ellipsoid along `direction` from the centre, and its outward unit normal."""
        d = unit(direction)
        s = 1.0 / np.sqrt(np.sum((d / self.semi_axes_mm) ** 2))
        p = self.centre_mm + s * d
        n = unit((p - self.centre_mm) / self.semi_axes_mm**2)
        return p, n

    def outward_normal(self, point_mm: np.ndarray) -> np.ndarray:
        """Outward unit normal of the ellipsoid level set through `point_mm`."""
        q = (np.asarray(point_mm, dtype=np.float64) - self.centre_mm) / self.semi_axes_mm**2
        if not np.any(q):
            return self.anterior.copy()
        return unit(q)


DEFAULT_BODY = BreastBody()


@dataclass(frozen=True)
class TissueLoads:
    """What deforms the breast (MRI frame, mm).

    Attributes:
        contact_mm: (3,) needle entry point on the skin.
        push_mm: (3,) displacement of the skin at the contact (the indentation; normal + tangential parts).
        sag_mm: gravity sag of the most anterior tissue, mm.
        gravity: (3,) unit direction of gravity in the MRI frame.
        rotation_deg: (3,) small rigid rotation (rotation vector, degrees) about the breast centre.
        translation_mm: (3,) small rigid translation.
        body: the breast the loads act on.
    """

    contact_mm: np.ndarray
    push_mm: np.ndarray
    sag_mm: float = 0.0
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, -1.0, 0.0]))
    rotation_deg: np.ndarray = field(default_factory=lambda: np.zeros(3))
    translation_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    body: BreastBody = DEFAULT_BODY

    def __post_init__(self) -> None:
        for name in ("contact_mm", "push_mm", "rotation_deg", "translation_mm"):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: expected 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        if not np.isfinite(self.sag_mm):
            raise ValueError(f"sag_mm: expected a finite number, got {self.sag_mm!r}")
        object.__setattr__(self, "gravity", unit(np.asarray(self.gravity, dtype=np.float64)))


def _half_space(d: np.ndarray, normal_in: np.ndarray, push: np.ndarray, body: BreastBody) -> np.ndarray:
    """Boussinesq + Cerruti displacement (K, 3) at offsets d (K, 3) from the contact, scaled so u(0) = push."""
    nu = body.poisson_ratio
    a = body.contact_radius_mm
    n = normal_in
    pn = float(push @ n)
    pt = push - pn * n
    qt = float(np.linalg.norm(pt))
    e1 = (
        pt / qt
        if qt > 1e-12
        else unit(np.cross(n, [1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0]))
    )
    e2 = np.cross(n, e1)
    x = d @ e1
    y = d @ e2
    z = np.maximum(d @ n, 0.0) + a  # depth below the (raised) load point; > 0 everywhere
    rho = np.sqrt(x * x + y * y + z * z)
    rz = rho + z
    k = 1.0 - 2.0 * nu
    # Boussinesq, unit normal load (the common 1/(4 pi G) factor is absorbed in the scaling below)
    bx = x * z / rho**3 - k * x / (rho * rz)
    by = y * z / rho**3 - k * y / (rho * rz)
    bz = z * z / rho**3 + 2.0 * (1.0 - nu) / rho
    # Cerruti, unit tangential load along e1
    cx = 1.0 / rho + x * x / rho**3 + k * (1.0 / rz - x * x / (rho * rz * rz))
    cy = x * y / rho**3 - k * x * y / (rho * rz * rz)
    cz = x * z / rho**3 + k * x / (rho * rz)
    sb = pn / ((3.0 - 2.0 * nu) / a)  # Boussinesq u_z at the contact = (3 - 2 nu) / a
    sc = qt / ((3.0 - 2.0 * nu) / (2.0 * a))  # Cerruti u_x at the contact = (3 - 2 nu) / (2 a)
    ux = sb * bx + sc * cx
    uy = sb * by + sc * cy
    uz = sb * bz + sc * cz
    return ux[:, None] * e1 + uy[:, None] * e2 + uz[:, None] * n


def deform(points_mri: np.ndarray, loads: TissueLoads, *, body: BreastBody | None = None) -> np.ndarray:
    """Deformed positions of tissue points, still in MRI-frame coordinates.

    Args:
        points_mri: (K, 3) or (3,) mm, MRI frame (markers, lesions, surface vertices).
        loads: the loads.
        body: overrides `loads.body`.
    Returns:
        (K, 3) (or (3,)) deformed positions, mm, MRI frame (the world applies T_camera_mri afterwards).
    """
    p2, single = tissue_points(points_mri)
    b = body if body is not None else loads.body
    h = (p2 - b.centre_mm) @ b.anterior  # height above the chest wall
    depth = b.depth_mm
    # anchored at the chest wall: smoothstep from 0 at the wall to 1 at 25 % of the breast height
    s = np.clip(h / (0.25 * depth), 0.0, 1.0)
    anchor = s * s * (3.0 - 2.0 * s)
    u = np.zeros_like(p2)
    if np.any(loads.push_mm):
        normal_in = -b.outward_normal(loads.contact_mm)
        u += _half_space(p2 - loads.contact_mm, normal_in, loads.push_mm, b)
    if loads.sag_mm:
        u += loads.sag_mm * np.clip(h / depth, 0.0, 1.2)[:, None] ** 2 * loads.gravity
    out = reposition(p2 + anchor[:, None] * u, b, loads.rotation_deg, loads.translation_mm)
    return out[0] if single else out


def tissue_points(points_mri: np.ndarray) -> tuple[np.ndarray, bool]:
    """(K, 3) float points from (K, 3) or (3,), and whether a single point was given (ValueError otherwise)."""
    p = np.asarray(points_mri, dtype=np.float64)
    single = p.ndim == 1
    p2 = p.reshape(1, 3) if single else p
    if p2.ndim != 2 or p2.shape[1] != 3:
        raise ValueError(f"points_mri: expected shape (K, 3) or (3,), got {p.shape}")
    return p2, single


def reposition(
    points_mm: np.ndarray, body: BreastBody, rotation_deg: np.ndarray, translation_mm: np.ndarray
) -> np.ndarray:
    """The patient's rigid repositioning: a rotation (vector, degrees) about the breast centre, then a
    translation (MRI frame, mm)."""
    if not (np.any(rotation_deg) or np.any(translation_mm)):
        return points_mm
    R = Rotation.from_rotvec(np.radians(rotation_deg)).as_matrix()  # noqa: N806
    return (points_mm - body.centre_mm) @ R.T + body.centre_mm + translation_mm


def random_loads(
    rng: np.random.Generator,
    *,
    scale: float = 1.0,
    body: BreastBody = DEFAULT_BODY,
    target_mm: np.ndarray | None = None,
    rigid: bool = True,
    avoid_mm: np.ndarray | None = None,
    clearance_mm: float = 20.0,
) -> TissueLoads:
    """Random but plausible loads: lesion displacements of 2-6 mm typical (the paper's phantom: mean 4.3 mm).

    Args:
        rng: random generator.
        scale: multiplies the push, the sag and the rigid motion (0 = no deformation).
        body: the breast.
        target_mm: (3,) the lesion the needle aims at; the entry point is then on the skin in front of it
            (within ~25 deg of the line from the breast centre through it). Default: a random anterior point.
        rigid: include a small rigid motion (<= 2 deg, <= 3 mm).
        avoid_mm: (K, 3) points the entry must keep `clearance_mm` away from (the skin markers: a clinician
            does not push the needle in through a marker).
        clearance_mm: see avoid_mm.
    Returns:
        TissueLoads.
    """
    if not np.isfinite(scale) or scale < 0:
        raise ValueError(f"scale: expected a number >= 0, got {scale!r}")
    if target_mm is not None:
        axis = unit(
            np.asarray(target_mm, dtype=np.float64) - body.centre_mm + 0.3 * body.depth_mm * body.anterior
        )
    else:
        axis = body.anterior
    avoid = None if avoid_mm is None else np.asarray(avoid_mm, dtype=np.float64).reshape(-1, 3)
    max_tilt = 25.0 if target_mm is not None else 50.0
    for attempt in range(200):
        # widen the cone slowly if the markers crowd the preferred entry region
        tilt = np.radians(rng.uniform(0.0, max_tilt + 0.25 * attempt))
        perp = unit(np.cross(axis, rng.normal(size=3)))
        direction = np.cos(tilt) * axis + np.sin(tilt) * perp
        contact, outward = body.skin_point(direction)
        if (
            avoid is None
            or len(avoid) == 0
            or np.min(np.linalg.norm(avoid - contact, axis=1)) >= clearance_mm
        ):
            break
    tangent = unit(np.cross(outward, rng.normal(size=3)))
    push = scale * (-rng.uniform(8.0, 17.0) * outward + rng.uniform(0.0, 5.5) * tangent)
    g = rng.normal(size=3)
    g = unit(g - 0.6 * (g @ body.anterior) * body.anterior - 0.8 * body.anterior)  # mostly posterior/lateral
    rot = rng.normal(size=3)
    rot = scale * rng.uniform(0.0, 2.0) * unit(rot) if rigid else np.zeros(3)
    trans = scale * rng.uniform(0.0, 3.0) * unit(rng.normal(size=3)) if rigid else np.zeros(3)
    return TissueLoads(
        contact_mm=contact,
        push_mm=push,
        sag_mm=float(scale * rng.uniform(5.5, 12.5)),
        gravity=g,
        rotation_deg=rot,
        translation_mm=trans,
        body=body,
    )


def nonrigid_part(loads: TissueLoads) -> TissueLoads:
    """The same loads without the rigid motion (for measuring how far tissue moved relative to the breast)."""
    return replace(loads, rotation_deg=np.zeros(3), translation_mm=np.zeros(3))


def skin_entry(
    deform_fn: Callable[[np.ndarray], np.ndarray],
    body: BreastBody,
    origin_mm: np.ndarray,
    direction: np.ndarray,
    *,
    iterations: int = 12,
) -> tuple[np.ndarray, float]:
    """Where a needle on the line origin + s direction enters the deformed breast, as a material skin point.

    The skin point X of the (undeformed, MRI-frame) body whose deformed position `deform_fn(X)` lies on the line,
    on the side the needle comes from: the point a tissue model must push for a needle along that line. Gauss-Newton
    on the skin's two angles (from the body's centre), started where the line enters the undeformed body.

    Args:
        deform_fn: (K, 3) MRI points -> (K, 3) their deformed positions, in the frame of the line (the tissue's
            static state: `tissue.deform(points)`, no push).
        body: the breast (its ellipsoid is the skin).
        origin_mm: (3,) a point of the line outside the breast (the needle guide); direction: (3,) along the needle.
        iterations: Gauss-Newton iterations at most.
    Returns:
        (X (3,), miss_mm: the distance of deform_fn(X) from the line, ~0 when solved).
    Raises:
        ValueError when the line misses the undeformed breast.
    """
    o = np.asarray(origin_mm, dtype=np.float64).reshape(3)
    d = unit(np.asarray(direction, dtype=np.float64).reshape(3))
    # first crossing of the line with the undeformed ellipsoid |(o + s d - c) / a| = 1
    q0, qd = (o - body.centre_mm) / body.semi_axes_mm, d / body.semi_axes_mm
    a, b, c = qd @ qd, 2.0 * (q0 @ qd), q0 @ q0 - 1.0
    disc = b * b - 4.0 * a * c
    if disc <= 0:
        raise ValueError(f"skin_entry: the line from {np.round(o, 1).tolist()} misses the breast")
    s0 = (-b - np.sqrt(disc)) / (2.0 * a)
    e1, e2 = perpendicular_basis(d)
    ang = np.zeros(2)
    base = unit(o + s0 * d - body.centre_mm)
    t1, t2 = perpendicular_basis(base)

    def skin(x: np.ndarray) -> np.ndarray:
        return body.skin_point(base + x[0] * t1 + x[1] * t2)[0]

    def offset(y: np.ndarray) -> np.ndarray:  # (K, 2) perpendicular offsets from the line
        rel = y - o
        return np.stack([rel @ e1, rel @ e2], axis=-1)

    h = 1e-3
    for _ in range(iterations):
        pts = np.stack([skin(ang), skin(ang + [h, 0.0]), skin(ang + [0.0, h])])
        r_all = offset(np.asarray(deform_fn(pts), dtype=np.float64))
        r = r_all[0]
        if np.linalg.norm(r) < 1e-3:
            break
        jac = np.stack([(r_all[1] - r) / h, (r_all[2] - r) / h], axis=1)
        try:
            ang = ang - np.linalg.solve(jac, r)
        except np.linalg.LinAlgError:
            break
    x = skin(ang)
    miss = float(np.linalg.norm(offset(np.asarray(deform_fn(x[None]), dtype=np.float64))[0]))
    return x, miss


# ------------------------------------------------------------------------------------------------ tissue models
@runtime_checkable
class TissueModel(Protocol):
    """A model of how the breast deforms between the MRI and the room, for the simulated world (MRI frame, mm).

    One of several (the analytic elastic half-space below, a large-deformation hyperelastic FE model, ...): the
    simulated world takes any of them, and no estimator default may be tuned to one. An instance holds one room
    set-up (the static loads between the MRI and the procedure, drawn per seed); the needle's push at the entry
    point is the only load that changes during a procedure.

    Attributes:
        name: short identifier shown in results ("analytic", "hyperelastic", ...).
        body: the breast the loads act on.
        push_magnitude_mm: how far the needle's push moves the skin at the entry point at full depth (the
            world scales it with the tip's depth; 0 = the needle does not push).
    """

    name: str
    body: BreastBody
    push_magnitude_mm: float

    def deform(
        self,
        points_mri: np.ndarray,
        *,
        contact_mm: np.ndarray | None = None,
        push_mm: np.ndarray | None = None,
    ) -> np.ndarray:
        """Deformed positions (K, 3) of tissue points (K, 3) under the room loads plus the needle's push
        `push_mm` (3,) at the skin point `contact_mm` (3,), both MRI frame; no push when either is None."""
        ...


@dataclass(frozen=True)
class AnalyticTissue:
    """The analytic model: Boussinesq/Cerruti push + gravity sag + chest-wall anchoring + rigid motion (`deform`).

    The needle's push replaces the loads' own indentation (`loads.push_mm` is its largest magnitude, reached at
    full depth; see `push_magnitude_mm`).
    """

    loads: TissueLoads
    name: str = "analytic"

    @property
    def body(self) -> BreastBody:
        return self.loads.body

    @property
    def push_magnitude_mm(self) -> float:
        return float(np.linalg.norm(self.loads.push_mm))

    def deform(
        self,
        points_mri: np.ndarray,
        *,
        contact_mm: np.ndarray | None = None,
        push_mm: np.ndarray | None = None,
    ) -> np.ndarray:
        if contact_mm is None or push_mm is None:
            return deform(points_mri, replace(self.loads, push_mm=np.zeros(3)))
        return deform(points_mri, replace(self.loads, contact_mm=contact_mm, push_mm=push_mm))
