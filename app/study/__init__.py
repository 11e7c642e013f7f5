"""The paper's phantom evaluation rerun in simulation (Tables I and II), with "what if" knobs.

- `trial`: the study's configuration and one simulated biopsy in the one simulated world (`app.sim.world`).
- `tables`: statistics (Wilcoxon, Spearman), the Markdown report, the figures, results.json.
- `sweep`: one study per value of one knob.
- `sessions`: the same tables from recorded sessions instead of the simulator.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from app.study.tables import report_markdown, statistics, write_outputs
from app.study.trial import ProgressFn, StudyConfig, TrialFailed, run_trial, setup
from tracking.sim.hyperelastic import NotConverged

__all__ = [
    "StudyConfig",
    "TrialFailed",
    "report_markdown",
    "run_study",
    "run_trial",
    "setup",
    "statistics",
    "write_outputs",
]


def run_study(config: StudyConfig, *, progress: ProgressFn | None = None) -> dict[str, Any]:
    """All trials and their statistics (JSON-able after `app.report.jsonable`)."""
    t0 = time.perf_counter()
    env = setup(config)
    trials: list[dict[str, Any]] = []
    for k in range(config.trials):
        try:
            trials.append(run_trial(env, k))
        except TrialFailed as exc:
            trials.append({"trial": k, "seed": config.world_config(k).seed, "ok": False, "reason": str(exc)})
        except NotConverged as exc:
            # the simulated tissue of this room set-up could not be solved: not scored
            seed = config.world_config(k).seed
            trials.append(
                {"trial": k, "seed": seed, "ok": False, "reason": f"not simulated (world seed {seed}): {exc}"}
            )
        if progress is not None:
            progress((k + 1) / config.trials)
    model = env.patient.model
    return {
        "config": dataclasses.asdict(config),
        "setup": {
            "n_markers": int(len(model.markers_mm)),
            "lesion": model.lesions[0].name if model.lesions else None,
            "focal_px": float(env.calib.K_left[0, 0]),
            "image_size": list(env.calib.image_size),
            "baseline_mm": env.calib.baseline_mm,
            "tool": env.tool.name,
            "tissue": config.tissue,  # the trials' worlds use this one (StudyConfig.world_config)
            "model_source": str(model.provenance.get("source", "mri.segment of the phantom scan")),
            "ground_truth": "the simulated world's true lesion and tip (app.sim.world): stand-in for the EM sensors",
        },
        "statistics": statistics(trials),
        "trials": trials,
        "runtime_s": time.perf_counter() - t0,
    }
