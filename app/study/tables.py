"""The study's statistics and outputs: Tables I and II in the paper's layout, the tests, the figures.

The paper reports mean (max) of the absolute components; so do we. Statistics: Wilcoxon signed-rank tests of
the error norms of every pair of registrations (paired per trial) and Spearman's rank correlation between each
registration's error and the lesion displacement (scipy.stats). Registrations are whatever the trials carry
(`trial["registrations"]`, e.g. tps, rigid, ebs, fem), in that order.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from app.report import write_json


def _abs_mean_max(rows: np.ndarray) -> dict[str, dict[str, float]]:
    """Per column of (n, 3) vectors + the norm: mean and max of the absolute value."""
    rows = np.asarray(rows, float).reshape(-1, 3)
    out: dict[str, dict[str, float]] = {}
    if len(rows) == 0:
        nan = {"mean": math.nan, "max": math.nan}
        return {"x": dict(nan), "y": dict(nan), "z": dict(nan), "norm": dict(nan)}
    for k, axis in enumerate("xyz"):
        a = np.abs(rows[:, k])
        out[axis] = {"mean": float(a.mean()), "max": float(a.max())}
    n = np.linalg.norm(rows, axis=1)
    out["norm"] = {"mean": float(n.mean()), "max": float(n.max()), "median": float(np.median(n))}
    return out


LABELS = {
    "tps": "TPS",
    "rigid": "Rigid",
    "ebs": "EBS",
    "fem": "FE",
    "hybrid": "FE+TPS",
    "select": "FE or TPS (LOO)",
}


def registrations_of(trials: list[dict[str, Any]]) -> list[str]:
    """The registrations the trials were scored with (the first successful trial's list)."""
    for tr in trials:
        if tr.get("ok"):
            return list(tr.get("registrations", ("tps", "rigid")))
    return ["tps", "rigid"]


def statistics(trials: list[dict[str, Any]]) -> dict[str, Any]:
    """Tables I and II and the tests from the successful trials."""
    from scipy import stats

    ok = [tr for tr in trials if tr.get("ok")]
    modes = registrations_of(trials)
    errors = {m: np.array([tr[m]["error_mm"] for tr in ok], float).reshape(-1, 3) for m in modes}
    norms = {m: np.linalg.norm(e, axis=1) for m, e in errors.items()}
    disp = np.array([tr["displacement_mm"] for tr in ok], float).reshape(-1, 3)
    d_needle = np.array([tr["d_needle_mm"] for tr in ok], float).reshape(-1, 3)
    d_camera = np.array([tr["d_camera_mm"] for tr in ok], float).reshape(-1, 3)
    disp_n = np.linalg.norm(disp, axis=1)
    # the part of the lesion's motion no rigid registration follows (trials made before it was recorded: NaN)
    nonrigid = np.array([tr.get("nonrigid_displacement_mm", math.nan) for tr in ok], float)
    out: dict[str, Any] = {
        "n_trials": len(trials),
        "n_ok": len(ok),
        "registrations": modes,
        "failures": [
            {"trial": tr["trial"], "reason": tr.get("reason", "")} for tr in trials if not tr.get("ok")
        ],
        "table1": {**{m: _abs_mean_max(e) for m, e in errors.items()}, "displacement": _abs_mean_max(disp)},
        "table2": {"needle": _abs_mean_max(d_needle), "camera": _abs_mean_max(d_camera)},
        "nonrigid_displacement": (
            {
                "mean": float(nonrigid.mean()),
                "max": float(nonrigid.max()),
                "min": float(nonrigid.min()),
            }
            if len(ok) and np.all(np.isfinite(nonrigid))
            else None
        ),
        "ratios_to_tps": {
            m: {
                "mean": float(norms[m].mean() / norms["tps"].mean()),
                "max": float(norms[m].max() / norms["tps"].max()),
            }
            for m in modes
            if m != "tps" and "tps" in modes and len(ok) and norms["tps"].mean() > 0
        },
    }
    wilcoxon: dict[str, Any] = {}
    for i, a in enumerate(modes):
        for b in modes[i + 1 :]:
            w: dict[str, Any] = {"a": a, "b": b, "n": len(ok), "statistic": None, "p": None, "note": ""}
            if len(ok) >= 2 and np.any(norms[a] != norms[b]):
                res = stats.wilcoxon(norms[a], norms[b])
                w.update(
                    statistic=float(res.statistic),
                    p=float(res.pvalue),
                    median_a_mm=float(np.median(norms[a])),
                    median_b_mm=float(np.median(norms[b])),
                    a_better_in=int(np.sum(norms[a] < norms[b])),
                )
            else:
                w["note"] = "needs >= 2 trials with differing errors"
            wilcoxon[f"{a}_vs_{b}"] = w
    out["wilcoxon"] = wilcoxon
    spearman: dict[str, Any] = {}
    for m in modes:
        sp: dict[str, Any] = {"n": len(ok), "rho": None, "p": None}
        if len(ok) >= 3 and np.ptp(norms[m]) > 0 and np.ptp(disp_n) > 0:
            res = stats.spearmanr(norms[m], disp_n)
            sp.update(rho=float(res.statistic), p=float(res.pvalue))
        spearman[m] = sp
    out["spearman_error_vs_displacement"] = spearman
    spearman_nr: dict[str, Any] = {}
    for m in modes:
        sp = {"n": len(ok), "rho": None, "p": None}
        if len(ok) >= 3 and np.all(np.isfinite(nonrigid)) and np.ptp(norms[m]) > 0 and np.ptp(nonrigid) > 0:
            res = stats.spearmanr(norms[m], nonrigid)
            sp.update(rho=float(res.statistic), p=float(res.pvalue))
        spearman_nr[m] = sp
    out["spearman_error_vs_nonrigid"] = spearman_nr
    return out


def _mm(cell: dict[str, float]) -> str:
    if cell is None or not math.isfinite(cell.get("mean", math.nan)):
        return "n/a"
    return f"{cell['mean']:.2f} ({cell['max']:.2f})"


def report_markdown(results: dict[str, Any]) -> str:
    """The Markdown report: Tables I and II in the paper's layout, the tests, the set-up."""
    s = results["statistics"]
    c = results["config"]
    t1, t2 = s["table1"], s["table2"]
    if "sessions" in c:
        head = [
            "# breastnav study from recorded sessions",
            "",
            f"{s['n_ok']} of {s['n_trials']} sessions usable (one trial each: the last frame of each session). "
            f"Ground truth: {results['setup']['ground_truth']}. Displacement: the true lesion's motion over the "
            "session.",
        ]
    else:
        head = [
            "# breastnav simulated phantom study",
            "",
            f"{s['n_ok']} of {s['n_trials']} trials completed; seed {c['seed']}; "
            f"{results['setup']['n_markers']} markers; image {c['width']}x{c['height']} px "
            f"(f = {results['setup']['focal_px']:.0f} px); baseline {c['baseline_mm']:g} mm; "
            f"centroid noise {c['noise_px']:g} px; tissue model {c.get('tissue', c['world']['tissue'])}, deformation scale "
            f"{c['deformation_scale']:g}; navigation with {LABELS.get(s['registrations'][0], s['registrations'][0])}. "
            f"Ground truth: {results['setup']['ground_truth']}.",
        ]
    lines = [
        *head,
        "",
        "## Table I: lesion estimate error (camera frame) and target displacement",
        "",
        "Mean (max) of the absolute value, mm.",
        "",
        "| | | e_x [mm] | e_y [mm] | e_z [mm] | Norm [mm] |",
        "|---|---|---|---|---|---|",
    ]
    modes = s["registrations"]
    for k, key in enumerate(modes):
        r = t1[key]
        lines.append(
            f"| {'Estimate' if k == 0 else ''} | {LABELS.get(key, key)} | {_mm(r['x'])} | {_mm(r['y'])} "
            f"| {_mm(r['z'])} | {_mm(r['norm'])} |"
        )
    d = t1["displacement"]
    lines.append(
        f"| Target displacement | | {_mm(d['x'])} | {_mm(d['y'])} | {_mm(d['z'])} | {_mm(d['norm'])} |"
    )
    nr = s.get("nonrigid_displacement")
    if nr is not None:
        lines.append(f"| Non-rigid displacement | | | | | {nr['mean']:.2f} ({nr['max']:.2f}) |")
    lines += [""]
    if nr is not None:
        lines += [
            f"Non-rigid displacement: the lesion's distance from where the best rigid fit of the true markers puts "
            f"it (what no rigid registration follows), {nr['min']:.2f}-{nr['max']:.2f} mm. Lesion and marker "
            f"layout: {c.get('layout', 'fixed')}.",
            "",
        ]
    ratios = s.get("ratios_to_tps") or {}
    if ratios:
        lines.append(
            "Error relative to TPS (mean, max): "
            + "; ".join(f"{LABELS.get(m, m)} {r['mean']:.2f}x, {r['max']:.2f}x" for m, r in ratios.items())
            + "."
        )
        lines.append("")
    for w in s["wilcoxon"].values():
        a, b = LABELS.get(w["a"], w["a"]), LABELS.get(w["b"], w["b"])
        if w.get("p") is not None:
            lines.append(
                f"Wilcoxon signed-rank test, {a} vs {b} error norm: n = {w['n']}, statistic = "
                f"{w['statistic']:.1f}, p = {w['p']:.3g} (median {a} {w['median_a_mm']:.2f} mm, {b} "
                f"{w['median_b_mm']:.2f} mm; {a} better in {w['a_better_in']} of {w['n']})."
            )
        else:
            lines.append(f"Wilcoxon signed-rank test, {a} vs {b}: not computed ({w.get('note', '')}).")
    for m, sp in s["spearman_error_vs_displacement"].items():
        if sp.get("rho") is not None:
            lines.append(
                f"Spearman rank correlation, {LABELS.get(m, m)} error vs lesion displacement: r_s = "
                f"{sp['rho']:.3f} (p = {sp['p']:.3g}, n = {sp['n']})."
            )
        else:
            lines.append(
                f"Spearman rank correlation, {LABELS.get(m, m)}: not computed (too few trials or no spread)."
            )
    for m, sp in (s.get("spearman_error_vs_nonrigid") or {}).items():
        if sp.get("rho") is not None:
            lines.append(
                f"Spearman rank correlation, {LABELS.get(m, m)} error vs non-rigid displacement: r_s = "
                f"{sp['rho']:.3f} (p = {sp['p']:.3g}, n = {sp['n']})."
            )
    n2, c2 = t2["needle"], t2["camera"]
    lines += [
        "",
        "## Table II: needle tip to lesion after insertion",
        "",
        "Mean (max) of the absolute value, mm. Needle frame: x, y normal to the needle, z along it.",
        "",
        "| | | d_x [mm] | d_y [mm] | d_z [mm] | Norm [mm] |",
        "|---|---|---|---|---|---|",
        f"| Error | needle frame | {_mm(n2['x'])} | {_mm(n2['y'])} | {_mm(n2['z'])} | {_mm(n2['norm'])} |",
        f"| | camera frame | {_mm(c2['x'])} | {_mm(c2['y'])} | {_mm(c2['z'])} | {_mm(c2['norm'])} |",
        "",
        "Paper (real phantom, 15 trials): Table I TPS 1.16 (2.15) mm, rigid 1.34 (2.11) mm, displacement "
        "4.30 (5.64) mm; Table II norm 2.21 (6.17) mm.",
        "",
        "## Figures",
        "",
        "![final target positions](targets_needle_frame.png)",
        "",
        "![error vs displacement](error_vs_displacement.png)",
        "",
    ]
    if s["failures"]:
        lines += ["## Failed trials", ""]
        lines += [f"- trial {f['trial']}: {f['reason']}" for f in s["failures"]]
        lines.append("")
    lines.append(f"Runtime {results['runtime_s']:.1f} s.")
    return "\n".join(lines) + "\n"


def write_figures(results: dict[str, Any], out: Path) -> list[Path]:
    """targets_needle_frame.png (targets in the plane normal to the needle, coloured by the along-needle
    error) and error_vs_displacement.png (each registration's error norm vs lesion displacement)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [tr for tr in results["trials"] if tr.get("ok")]
    paths = []
    d = np.array([tr["d_needle_mm"] for tr in ok], float).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ax.axhline(0, color="0.8", lw=0.8)
    ax.axvline(0, color="0.8", lw=0.8)
    if len(d):
        sc = ax.scatter(d[:, 0], d[:, 1], c=d[:, 2], cmap="coolwarm", s=60, edgecolors="k", zorder=3)
        fig.colorbar(sc, ax=ax, label="along-needle error d_z [mm]")
        r = float(np.mean(np.hypot(d[:, 0], d[:, 1])))
        ax.add_patch(
            plt.Circle((0, 0), r, fill=False, ls="--", color="0.4", label=f"mean normal error {r:.2f} mm")
        )
        lim = max(2.0, float(np.max(np.abs(d[:, :2]))) * 1.2)
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.legend(loc="upper right", fontsize=8)
    ax.plot([0], [0], marker="+", color="k", ms=14, mew=2, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("d_x [mm] (needle frame)")
    ax.set_ylabel("d_y [mm] (needle frame)")
    ax.set_title("Targets relative to the needle tip (+)")
    fig.tight_layout()
    p = out / "targets_needle_frame.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(6, 4))
    disp = [tr["displacement_norm_mm"] for tr in ok]
    for k, m in enumerate(registrations_of(results["trials"])):
        marker = "osD^v"[k % 5]
        face = f"C{k}" if k == 0 else "none"
        ax.scatter(
            disp,
            [tr[m]["error_norm_mm"] for tr in ok],
            label=LABELS.get(m, m),
            marker=marker,
            facecolors=face,
            edgecolors=f"C{k}",
        )
    ax.set_xlabel("lesion displacement [mm]")
    ax.set_ylabel("lesion estimate error [mm]")
    ax.set_title("Lesion estimate error vs displacement")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out / "error_vs_displacement.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def write_outputs(results: dict[str, Any], out: str | Path) -> dict[str, Path]:
    """DIR/results.json, DIR/report.md and the PNG figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"results": out / "results.json", "report": out / "report.md"}
    write_json(paths["results"], results, indent=1)
    figs = write_figures(results, out)
    paths["report"].write_text(report_markdown(results))
    paths.update({p.stem: p for p in figs})
    return paths
