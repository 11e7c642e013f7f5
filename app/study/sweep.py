"""Sweeps: one study per value of one knob ("what if"), with a summary table."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from app.report import write_json
from app.study.tables import LABELS, _mm, write_outputs
from app.study.trial import ProgressFn, StudyConfig

SWEEPABLE: dict[str, type] = {
    "noise_px": float,
    "width": int,  # the height follows at 16:9
    "baseline_mm": float,
    "markers": int,
    "deformation_scale": float,
    "camera_distance_mm": float,
}


def parse_sweep(text: str) -> tuple[str, list[Any]]:
    """ "markers=5,6,8,10" -> ("markers", [5, 6, 8, 10]); names as in SWEEPABLE (dashes allowed)."""
    name, sep, values = text.partition("=")
    name = name.strip().replace("-", "_")
    if not sep or name not in SWEEPABLE:
        raise ValueError(
            f"--sweep: expected NAME=V1,V2,... with NAME one of {sorted(SWEEPABLE)}, got {text!r}"
        )
    kind = SWEEPABLE[name]
    try:
        vals = [kind(v) for v in values.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--sweep: {name} values must be {kind.__name__}s, got {values!r}") from None
    if not vals:
        raise ValueError(f"--sweep: no values for {name} in {text!r}")
    return name, vals


def sweep_config(base: StudyConfig, name: str, value: Any) -> StudyConfig:
    """`base` with one knob changed (width also sets the height, 16:9); validated."""
    if name == "width":
        return dataclasses.replace(base, width=int(value), height=max(120, round(int(value) * 9 / 16)))
    return dataclasses.replace(base, **{name: value})


def run_sweep(
    base: StudyConfig, name: str, values: list[Any], out: str | Path, *, progress: ProgressFn | None = None
) -> dict[str, Any]:
    """One study per value of one knob: DIR/<name>=<value>/ (full outputs each) + DIR/sweep.json, DIR/sweep.md."""
    out = Path(out)
    configs = [sweep_config(base, name, v) for v in values]  # validate every value before running any
    rows = []
    for i, (value, cfg) in enumerate(zip(values, configs, strict=True)):

        def sub(fraction: float, i: int = i) -> None:
            if progress is not None:
                progress((i + fraction) / len(values))

        from app.study import run_study

        results = run_study(cfg, progress=sub)
        write_outputs(results, out / f"{name}={value}")
        s = results["statistics"]
        first_pair = next(iter(s["wilcoxon"].values()), {})
        rows.append(
            {
                name: value,
                "n_ok": s["n_ok"],
                "n_trials": s["n_trials"],
                "registrations": s["registrations"],
                "lesion_error_mm": {m: s["table1"][m]["norm"] for m in s["registrations"]},
                "displacement_mm": s["table1"]["displacement"]["norm"],
                "wilcoxon": {"pair": [first_pair.get("a"), first_pair.get("b")], "p": first_pair.get("p")},
                "tip_to_lesion_mm": s["table2"]["needle"]["norm"],
                "tip_normal_x_mm": s["table2"]["needle"]["x"],
                "tip_normal_y_mm": s["table2"]["needle"]["y"],
            }
        )
    sweep = {"name": name, "values": values, "base": dataclasses.asdict(base), "rows": rows}
    write_json(out / "sweep.json", sweep, indent=1)
    (out / "sweep.md").write_text(sweep_markdown(sweep))
    return sweep


def sweep_markdown(sweep: dict[str, Any]) -> str:
    """One row per value: each registration's lesion error, the first pair's Wilcoxon p, displacement,
    tip-to-lesion (mean (max), mm)."""
    name = sweep["name"]
    b = sweep["base"]
    modes = list(b["registrations"])
    pair = " vs ".join(LABELS.get(m, m) for m in modes[:2])
    lines = [
        f"# breastnav simulated study: sweep of {name}",
        "",
        f"{b['trials']} trials per value, seed {b['seed']}; other settings: noise {b['noise_px']:g} px, image "
        f"{b['width']}x{b['height']} px, baseline {b['baseline_mm']:g} mm, tissue {b['tissue']}, deformation "
        f"scale {b['deformation_scale']:g}. Mean (max), mm; full tables in each `{name}=<value>/report.md`.",
        "",
        f"| {name} | trials ok | "
        + " | ".join(f"lesion error {LABELS.get(m, m)}" for m in modes)
        + f" | Wilcoxon p ({pair}) | displacement | tip-to-lesion | tip d_x | tip d_y |",
        "|" + "---|" * (len(modes) + 7),
    ]
    for r in sweep["rows"]:
        p = r["wilcoxon"]["p"]
        lines.append(
            f"| {r[name]} | {r['n_ok']}/{r['n_trials']} | "
            + " | ".join(_mm(r["lesion_error_mm"][m]) for m in modes)
            + f" | {'n/a' if p is None else f'{p:.3g}'} | {_mm(r['displacement_mm'])} | {_mm(r['tip_to_lesion_mm'])} "
            f"| {_mm(r['tip_normal_x_mm'])} | {_mm(r['tip_normal_y_mm'])} |"
        )
    return "\n".join(lines) + "\n"
