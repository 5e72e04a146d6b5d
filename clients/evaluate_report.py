"""The presentation half of `keyloc evaluate`: report.md, the plots and the files of the report folder.

keyloc/score/evaluate.py computes the numbers (per-target metrics and the aggregates of each run, as the
`metrics` dict); this module only lays them out: the markdown tables (the thesis's Tables 5.9 and 5.10, BOP
AR, DREAM's AUCs, the data of PK-ROKED's Figs. 3 and 4, the pose confidence) and the matplotlib plots. It
lives on the client side so that the core package needs neither matplotlib nor any report text.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from keyloc.formats.bop_csv import write_bop_csv
from keyloc.score import keypoint_error as ke
from keyloc.score.evaluate import Run, bop_estimates, clean_json


def write_outputs(out: Path, metrics: dict, runs: list[Run]) -> list[Path]:
    """metrics.json, estimates.csv (first run; estimates_<label>.csv for every run when several), report.md,
    plots. Returns the written paths."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    p = out / "metrics.json"
    p.write_text(json.dumps(clean_json(metrics), indent=1, allow_nan=False))
    written.append(p)
    p = out / "estimates.csv"
    write_bop_csv(p, bop_estimates(runs[0].records))
    written.append(p)
    if len(runs) > 1:
        for run in runs:
            p = out / f"estimates_{_safe(run.label)}.csv"
            write_bop_csv(p, bop_estimates(run.records))
            written.append(p)
    p = out / "report.md"
    p.write_text(report_markdown(metrics))
    written.append(p)
    written += write_plots(out, metrics)
    return written


def _safe(label: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in label)


# ---------------------------------------------------------------------------------------------- report.md


def _fmt(v, scale: float = 1.0, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v * scale:.{digits}f}"


def report_markdown(metrics: dict) -> str:
    """report.md: dataset, the two thesis-style tables, DREAM's AUCs, BOP AR and PK-ROKED's plot data."""
    runs = metrics["runs"]
    lines = _header_markdown(metrics)
    lines += _pose_table_markdown(runs)
    lines += _keypoint_table_markdown(runs)
    lines += _recall_table_markdown(runs)
    lines += _pck_at_c_markdown(runs)
    lines += _precision_at_s_markdown(runs)
    lines += _confidence_markdown(runs)
    lines += [
        "",
        "precision@s: the fraction of in-frame GT keypoints whose prediction lies within Mahalanobis distance s of "
        "it under the predicted covariance. For a calibrated 2-D Gaussian that is 1 − exp(−s²/2) (39.3 % at s = 1); "
        "the 68/95/99.7 % figures are one-dimensional. The erf rows use the radius √(χ²₂⁻¹(erf(s/√2))), whose "
        "ideal is erf(s/√2): the paper's figure drawn literally.",
        "",
        "Plots: pck_at_c.png, precision_at_s.png, add_accuracy.png, confidence_roc.png, contact_sheet.png. "
        "Per-target values: "
        "metrics.json. BOP results: estimates.csv.",
        "",
    ]
    return "\n".join(lines)


def _header_markdown(metrics: dict) -> list[str]:
    return [
        f"# keyloc evaluation: {metrics['dataset']} ({metrics['split']})",
        "",
        f"Targets: {metrics['n_targets']} (objects {metrics['obj_ids']}); keypoints: {metrics['keypoints']}; "
        f"written by keyloc {metrics.get('keyloc_version', '?')}.",
        "Units: mm, degrees, pixels. Means and medians are over the targets where PnP found a pose; recalls count "
        "failures as misses.",
    ]


def _pose_table_markdown(runs: dict) -> list[str]:
    """Pose errors by run, laid out like the thesis's Table 5.9."""
    lines = [
        "",
        "## Pose errors by run (layout of the thesis's Table 5.9)",
        "",
        "| run | PnP | success | ADD mean / med (mm) | ACPD (mm) | MCPD (mm) | RE mean / med (°) | "
        "TE mean / med (mm) | IoU | RPErr (px) | reproj (px) | NEES (6 if cov6 is consistent) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in runs.items():
        a, e = r["aggregate"], r["aggregate"]["errors"]
        lines.append(
            f"| {label} | {r['config'].get('pnp')} | {a['n_success']}/{a['n_targets']} | "
            f"{_fmt(e['add_m']['mean'], 1e3)} / {_fmt(e['add_m']['median'], 1e3)} | "
            f"{_fmt(e['acpd_m']['mean'], 1e3)} | {_fmt(e['mcpd_m']['mean'], 1e3)} | "
            f"{_fmt(e['re_deg']['mean'])} / {_fmt(e['re_deg']['median'])} | "
            f"{_fmt(e['te_m']['mean'], 1e3)} / {_fmt(e['te_m']['median'], 1e3)} | {_fmt(e['iou']['mean'], 1, 3)} | "
            f"{_fmt(e['rperr_px']['mean'])} | {_fmt(e['reproj_err_px']['mean'])} | {_fmt(e['nees']['mean'])} |"
        )
    return lines


def _keypoint_table_markdown(runs: dict) -> list[str]:
    """Keypoints and recall by run, laid out like the thesis's Table 5.10, with what its columns mean."""
    lines = [
        "",
        "## Keypoints and recall by run (layout of the thesis's Table 5.10)",
        "",
        "| run | RE (°) | TE (mm) | RPErr (px) | IoU | OKS | PCK in-frame | PCK visible | AP0.5 (OKS) | "
        "ADD(-S) 0.1d | ADD 0.1d | ADI 0.1d | BOP AR |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in runs.items():
        a, e, k, rc = (
            r["aggregate"],
            r["aggregate"]["errors"],
            r["aggregate"]["keypoints"],
            r["aggregate"]["recall"],
        )
        b = a["bop19"]
        ar = b.get("ar", None)
        ar_txt = _fmt(ar, 1, 3) if ar is not None else f"{_fmt(np.mean([b['ar_mssd'], b['ar_mspd']]), 1, 3)}*"
        lines.append(
            f"| {label} | {_fmt(e['re_deg']['mean'])} | {_fmt(e['te_m']['mean'], 1e3)} | "
            f"{_fmt(e['rperr_px']['mean'])} | {_fmt(e['iou']['mean'], 1, 3)} | {_fmt(a['oks_mean'], 1, 3)} | "
            f"{_fmt(k['pck_bbox005'], 1, 3)} | {_fmt(k['pck_bbox005_visible'], 1, 3)} | "
            f"{_fmt(a['ap50']['oks'], 1, 3)} | {_fmt(rc['ad_0.1d'], 1, 3)} | {_fmt(rc['add_0.1d'], 1, 3)} | "
            f"{_fmt(rc['adi_0.1d'], 1, 3)} | {ar_txt} |"
        )
    lines += [
        "",
        "PCK: thesis definition, correct within 0.05 × the bbox_obj diagonal, over in-frame GT keypoints (occluded "
        "included, as DREAM) and over visible ones. AP0.5: keyloc's reading of the thesis (frames ranked by mean "
        "keypoint score, true positive when OKS ≥ 0.5, COCO 101-point AP). BOP AR: mean of AR_VSD, AR_MSSD and "
        "AR_MSPD; * = without VSD (no depth), mean of AR_MSSD and AR_MSPD only.",
    ]
    return lines


def _recall_table_markdown(runs: dict) -> list[str]:
    """BOP'19 AR, DREAM's AUCs and the other recalls by run."""
    lines = [
        "",
        "## BOP'19, DREAM and other recalls",
        "",
        "| run | AR_MSSD | AR_MSPD | AR_VSD | DREAM PCK AUC | DREAM ADD AUC (keypoints) | "
        "ADD AUC (model points) | proj 5 px | 5°5cm | 2°2cm | success |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in runs.items():
        a, b, rc = r["aggregate"], r["aggregate"]["bop19"], r["aggregate"]["recall"]
        lines.append(
            f"| {label} | {_fmt(b['ar_mssd'], 1, 3)} | {_fmt(b['ar_mspd'], 1, 3)} | {_fmt(b.get('ar_vsd'), 1, 3)} | "
            f"{_fmt(a['keypoints']['dream_pck_auc'], 1, 4)} | "
            f"{_fmt(a['dream_add_auc_keypoints']['add_auc'], 1, 4)} | "
            f"{_fmt(a['dream_add_auc_model_points']['add_auc'], 1, 4)} | {_fmt(rc['proj_5px'], 1, 3)} | "
            f"{_fmt(rc['5deg_5cm'], 1, 3)} | {_fmt(rc['2deg_2cm'], 1, 3)} | {_fmt(a['success_rate'], 1, 3)} |"
        )
    return lines


def _pck_at_c_markdown(runs: dict) -> list[str]:
    """The numbers behind PK-ROKED's Fig. 3; the thresholds are the first run's (every run has the same)."""
    first = next(iter(runs.values()))["aggregate"]["keypoints"]
    lines = [
        "",
        "## PCK@c (PK-ROKED Fig. 3; pck_at_c.png)",
        "",
        "| c (px) | " + " | ".join(str(c) for c in first["pck_at_c"]["c_px"]) + " |",
        "|---|" + "---|" * len(first["pck_at_c"]["c_px"]),
    ]
    for label, r in runs.items():
        v = r["aggregate"]["keypoints"]["pck_at_c"]["pck"]
        lines.append(f"| {label} | " + " | ".join(_fmt(x, 1, 3) for x in (v or [None] * 21)) + " |")
    return lines


def _precision_at_s_markdown(runs: dict) -> list[str]:
    """The numbers behind PK-ROKED's Fig. 4 with both ideal curves; s and the ideals are the first run's."""
    ps = next(iter(runs.values()))["aggregate"]["keypoints"]["precision_at_s"]
    lines = [
        "",
        "## precision@s (PK-ROKED Fig. 4; precision_at_s.png)",
        "",
        "| s | " + " | ".join(f"{s:g}" for s in ps["s"]) + " |",
        "|---|" + "---|" * len(ps["s"]),
        "| ideal 1 − exp(−s²/2) | " + " | ".join(_fmt(x, 1, 3) for x in ps["ideal_chi2"]) + " |",
        "| ideal erf(s/√2) | " + " | ".join(_fmt(x, 1, 3) for x in ps["ideal_erf"]) + " |",
    ]
    for label, r in runs.items():
        p = r["aggregate"]["keypoints"]["precision_at_s"]
        lines.append(
            f"| {label} (radius s) | " + " | ".join(_fmt(x, 1, 3) for x in (p["chi2"] or [None] * 12)) + " |"
        )
        lines.append(
            f"| {label} (erf radius) | " + " | ".join(_fmt(x, 1, 3) for x in (p["erf"] or [None] * 12)) + " |"
        )
    return lines


def _confidence_markdown(runs: dict) -> list[str]:
    lines = [
        "",
        "## Pose confidence (confidence_roc.png)",
        "",
        "| run | fitted | threshold | correct kept | wrong flagged | correct / wrong / no pose | "
        "wrong or no pose flagged | ROC AUC | wrong flagged at ≤ 5 % false alarm (τ set here) | absent flagged |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in runs.items():
        c = r["aggregate"].get("confidence") or {}
        if not c.get("available"):
            continue
        roc = c["roc"]
        ab = c.get("absent")
        lines.append(
            f"| {label} | {'yes' if c['fitted'] else 'no (χ² test)'} | {_fmt(c['threshold'], 1, 3)} | "
            f"{_fmt(c['correct_kept'], 1, 3)} | {_fmt(c['wrong_flagged'], 1, 3)} | "
            f"{c['n_correct']} / {c['n_wrong']} / {c['n_no_pose']} | {_fmt(c['wrong_or_no_pose_flagged'], 1, 3)} | "
            f"{_fmt(roc['auc'], 1, 3)} | {_fmt(roc['detection_at_5pct'], 1, 3)} | "
            + ("–" if ab is None else f"{_fmt(ab['flagged'], 1, 3)} of {ab['n_images']}")
            + " |"
        )
    lines += [
        "",
        "Correct: ADD(-S) < 0.1 d; wrong: a pose with ADD(-S) ≥ 0.1 d; no pose: PnP or the localiser found none "
        "(always flagged). `valid` = enough inliers and score ≥ threshold (docs/guide/convert.md, Pose confidence); "
        "the threshold is the model's, set on validation poses for a 5 % false-alarm rate, unless fitted on this "
        "set (--fit-confidence; then the figures are in-sample). The ROC sweeps the threshold over the poses; its "
        "5 % column is the best detection at ≤ 5 % false alarm with τ chosen on this set.",
    ]
    return lines


# ---------------------------------------------------------------------------------------------- plots


def write_plots(out: Path, metrics: dict) -> list[Path]:
    """pck_at_c.png, precision_at_s.png, add_accuracy.png and confidence_roc.png; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = metrics["runs"]
    plots = (
        ("pck_at_c.png", lambda ax: _plot_pck_at_c(ax, runs)),
        ("precision_at_s.png", lambda ax: _plot_precision_at_s(ax, runs)),
        ("add_accuracy.png", lambda ax: _plot_add_accuracy(ax, runs, metrics.get("diameters_m", []))),
        ("confidence_roc.png", lambda ax: _plot_confidence_roc(ax, runs)),
    )
    written = []
    for name, draw in plots:
        fig, ax = plt.subplots(figsize=(5, 3.6), dpi=120)
        draw(ax)
        fig.tight_layout()
        written.append(out / name)
        fig.savefig(written[-1])
        plt.close(fig)
    return written


def _plot_pck_at_c(ax, runs: dict) -> None:
    for label, r in runs.items():
        k = r["aggregate"]["keypoints"]["pck_at_c"]
        if k["pck"] is not None:
            ax.plot(k["c_px"], k["pck"], marker="o", ms=3, label=label)
    ax.set(
        xlabel="threshold c (px)",
        ylabel="PCK@c (in-frame keypoints)",
        ylim=(0, 1.02),
        xlim=(0, 20),
        title="PCK@c (PK-ROKED Fig. 3)",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _plot_precision_at_s(ax, runs: dict) -> None:
    first = next(iter(runs.values()))["aggregate"]["keypoints"]["precision_at_s"]
    s = np.asarray(first["s"])
    ss = np.linspace(0, 3, 200)
    ax.plot(ss, ke.ideal_precision_chi2(ss), "k-", lw=1.5, label="ideal 2-D: 1 − exp(−s²/2)")
    ax.plot(ss, ke.ideal_precision_erf(ss), "k:", lw=1.2, label="ideal erf(s/√2) (paper's axis)")
    for label, r in runs.items():
        p = r["aggregate"]["keypoints"]["precision_at_s"]
        if p["chi2"] is not None:
            line = ax.plot(s, p["chi2"], marker="o", ms=3, label=f"{label} (radius s)")[0]
            ax.plot(
                s, p["erf"], marker="x", ms=3, ls="--", color=line.get_color(), label=f"{label} (erf radius)"
            )
    ax.set(
        xlabel="sigma multiplier s",
        ylabel="precision@s",
        ylim=(0, 1.02),
        xlim=(0, 3.05),
        title="precision@s (PK-ROKED Fig. 4)",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)


def _plot_add_accuracy(ax, runs: dict, diameters_m: list) -> None:
    for label, r in runs.items():
        c = r["aggregate"]["add_accuracy_curve"]
        ax.plot(c["threshold_mm"], c["accuracy"], label=label)
    # dotted: the 0.1 d threshold of each object, in mm
    diams = sorted({round(d * 100, 3) for d in diameters_m})
    for d in diams:
        ax.axvline(d, color="grey", ls=":", lw=1)
    ax.set(
        xlabel="ADD threshold (mm)" + (" (dotted: 0.1 d)" if diams else ""),
        ylabel="accuracy (fraction of targets)",
        ylim=(0, 1.02),
        xlim=(0, 100),
        title="ADD accuracy vs threshold",
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _plot_confidence_roc(ax, runs: dict) -> None:
    for label, r in runs.items():
        c = r["aggregate"].get("confidence") or {}
        if not c.get("available") or not c["roc"]["false_alarm"]:
            continue
        roc = c["roc"]
        line = ax.plot(roc["false_alarm"], roc["detection"], label=f"{label} (AUC {_fmt(roc['auc'], 1, 3)})")[
            0
        ]
        if c["false_alarm"] is not None and c["wrong_flagged"] is not None:
            ax.plot([c["false_alarm"]], [c["wrong_flagged"]], "o", color=line.get_color(), ms=5)
    ax.axvline(0.05, color="grey", ls=":", lw=1)
    ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls="--")
    ax.set(
        xlabel="correct poses flagged (false alarm)",
        ylabel="wrong poses flagged (ADD(-S) ≥ 0.1 d)",
        xlim=(0, 1),
        ylim=(0, 1.02),
        title="Pose confidence ROC (dot: the model's threshold)",
    )
    ax.grid(alpha=0.3)
    # no run with a confidence: an empty legend would only warn
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
