"""Rigid (Arun/Kabsch) and elastic (3-D thin-plate spline) registration, and the expected lesion error.

The TPS is the one scipy's `RBFInterpolator(kernel="linear", degree=1, smoothing=lambda)` builds (kernel
phi(r) = -r plus an affine part), solved here directly so that the per-frame work is one small dense solve and
mapping a 30k-vertex surface is one distance matrix and a matrix product. `tests/tracking/test_registration.py`
checks it against scipy.

The TPS estimate at any point x is linear in the tracked marker positions Y (n, 3): f(x) = b(x)^T Y, with
b(x) (n,) the interpolation weights of x (they depend only on the MRI marker positions and lambda). With
isotropic marker localisation noise of RMS magnitude FLE, the lesion estimate error therefore has RMS
|b(lesion)| * FLE exactly; `expected_lesion_error` uses that (and Fitzpatrick's TRE formula for rigid).

Two physics-based modes sit beside TPS (`REGISTRATION_MODES`): "ebs", the elastic body spline
(`tracking.ebs`), and "fem", kriging with the finite-element response of the breast to unknown smooth loads
(`tracking.fem`; needs the patient's `FemModel`), and "hybrid": the FE prior plus a thin-plate kernel for what
the FE prior leaves at the markers (one kriging system; the data weigh the two by restricted likelihood). All
three fit the markers' residuals after the rigid pre-alignment.
`BreastRegistration.model_error` adds what marker noise does not cover: the deformation model's own error,
from leave-one-marker-out prediction (`tracking.kernel`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Literal

import numpy as np
from scipy.spatial.distance import cdist

from tracking.ebs import DEFAULT_POISSON, ebs_displacement, ebs_kernel
from tracking.geometry import apply_transform, homogeneous, invert_transform, kabsch
from tracking.kernel import KernelSolution, affine_basis, solve_kernel

if TYPE_CHECKING:
    from mri.tetmesh import PointLocation
    from tracking.fem import FemFit, FemModel, NeedleLoad, PushReference

MIN_TPS_MARKERS = 5
MIN_RIGID_MARKERS = 3
REGISTRATION_MODES = ("tps", "rigid", "ebs", "fem", "hybrid", "select")
RegistrationMode = Literal["tps", "rigid", "ebs", "fem", "hybrid", "select"]
FE_MODES = ("fem", "hybrid", "select")  # the modes that need the patient's FemModel


def _points(value: np.ndarray, name: str, *, min_rows: int = 1, allow_nan: bool = False) -> np.ndarray:
    try:
        p = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected an (N, 3) array of numbers, got {type(value).__name__}") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (N, 3), got {p.shape}")
    if len(p) < min_rows:
        raise ValueError(f"{name}: expected at least {min_rows} points, got {len(p)}")
    bad = ~np.isfinite(p)
    if bad.any() and not allow_nan:
        raise ValueError(f"{name}: contains NaN or inf (rows {sorted(set(np.nonzero(bad)[0].tolist()))[:5]})")
    return p


# ------------------------------------------------------------------------------------------------------- rigid


@dataclass(frozen=True)
class RigidFit:
    """A rigid fit. T_fixed_moving: (4, 4) maps moving points onto fixed; fre_mm: RMS residual (mm);
    residuals_mm: (N,) per-point residual distance (mm)."""

    T_fixed_moving: np.ndarray
    fre_mm: float
    residuals_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))


def fit_rigid(fixed: np.ndarray, moving: np.ndarray) -> RigidFit:
    """Least-squares rotation and translation mapping `moving` onto `fixed` (Arun/Kabsch, no reflection).

    Args:
        fixed: (N, 3) float, mm, N >= 3, not collinear.
        moving: (N, 3) float, mm, same order as `fixed`.
    Returns:
        RigidFit with T_fixed_moving (4, 4), fre_mm (RMS residual) and residuals_mm (N,).
    Raises:
        ValueError if the shapes differ, N < 3, values are not finite or the points are collinear.
    """
    f = _points(fixed, "fixed", min_rows=MIN_RIGID_MARKERS)
    m = _points(moving, "moving", min_rows=MIN_RIGID_MARKERS)
    if f.shape != m.shape:
        raise ValueError(f"fixed and moving must have the same shape, got {f.shape} and {m.shape}")
    _check_spread(np.linalg.svd(m - m.mean(axis=0), compute_uv=False))
    return _rigid_fit(f, m)


def _check_spread(s: np.ndarray) -> None:
    """fit_rigid's check of the moving points' singular values (about their mean)."""
    if s[1] < 1e-6 * max(s[0], 1e-12) or s[0] == 0:
        raise ValueError(
            f"moving: points are collinear or coincident (singular values {s.round(6).tolist()})"
        )


def _rigid_fit(f: np.ndarray, m: np.ndarray) -> RigidFit:
    """fit_rigid on checked points."""
    T = homogeneous(*kabsch(f, m)[:2])
    res = np.linalg.norm(m @ T[:3, :3].T + T[:3, 3] - f, axis=1)
    return RigidFit(T_fixed_moving=T, fre_mm=float(np.sqrt(np.mean(res**2))), residuals_mm=res)


# ------------------------------------------------------------------------------------------------------- TPS


def _tps_matrix(centres: np.ndarray, smoothing: float, *, jitter: bool = False) -> np.ndarray:
    """The TPS system matrix [[K + lambda I, P], [P^T, 0]] (n+4, n+4); K_ij = -|c_i - c_j|. jitter: also the
    1e-10 * max|c_i - c_j| on the diagonal that `tracking.kernel.solve_kernel` adds."""
    n = len(centres)
    d = cdist(centres, centres)
    L = np.zeros((n + 4, n + 4))  # noqa: N806
    L[:n, :n] = -d + (smoothing + (1e-10 * float(np.max(d)) if jitter else 0.0)) * np.eye(n)
    L[:n, n] = 1.0
    L[:n, n + 1 :] = centres
    L[n, :n] = 1.0
    L[n + 1 :, :n] = centres.T
    return L


def _tps_system(centres: np.ndarray, smoothing: float) -> np.ndarray:
    """Inverse of the TPS system matrix (`_tps_matrix`)."""
    return np.linalg.inv(_tps_matrix(centres, smoothing))


@lru_cache(maxsize=128)
def _tps_inverse_of(key: bytes, smoothing: float, jitter: bool) -> np.ndarray:
    centres = np.frombuffer(key, dtype=np.float64).reshape(-1, 3)
    if not jitter:
        out = _tps_system(centres, smoothing)
    else:
        # the TPS as `tracking.kernel.solve_kernel` solves it (K = -|c_i - c_j| (x) I3 with its jitter, affine
        # part [1, x] (x) I3): that system is the scalar one (x) I3, so its inverse is the scalar inverse (x) I3
        n = len(centres)
        L = _tps_matrix(centres, smoothing, jitter=True)  # noqa: N806
        try:
            out = np.linalg.inv(L)
        except np.linalg.LinAlgError:
            raise ValueError("kernel system is singular (degenerate marker layout)") from None
        if not np.all(np.isfinite(out)) or np.max(np.abs(L @ out - np.eye(n + 4))) > 1e-4:
            raise ValueError("kernel system is singular (degenerate marker layout)")
    out.setflags(write=False)
    return out


@lru_cache(maxsize=128)
def _marker_set_of(key: bytes) -> tuple[np.ndarray, np.ndarray]:
    centres = np.frombuffer(key, dtype=np.float64).reshape(-1, 3)
    sv = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)
    design = _design(centres, centres)
    sv.setflags(write=False)
    design.setflags(write=False)
    return sv, design


def _marker_set(centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What `fit_breast` needs of the MRI markers used that does not depend on the frame, cached per set: the
    singular values of the markers about their mean (fit_rigid's collinearity and the TPS coplanarity checks)
    and the TPS design at the markers themselves (read-only)."""
    return _marker_set_of(np.ascontiguousarray(centres, dtype=np.float64).tobytes())


def _tps_inverse(centres: np.ndarray, smoothing: float, *, jitter: bool = False) -> np.ndarray:
    """`_tps_system` (jitter: the kernel-system form of `_tps_kernel_solution`), cached per marker set and lambda:
    the markers found change seldom between frames, so the per-frame fit is a matrix product (read-only)."""
    c = np.ascontiguousarray(centres, dtype=np.float64)
    return _tps_inverse_of(c.tobytes(), float(smoothing), bool(jitter))


def _design(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(K, n+4) rows [phi(|x - c_j|) ..., 1, x, y, z] for evaluating a TPS at `points`."""
    out = np.empty((len(points), len(centres) + 4))
    out[:, : len(centres)] = -cdist(points, centres)
    out[:, len(centres)] = 1.0
    out[:, len(centres) + 1 :] = points
    return out


def point_design(points: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """(K, N+4) C-contiguous float64 rows [|x - m_j| for all N markers ..., 1, x, y, z]: everything about points
    that are mapped every frame (a surface mesh) that does not depend on the frame, for
    `BreastRegistration.apply_design` (one matrix product, whichever markers are found)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    m = np.asarray(markers, dtype=np.float64).reshape(-1, 3)
    out = np.empty((len(p), len(m) + 4))
    out[:, : len(m)] = cdist(p, m)
    out[:, len(m)] = 1.0
    out[:, len(m) + 1 :] = p
    return out


def tps_weights(centres: np.ndarray, points: np.ndarray, *, smoothing: float = 0.0) -> np.ndarray:
    """Interpolation weights b(x) (K, n): the TPS estimate at points x is b(x) @ targets (n, 3).

    Args:
        centres: (n, 3) source (MRI) marker positions, mm, n >= 5, not coplanar.
        points: (K, 3) query points in the source frame, mm.
        smoothing: lambda >= 0 (0 = interpolating).
    """
    n = len(centres)
    Linv = _tps_inverse(centres, smoothing)  # noqa: N806
    return _design(np.asarray(points, dtype=np.float64), centres) @ Linv[:, :n]


@dataclass(frozen=True)
class BreastRegistration:
    """MRI -> camera map of the breast, fitted to the tracked skin markers.

    Attributes:
        mode: what was actually used: "tps", "rigid", "ebs" (elastic body spline), "fem" (finite elements) or
            "hybrid" (finite elements plus a thin-plate spline on their residual).
        fell_back: True when the mode asked for could not be used (too few markers, a degenerate layout, no FE
            model) and `mode` says what was used instead.
        message: why it fell back ("" otherwise).
        fre_mm: RMS residual at the markers used (0 for an interpolating TPS: not an accuracy measure).
        n_markers: markers used.
        used: (N,) bool, which model markers were used.
        T_camera_mri: (4, 4) the rigid fit (always computed; the rigid map in "rigid" mode, the pre-alignment of
            "ebs" and "fem").
        rigid_fre_mm: RMS residual of the rigid fit (how much the breast deformed, plus noise).
        smoothing: the TPS / EBS / FE lambda.
        centres_mm: (n, 3) MRI marker positions used as TPS / EBS centres.
        coeffs: (n + 4, 3) kernel weights then affine part [1, x, y, z] (TPS: of positions; EBS: of the residual
            displacements after the pre-alignment).
        poisson_ratio: the EBS / FE tissue Poisson ratio.
        kernel: the EBS / FE kernel-system solution (leave-one-out residuals, prediction variance).
        fem: the FE fit ("fem" and "hybrid" modes).
        rigid_loo_mm: RMS leave-one-out residual of the rigid fit ("rigid" mode; NaN with 3 markers).
    """

    mode: RegistrationMode
    fell_back: bool
    message: str
    fre_mm: float
    n_markers: int
    used: np.ndarray
    T_camera_mri: np.ndarray
    rigid_fre_mm: float
    smoothing: float = 0.0
    centres_mm: np.ndarray | None = None
    coeffs: np.ndarray | None = None
    poisson_ratio: float = DEFAULT_POISSON
    kernel: KernelSolution | None = field(default=None, repr=False)
    fem: FemFit | None = field(default=None, repr=False)
    rigid_loo_mm: float = float("nan")

    def apply(
        self,
        points_mri: np.ndarray,
        *,
        distances_mm: np.ndarray | None = None,
        location: PointLocation | None = None,
    ) -> np.ndarray:
        """Map points from the MRI frame to the camera frame.

        Args:
            points_mri: (K, 3) or (3,) mm, MRI (RAS) frame.
            distances_mm: optional (K, N) precomputed distances from the points to ALL N model markers (e.g.
                for a surface mesh that is warped every frame); the columns of the markers used are taken (TPS,
                EBS).
            location: optional precomputed location of the points in the FE mesh (FE; e.g.
                `FemModel.surface_location`).
        Returns:
            (K, 3) (or (3,)) mm, camera frame.
        """
        p = np.asarray(points_mri, dtype=np.float64)
        single = p.ndim == 1
        p2 = p.reshape(1, 3) if single else p
        if p2.ndim != 2 or p2.shape[1] != 3:
            raise ValueError(f"points_mri: expected shape (K, 3) or (3,), got {p.shape}")
        d = None
        if distances_mm is not None:
            d = np.asarray(distances_mm)
            if d.shape != (len(p2), len(self.used)):
                raise ValueError(f"distances_mm: expected shape {(len(p2), len(self.used))}, got {d.shape}")
            d = d[:, self.used]
        if self.mode == "tps" and self.coeffs is not None and self.centres_mm is not None:
            n = len(self.centres_mm)
            c = self.coeffs
            out = p2 @ c[n + 1 :] + c[n]
            out -= (cdist(p2, self.centres_mm) if d is None else d) @ c[:n]
        elif self.mode == "ebs" and self.coeffs is not None and self.centres_mm is not None:
            n = len(self.centres_mm)
            u = ebs_displacement(
                p2,
                self.centres_mm,
                self.coeffs[:n],
                self.coeffs[n:],
                poisson_ratio=self.poisson_ratio,
                distances_mm=d,
            )
            out = apply_transform(self.T_camera_mri, p2 + u)
        elif self.mode in FE_MODES and self.fem is not None:
            out = apply_transform(self.T_camera_mri, p2 + self.fem.displacement(p2, location=location))
        else:
            out = apply_transform(self.T_camera_mri, p2)
        return out[0] if single else out

    def apply_design(self, design: np.ndarray, *, location: PointLocation | None = None) -> np.ndarray:
        """`apply` for the points of a `point_design` (K, N+4) over all N model markers: (K, 3) camera mm. TPS: one
        matrix product with the TPS weights of the markers used (zero for the others) and the affine part (20k
        points: ~0.1 ms instead of ~0.5 ms through `apply(distances_mm=...)`; the same values to ~1e-12 mm); rigid:
        the transform of the design's coordinates; EBS, FE and hybrid: `apply` with the design's distances (and the FE
        `location` of the points).
        """
        d = np.asarray(design)
        n_all = len(self.used)
        if d.ndim != 2 or d.shape[1] != n_all + 4:
            raise ValueError(
                f"design: expected shape (K, {n_all + 4}) (point_design over all markers), got {d.shape}"
            )
        if self.mode == "tps" and self.coeffs is not None and self.centres_mm is not None:
            n = len(self.centres_mm)
            full = np.zeros((n_all + 4, 3))
            full[:n_all][self.used] = -self.coeffs[:n]  # the kernel is -r
            full[n_all:] = self.coeffs[n:]
            return d @ full
        if self.mode in ("ebs", *FE_MODES):
            return self.apply(d[:, n_all + 1 :], distances_mm=d[:, :n_all], location=location)
        return apply_transform(self.T_camera_mri, d[:, n_all + 1 :])

    def _terms(
        self, model_markers_mri: np.ndarray, lesion: np.ndarray
    ) -> tuple[KernelSolution, np.ndarray, np.ndarray, np.ndarray]:
        """The kernel solution and (kx, px, kxx) at the lesion, for the elastic modes."""
        if self.mode in FE_MODES and self.fem is not None:
            kx, px, kxx = self.fem.point_terms(lesion)
            return self.fem.solution, kx, px, kxx
        src = np.asarray(model_markers_mri, dtype=np.float64)[self.used]
        if self.mode == "ebs" and self.kernel is not None:
            kx = ebs_kernel(lesion.reshape(1, 3), src, poisson_ratio=self.poisson_ratio)
            return self.kernel, kx, affine_basis(lesion), np.zeros((3, 3))
        # TPS as a kernel system: K = -|c_i - c_j| (x) I3, affine part
        sol = _tps_kernel_solution(src, self)
        kx = np.kron(-cdist(lesion.reshape(1, 3), src), np.eye(3))
        return sol, kx, affine_basis(lesion), np.zeros((3, 3))

    def lesion_error(self, model_markers_mri: np.ndarray, lesion_mri: np.ndarray, *, fle_mm: float) -> float:
        """Expected RMS error (mm) of `apply(lesion_mri)` from isotropic marker noise of RMS `fle_mm`.

        Exact for the TPS (linear in the markers), to first order for EBS and FE (linear in the residuals, whose
        affine / rigid part absorbs the pre-alignment's own noise), Fitzpatrick's formula for rigid; see
        expected_lesion_error. The tissue model's own error is `model_error`.

        Args:
            model_markers_mri: (N, 3) the model markers this registration was fitted with.
            lesion_mri: (3,) mm. fle_mm: RMS 3-D marker localisation error, mm.
        """
        src = np.asarray(model_markers_mri, dtype=np.float64)[self.used]
        lesion = np.asarray(lesion_mri, dtype=np.float64)
        if self.mode == "tps":
            b = tps_weights(src, lesion.reshape(1, 3), smoothing=self.smoothing)[0]
            return float(np.linalg.norm(b) * fle_mm)
        if self.mode in ("ebs", *FE_MODES):
            sol, kx, px, _kxx = self._terms(model_markers_mri, lesion)
            w = sol.weights(kx, px)
            return float(np.linalg.norm(w) * fle_mm / np.sqrt(3.0))
        return rigid_tre_rms(src, lesion, fle_mm=fle_mm)

    def model_error(self, model_markers_mri: np.ndarray, lesion_mri: np.ndarray) -> float:
        """Expected RMS error (mm) of the lesion estimate from the deformation model itself (not marker noise).

        Estimated from the markers: each used marker is predicted from the others (leave-one-out); how far
        off those predictions are, relative to what the model's covariance expects, scales the kriging variance
        at the lesion (see `tracking.kernel`). Rigid: the RMS leave-one-out residual of the rigid fit.
        """
        lesion = np.asarray(lesion_mri, dtype=np.float64).reshape(3)
        if self.mode == "rigid":
            return self.rigid_loo_mm if np.isfinite(self.rigid_loo_mm) else self.rigid_fre_mm
        if self.mode == "tps" and self.kernel is None and self.centres_mm is not None:
            return _tps_model_error(self, np.asarray(model_markers_mri, dtype=np.float64)[self.used], lesion)
        sol, kx, px, kxx = self._terms(model_markers_mri, lesion)
        return float(np.sqrt(sol.amplitude() * sol.variance(kx, px, kxx)))

    def total_error(self, model_markers_mri: np.ndarray, lesion_mri: np.ndarray, *, fle_mm: float) -> float:
        """sqrt(lesion_error^2 + model_error^2), mm."""
        return float(
            np.hypot(
                self.lesion_error(model_markers_mri, lesion_mri, fle_mm=fle_mm),
                self.model_error(model_markers_mri, lesion_mri),
            )
        )


def _tps_model_error(reg: BreastRegistration, src: np.ndarray, lesion: np.ndarray) -> float:
    """`model_error` of a TPS from the scalar system: `_tps_kernel_solution`'s block system is the scalar TPS
    system (x) I3, so its leave-one-out amplitude is mean_i |alpha_i|^2 / Linv_ii / 3 and the variance at x is
    -3 b Linv b^T, b = [-|x - c_j|, 1, x] (the same numbers as `KernelSolution.amplitude` and `.variance`)."""
    n = len(src)
    linv = _tps_inverse(src, reg.smoothing, jitter=True)
    alpha = linv[:n, :n] @ (reg.apply(src) - src)
    amplitude = float(np.sum(np.einsum("ij,ij->i", alpha, alpha) / np.diag(linv)[:n])) / (3 * n)
    b = np.empty(n + 4)
    b[:n] = -np.sqrt(np.einsum("ij,ij->i", src - lesion, src - lesion))
    b[n] = 1.0
    b[n + 1 :] = lesion
    variance = max(-3.0 * float(b @ linv @ b), 0.0)
    return float(np.sqrt(amplitude * variance))


def _tps_kernel_solution(src: np.ndarray, reg: BreastRegistration) -> KernelSolution:
    """The TPS as a block kernel system on the displacements (same fit as `fit_breast`'s TPS). Built from the
    fitted marker positions: the data themselves when interpolating (lambda = 0)."""
    if reg.kernel is not None:
        return reg.kernel
    dst = reg.apply(src)  # the fitted positions (interpolating: the markers' own)
    K = np.kron(-cdist(src, src), np.eye(3))  # noqa: N806
    return solve_kernel(K, affine_basis(src), (dst - src).reshape(-1), smoothing=reg.smoothing)


def fit_breast(
    model_markers_mri: np.ndarray,
    markers_camera: np.ndarray,
    *,
    mode: RegistrationMode = "tps",
    smoothing: float = 0.0,
    fem: FemModel | None = None,
    poisson_ratio: float = DEFAULT_POISSON,
    noise_mm: float = 0.0,
    needle_camera: tuple[np.ndarray, np.ndarray] | None = None,
    push_reference: PushReference | None = None,
) -> BreastRegistration:
    """Fit the MRI -> camera map of the breast from the tracked markers.

    Args:
        model_markers_mri: (N, 3) marker centroids from MODEL.json, mm, MRI frame.
        markers_camera: (N, 3) the same markers tracked in the camera frame, mm; NaN rows = not found.
        mode: "tps" (thin-plate spline with affine part; needs >= 5 markers, else rigid with a message),
            "rigid", "ebs" (elastic body spline on the residual after a rigid pre-alignment; >= 5 markers) or
            "fem" (finite-element model `fem`, built for these model markers; TPS when no FE model is given) or
            "hybrid" (the same FE model plus a thin-plate kernel on its residual; TPS without an FE model) or
            "select" (per frame, the FE prior or a TPS for the markers' static deformation, whichever has the smaller
            leave-one-out residual at the markers, with "fem"'s needle push in both: `tracking.fem.fit_fem(static=
            "loo")`; TPS without an FE model).
        smoothing: lambda >= 0 (0 interpolates the markers exactly; > 0 approximates noisy markers). TPS: mm;
            EBS: in the kernel's units; FE: relative to the (unit) mean marker variance.
        fem: the precomputed FE model (`tracking.fem.build_fem_model`), for modes "fem" and "hybrid".
        poisson_ratio: EBS tissue Poisson ratio (the FE model carries its own).
        noise_mm: per-axis standard deviation of the tracked markers' noise, mm: the FE fit smooths by it
            (relative to how much the markers moved) instead of interpolating noisy markers.
        needle_camera: (tip (3,), unit axis (3,)) of the tracked needle, camera frame, or None: "fem" adds its
            push at the skin entry (where its line, mapped by the rigid pre-alignment, crosses the model's skin),
            along the needle, with the expected magnitude `tracking.fem.NEEDLE_PUSH_MM` reached at the target's
            depth (`tracking.fem.NeedleLoad`); no term while the tip is outside the skin. Off by default
            (`PipelineConfig.fem_needle`): the magnitude is a prior not measured on tissue, and each new entry
            costs a disc solve (~136 ms) in the tracking loop. Why the magnitude is a prior, not fitted: on the
            study's large regime (seed 0) the markers gave the fitted term weight 0 in 9 of 15 trials and 3-4x
            the true push in others, and FE went 3.08 (max 6.77) -> 3.49 (11.88) mm with it.
        push_reference: with `needle_camera`, the push is measured instead of assumed: its size is how far the
            markers moved since the tip entered the skin (`tracking.fem.measure_push` against this reference,
            `tracking.fem.push_reference_step`); no push term when it cannot be measured.
    Returns:
        BreastRegistration.
    Raises:
        ValueError for bad shapes/values or fewer than 3 markers found.
    """
    src = _points(model_markers_mri, "model_markers_mri")
    dst = _points(markers_camera, "markers_camera", allow_nan=True)
    if src.shape != dst.shape:
        raise ValueError(
            f"markers_camera: expected shape {src.shape} like model_markers_mri, got {dst.shape}"
        )
    if mode not in REGISTRATION_MODES:
        raise ValueError(f"mode: expected one of {REGISTRATION_MODES}, got {mode!r}")
    if not np.isfinite(smoothing) or smoothing < 0:
        raise ValueError(f"smoothing: expected a number >= 0, got {smoothing!r}")
    used = np.all(np.isfinite(dst), axis=1)
    n = int(used.sum())
    if n < MIN_RIGID_MARKERS:
        raise ValueError(f"markers_camera: need at least {MIN_RIGID_MARKERS} markers found, got {n}")
    s, d = src[used], dst[used]
    sv, design_ss = _marker_set(s)
    _check_spread(sv)  # fit_rigid(d, s)'s check, on the cached singular values
    rigid = _rigid_fit(d, s)
    message = ""
    common = dict(n_markers=n, used=used, T_camera_mri=rigid.T_fixed_moving, rigid_fre_mm=rigid.fre_mm)
    if mode in FE_MODES:
        if fem is None:
            message = "no FE model for this patient model: TPS used"
            mode = "tps"
        elif fem.n_markers != len(src) or not np.allclose(fem.markers_mm, src, atol=1e-6):
            message = "the FE model was built for other markers: TPS used"
            mode = "tps"
        else:
            T_mri_camera = invert_transform(rigid.T_fixed_moving)  # noqa: N806
            residual = apply_transform(T_mri_camera, d) - s
            try:
                needle = None
                # "fem" only: with the hybrid's thin-plate part the needle's weight was chosen where it hurt (study,
                # large regime, seed 0: its max error 6.85 -> 9.77 mm, against FE's 6.79 -> 6.79)
                if needle_camera is not None and mode in ("fem", "select"):
                    from tracking.fem import NEEDLE_PUSH_MM

                    tip_c, axis_c = (np.asarray(v, dtype=np.float64).reshape(3) for v in needle_camera)
                    needle = fem.needle_load(
                        apply_transform(T_mri_camera, tip_c),
                        T_mri_camera[:3, :3] @ axis_c,
                        push_mm=1.0 if push_reference is not None else NEEDLE_PUSH_MM,
                        ramp=push_reference is None,
                    )
                    if needle is not None and push_reference is not None:
                        needle = _measured_needle(fem, needle, residual, used, push_reference)
                fit = _fit_fem(
                    fem,
                    residual,
                    used,
                    smoothing=float(smoothing),
                    noise_mm=float(noise_mm),
                    hybrid=mode == "hybrid",
                    needle=needle,
                    static="loo" if mode == "select" else "fe",
                )
            except ValueError as exc:
                message = f"FE system unsolvable ({exc}): rigid registration used"
            else:
                fre = _fre(fit.solution, residual, fit.smoothing)
                return BreastRegistration(
                    mode=mode,
                    fell_back=False,
                    message="",
                    fre_mm=fre,
                    smoothing=fit.smoothing,
                    kernel=fit.solution,
                    fem=fit,
                    poisson_ratio=fem.poisson_ratio,
                    **common,
                )
    if mode in ("tps", "ebs"):
        name = mode.upper()
        if n < MIN_TPS_MARKERS:
            message = f"{name} needs >= {MIN_TPS_MARKERS} markers, {n} found: rigid registration used"
        elif sv[2] < 1e-3 * sv[0]:
            message = f"the markers found are coplanar: {name} undetermined, rigid registration used"
        elif mode == "tps":
            coeffs = _tps_inverse(s, float(smoothing))[:, :n] @ d
            fitted = (design_ss @ coeffs) - d
            fre = float(np.sqrt(np.mean(np.sum(fitted**2, axis=1))))
            return BreastRegistration(
                mode="tps",
                fell_back=bool(message),
                message=message,
                fre_mm=fre,
                smoothing=float(smoothing),
                centres_mm=s,
                coeffs=coeffs,
                **common,
            )
        else:
            residual = apply_transform(invert_transform(rigid.T_fixed_moving), d) - s
            sol = solve_kernel(
                ebs_kernel(s, s, poisson_ratio=poisson_ratio),
                affine_basis(s),
                residual,
                smoothing=float(smoothing),
            )
            coeffs = np.vstack([sol.alpha.reshape(n, 3), sol.beta.reshape(4, 3)])
            return BreastRegistration(
                mode="ebs",
                fell_back=False,
                message="",
                fre_mm=_fre(sol, residual, float(smoothing)),
                smoothing=float(smoothing),
                centres_mm=s,
                coeffs=coeffs,
                poisson_ratio=float(poisson_ratio),
                kernel=sol,
                **common,
            )
    return BreastRegistration(
        mode="rigid",
        fell_back=bool(message),
        message=message,
        fre_mm=rigid.fre_mm,
        smoothing=float(smoothing),
        rigid_loo_mm=_rigid_loo(d, s),
        **common,
    )


def _measured_needle(
    fem: FemModel, needle: NeedleLoad, residual: np.ndarray, used: np.ndarray, reference: PushReference
) -> NeedleLoad | None:
    """`needle` (its disc displaced 1 mm) scaled to the push the markers measure against `reference`, or None
    when it cannot be measured or is 0."""
    from tracking.fem import measure_push

    full = np.full((len(used), 3), np.nan)
    full[used] = residual
    push = measure_push(fem, needle, full, reference)
    if not push:
        return None
    return dataclasses.replace(needle, expected=push * needle.expected, push_mm=push)


def _fit_fem(
    fem: FemModel,
    residual: np.ndarray,
    used: np.ndarray,
    *,
    smoothing: float,
    noise_mm: float,
    hybrid: bool,
    needle: NeedleLoad | None = None,
    static: str = "fe",
) -> FemFit:
    from tracking.fem import fit_fem

    # the needle's push: its expected amount only (needle_weight 0): the markers cannot weigh it (see NEEDLE_PUSH_MM)
    return fit_fem(
        fem,
        residual,
        used,
        smoothing=smoothing,
        noise_mm=noise_mm,
        tps_weight=None if hybrid else 0.0,
        needle=needle,
        needle_weight=0.0 if needle is not None else None,
        static=static,
    )


def _fre(sol: KernelSolution, residual: np.ndarray, smoothing: float) -> float:
    """RMS misfit at the markers of a kernel fit: (K + lambda I) alpha + P beta = d, so d - fit = lambda alpha."""
    a = sol.alpha.reshape(-1, 3)
    return float(smoothing * np.sqrt(np.mean(np.sum(a**2, axis=1))))


def _rigid_loo(fixed: np.ndarray, moving: np.ndarray) -> float:
    """RMS leave-one-out residual of the rigid fit: each marker predicted by the fit to the others."""
    n = len(moving)
    if n <= MIN_RIGID_MARKERS:
        return float("nan")
    res = []
    for i in range(n):
        keep = np.arange(n) != i
        R, t, _ = kabsch(fixed[keep], moving[keep])  # noqa: N806
        res.append(float(np.sum((R @ moving[i] + t - fixed[i]) ** 2)))
    return float(np.sqrt(np.mean(res)))


# ----------------------------------------------------------------------------------------- expected error


def rigid_tre_rms(markers_mri: np.ndarray, target_mri: np.ndarray, *, fle_mm: float) -> float:
    """Fitzpatrick's expected RMS target registration error of a rigid point fit.

    TRE^2 = FLE^2 / N * (1 + 1/3 * sum_k d_k^2 / f_k^2), d_k the target's distance from principal axis k of the
    markers, f_k the markers' RMS distance from that axis.

    Args:
        markers_mri: (N, 3) markers used, mm. target_mri: (3,) mm. fle_mm: RMS 3-D marker localisation error.
    """
    m = np.asarray(markers_mri, dtype=np.float64)
    c = m.mean(axis=0)
    _, _, vt = np.linalg.svd(m - c)
    a = (m - c) @ vt.T  # marker coordinates in the principal axes
    t = (np.asarray(target_mri, dtype=np.float64) - c) @ vt.T
    ratio = 0.0
    for k in range(3):
        others = [j for j in range(3) if j != k]
        f2 = np.mean(np.sum(a[:, others] ** 2, axis=1))
        d2 = np.sum(t[others] ** 2)
        ratio += d2 / max(f2, 1e-12)
    return float(fle_mm * np.sqrt((1.0 + ratio / 3.0) / len(m)))


def expected_lesion_error(
    model_markers_mri: np.ndarray,
    markers_camera: np.ndarray,
    lesion_mri: np.ndarray,
    *,
    fle_mm: float,
    mode: Literal["tps", "rigid"] = "tps",
    smoothing: float = 0.0,
    n_samples: int = 32,
    seed: int = 0,
    method: Literal["analytic", "montecarlo"] = "analytic",
) -> float:
    """Expected RMS error of the lesion estimate caused by marker localisation noise (not FRE).

    Args:
        model_markers_mri: (N, 3) MODEL.json markers, mm.
        markers_camera: (N, 3) tracked markers, NaN rows = missing (they are left out, as in fit_breast).
        lesion_mri: (3,) lesion centroid, MRI frame, mm.
        fle_mm: RMS 3-D marker localisation error, mm (isotropic).
        mode: registration asked for; falls back to rigid like `fit_breast`.
        smoothing: TPS lambda.
        n_samples, seed: Monte-Carlo perturbations (method="montecarlo").
        method: "analytic" (exact for TPS, which is linear in the markers; Fitzpatrick's formula for rigid)
            or "montecarlo" (perturb the markers by FLE, refit, RMS of the lesion displacement).
    Returns:
        RMS lesion displacement, mm.
    """
    if not np.isfinite(fle_mm) or fle_mm < 0:
        raise ValueError(f"fle_mm: expected a number >= 0, got {fle_mm!r}")
    lesion = np.asarray(lesion_mri, dtype=np.float64)
    if lesion.shape != (3,) or not np.all(np.isfinite(lesion)):
        raise ValueError(f"lesion_mri: expected 3 finite numbers, got {lesion_mri!r}")
    reg = fit_breast(model_markers_mri, markers_camera, mode=mode, smoothing=smoothing)
    src = np.asarray(model_markers_mri, dtype=np.float64)[reg.used]
    if method == "analytic":
        return reg.lesion_error(model_markers_mri, lesion, fle_mm=fle_mm)
    if method != "montecarlo":
        raise ValueError(f"method: expected 'analytic' or 'montecarlo', got {method!r}")
    if n_samples < 1:
        raise ValueError(f"n_samples: expected >= 1, got {n_samples}")
    rng = np.random.default_rng(seed)
    dst = np.asarray(markers_camera, dtype=np.float64)[reg.used]
    base = reg.apply(lesion)
    sigma = fle_mm / np.sqrt(3.0)  # per-axis sigma for an RMS 3-D error of fle_mm
    errs = np.empty(n_samples)
    for i in range(n_samples):
        noisy = dst + rng.normal(0.0, sigma, dst.shape)
        r = fit_breast(src, noisy, mode=reg.mode, smoothing=reg.smoothing)
        errs[i] = np.sum((r.apply(lesion) - base) ** 2)
    return float(np.sqrt(np.mean(errs)))
