"""02: one stereo frame through the per-frame pipeline, step by step, with no threads at all.

Makes the phantom and segments it (the patient model), places it in front of the simulated camera with the
tissue deformed, renders the IR image pair, and runs `tracking.pipeline.process_frame`: blobs, stereo points,
labels, tool pose, TPS lesion estimate. Compares the estimate with the simulator's truth and with the rigid
baseline. Run: `.venv/bin/python examples/02_one_frame_pipeline.py [--seed 0]`.
"""

from __future__ import annotations

import argparse

import numpy as np

from app.sim.world import SimWorld, WorldConfig
from mri.phantom import make_phantom
from mri.segment import SegmentationConfig, segment_volume
from tracking.calibration import simulated_calibration
from tracking.pipeline import PipelineConfig, PipelineContext, process_frame
from tracking.sim.camera import render_stereo
from tracking.stereo import StereoRig
from tracking.tool import load_tool


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="phantom and scene seed")
    args = parser.parse_args(argv)

    volume, truth = make_phantom(args.seed)
    model, report = segment_volume(volume, SegmentationConfig())
    print("\n".join(report.summary_lines()))
    calib, tool = simulated_calibration(), load_tool()
    world = SimWorld(
        model, truth, tool, config=WorldConfig(seed=args.seed), right_camera_mm=-calib.R.T @ calib.T
    )
    scene = world.scene(3.0, 0)  # the guide at the skin, 3 s into the procedure
    left, right = render_stereo(
        calib, scene.centres_mm, scene.radii_mm, rng=np.random.default_rng(0), visible=scene.visible
    )
    context = PipelineContext(rig=StereoRig.from_calibration(calib), model=model, tool=tool)
    out = {}
    for mode in ("tps", "rigid"):
        result, _ = process_frame(
            left, right, context=context, config=PipelineConfig(registration=mode), state=None
        )
        true_lesion = scene.truth["world"].lesion_mm
        err = float(np.linalg.norm(result.lesions[0].estimate_mm - true_lesion))
        out[mode] = err
        print(
            f"{mode}: {len(result.blobs_left)}+{len(result.blobs_right)} blobs, {len(result.points.points_mm)} "
            f"points, missing markers {result.missing}, tool {'seen' if result.tool else 'not seen'}, "
            f"lesion error {err:.2f} mm (expected from marker noise "
            f"{result.lesions[0].expected_error_mm:.2f} mm); stages { {k: round(v, 2) for k, v in result.stage_ms.items()} }"
        )
    return out


if __name__ == "__main__":
    main()
