"""The presentation half of `keyloc evaluate`: report.md, the plots and the files of the report folder.

keyloc/score/evaluate.py computes the numbers (per-target metrics and the aggregates of each run, as the
`metrics` dict); this module only lays them out: the markdown tables (the thesis's Tables 5.9 and 5.10, BOP
AR, DREAM's AUCs, the data of PK-ROKED's Figs. 3 and 4, the pose confidence) and the matplotlib plots. It
lives on the client side so that the core package needs neither matplotlib nor any report text.
"""

from __future__ import annotations

import functools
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


def _fmt3(v) -> str:
    return _fmt(v, 1, 3)


def _row(cells) -> str:
    """One markdown table row: "| a | b | c |"."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def _table_head(title: str, header: str) -> list[str]:
    """A section of report.md up to its table's first row: "## title", the header line (the column names, as
    _row writes them) and the separator."""
    return ["", f"## {title}", "", header, "|" + "---|" * (header.count("|") - 1)]


def _mean_median(e: dict, key: str, scale: float = 1.0) -> str:
    return f"{_fmt(e[key]['mean'], scale)} / {_fmt(e[key]['median'], scale)}"


def _run_table(title: str, header: str, notes: tuple[str, ...] = ()):
    """The report.md section of a table of one row per run, from the function that gives a run's cells
    (cells(label, run) -> list, None to leave the run out): `markdown(runs) -> lines`; notes follow the table."""

    def table(cells):
        @functools.wraps(cells)
        def markdown(runs: dict) -> list[str]:
            rows = [cells(label, r) for label, r in runs.items()]
            return [*_table_head(title, header), *(_row(c) for c in rows if c is not None), *notes]

        return markdown

    return table


@_run_table(
    "Pose errors by run (layout of the thesis's Table 5.9)",
    "| run | PnP | success | ADD mean / med (mm) | ACPD (mm) | MCPD (mm) | RE mean / med (°) | "
    "TE mean / med (mm) | IoU | RPErr (px) | reproj (px) | NEES (6 if cov6 is consistent) |",
)
def _pose_table_markdown(label: str, r: dict) -> list:
    """Pose errors by run, laid out like the thesis's Table 5.9."""
    a, e = r["aggregate"], r["aggregate"]["errors"]
    cells = [label, r["config"].get("pnp"), f"{a['n_success']}/{a['n_targets']}"]
    cells += [_mean_median(e, "add_m", 1e3), _fmt(e["acpd_m"]["mean"], 1e3), _fmt(e["mcpd_m"]["mean"], 1e3)]
    cells += [_mean_median(e, "re_deg"), _mean_median(e, "te_m", 1e3), _fmt3(e["iou"]["mean"])]
    return cells + [_fmt(e[k]["mean"]) for k in ("rperr_px", "reproj_err_px", "nees")]


@_run_table(
    "Keypoints and recall by run (layout of the thesis's Table 5.10)",
    "| run | RE (°) | TE (mm) | RPErr (px) | IoU | OKS | PCK in-frame | PCK visible | AP0.5 (OKS) | "
    "ADD(-S) 0.1d | ADD 0.1d | ADI 0.1d | BOP AR |",
    notes=(
        "",
        "PCK: thesis definition, correct within 0.05 × the bbox_obj diagonal, over in-frame GT keypoints (occluded "
        "included, as DREAM) and over visible ones. AP0.5: keyloc's reading of the thesis (frames ranked by mean "
        "keypoint score, true positive when OKS ≥ 0.5, COCO 101-point AP). BOP AR: mean of AR_VSD, AR_MSSD and "
        "AR_MSPD; * = without VSD (no depth), mean of AR_MSSD and AR_MSPD only.",
    ),
)
def _keypoint_table_markdown(label: str, r: dict) -> list:
    """Keypoints and recall by run, laid out like the thesis's Table 5.10, with what its columns mean."""
    a = r["aggregate"]
    e, k, rc, b = a["errors"], a["keypoints"], a["recall"], a["bop19"]
    ar = b.get("ar", None)
    ar_txt = _fmt3(ar) if ar is not None else f"{_fmt3(np.mean([b['ar_mssd'], b['ar_mspd']]))}*"
    cells = [label, _fmt(e["re_deg"]["mean"]), _fmt(e["te_m"]["mean"], 1e3), _fmt(e["rperr_px"]["mean"])]
    cells += [_fmt3(v) for v in (e["iou"]["mean"], a["oks_mean"], k["pck_bbox005"], k["pck_bbox005_visible"])]
    cells += [_fmt3(v) for v in (a["ap50"]["oks"], rc["ad_0.1d"], rc["add_0.1d"], rc["adi_0.1d"])]
    return [*cells, ar_txt]


@_run_table(
    "BOP'19, DREAM and other recalls",
    "| run | AR_MSSD | AR_MSPD | AR_VSD | DREAM PCK AUC | DREAM ADD AUC (keypoints) | "
    "ADD AUC (model points) | proj 5 px | 5°5cm | 2°2cm | success |",
)
def _recall_table_markdown(label: str, r: dict) -> list:
    """BOP'19 AR, DREAM's AUCs and the other recalls by run."""
    a, b, rc = r["aggregate"], r["aggregate"]["bop19"], r["aggregate"]["recall"]
    aucs = [a["keypoints"]["dream_pck_auc"]]
    aucs += [a[f"dream_add_auc_{p}"]["add_auc"] for p in ("keypoints", "model_points")]
    cells = [label, *(_fmt3(v) for v in (b["ar_mssd"], b["ar_mspd"], b.get("ar_vsd")))]
    cells += [_fmt(v, 1, 4) for v in aucs]
    return cells + [_fmt3(v) for v in (rc["proj_5px"], rc["5deg_5cm"], rc["2deg_2cm"], a["success_rate"])]


def _pck_at_c_markdown(runs: dict) -> list[str]:
    """The numbers behind PK-ROKED's Fig. 3; the thresholds are the first run's (every run has the same)."""
    first = next(iter(runs.values()))["aggregate"]["keypoints"]
    lines = _table_head("PCK@c (PK-ROKED Fig. 3; pck_at_c.png)", _row(["c (px)", *first["pck_at_c"]["c_px"]]))
    for label, r in runs.items():
        v = r["aggregate"]["keypoints"]["pck_at_c"]["pck"]
        lines.append(_row([label, *map(_fmt3, v or [None] * 21)]))
    return lines


def _precision_at_s_markdown(runs: dict) -> list[str]:
    """The numbers behind PK-ROKED's Fig. 4 with both ideal curves; s and the ideals are the first run's."""
    ps = next(iter(runs.values()))["aggregate"]["keypoints"]["precision_at_s"]
    lines = _table_head(
        "precision@s (PK-ROKED Fig. 4; precision_at_s.png)", _row(["s", *(f"{s:g}" for s in ps["s"])])
    )
    lines.append(_row(["ideal 1 − exp(−s²/2)", *map(_fmt3, ps["ideal_chi2"])]))
    lines.append(_row(["ideal erf(s/√2)", *map(_fmt3, ps["ideal_erf"])]))
    for label, r in runs.items():
        p = r["aggregate"]["keypoints"]["precision_at_s"]
        lines.append(_row([f"{label} (radius s)", *map(_fmt3, p["chi2"] or [None] * 12)]))
        lines.append(_row([f"{label} (erf radius)", *map(_fmt3, p["erf"] or [None] * 12)]))
    return lines


@_run_table(
    "Pose confidence (confidence_roc.png)",
    "| run | fitted | threshold | correct kept | wrong flagged | correct / wrong / no pose | "
    "wrong or no pose flagged | ROC AUC | wrong flagged at ≤ 5 % false alarm (τ set here) | absent flagged |",
    notes=(
        "",
        "Correct: ADD(-S) < 0.1 d; wrong: a pose with ADD(-S) ≥ 0.1 d; no pose: PnP or the localiser found none "
        "(always flagged). `valid` = enough inliers and score ≥ threshold (docs/guide/convert.md, Pose confidence); "
        "the threshold is the model's, set on validation poses for a 5 % false-alarm rate, unless fitted on this "
        "set (--fit-confidence; then the figures are in-sample). The ROC sweeps the threshold over the poses; its "
        "5 % column is the best detection at ≤ 5 % false alarm with τ chosen on this set.",
    ),
)
def _confidence_markdown(label: str, r: dict) -> list | None:
    """The pose confidence by run (runs without one are left out)."""
    c = r["aggregate"].get("confidence") or {}
    if not c.get("available"):
        return None
    roc = c["roc"]
    ab = c.get("absent")
    cells = [label, "yes" if c["fitted"] else "no (χ² test)"]
    cells += [_fmt3(c[k]) for k in ("threshold", "correct_kept", "wrong_flagged")]
    cells.append(f"{c['n_correct']} / {c['n_wrong']} / {c['n_no_pose']}")
    cells += [_fmt3(v) for v in (c["wrong_or_no_pose_flagged"], roc["auc"], roc["detection_at_5pct"])]
    cells.append("–" if ab is None else f"{_fmt3(ab['flagged'])} of {ab['n_images']}")
    return cells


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


def _axes(ax, title: str, xlabel: str, ylabel: str, xlim: tuple, legend: int | None = 7) -> None:
    """A plot's axes: labels, x limits (y: 0 to 1.02), title, a light grid and, unless legend is None, the
    legend in that font size."""
    ax.set(xlabel=xlabel, ylabel=ylabel, ylim=(0, 1.02), xlim=xlim, title=title)
    ax.grid(alpha=0.3)
    if legend is not None:
        ax.legend(fontsize=legend)


def _plot_pck_at_c(ax, runs: dict) -> None:
    for label, r in runs.items():
        k = r["aggregate"]["keypoints"]["pck_at_c"]
        if k["pck"] is not None:
            ax.plot(k["c_px"], k["pck"], marker="o", ms=3, label=label)
    _axes(ax, "PCK@c (PK-ROKED Fig. 3)", "threshold c (px)", "PCK@c (in-frame keypoints)", (0, 20))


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
    _axes(ax, "precision@s (PK-ROKED Fig. 4)", "sigma multiplier s", "precision@s", (0, 3.05), legend=6)


def _plot_add_accuracy(ax, runs: dict, diameters_m: list) -> None:
    for label, r in runs.items():
        c = r["aggregate"]["add_accuracy_curve"]
        ax.plot(c["threshold_mm"], c["accuracy"], label=label)
    # dotted: the 0.1 d threshold of each object, in mm
    diams = sorted({round(d * 100, 3) for d in diameters_m})
    for d in diams:
        ax.axvline(d, color="grey", ls=":", lw=1)
    xlabel = "ADD threshold (mm)" + (" (dotted: 0.1 d)" if diams else "")
    _axes(ax, "ADD accuracy vs threshold", xlabel, "accuracy (fraction of targets)", (0, 100))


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
    title = "Pose confidence ROC (dot: the model's threshold)"
    # no run with a confidence: an empty legend would only warn
    legend = 7 if ax.get_legend_handles_labels()[0] else None
    _axes(
        ax,
        title,
        "correct poses flagged (false alarm)",
        "wrong poses flagged (ADD(-S) ≥ 0.1 d)",
        (0, 1),
        legend,
    )
