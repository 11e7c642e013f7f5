"""02: one stereo frame through the per-frame pipeline, step by step, with no threads at all.

Makes the phantom and segments it (the patient model), places it in front of the simulated camera with the
tissue deformed, renders the IR image pair, and runs `tracking.pipeline.process_frame`: blobs, stereo points,
labels, tool pose, TPS lesion estimate. Compares the estimate with the simulator's truth and with the rigid
baseline. Run: `.venv/bin/python examples/02_one_frame_pipeline.py [--seed 0]`.
"""

from __future__ import annotations

import argparse

import numpy as np

from app.sim.patient import phantom_patient
from app.sim.world import SimWorld, WorldConfig
from tracking.calibration import simulated_calibration
from tracking.pipeline import PipelineConfig, PipelineContext, process_frame
from tracking.stereo import StereoRig
from tracking.tool import load_tool


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="phantom and scene seed")
    args = parser.parse_args(argv)

    patient = phantom_patient(args.seed)  # the phantom's MRI, segmented for real
    model = patient.model
    calib, tool = simulated_calibration(), load_tool()
    world = SimWorld(patient, tool, calib, config=WorldConfig(seed=args.seed))
    (left, right), truth = world.render(3.0, np.random.default_rng(0))  # the guide at the skin, 3 s in
    context = PipelineContext(rig=StereoRig.from_calibration(calib), model=model, tool=tool)
    out = {}
    for mode in ("tps", "rigid"):
        result, _ = process_frame(
            left, right, context=context, config=PipelineConfig(registration=mode), state=None
        )
        true_lesion = truth.lesion_mm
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
