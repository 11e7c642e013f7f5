"""tracking/fem.py and the "fem" registration mode: FE stiffness, FE kriging, fall-backs, the pipeline."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mri.tetmesh import breast_tetmesh
from tracking.fem import build_fem_model, fem_basis, fem_model_for, fit_fem, linear_stiffness
from tracking.geometry import apply_transform, homogeneous
from tracking.kernel import rigid_basis
from tracking.registration import fit_breast
from tracking.sim.tissue import DEFAULT_BODY, BreastBody


def ellipsoid_mask(body: BreastBody, voxel_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """The body as the phantom draws it: the breast hemi-ellipsoid on a chest slab spanning the field of view."""
    c, a = body.centre_mm, body.semi_axes_mm
    xs = np.arange(c[0] - a[0] - 20, c[0] + a[0] + 20, voxel_mm)
    ys = np.arange(c[1] - 30, c[1] + a[1] + 20, voxel_mm)
    zs = np.arange(c[2] - a[2] - 20, c[2] + a[2] + 20, voxel_mm)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")  # noqa: N806
    q = ((X - c[0]) / a[0]) ** 2 + ((Y - c[1]) / a[1]) ** 2 + ((Z - c[2]) / a[2]) ** 2
    mask = ((q <= 1.0) & (Y >= c[1])) | ((Y < c[1]) & (Y >= c[1] - 25))
    T = np.diag([voxel_mm, voxel_mm, voxel_mm, 1.0])  # noqa: N806
    T[:3, 3] = [xs[0], ys[0], zs[0]]
    return mask, T


@pytest.fixture(scope="module")
def mesh():
    return breast_tetmesh(*ellipsoid_mask(DEFAULT_BODY), cell_mm=8.0)


@pytest.fixture(scope="module")
def basis(mesh):
    return fem_basis(mesh, patch_spacing_mm=25.0)


def markers_on(body: BreastBody, rng: np.random.Generator, n: int = 10) -> np.ndarray:
    from tracking.registration_eval import sample_skin_markers

    return sample_skin_markers(rng, body, n)


def test_stiffness_passes_the_patch_test(mesh):
    K = linear_stiffness(mesh, poisson_ratio=0.45)  # noqa: N806
    assert abs(K - K.T).max() < 1e-12
    # linearised rigid motions cost nothing; an affine field is in equilibrium at every interior node
    rig = rigid_basis(mesh.nodes_mm, mesh.nodes_mm.mean(axis=0))
    assert np.abs(K @ rig).max() < 1e-9 * abs(K).max() * np.abs(mesh.nodes_mm).max()
    A = np.array([[0.01, 0.002, 0.0], [0.0, -0.02, 0.003], [0.001, 0.0, 0.015]])  # noqa: N806
    f = (K @ (mesh.nodes_mm @ A.T).reshape(-1)).reshape(-1, 3)
    skin = np.zeros(len(mesh.nodes_mm), dtype=bool)
    skin[np.unique(mesh.skin_faces()[0])] = True
    interior = ~skin & ~mesh.fixed
    assert interior.sum() > 50
    assert np.abs(f[interior]).max() < 1e-9 * np.abs(f).max()


def test_fem_is_exact_for_rigid_motions_and_interpolates_the_markers(basis):
    rng = np.random.default_rng(0)
    markers = markers_on(DEFAULT_BODY, rng)
    lesion = DEFAULT_BODY.centre_mm + [5.0, 25.0, -4.0]
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    T = homogeneous(Rotation.from_rotvec([0.1, 0.25, -0.2]).as_matrix(), np.array([10.0, -5.0, 420.0]))  # noqa: N806
    reg = fit_breast(markers, apply_transform(T, markers), mode="fem", fem=fem)
    assert reg.mode == "fem" and not reg.fell_back and reg.n_markers == 10
    assert np.allclose(reg.apply(lesion), apply_transform(T, lesion), atol=1e-6)
    # a deformation no load explains (each marker jittered on its own): without a nugget the markers are met
    # exactly (no noise given) and the noise level smooths them; by default the restricted likelihood puts the
    # jitter into the nugget (model misfit) rather than into the field
    bent = apply_transform(T, markers + rng.normal(0, 2.0, markers.shape))
    exact = dataclasses.replace(fem, nugget_grid=(0.0,))
    reg = fit_breast(markers, bent, mode="fem", fem=exact)
    assert np.allclose(reg.apply(markers), bent, atol=1e-6) and reg.fre_mm < 1e-6 and reg.fem.nugget == 0.0
    smooth = fit_breast(markers, bent, mode="fem", fem=exact, noise_mm=1.0)
    assert smooth.smoothing > 0 and 0.05 < smooth.fre_mm < 2.0
    misfit = fit_breast(markers, bent, mode="fem", fem=fem)
    assert misfit.fem.nugget == max(fem.nugget_grid) and misfit.fre_mm > 0.5


def test_affine_part_with_extrapolated_markers_reproduces_affine_maps(mesh):
    rng = np.random.default_rng(6)
    markers = markers_on(DEFAULT_BODY, rng)
    lesion = DEFAULT_BODY.centre_mm + [5.0, 25.0, -4.0]
    affine = fem_basis(mesh, polynomial="affine", strain_family=False, patch_spacing_mm=30.0)
    fem = build_fem_model(affine, markers, lesions_mm=lesion[None], attach="extrapolate")
    A = np.eye(3) + 0.04 * rng.normal(size=(3, 3))  # noqa: N806
    T = homogeneous(Rotation.from_rotvec([0.1, 0.25, -0.2]).as_matrix(), np.array([10.0, -5.0, 420.0]))  # noqa: N806

    def world(p):
        return apply_transform(T, (p - lesion) @ A.T + lesion + [2.0, -1.0, 0.5])

    reg = fit_breast(markers, world(markers), mode="fem", fem=fem)
    assert np.allclose(reg.apply(lesion), world(lesion), atol=1e-6)
    # the default model (markers move with their skin points, strain penalised) is close but not exact
    default = build_fem_model(fem_basis(mesh, patch_spacing_mm=30.0), markers, lesions_mm=lesion[None])
    err = np.linalg.norm(
        fit_breast(markers, world(markers), mode="fem", fem=default).apply(lesion) - world(lesion)
    )
    assert 1e-6 < err < 1.0


def test_lesion_displacement_is_linear_in_the_marker_displacements(basis):
    rng = np.random.default_rng(1)
    markers = markers_on(DEFAULT_BODY, rng)
    fem = build_fem_model(basis, markers)
    used = np.ones(10, dtype=bool)
    used[[2, 7]] = False
    d1, d2 = rng.normal(size=(8, 3)), rng.normal(size=(8, 3))
    p = DEFAULT_BODY.centre_mm + rng.uniform(-20, 20, (5, 3)) + [0, 30, 0]
    w = np.full(len(fem.families), 1.0 / len(fem.families))
    u1, u2 = (fit_fem(fem, d, used, weights=w).displacement(p) for d in (d1, d2))
    u12 = fit_fem(fem, 2.0 * d1 - d2, used, weights=w).displacement(p)
    assert np.allclose(u12, 2.0 * u1 - u2, atol=1e-9)


def test_the_markers_choose_the_kind_of_load(basis):
    """Residuals made by body forces, or by broad skin patches, get that family's prior weight (restricted
    likelihood). (Patches much narrower than the marker spacing are not identifiable from 12 markers.)"""
    rng = np.random.default_rng(5)
    markers = markers_on(DEFAULT_BODY, rng, 12)
    fem = build_fem_model(basis, markers)
    used = np.ones(12, dtype=bool)
    for f in (0, len(fem.families) - 1):
        picks = []
        for _ in range(3):
            F = fem.basis.loads[f]  # noqa: N806
            c = rng.normal(size=F.shape[1])
            nodal = F @ c if fem.basis.direct[f] else fem.basis.solve(F @ c)
            d = fem.interpolate(nodal, fem.locate(markers))
            picks.append(int(np.argmax(fit_fem(fem, d, used).weights)))
        assert np.bincount(picks, minlength=len(fem.families)).argmax() == f, (fem.families[f], picks)


def test_what_the_fe_prior_explains_gets_no_nugget_and_no_tps_and_is_reproduced(basis):
    """Residuals made by a load on this mesh: the restricted likelihood puts nothing into the nugget or the
    thin-plate kernel, so "fem" and "hybrid" both meet the markers exactly and agree."""
    rng = np.random.default_rng(7)
    markers = markers_on(DEFAULT_BODY, rng)
    lesion = DEFAULT_BODY.centre_mm + [5.0, 25.0, -4.0]
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    F = basis.loads[0]  # noqa: N806  (body forces)
    nodal = basis.solve(F @ rng.normal(size=F.shape[1]))
    nodal *= 4.0 / np.abs(fem.interpolate(nodal, fem.locate(markers))).max()
    d = fem.interpolate(nodal, fem.locate(markers))
    T = homogeneous(Rotation.from_rotvec([0.1, 0.25, -0.2]).as_matrix(), np.array([10.0, -5.0, 420.0]))  # noqa: N806
    cam = apply_transform(T, markers + d)
    fits = {m: fit_breast(markers, cam, mode=m, fem=fem) for m in ("fem", "hybrid")}
    for mode, reg in fits.items():
        assert reg.mode == mode and reg.fem.nugget == 0.0 and reg.fem.tps_weight == 0.0
        assert reg.fre_mm < 1e-6 and np.allclose(reg.apply(markers), cam, atol=1e-6)
    assert np.allclose(fits["fem"].apply(lesion), fits["hybrid"].apply(lesion), atol=1e-9)


def test_hybrid_tps_part_reproduces_the_markers_and_is_linear(basis):
    """With a thin-plate weight the hybrid field still interpolates the markers (nugget 0), the thin-plate part
    moves the lesion, the surface location path agrees with the point path, and the field is linear in the
    residuals for fixed weights."""
    rng = np.random.default_rng(8)
    markers = markers_on(DEFAULT_BODY, rng)
    lesion = DEFAULT_BODY.centre_mm + [0.0, 30.0, 5.0]
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    used = np.ones(10, dtype=bool)
    used[3] = False
    d1, d2 = rng.normal(0, 1.5, (9, 3)), rng.normal(0, 1.5, (9, 3))
    w = np.full(len(fem.families), 1.0 / len(fem.families))
    f1 = fit_fem(fem, d1, used, weights=w, nugget=0.0, tps_weight=1.0)
    f0 = fit_fem(fem, d1, used, weights=w, nugget=0.0, tps_weight=0.0)
    assert f1.tps_weight == 1.0 and f1.nugget == 0.0
    at_markers = f1.displacement(markers[used])  # the markers sit outside the mesh: attached to the skin
    assert np.allclose(at_markers, d1, atol=1e-6)
    assert np.linalg.norm(f1.lesion_displacements() - f0.lesion_displacements()) > 1e-3
    p = lesion + rng.uniform(-10, 10, (4, 3))
    assert np.allclose(f1.displacement(p, location=fem.locate(p)), f1.displacement(p), atol=1e-9)
    f2 = fit_fem(fem, d2, used, weights=w, nugget=0.0, tps_weight=1.0)
    f12 = fit_fem(fem, 2.0 * d1 - d2, used, weights=w, nugget=0.0, tps_weight=1.0)
    assert np.allclose(f12.displacement(p), 2.0 * f1.displacement(p) - f2.displacement(p), atol=1e-9)
    with pytest.raises(ValueError, match="tps_weight: expected a number >= 0 or None, got -1"):
        fit_fem(fem, d1, used, tps_weight=-1.0)


def test_surface_design_warp_matches_apply_in_every_elastic_mode(basis):
    """The per-frame surface warp (`apply_design` on a precomputed `point_design`) is the registration's own map in
    "ebs", "fem" and "hybrid", not the rigid pre-alignment."""
    from tracking.registration import point_design

    rng = np.random.default_rng(12)
    markers = markers_on(DEFAULT_BODY, rng)
    surface = markers.mean(axis=0) + rng.uniform(-25, 25, (50, 3))
    fem = build_fem_model(basis, markers, surface_mm=surface)
    T = homogeneous(Rotation.from_rotvec([0.05, -0.1, 0.08]).as_matrix(), [3.0, -2.0, 5.0])  # noqa: N806
    cam = apply_transform(T, markers + rng.normal(0, 2.0, markers.shape))
    cam[3] = np.nan
    design = point_design(surface, markers)
    for mode in ("ebs", "fem", "hybrid"):
        reg = fit_breast(markers, cam, mode=mode, fem=fem)
        assert reg.mode == mode and not reg.fell_back
        direct = reg.apply(surface, location=fem.surface_location)
        assert np.abs(reg.apply_design(design, location=fem.surface_location) - direct).max() < 1e-9
        assert np.abs(direct - apply_transform(reg.T_camera_mri, surface)).max() > 0.1  # not the rigid map


def test_missing_markers_and_fallbacks(basis):
    rng = np.random.default_rng(2)
    markers = markers_on(DEFAULT_BODY, rng)
    fem = build_fem_model(basis, markers)
    cam = markers + rng.normal(0, 1.0, markers.shape)
    cam[[1, 4]] = np.nan
    exact = dataclasses.replace(fem, nugget_grid=(0.0,))
    for mode in ("fem", "hybrid"):
        reg = fit_breast(markers, cam, mode=mode, fem=exact)
        assert reg.mode == mode and reg.n_markers == 8 and not reg.used[1]
        assert np.allclose(reg.apply(markers[reg.used]), cam[reg.used], atol=1e-6)
        no_model = fit_breast(markers, cam, mode=mode)
        assert no_model.mode == "tps" and no_model.fell_back and "no FE model" in no_model.message
        other = fit_breast(markers + 1.0, cam, mode=mode, fem=fem)
        assert other.mode == "tps" and "built for other markers" in other.message


def test_expected_errors_noise_part_matches_monte_carlo_and_model_part_grows_with_bending(basis):
    rng = np.random.default_rng(3)
    markers = markers_on(DEFAULT_BODY, rng)
    lesion = DEFAULT_BODY.centre_mm + [0.0, 30.0, 5.0]
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    dst = markers + rng.normal(0, 1.0, markers.shape)
    reg = fit_breast(markers, dst, mode="fem", fem=fem)
    analytic = reg.lesion_error(markers, lesion, fle_mm=0.5)
    base = reg.apply(lesion)
    sigma = 0.5 / np.sqrt(3)
    sq = [
        np.sum(
            (
                fit_breast(markers, dst + rng.normal(0, sigma, dst.shape), mode="fem", fem=fem).apply(lesion)
                - base
            )
            ** 2
        )
        for _ in range(200)
    ]
    assert analytic == pytest.approx(np.sqrt(np.mean(sq)), rel=0.15)
    # the model's own error: zero for a motion the model explains, larger the more the markers disagree with it
    T = homogeneous(Rotation.from_rotvec([0.3, 0.0, -0.2]).as_matrix(), np.array([3.0, 1.0, 2.0]))  # noqa: N806
    rigid = fit_breast(markers, apply_transform(T, markers), mode="fem", fem=fem)
    assert rigid.model_error(markers, lesion) < 1e-6
    small = fit_breast(markers, markers + rng.normal(0, 0.5, markers.shape), mode="fem", fem=fem)
    large = fit_breast(markers, markers + rng.normal(0, 3.0, markers.shape), mode="fem", fem=fem)
    assert 0 < small.model_error(markers, lesion) < large.model_error(markers, lesion)
    # not a precomputed lesion: computed from the mesh, the same for a precomputed one
    other = lesion + [0.0, 0.0, 1e-3]
    assert large.model_error(markers, other) == pytest.approx(large.model_error(markers, lesion), rel=1e-2)


def test_fem_model_for_needs_a_tetmesh():
    from mri.model import PatientModel

    with pytest.raises(ValueError, match="no tetrahedral mesh"):
        fem_model_for(PatientModel(markers_mm=np.zeros((3, 3)), lesions=(), surface=None))
    with pytest.raises(ValueError, match="polynomial: expected .affine., .rigid. or .none., got .quadratic."):
        fem_basis(breast_tetmesh(*ellipsoid_mask(DEFAULT_BODY, 4.0), cell_mm=12.0), polynomial="quadratic")


def test_process_frame_runs_fem_and_ebs_from_rendered_images():
    """Through the whole pipeline: blobs -> stereo -> labels -> registration="fem" | "hybrid" | "ebs" on a rendered
    pair."""

    from app.recording.payloads import frame_result_payload
    from app.sim.snapshot import STILL, snapshot
    from tracking.fem import fem_model_for
    from tracking.pipeline import PipelineConfig, PipelineContext, process_frame
    from tracking.sim.tissue import BreastBody
    from tracking.stereo import StereoRig

    frame = snapshot(5, config=dataclasses.replace(STILL, n_distractors=0), inserted_mm=20.0)
    body = BreastBody.from_phantom(frame.patient.truth["body"])
    model = dataclasses.replace(frame.model, tetmesh=breast_tetmesh(*ellipsoid_mask(body), cell_mm=8.0))
    fem = fem_model_for(model, patch_spacing_mm=25.0)
    rig = StereoRig.from_calibration(frame.calib)
    context = PipelineContext(rig=rig, model=model, tool=frame.tool, fem=fem)
    rigid_err = np.linalg.norm(frame.truth.lesion_undeformed_mm - frame.truth.lesion_mm)
    for mode in ("fem", "hybrid", "ebs"):
        result, _state = process_frame(
            frame.left, frame.right, context=context, config=PipelineConfig(registration=mode), state=None
        )
        reg = result.registration
        assert reg is not None and reg.mode == mode and not reg.fell_back and reg.n_markers == 10
        est = result.lesions[0]
        assert np.linalg.norm(est.estimate_mm - frame.truth.lesion_mm) < min(2.0, rigid_err)
        assert 0 < est.model_error_mm < 5.0 and est.total_error_mm >= est.expected_error_mm
        assert result.surface_camera_mm.shape == model.surface.vertices_mm.shape
        d = np.linalg.norm(result.surface_camera_mm[:, None] - frame.truth.markers_mm[None], axis=-1).min(
            axis=0
        )
        assert np.all(d < 15.0)
        assert frame_result_payload(result)["registration"]["mode"] == mode
    # without the FE model in the context, "fem" says so and uses TPS
    plain = PipelineContext(rig=rig, model=model, tool=frame.tool)
    result, _ = process_frame(
        frame.left, frame.right, context=plain, config=PipelineConfig(registration="fem"), state=None
    )
    assert result.registration.mode == "tps" and "no FE model" in result.registration.message


def test_the_per_visible_set_cache_gives_the_uncached_fit(basis):
    rng = np.random.default_rng(3)
    markers = markers_on(DEFAULT_BODY, rng)
    lesion = DEFAULT_BODY.centre_mm + [5.0, 25.0, -4.0]
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    fits = []
    for k in range(4):  # two visible sets, each seen twice, with other displacements each time
        cam = markers + rng.normal(0, 1.5, markers.shape)
        if k % 2:
            cam[[2, 7]] = np.nan
        cached = fit_breast(markers, cam, mode="hybrid", fem=fem, noise_mm=0.3)
        fresh = fit_breast(
            markers, cam, mode="hybrid", fem=dataclasses.replace(fem), noise_mm=0.3
        )  # replace: an empty cache
        assert np.allclose(cached.apply(lesion), fresh.apply(lesion), atol=1e-9)
        assert cached.fem.tps_weight == fresh.fem.tps_weight and cached.fem.nugget == fresh.fem.nugget
        fits.append(cached)
    assert len(fem.visible_cache) == 2  # one entry per visible set (hybrid search)
    fit_breast(markers, cam, mode="fem", fem=fem, noise_mm=0.3)
    assert len(fem.visible_cache) == 3  # the FE-only search is another entry


def _needle_case(basis, seed: int):
    """A model with a lesion under a needle entry, and the needle's tip past the skin (MRI frame)."""
    rng = np.random.default_rng(seed)
    body = DEFAULT_BODY
    tip = body.centre_mm + np.array([4.0, 14.0, -3.0])  # deep, near the chest wall
    axis = np.array([0.15, -1.0, 0.1]) / np.linalg.norm([0.15, -1.0, 0.1])
    entry = basis.mesh.skin_crossing(tip, axis)[0]
    markers = markers_on(body, rng, 10)
    markers = markers[np.linalg.norm(markers - entry, axis=1) > 20.0]  # the markers keep clear of the needle
    lesion = entry + 12.0 * axis  # under the entry, where the push moves the tissue most
    return build_fem_model(basis, markers, lesions_mm=lesion[None]), markers, lesion, tip, axis


def test_needle_load_is_located_on_the_skin_and_absent_outside(basis):
    fem, _markers, _lesion, tip, axis = _needle_case(basis, 11)
    load = fem.needle_load(tip, axis)
    assert load is not None and load.depth_mm > 10.0
    assert basis.mesh.nearest_skin(load.entry_mm[None])[4][0] < 1.0  # rounded to NEEDLE_QUANTUM_MM
    assert np.allclose(load.direction, axis, atol=0.01)
    assert np.mean(load.markers**2) == pytest.approx(1.0)
    # the lesion's response is the same field as the nodal solve interpolated there
    u = fem.interpolate(fem.needle_nodal(load), fem.lesion_location)
    assert np.allclose(u.reshape(-1), load.lesions, atol=1e-9 * np.abs(load.lesions).max())
    assert fem.needle_load(load.entry_mm - 5.0 * axis, axis) is None  # tip outside the skin: no push yet
    with pytest.raises(ValueError, match="needle"):
        fem.needle_load(tip, np.zeros(3))


def test_restricted_likelihood_rank_one_update_matches_the_direct_one():
    from tracking.fem import _restricted_loglik_eig

    rng = np.random.default_rng(3)
    k = 9
    A = rng.normal(size=(2, k, k))  # noqa: N806
    covs = np.einsum("gij,gkj->gik", A, A)
    eig, vec = np.linalg.eigh(covs)
    z, b = rng.normal(size=k), rng.normal(size=k)
    nug, vs = np.array([0.0, 0.3]), np.array([0.0, 2.0, 7.0])
    ll, q = _restricted_loglik_eig(eig, vec, z, nug, b, vs)
    for g in range(2):
        for j, nu in enumerate(nug):
            for i, v in enumerate(vs):
                c = covs[g] + nu * np.eye(k) + v * np.outer(b, b)
                qq = z @ np.linalg.solve(c, z)
                direct = -0.5 * k * np.log(qq) - 0.5 * np.linalg.slogdet(c)[1]
                assert q[g, j, i] == pytest.approx(qq, rel=1e-9)
                assert ll[g, j, i] == pytest.approx(direct, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("push_mm, sag_mm, ratio", [(8.0, 0.0, 0.9), (14.0, 4.0, 0.7)])
def test_fem_with_the_tracked_needle_follows_a_push_the_markers_barely_see(basis, push_mm, sag_mm, ratio):
    """The analytic tissue (Boussinesq/Cerruti push at the needle's entry, along the needle, not the estimator's
    model; two magnitudes around the expected NEEDLE_PUSH_MM, one with a gravity sag) pushed by a needle whose tip
    is past the lesion: the markers keep clear of the entry and barely move, the lesion under it moves far more.
    Told where the tracked needle is, "fem" takes its push off the markers and moves the lesion with it; without
    the needle (and on the code before, which weighed the push by the markers alone) the lesion lags."""
    from tracking.sim.tissue import AnalyticTissue, TissueLoads

    _fem, markers, lesion, tip, axis = _needle_case(basis, 11)
    entry = basis.mesh.skin_crossing(tip, axis)[0]
    markers = markers[np.linalg.norm(markers - entry, axis=1) > 35.0]  # as far as the study's (25-66 mm)
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    loads = TissueLoads(
        contact_mm=entry, push_mm=push_mm * axis, sag_mm=sag_mm, gravity=np.array([0.3, -1.0, 0.0])
    )
    tissue = AnalyticTissue(loads)
    T = homogeneous(Rotation.from_rotvec([0.05, -0.1, 0.2]).as_matrix(), np.array([3.0, 8.0, 400.0]))  # noqa: N806
    push = dict(contact_mm=entry, push_mm=push_mm * axis)  # at full depth: the tip is past the lesion
    cam = apply_transform(T, tissue.deform(markers, **push))
    truth = apply_transform(T, tissue.deform(lesion, **push))
    needle_cam = (apply_transform(T, tip), T[:3, :3] @ axis)
    with_needle = fit_breast(markers, cam, mode="fem", fem=fem, needle_camera=needle_cam)
    without = fit_breast(markers, cam, mode="fem", fem=fem)
    tps = fit_breast(markers, cam, mode="tps")
    assert with_needle.fem.needle is not None and without.fem.needle is None
    err_with, err_without, err_tps = (
        float(np.linalg.norm(r.apply(lesion) - truth)) for r in (with_needle, without, tps)
    )
    lesion_push = float(np.linalg.norm(tissue.deform(lesion, **push) - tissue.deform(lesion)))
    assert lesion_push > 3.0  # the lesion moved far more than the markers' fit follows
    # measured: 1.96 against 2.31 / 2.29 mm (8 mm push), 2.26 against 3.52 / 3.78 (14 mm and the sag)
    assert err_with < ratio * min(err_without, err_tps), (err_with, err_without, err_tps, lesion_push)


def test_the_needle_cache_keeps_its_size_and_each_kept_disc_keeps_its_field(basis, monkeypatch):
    """A new entry adds two entries (the disc and its nodal field): the cache evicts room for both, so it never
    grows past its size, and the newest disc's field is the cached one (no solve per frame)."""
    import tracking.fem as fem_module

    monkeypatch.setattr(fem_module, "_NEEDLE_CACHE_SIZE", 6)
    fem, _markers, _lesion, tip, axis = _needle_case(basis, 11)
    fem.needle_cache.clear()
    for k in range(6):
        load = fem.needle_load(tip + np.array([2.0 * k, 0.0, 0.0]), axis, push_mm=10.0)
        assert load is not None and load.expected > 0
        assert len(fem.needle_cache) <= 6, len(fem.needle_cache)
    key = (load.entry_mm.tobytes(), load.direction.tobytes(), "disc-nodal")
    assert fem.needle_nodal(load) is fem.needle_cache[key]


def test_fem_moves_the_lesion_with_a_needle_push_that_no_marker_sees(basis):
    """The markers did not move at all (the push did not reach them) while the lesion under the entry moved with
    the analytic tissue's push: the markers alone cannot weigh the push (the code before gave it weight 0 and left
    the lesion where it was, error = its whole push); the tracked needle's expected push moves it."""
    from tracking.sim.tissue import AnalyticTissue, TissueLoads

    fem, markers, lesion, tip, axis = _needle_case(basis, 11)
    entry = basis.mesh.skin_crossing(tip, axis)[0]
    tissue = AnalyticTissue(TissueLoads(contact_mm=entry, push_mm=10.0 * axis))
    moved = tissue.deform(lesion, contact_mm=entry, push_mm=10.0 * axis)
    T = homogeneous(Rotation.from_rotvec([0.1, 0.0, -0.2]).as_matrix(), np.array([-5.0, 2.0, 380.0]))  # noqa: N806
    reg = fit_breast(
        markers,
        apply_transform(T, markers),
        mode="fem",
        fem=fem,
        needle_camera=(apply_transform(T, tip), T[:3, :3] @ axis),
    )
    push = float(np.linalg.norm(moved - lesion))
    err = float(np.linalg.norm(reg.apply(lesion) - apply_transform(T, moved)))
    assert push > 4.0 and err < 0.5 * push, (err, push)


def _pushed_frames(tissue, markers, lesion, entry, push):
    """Markers and lesion (MRI frame) before the needle enters and with its push `push` (3,) at `entry`."""
    before = tissue.deform(np.vstack([markers, lesion[None]]))
    after = tissue.deform(np.vstack([markers, lesion[None]]), contact_mm=entry, push_mm=push)
    return before[:-1], after[:-1], after[-1]


def _hyperelastic(entry, push_max):
    from tracking.sim.hyperelastic import HyperelasticTissue, RoomSetup

    room = RoomSetup(gravity_room=-DEFAULT_BODY.anterior, gravity_scale=0.5, fat_kpa=1.0, material_seed=1)
    return HyperelasticTissue.simulate(
        DEFAULT_BODY, room, entry_mm=entry, push_mm=push_max, cell_mm=14.0, push_levels=2
    )


@pytest.mark.parametrize("tissue_name", ["analytic", "hyperelastic"])
def test_the_measured_push_follows_the_tissues_push_at_two_sizes(basis, tissue_name):
    """Two tissue models that are not the estimator's (the analytic Boussinesq/Cerruti push with a gravity sag; the
    coarse neo-Hookean breast under supine gravity, its skin disc displaced), each pushed at two sizes by a needle
    whose tip is past the lesion. The pipeline's push reference is taken with the tip outside the skin (the static
    loads already there, another rigid pose: the patient breathed), then "fem" measures the push from how far the
    markers moved since: it grows with the tissue's push, reads 0.45-1.2x of it, and moves the lesion closer to the
    truth than FE without a push (measured 0.73 / 0.82 against 1.20 / 4.10 mm analytic, 0.95 / 2.19 against
    1.49 / 3.24 hyperelastic). The code before had no measured push (the prior NEEDLE_PUSH_MM
    only, the same for every size)."""
    from tracking.fem import push_reference_step
    from tracking.sim.tissue import AnalyticTissue, TissueLoads

    _fem, markers, lesion, tip, axis = _needle_case(basis, 11)
    entry = basis.mesh.skin_crossing(tip, axis)[0]
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    T0 = homogeneous(Rotation.from_rotvec([0.05, -0.1, 0.2]).as_matrix(), np.array([3.0, 8.0, 400.0]))  # noqa: N806
    T1 = T0.copy()  # noqa: N806
    T1[:3, 3] += [0.0, -1.2, 1.6]  # breathing: a rigid shift between the reference and now
    outside_tip = entry - 15.0 * axis
    sizes = (6.0, 16.0) if tissue_name == "analytic" else (5.0, 10.0)
    if tissue_name == "hyperelastic":
        hyper = _hyperelastic(entry, sizes[1] * axis)
        entry = hyper.entry_mm
    measured, errors = [], []
    for size in sizes:
        push = size * axis
        if tissue_name == "analytic":
            loads = TissueLoads(
                contact_mm=entry, push_mm=push, sag_mm=4.0, gravity=np.array([0.3, -1.0, 0.0])
            )
            tissue = AnalyticTissue(loads)
        else:
            tissue = hyper
        before, after, truth = _pushed_frames(tissue, markers, lesion, entry, push)
        cam0, cam1 = apply_transform(T0, before), apply_transform(T1, after)
        ref_reg = fit_breast(markers, cam0, mode="tps")
        ref = push_reference_step(
            fem, None, ref_reg.T_camera_mri, cam0, apply_transform(T0, outside_tip), T0[:3, :3] @ axis
        )
        assert ref is not None and np.all(ref.frames == 1)
        needle = (apply_transform(T1, tip), T1[:3, :3] @ axis)
        # the tip past the skin: the reference stays as it was
        assert push_reference_step(fem, ref, ref_reg.T_camera_mri, cam1, *needle) is ref
        reg = fit_breast(markers, cam1, mode="fem", fem=fem, needle_camera=needle, push_reference=ref)
        without = fit_breast(markers, cam1, mode="fem", fem=fem)
        assert reg.fem.needle is not None and without.fem.needle is None
        true_push = float(
            np.linalg.norm(tissue.deform(entry, contact_mm=entry, push_mm=push) - tissue.deform(entry))
        )
        measured.append(reg.fem.needle.push_mm)
        # measured 0.75x / 0.58x (analytic 6 / 16 mm), 0.65x / 0.62x (hyperelastic): the estimator's linear disc
        # reaches the markers farther than these tissues' pushes do, so it reads low
        assert 0.45 < reg.fem.needle.push_mm / true_push < 1.2, (reg.fem.needle.push_mm, true_push)
        err = float(np.linalg.norm(reg.apply(lesion) - apply_transform(T1, truth)))
        err_without = float(np.linalg.norm(without.apply(lesion) - apply_transform(T1, truth)))
        errors.append((err, err_without))
        assert err < err_without, errors
    assert measured[1] > 1.3 * measured[0], measured


def test_the_push_reference_averages_before_the_entry_and_no_measure_without_it(basis):
    """The reference averages a marker over the frames it was seen in before the entry (a marker seen first later
    starts from its own first frame); with fewer than MIN_PUSH_MARKERS markers seen both before and now, or no
    reference, the push is not measured and "fem" fits without a push term."""
    from tracking.fem import MIN_PUSH_MARKERS, PushReference, measure_push, update_push_reference

    r1 = np.array([[1.0, 0.0, 0.0], [np.nan] * 3, [0.0, 2.0, 0.0]])
    r2 = np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 5.0], [np.nan] * 3])
    ref = update_push_reference(update_push_reference(None, r1, tip_outside=True), r2, tip_outside=True)
    assert np.allclose(ref.residuals_mm, [[2.0, 0.0, 0.0], [0.0, 0.0, 5.0], [0.0, 2.0, 0.0]])
    assert ref.frames.tolist() == [2, 1, 1]
    assert update_push_reference(ref, r1 + 9.0, tip_outside=False) is ref
    fem, markers, _lesion, tip, axis = _needle_case(basis, 11)
    needle = fem.needle_load(tip, axis, push_mm=1.0, ramp=False)
    n = len(markers)
    few = np.full((n, 3), np.nan)
    few[: MIN_PUSH_MARKERS - 1] = 0.0
    assert measure_push(fem, needle, np.zeros((n, 3)), PushReference(few, np.ones(n, dtype=np.int64))) is None
    assert measure_push(fem, needle, np.zeros((n, 3)), None) is None
    cam = markers + np.array([0.0, 0.0, 400.0])
    reg = fit_breast(
        markers,
        cam,
        mode="fem",
        fem=fem,
        needle_camera=(tip + np.array([0.0, 0.0, 400.0]), axis),
        push_reference=PushReference(few, np.ones(n, dtype=np.int64)),
    )
    assert reg.mode == "fem" and reg.fem.needle is None


def test_a_needle_entry_moved_by_a_quantum_solves_only_its_new_disc_nodes(basis):
    """The disc's K^-1 columns are kept per node on the basis: an entry moved by NEEDLE_QUANTUM_MM shares
    most of its disc with the last one and solves only the nodes new to it (the code before solved 3 columns per disc
    node at every new entry), and its load equals the one solved from nothing."""
    from tracking.fem import NEEDLE_QUANTUM_MM

    fem, _markers, _lesion, tip, axis = _needle_case(basis, 11)
    solved = []
    plain = basis.solve

    def counting(rhs):
        solved.append(np.asarray(rhs).shape[1])
        return plain(rhs)

    object.__setattr__(basis, "solve", counting)
    try:
        basis.columns_cache.clear()
        fem.needle_cache.clear()
        first = fem.needle_load(tip, axis, push_mm=10.0)
        disc_columns = sum(solved)
        assert disc_columns >= 6  # a few disc nodes (this coarse mesh), 3 columns each
        solved.clear()
        side = np.cross(axis, [1.0, 0.0, 0.0])
        side /= np.linalg.norm(side)
        step = NEEDLE_QUANTUM_MM
        moved = fem.needle_load(tip + step * side, axis, push_mm=10.0)
        assert not np.array_equal(moved.entry_mm, first.entry_mm)
        assert sum(solved) < disc_columns and sum(solved) <= 6, (solved, disc_columns)  # the new nodes only
        warm = (moved.markers, moved.lesions, moved.load, fem.needle_nodal(moved))
        basis.columns_cache.clear()
        fem.needle_cache.clear()
        cold = fem.needle_load(tip + step * side, axis, push_mm=10.0)
        for a, b in zip(warm, (cold.markers, cold.lesions, cold.load, fem.needle_nodal(cold)), strict=True):
            assert np.allclose(a, b, rtol=1e-10, atol=1e-12)
    finally:
        object.__setattr__(basis, "solve", plain)


def test_select_keeps_the_static_field_with_the_smaller_leave_one_out_error(basis):
    """The "select" registration: for residuals made by a load on this mesh the FE prior predicts each marker from the others (its
    leave-one-out residual well below the TPS's), so it is kept and equals "fem"; for a field no load on this
    fixed-chest-wall mesh makes (a linear stretch of the whole breast, chest wall included: the TPS's affine part
    reproduces it from any 5 markers) the TPS predicts the left-out markers clearly better and is chosen, and its lesion is then the "tps" registration's own, to rounding (a TPS is affine-equivariant: fitted
    on the pre-aligned residuals it is the camera-frame TPS)."""
    rng = np.random.default_rng(21)
    markers = markers_on(DEFAULT_BODY, rng)
    lesion = DEFAULT_BODY.centre_mm + [6.0, 20.0, -5.0]
    fem = build_fem_model(basis, markers, lesions_mm=lesion[None])
    T = homogeneous(Rotation.from_rotvec([0.1, 0.25, -0.2]).as_matrix(), np.array([10.0, -5.0, 420.0]))  # noqa: N806
    F = basis.loads[0]  # noqa: N806  (body forces)
    nodal = basis.solve(F @ rng.normal(size=F.shape[1]))
    nodal *= 4.0 / np.abs(fem.interpolate(nodal, fem.locate(markers))).max()
    cam = apply_transform(T, markers + fem.interpolate(nodal, fem.locate(markers)))
    sel, fe = (fit_breast(markers, cam, mode=m, fem=fem) for m in ("select", "fem"))
    assert sel.mode == "select" and sel.fem.static == "fe" and sel.fem.loo_mm[0] < 0.5 * sel.fem.loo_mm[1]
    assert np.allclose(sel.apply(lesion), fe.apply(lesion), atol=1e-9)

    c = DEFAULT_BODY.centre_mm
    x = markers - c
    A = np.array([[0.06, 0.03, -0.02], [0.04, -0.05, 0.03], [-0.03, 0.05, 0.04]])  # noqa: N806
    cam = apply_transform(T, markers + x @ A.T)  # up to ~5 mm
    sel, tps = (fit_breast(markers, cam, mode=m, fem=fem) for m in ("select", "tps"))
    assert sel.fem.static == "tps" and sel.fem.loo_mm[1] < sel.fem.loo_mm[0]
    assert np.allclose(sel.apply(lesion), tps.apply(lesion), atol=1e-6)
    # its expected error is the TPS's own (the same leave-one-out amplitude and kriging variance at the lesion)
    assert np.isclose(sel.model_error(markers, lesion), tps.model_error(markers, lesion), rtol=1e-4)
    assert np.isclose(
        sel.lesion_error(markers, lesion, fle_mm=0.3),
        tps.lesion_error(markers, lesion, fle_mm=0.3),
        rtol=1e-4,
    )
    # with fewer markers than `MIN_LOO_MARKERS` the TPS is not tried
    few = cam.copy()
    few[5:] = np.nan
    reg = fit_breast(markers, few, mode="select", fem=fem)
    assert reg.fem.static == "fe" and reg.fem.loo_mm is None


def test_select_with_the_tracked_needle_adds_the_push_to_the_tps_field(basis):
    """With the needle's push, the static field is fitted to the markers less the push's field and the push is added
    to the lesion: the TPS static field = the TPS of the markers less the push, plus the push; "select" passes the
    tracked needle on as "fem" does."""
    from tracking.fem import NEEDLE_PUSH_MM

    fem, markers, lesion, tip, axis = _needle_case(basis, 11)
    x = markers - DEFAULT_BODY.centre_mm
    residual = np.column_stack([5e-5 * x[:, 2] ** 3, 0.0 * x[:, 0], 5e-5 * x[:, 0] ** 3])
    needle = fem.needle_load(tip, axis, push_mm=NEEDLE_PUSH_MM)
    used = np.ones(len(markers), bool)
    fit = fit_fem(fem, residual, used, needle=needle, needle_weight=0.0, static="tps")
    assert fit.static == "tps" and fit.needle is needle and needle.push_mm > 0
    push_markers = (needle.expected * needle.markers).reshape(-1, 3)
    push_lesion = needle.expected * needle.lesions
    tps = fit_breast(markers, markers + residual - push_markers, mode="tps")
    assert np.linalg.norm(push_lesion) > 1.0
    assert np.allclose(fit.lesion_displacements()[0], tps.apply(lesion) - lesion + push_lesion, atol=1e-6)
    assert np.allclose(fit.displacement(lesion[None] + 1e-3)[0], fit.lesion_displacements()[0], atol=0.05)
    T = homogeneous(Rotation.from_rotvec([0.1, 0.0, -0.2]).as_matrix(), np.array([-5.0, 2.0, 380.0]))  # noqa: N806
    reg = fit_breast(
        markers,
        apply_transform(T, markers + residual),
        mode="select",
        fem=fem,
        needle_camera=(apply_transform(T, tip), T[:3, :3] @ axis),
    )
    assert reg.fem.needle is not None and reg.fem.needle.push_mm > 0
