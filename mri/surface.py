"""Breast skin surface: body mask -> chest wall cut off -> marching cubes -> Taubin smoothing -> vertex-clustering
decimation.

Everything runs on a strided sub-sampling of the volume (about `voxel_mm` voxels), which keeps a
256 x 256 x 160 scan well under a second; the mesh is returned in scanner RAS mm with outward normals.

The body mask of a breast MRI holds the breast and, behind it, the trunk (chest wall, or the phantom's
slab). The breast is what the navigation warps, draws and enters, so the mesh is the breast alone: going from
the anterior end of the body towards the back, the first coronal slice whose body area jumps to well over
the slice in front of it (and to at least half the largest slice) is where the breast meets the trunk; it and
everything behind it are left out, which closes the mesh with a flat base at the chest wall.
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


def chest_wall_slice(mask: np.ndarray, axis: int, anterior_sign: float, *, jump: float = 1.6) -> int | None:
    """Index along `axis` of the first slice of the trunk behind the breast, or None when there is none.

    Args:
        mask: (I, J, K) bool body mask.
        axis: the mask axis closest to RAS anterior (+y).
        anterior_sign: +1 if a higher index along `axis` is more anterior, -1 otherwise.
        jump: the trunk's slice area must be at least this many times the area of the slice in front of it.
    Returns:
        The slice index, or None (no trunk in the field of view: the mask is left whole).
    """
    area = mask.sum(axis=tuple(i for i in range(3) if i != axis)).astype(float)
    order = np.arange(len(area))[::-1] if anterior_sign > 0 else np.arange(len(area))  # anterior first
    biggest = float(area.max()) if len(area) else 0.0
    previous = None
    for k in order:
        if area[k] == 0:
            previous = None
            continue
        if previous is not None and area[k] >= jump * area[previous] and area[k] >= 0.5 * biggest:
            return int(k)
        previous = k
    return None


def _cut_chest_wall(mask: np.ndarray, volume: Volume) -> np.ndarray:
    """The breast part of a body mask: the trunk from `chest_wall_slice` backwards removed."""
    a = np.asarray(volume.affine, dtype=float)[:3, :3]
    axis = int(np.argmax(np.abs(a[1])))
    sign = float(np.sign(a[1, axis])) or 1.0
    k = chest_wall_slice(mask, axis, sign)
    if k is None:
        return mask
    out = mask.copy()
    index = [slice(None)] * 3
    index[axis] = slice(0, k + 1) if sign > 0 else slice(k, None)
    out[tuple(index)] = False
    labels, n = ndimage.label(out)
    if n > 1:  # keep the breast(s): drop crumbs of the trunk left in front of the cut
        sizes = np.bincount(labels.ravel())
        sizes[0] = 0
        out = np.isin(labels, np.flatnonzero(sizes >= 0.05 * sizes.max()))
    return out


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
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering: merge all vertices in each `cell_mm` cube to their mean; drop degenerate faces.

    Returns (new vertices, new faces, (V,) new index of each input vertex or -1 where its cluster was dropped).
    """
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
    return new_v[used], remap[f], remap[inverse]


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
    cut_chest_wall: bool = True,
    progress=None,
) -> Mesh:
    """The skin surface of the breast as a closed triangle mesh in scanner RAS mm.

    Args:
        volume: the scan.
        threshold: body (tissue vs air) intensity threshold.
        voxel_mm: coarse grid size for the mask and marching cubes, mm.
        smoothing_iterations: Taubin smoothing passes (0 = none).
        max_faces: the mesh is decimated (vertex clustering) to at most this many faces.
        cut_chest_wall: leave the trunk behind the breast out (see the module docstring); False meshes the
            whole body mask.
        progress: optional callback(fraction 0..1).
    Returns:
        Mesh with vertices (V, 3) RAS mm and faces (F, 3), F <= max_faces, normals pointing out of the body.
    """
    from skimage.measure import marching_cubes

    if max_faces < 100:
        raise ValueError(f"max_faces: expected >= 100, got {max_faces!r}")
    mask, step = body_mask(volume, threshold, voxel_mm=voxel_mm)
    if cut_chest_wall:
        mask = _cut_chest_wall(mask, volume)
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
        verts_mm, faces, _ = _cluster_decimate(verts_mm, faces, cell)
    mesh = Mesh(verts_mm, faces)
    if signed_volume_mm3(mesh) < 0:  # left-handed affine (or marching-cubes winding): make normals point out
        mesh = Mesh(verts_mm, faces[:, ::-1].copy())
    return mesh


def decimate(mesh: Mesh, max_faces: int) -> tuple[Mesh, np.ndarray]:
    """A coarser copy of `mesh` (vertex clustering) and which coarse vertex each original vertex went to.

    Used to draw a mesh with fewer triangles: a coarse vertex is the mean of its original vertices, so the
    coarse copy of a deformed mesh is the same average of the deformed vertices.

    Args:
        mesh: the mesh (V vertices).
        max_faces: at most this many faces in the copy (>= 100); a mesh already small enough is returned as is.
    Returns:
        (coarse mesh, (V,) int index of each original vertex's coarse vertex, -1 where it was dropped).
    """
    if max_faces < 100:
        raise ValueError(f"max_faces: expected >= 100, got {max_faces!r}")
    v = np.asarray(mesh.vertices_mm, dtype=float)
    f = np.asarray(mesh.faces, dtype=np.int64)
    labels = np.arange(len(v))
    if len(f) <= max_faces:
        return mesh, labels
    extent = float(np.max(np.ptp(v, axis=0))) if len(v) else 1.0
    cell = extent / 200.0
    new_v, new_f = v, f
    while len(new_f) > max_faces:
        cell *= 1.2
        new_v, new_f, labels = _cluster_decimate(v, f, cell)
    return Mesh(new_v, new_f), labels
