"""app.ui.targeting: the targeting numbers and the alerts, on a real FrameResult moved to a known geometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from app.runtime.state import Snapshot
from app.ui import targeting


def _placed(result, *, tip, axis, lesion):
    """The result with its tool tip/axis and first lesion estimate moved to the given camera-frame geometry."""
    tool = dataclasses.replace(result.tool, tip_mm=np.asarray(tip, float), axis=np.asarray(axis, float))
    les = dataclasses.replace(result.lesions[0], estimate_mm=np.asarray(lesion, float))
    return dataclasses.replace(result, tool=tool, lesions=(les, *result.lesions[1:]))


def test_distance_miss_and_depth_in_the_needle_frame(app_parts):
    r = _placed(app_parts.result, tip=[0.0, 0.0, 400.0], axis=[0.0, 0.0, 2.0], lesion=[3.0, -4.0, 420.0])
    t = targeting.targeting(Snapshot(result=r), r.lesions[0].name, app_parts.model)
    assert t.distance_mm == pytest.approx(math.sqrt(9 + 16 + 400))
    assert t.along_mm == pytest.approx(20.0) and t.normal_mm == pytest.approx(5.0)
    # Looking down +z with screen-up camera -y: right is +x. The lesion is 3 mm right and 4 mm up of the
    # needle's line, so the tip's projected miss is 3 mm left and 4 mm down of the lesion.
    assert t.miss_mm == pytest.approx((-3.0, -4.0))
    assert t.state == "far" and t.lesion == r.lesions[0].name
    assert t.target_radius_mm == pytest.approx(
        targeting.lesion_radius_mm(app_parts.model.lesions[0].volume_mm3)
    )
    f, up, right = targeting.needle_axes(np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose((f, up, right), ([0, 0, 1], [0, -1, 0], [1, 0, 0]), atol=1e-12)


@pytest.mark.parametrize(
    "lesion, state",
    [
        ([0.0, 0.0, 430.0], "far"),
        ([0.0, 0.0, 410.0], "approach"),
        ([0.0, 3.0, 402.0], "close"),
        ([0.0, 1.0, 401.0], "reached"),
        ([0.0, 0.0, 396.0], "overshoot"),
    ],
)
def test_the_number_is_coloured_by_state(app_parts, lesion, state):
    r = _placed(app_parts.result, tip=[0.0, 0.0, 400.0], axis=[0.0, 0.0, 1.0], lesion=lesion)
    t = targeting.targeting(Snapshot(result=r), "", app_parts.model)
    assert t.state == state and targeting.STATE_COLOURS[state].startswith("#")


def test_no_tool_gives_no_numbers(app_parts):
    r = dataclasses.replace(app_parts.result, tool=None)
    t = targeting.targeting(Snapshot(result=r), "", app_parts.model)
    assert (t.distance_mm, t.along_mm, t.miss_mm, t.state) == (None, None, None, "none")
    assert targeting.targeting(Snapshot(), "", app_parts.model).state == "none"


def test_a_needle_along_the_screen_up_axis_still_has_axes():
    f, up, right = targeting.needle_axes(np.array([0.0, -1.0, 0.0]))
    assert abs(f @ up) < 1e-12 and abs(np.linalg.norm(right) - 1) < 1e-12


class _Status:
    def __init__(self, fault=None) -> None:
        self.button, self.fault = True, fault


def test_alerts_most_severe_first_with_the_hooks(app_parts):
    r = app_parts.result
    now = r.t_capture + 0.05
    assert targeting.alerts(Snapshot(result=r, link_state="up"), now=now, min_confidence=0.8) == ()
    # The hooks other parts fill later: a device fault, "tracking uncertain", per-marker confidence.
    uncertain = dataclasses.replace(r)
    object.__setattr__(uncertain, "uncertain", True)
    object.__setattr__(uncertain, "marker_confidence", np.array([0.99] * 7 + [0.3, 0.5]))
    from device.link import LinkStats

    snap = Snapshot(result=uncertain, device=_Status("encoder"), link_state="down", link_stats=LinkStats())
    codes = [a.code for a in targeting.alerts(snap, now=now, min_confidence=0.8)]
    assert codes == ["device-fault", "link-down", "tracking-uncertain", "markers-uncertain"]
    texts = [a.text for a in targeting.alerts(snap, now=now, min_confidence=0.8)]
    assert "encoder" in texts[0] and "2 marker" in texts[3]
    lost = dataclasses.replace(r, tool=None, registration=None)
    codes = [a.code for a in targeting.alerts(Snapshot(result=lost), now=now + 1.0, min_confidence=0.8)]
    assert codes == ["stale", "tool-lost", "breast-lost"]
    low = dataclasses.replace(r, confidence=0.5)
    alerts = targeting.alerts(Snapshot(result=low), now=now, min_confidence=0.8)
    assert [a.code for a in alerts] == ["low-confidence"] and alerts[0].level == "caution"
