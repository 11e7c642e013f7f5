"""Breast skin surface: body mask -> marching cubes -> Taubin smoothing -> vertex-clustering decimation.

Everything runs on a strided sub-sampling of the volume (about `voxel_mm` voxels), which keeps a
256 x 256 x 160 scan well under a second; the mesh is returned in scanner RAS mm with outward normals.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage, sparse

from mri.model import Mesh
from mri.volume import Volume


def body_mask(volume: Volume, threshold: float, *, voxel_mm: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """The patient's body on a coarse grid: threshold, largest connected component, holes filled.

    Args:
        volume: the scan.
        threshold: intensity separating background (air) from tissue.
        voxel_mm: target coarse voxel size in mm (strided sub-sampling, at least 1 voxel).
    Returns:
        (mask (I', J', K') bool, step (3,) int): mask[a, b, c] is voxel (a, b, c) * step of the volume.
    """
    step = np.maximum(1, np.round(voxel_mm / volume.spacing_mm)).astype(int)
    sub = volume.data[:: step[0], :: step[1], :: step[2]]
    mask = sub > threshold
    labels, n = ndimage.label(mask)
    if n == 0:
        raise ValueError(
            f"{volume.source or 'volume'}: no voxel above the body threshold {threshold:.4g} "
            f"(intensity range {float(volume.data.min()):.4g}..{float(volume.data.max()):.4g})"
        )
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    mask = labels == int(np.argmax(sizes))
    mask = ndimage.binary_fill_holes(mask)
    return mask, step


def _taubin(
    vertices: np.ndarray, faces: np.ndarray, iterations: int, lam: float = 0.5, mu: float = -0.53
) -> np.ndarray:
    """Taubin (lambda|mu) smoothing with the uniform Laplacian: smooths without the shrinkage of Laplace."""
    if iterations <= 0 or len(faces) == 0:
        return vertices
    n = len(vertices)
    i = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2], faces[:, 1], faces[:, 2], faces[:, 0]])
    j = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0], faces[:, 0], faces[:, 1], faces[:, 2]])
    adj = sparse.csr_matrix((np.ones(len(i)), (i, j)), shape=(n, n))
    adj.data[:] = 1.0  # duplicate edges summed above: back to 0/1
    deg = np.asarray(adj.sum(axis=1)).ravel()
    inv = sparse.diags(1.0 / np.maximum(deg, 1.0))
    avg = inv @ adj
    v = vertices.copy()
    for _ in range(iterations):
        v += lam * (avg @ v - v)
        v += mu * (avg @ v - v)
    return v


def _cluster_decimate(
    vertices: np.ndarray, faces: np.ndarray, cell_mm: float
) -> tuple[np.ndarray, np.ndarray]:
    """Vertex clustering: merge all vertices in each `cell_mm` cube to their mean; drop degenerate faces."""
    keys = np.floor((vertices - vertices.min(axis=0)) / cell_mm).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    n_new = int(inverse.max()) + 1
    counts = np.bincount(inverse, minlength=n_new).astype(np.float64)
    new_v = np.stack(
        [np.bincount(inverse, weights=vertices[:, d], minlength=n_new) for d in range(3)], axis=1
    )
    new_v /= counts[:, None]
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    # remove duplicate triangles (same vertex set), keeping the first orientation
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = np.full(n_new, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return new_v[used], remap[f]


def signed_volume_mm3(mesh: Mesh) -> float:
    """Signed enclosed volume (mm^3): positive when the faces are counter-clockwise seen from outside."""
    v = mesh.vertices_mm[mesh.faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


def surface_mesh(
    volume: Volume,
    threshold: float,
    *,
    voxel_mm: float = 2.0,
    smoothing_iterations: int = 10,
    max_faces: int = 50_000,
    progress=None,
) -> Mesh:
    """The skin surface of the body as a closed triangle mesh in scanner RAS mm.

    Args:
        volume: the scan.
        threshold: body (tissue vs air) intensity threshold.
        voxel_mm: coarse grid size for the mask and marching cubes, mm.
        smoothing_iterations: Taubin smoothing passes (0 = none).
        max_faces: the mesh is decimated (vertex clustering) to at most this many faces.
        progress: optional callback(fraction 0..1).
    Returns:
        Mesh with vertices (V, 3) RAS mm and faces (F, 3), F <= max_faces, normals pointing out of the body.
    """
    from skimage.measure import marching_cubes

    if max_faces < 100:
        raise ValueError(f"max_faces: expected >= 100, got {max_faces!r}")
    mask, step = body_mask(volume, threshold, voxel_mm=voxel_mm)
    if progress:
        progress(0.25)
    if min(mask.shape) < 3:
        raise ValueError(
            f"{volume.source or 'volume'}: too thin to mesh the skin (coarse grid {mask.shape} at {voxel_mm:g} mm)"
        )
    field = ndimage.gaussian_filter(mask.astype(np.float32), sigma=1.0, mode="constant")
    if field.max() <= 0.5:
        raise ValueError(
            f"{volume.source or 'volume'}: body mask too small to mesh ({int(mask.sum())} voxels)"
        )
    field = np.pad(field, 1)  # zero border: the mesh closes where the body meets the field of view
    verts, faces, _normals, _values = marching_cubes(field, level=0.5, allow_degenerate=False)
    if progress:
        progress(0.6)
    verts = (verts - 1.0) * step  # coarse index -> volume voxel index
    verts_mm = volume.voxel_to_mm(verts)
    faces = faces.astype(np.int64)
    verts_mm = _taubin(verts_mm, faces, smoothing_iterations)
    if progress:
        progress(0.8)
    cell = float(np.mean(volume.spacing_mm * step))
    while len(faces) > max_faces:
        cell *= 1.2
        verts_mm, faces = _cluster_decimate(verts_mm, faces, cell)
    mesh = Mesh(verts_mm, faces)
    if signed_volume_mm3(mesh) < 0:  # left-handed affine (or marching-cubes winding): make normals point out
        mesh = Mesh(verts_mm, faces[:, ::-1].copy())
    return mesh
