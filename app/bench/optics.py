"""Bench section `optics`: blob detection and stereo matching + triangulation on a simulated 1280x720 pair
(14 markers and 5 distractors: 2 specular streaks, 1 glare disc, 2 one-camera reflections, plus hot pixels),
next to OpenCV's SimpleBlobDetector (default parameters) on the same two images in the same run."""

from __future__ import annotations

import cv2
import numpy as np

from app.bench import summary, time_ms
from tracking.blobs import BlobConfig, detect_blobs
from tracking.calibration import simulated_calibration
from tracking.sim.camera import RenderConfig, marker_scene, render_stereo
from tracking.stereo import StereoConfig, StereoRig, match_and_triangulate

SCENE = RenderConfig(hot_pixels=20, specular_blobs=2, glare_discs=1, distractor_blobs=2)


def run(*, repeats: int, seed: int) -> dict:
    calib = simulated_calibration(width=1280, height=720)
    rig = StereoRig.from_calibration(calib)
    rng = np.random.default_rng(seed)
    centres, radii = marker_scene(14, rng=rng, radius_mm=5.0)
    left, right = render_stereo(calib, centres, radii, rng=rng, config=SCENE)
    blob_cfg, stereo_cfg = BlobConfig(), StereoConfig()
    bl, br = detect_blobs(left, blob_cfg), detect_blobs(right, blob_cfg)

    detection = time_ms(
        lambda: (detect_blobs(left, blob_cfg), detect_blobs(right, blob_cfg)), repeats=repeats
    )
    matching = time_ms(lambda: match_and_triangulate(rig, bl, br, stereo_cfg), repeats=repeats)
    detector = cv2.SimpleBlobDetector_create()
    ref_repeats = max(5, repeats // 4)  # the reference is ~10-50x slower; fewer repeats keep the bench short
    reference = time_ms(lambda: (detector.detect(left), detector.detect(right)), repeats=ref_repeats)
    render = time_ms(
        lambda: render_stereo(calib, centres, radii, rng=rng, config=SCENE), repeats=max(5, repeats // 4)
    )
    points = match_and_triangulate(rig, bl, br, stereo_cfg)

    ours = detection + matching
    return {
        "stages_ms": {
            "detection": summary(detection),
            "matching_triangulation": summary(matching),
            "reference_simpleblobdetector": summary(reference),
            "sim_render_pair": summary(render),
        },
        "total_ms": summary(ours),
        "reference_ms": summary(reference),
        "optics_ratio": float(np.median(ours) / np.median(reference)),
        "optics_scene": {
            "markers": int(len(centres)),
            "blobs_left": int(len(bl)),
            "blobs_right": int(len(br)),
            "points": int(len(points)),
        },
    }
