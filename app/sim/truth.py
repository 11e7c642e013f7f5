"""The simulated world's ground truth at one instant: the one type the world yields, the recorder writes
(`/truth`), and replay and the study read back.

In the paper's phantom study EM sensors in the lesion and at the needle tip gave the truth; here the simulator
does. Camera frame (left camera, OpenCV), mm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class WorldTruth:
    """Ground truth at one instant (camera frame, mm).

    Attributes:
        t: world time, s.
        lesion_mm: (3,) the target lesion's true centre.
        lesions_mm: (K, 3) every lesion, model order.
        lesion_undeformed_mm: (3,) where the MRI and the room's rigid placement alone would put the target.
        tip_mm, axis: (3,) the needle tip and its unit direction (hub to tip).
        T_camera_tool: (4, 4) the tool's true pose.
        T_camera_mri: (4, 4) the rigid placement of the breast in the room (breathing included).
        markers_mm: (N, 3) true skin-marker centres, MODEL order.
        visible: (N,) bool, MODEL order: the marker can be seen by the cameras (not hidden by the hand, the
            guide or the breast itself).
        depth_mm: tip depth beyond the skin entry point along the needle (< 0: outside).
        az_deg, el_deg: the needle guide's true angles.
    """

    t: float
    lesion_mm: np.ndarray
    lesions_mm: np.ndarray
    lesion_undeformed_mm: np.ndarray
    tip_mm: np.ndarray
    axis: np.ndarray
    T_camera_tool: np.ndarray
    T_camera_mri: np.ndarray
    markers_mm: np.ndarray
    visible: np.ndarray
    depth_mm: float
    az_deg: float
    el_deg: float

    @property
    def lesion_displacement_mm(self) -> float:
        """How far the tissue moved the target from where the MRI (and the rigid placement) puts it."""
        return float(np.linalg.norm(self.lesion_mm - self.lesion_undeformed_mm))

    def to_json(self) -> dict[str, Any]:
        """The `/truth` payload (full precision)."""
        out: dict[str, Any] = {}
        for name, value in self.__dict__.items():
            out[name] = value.tolist() if isinstance(value, np.ndarray) else value
        out["lesion_displacement_mm"] = self.lesion_displacement_mm
        return out

    @classmethod
    def from_json(cls, doc: dict[str, Any], *, source: str = "truth") -> WorldTruth:
        """Inverse of `to_json` (a recorded `/truth` payload)."""
        arrays = {
            "lesion_mm": (3,),
            "lesions_mm": (-1, 3),
            "lesion_undeformed_mm": (3,),
            "tip_mm": (3,),
            "axis": (3,),
            "T_camera_tool": (4, 4),
            "T_camera_mri": (4, 4),
            "markers_mm": (-1, 3),
        }
        try:
            kw: dict[str, Any] = {
                k: np.asarray(doc[k], dtype=np.float64).reshape(s) for k, s in arrays.items()
            }
            kw["visible"] = np.asarray(doc["visible"], dtype=bool)
            kw.update(
                t=float(doc["t"]),
                depth_mm=float(doc["depth_mm"]),
                az_deg=float(doc["az_deg"]),
                el_deg=float(doc["el_deg"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{source}: not a WorldTruth record ({type(exc).__name__}: {exc})") from None
        return cls(**kw)
