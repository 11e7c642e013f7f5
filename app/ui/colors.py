"""One palette for everything the browser shows (scene, blob images, legend), RGB 0..255."""

from __future__ import annotations

RGB = tuple[int, int, int]

MRI_SURFACE: RGB = (200, 205, 215)  # the pre-op MRI mesh (undeformed)
MRI_MARKER: RGB = (20, 120, 60)  # skin markers as segmented in the MRI
MRI_LESION: RGB = (120, 40, 160)  # lesion as segmented in the MRI
SURFACE: RGB = (235, 185, 155)  # TPS-warped live skin surface (camera space)
LABELLED: RGB = (40, 200, 80)  # reconstructed point labelled as a breast marker
MISSING: RGB = (250, 200, 0)  # model marker with no point (shown at its predicted position)
SPURIOUS: RGB = (230, 40, 40)  # reconstructed point that is neither tool nor breast
TOOL_MARKER: RGB = (40, 120, 255)  # reconstructed point matched to the needle tool
LESION: RGB = (170, 60, 220)  # estimated lesion (camera space)
LESION_OTHER: RGB = (120, 100, 140)  # a lesion that is not the selected target
NEEDLE: RGB = (45, 45, 50)  # needle shaft, hub to tip
TIP_TO_LESION: RGB = (0, 200, 220)  # line from the needle tip to the target lesion; the needle's path ahead
NEEDLE_ON_MRI: RGB = (255, 150, 30)  # the needle drawn on the MRI slices (bright on grey)
CAMERA: RGB = (60, 60, 60)  # camera frusta
UNMATCHED_BLOB: RGB = (255, 80, 80)  # blob found in one image but not matched in stereo

# The camera check: regions the blob detector rejected, one colour per reason (tracking.blobs.REASONS) ...
REJECTED: dict[str, RGB] = {
    "small": (90, 160, 255),  # hot pixels, noise specks
    "large": (255, 0, 255),  # glare
    "faint": (0, 255, 255),
    "inertia": (255, 150, 0),  # streaks, merged pairs
    "circularity": (255, 235, 0),
    "fill": (170, 100, 255),
    "border": (0, 110, 255),
    "no region": (200, 200, 200),
}
# ... and the grey-level histogram beside the images.
HIST_LEFT: RGB = (120, 200, 255)  # the left image's histogram
HIST_RIGHT: RGB = (255, 170, 90)  # the right image's
HIST_BACKGROUND: RGB = (230, 230, 230)  # the background level (and the noise band about it, shaded)
HIST_SEED: RGB = (0, 220, 200)  # where candidates start (background + seed level)
HIST_THRESHOLD: RGB = (255, 60, 60)  # the cut: the fixed threshold, or each blob's own cut (mode auto)

LEGEND: tuple[tuple[RGB, str], ...] = (
    (SURFACE, "live skin surface (TPS-warped)"),
    (LABELLED, "marker, labelled"),
    (MISSING, "marker missing (predicted position)"),
    (SPURIOUS, "spurious point"),
    (TOOL_MARKER, "needle-tool marker"),
    (LESION, "target lesion + expected-error sphere"),
    (NEEDLE, "needle (hub to tip)"),
    (TIP_TO_LESION, "tip to lesion; dashed: the needle's path ahead"),
    (MRI_SURFACE, "MRI model (pre-op)"),
    (MRI_MARKER, "MRI marker"),
    (MRI_LESION, "MRI lesion"),
)


def hex_color(rgb: RGB) -> str:
    """'#rrggbb' for an (r, g, b) 0..255 triple."""
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def legend_html() -> str:
    """The colour legend as a small HTML table (rendered by gui.add_html)."""
    rows = "".join(
        f'<div style="display:flex;align-items:center;gap:6px;font-size:12px;line-height:18px">'
        f'<span style="display:inline-block;width:12px;height:12px;border-radius:2px;'
        f'border:1px solid #555;background:{hex_color(rgb)}"></span>{text}</div>'
        for rgb, text in LEGEND
    )
    return f'<div style="padding:2px 4px">{rows}</div>'
