"""MRI slices for the bedside panel: three orthogonal planes through the lesion and a reslice along the needle,
each with the needle drawn in (the shaft solid, its path ahead dashed, the tip a dot) and the lesion outlined.

Planes are sampled in scanner RAS mm through the volume's affine (`scipy.ndimage.map_coordinates`, linear),
so any scan orientation shows the same way. Display conventions (radiological): axial and coronal with the
patient's right on the left of the image; axial anterior up; coronal and sagittal superior up; sagittal
anterior on the left. The needle reslice contains the needle axis, with the needle pointing down the image.
"""

from __future__ import annotations

import math
from typing import Any

import cv2
import numpy as np
from scipy import ndimage

from app.ui import colors

PANEL_PX = 200  # each of the four planes
FIELD_MM = 110.0  # field of view of each plane, mm

# (name, right-of-image direction, up-of-image direction) in RAS for the orthogonal planes.
PLANES: tuple[tuple[str, tuple[float, float, float], tuple[float, float, float]], ...] = (
    ("axial", (-1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ("coronal", (-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    ("sagittal", (0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),
)
EDGE_LABELS = {
    "axial": ("R", "L", "A", "P"),
    "coronal": ("R", "L", "S", "I"),
    "sagittal": ("A", "P", "S", "I"),
}


def intensity_window(volume: Any) -> tuple[float, float]:
    """(low, high) display window of a volume: its 1st and 99.5th intensity percentiles (subsampled)."""
    d = np.asarray(volume.data)
    step = max(1, int(round((d.size / 200_000) ** (1 / 3))))
    lo, hi = np.percentile(d[::step, ::step, ::step], [1.0, 99.5])
    return float(lo), float(hi) if hi > lo else float(lo) + 1.0


def needle_plane(axis_mri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(right, up) of the reslice along the needle: up = -axis (the needle points down the image), right
    normal to it and as close to the patient's left-right as the needle allows."""
    a = np.asarray(axis_mri, dtype=float)
    a = a / (np.linalg.norm(a) or 1.0)
    up = -a
    ref = np.array([-1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    right = ref - up * float(ref @ up)
    return right / np.linalg.norm(right), up


def sample_plane(
    volume: Any,
    centre_mm: np.ndarray,
    right: np.ndarray,
    up: np.ndarray,
    *,
    field_mm: float,
    px: int,
    outside: float | None = None,
) -> np.ndarray:
    """(px, px) float intensities of the plane through `centre_mm` spanned by unit `right` and `up` (RAS),
    row 0 at the top (+up); outside the scan: `outside` (default the volume's minimum)."""
    s = (np.arange(px) + 0.5) / px * field_mm - field_mm / 2
    uu, vv = np.meshgrid(s, -s)  # columns: right, rows: up (top row = +field/2)
    pts = np.asarray(centre_mm, float) + uu[..., None] * np.asarray(right) + vv[..., None] * np.asarray(up)
    ijk = volume.mm_to_voxel(pts.reshape(-1, 3))
    data = np.asarray(volume.data)
    cval = float(data.min()) if outside is None else float(outside)
    out = ndimage.map_coordinates(data, ijk.T, order=1, mode="constant", cval=cval)
    return out.reshape(px, px)


def _to_px(p_mm: np.ndarray, centre: np.ndarray, right: np.ndarray, up: np.ndarray, field_mm: float, px: int):
    d = np.asarray(p_mm, float) - centre
    scale = px / field_mm
    return float(d @ right) * scale + px / 2, px / 2 - float(d @ up) * scale, float(d @ np.cross(right, up))


def _clip_line(g: np.ndarray, a: tuple, b: tuple, colour, thickness: int, dashed: bool) -> None:
    a_i = (int(round(a[0])), int(round(a[1])))
    b_i = (int(round(b[0])), int(round(b[1])))
    if not dashed:
        cv2.line(g, a_i, b_i, colour, thickness, cv2.LINE_AA)
        return
    n = max(2, int(math.hypot(b[0] - a[0], b[1] - a[1]) / 6))
    for k in range(0, n, 2):
        p = (a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n)
        q = (a[0] + (b[0] - a[0]) * (k + 1) / n, a[1] + (b[1] - a[1]) * (k + 1) / n)
        cv2.line(g, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, thickness, cv2.LINE_AA)


def plane_image(
    volume: Any,
    name: str,
    centre_mm: np.ndarray,
    right: np.ndarray,
    up: np.ndarray,
    *,
    window: tuple[float, float],
    needle_mri: tuple[np.ndarray, np.ndarray] | None,
    lesions_mri: list[tuple[np.ndarray, float]],
    path_mm: float = 60.0,
    px: int = PANEL_PX,
    field_mm: float = FIELD_MM,
    cache: dict | None = None,
) -> np.ndarray:
    """One plane as (px, px, 3) uint8 RGB with the lesions (circles where the plane cuts them) and the needle
    (its projection onto the plane: shaft solid, `path_mm` ahead of the tip dashed, tip a dot) drawn in.
    `cache` (a dict the caller keeps) holds the grey planes already sampled: a plane through the lesion is
    sampled once, and only the drawing is redone when the needle moves."""
    key = (
        name,
        tuple(np.round(np.asarray(centre_mm, float), 3)),
        tuple(np.round(right, 6)),
        tuple(np.round(up, 6)),
        float(field_mm),
        int(px),
        tuple(window),
    )
    g = None if cache is None else cache.get(key)
    if g is None:
        outside = None
        if cache is not None:
            if "outside" not in cache:
                cache["outside"] = float(np.asarray(volume.data).min())
            outside = cache["outside"]
        sl = sample_plane(volume, centre_mm, right, up, field_mm=field_mm, px=px, outside=outside)
        lo, hi = window
        g = np.clip((sl - lo) / (hi - lo) * 255.0, 0, 255).astype(np.uint8)
        if cache is not None:
            if len(cache) > 16:  # the needle reslice changes as the needle moves: keep the cache small
                cache.clear()
                cache["outside"] = outside
            cache[key] = g
    rgb = cv2.cvtColor(g, cv2.COLOR_GRAY2RGB)
    centre = np.asarray(centre_mm, float)
    scale = px / field_mm
    for c, radius in lesions_mri:
        x, y, off = _to_px(c, centre, right, up, field_mm, px)
        if abs(off) < radius:
            r_px = max(2, int(round(math.sqrt(radius**2 - off**2) * scale)))
            cv2.circle(rgb, (int(round(x)), int(round(y))), r_px, colors.LESION, 1, cv2.LINE_AA)
    if needle_mri is not None:
        hub, tip = (np.asarray(p, float) for p in needle_mri)
        axis = (tip - hub) / (np.linalg.norm(tip - hub) or 1.0)
        a, b = _to_px(hub, centre, right, up, field_mm, px), _to_px(tip, centre, right, up, field_mm, px)
        ahead = _to_px(tip + axis * path_mm, centre, right, up, field_mm, px)
        _clip_line(rgb, ahead[:2], b[:2], colors.TIP_TO_LESION, 1, dashed=True)
        _clip_line(rgb, a[:2], b[:2], colors.NEEDLE_ON_MRI, 2, dashed=False)
        cv2.circle(rgb, (int(round(b[0])), int(round(b[1]))), 3, colors.MISSING, -1, cv2.LINE_AA)
    labels = EDGE_LABELS.get(name)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(rgb, name, (4, px - 6), font, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    if labels is not None:
        left, right_l, top, bottom = labels
        cv2.putText(rgb, left, (3, px // 2 + 4), font, 0.4, (200, 200, 0), 1, cv2.LINE_AA)
        cv2.putText(rgb, right_l, (px - 11, px // 2 + 4), font, 0.4, (200, 200, 0), 1, cv2.LINE_AA)
        cv2.putText(rgb, top, (px // 2 - 3, 12), font, 0.4, (200, 200, 0), 1, cv2.LINE_AA)
        cv2.putText(rgb, bottom, (px // 2 - 3, px - 4), font, 0.4, (200, 200, 0), 1, cv2.LINE_AA)
    return rgb


def mri_views(
    volume: Any,
    lesion_mri: np.ndarray,
    needle_mri: tuple[np.ndarray, np.ndarray] | None,
    lesions_mri: list[tuple[np.ndarray, float]],
    *,
    window: tuple[float, float],
    px: int = PANEL_PX,
    field_mm: float = FIELD_MM,
    cache: dict | None = None,
) -> np.ndarray:
    """The four planes as one (2 px, 2 px, 3) uint8 image: axial | coronal / sagittal | along the needle.

    Args:
        volume: mri.volume.Volume.
        lesion_mri: (3,) the target lesion's centre, MRI mm: the orthogonal planes pass through it.
        needle_mri: (hub, tip) of the needle in MRI mm, or None (no tool, or no registration).
        lesions_mri: (centre (3,), radius mm) of every lesion.
        window: display intensity window (`intensity_window`).
        cache: a dict kept by the caller across calls (see `plane_image`).
    """
    lesion = np.asarray(lesion_mri, float)
    tiles = []
    for name, right, up in PLANES:
        tiles.append(
            plane_image(
                volume,
                name,
                lesion,
                np.array(right),
                np.array(up),
                window=window,
                needle_mri=needle_mri,
                lesions_mri=lesions_mri,
                px=px,
                field_mm=field_mm,
                cache=cache,
            )
        )
    if needle_mri is not None:
        hub, tip = (np.asarray(p, float) for p in needle_mri)
        right, up = needle_plane(tip - hub)
        # The plane holds the needle's line; it is centred between the tip and the point of the line nearest
        # the lesion, and wide enough to show both with some of the shaft behind the tip.
        axis = -up
        nearest = tip + axis * float((lesion - tip) @ axis)
        centre = 0.5 * (tip + nearest)
        span = max(field_mm, float(np.linalg.norm(nearest - tip)) + 40.0)
        tiles.append(
            plane_image(
                volume,
                "along needle",
                centre,
                right,
                up,
                window=window,
                needle_mri=needle_mri,
                lesions_mri=lesions_mri,
                px=px,
                field_mm=span,
                cache=cache,
            )
        )
    else:
        blank = np.zeros((px, px, 3), np.uint8)
        cv2.putText(
            blank, "needle not tracked", (8, px // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (200, 200, 200), 1
        )
        tiles.append(blank)
    top = np.hstack([tiles[0], tiles[1]])
    bottom = np.hstack([tiles[2], tiles[3]])
    grid = np.vstack([top, bottom])
    grid[px - 1 : px + 1, :] = 90
    grid[:, px - 1 : px + 1] = 90
    return grid
