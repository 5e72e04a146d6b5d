"""keyloc score --results CSV --dataset DIR [--models DIR] [--targets FILE] [--split test] --out REPORT

Scores a BOP'19 results CSV (scene_id,im_id,obj_id,score,R,t,time; t in mm) from any method (CosyPose,
MegaPose, PVNet, `keyloc evaluate`'s estimates.csv) against a BOP dataset, with bop_toolkit's BOP'19 settings,
and writes to REPORT/: score.json (AR_MSSD, AR_MSPD, AR_VSD where the dataset has depth, recalls per
threshold and per object, the thesis's recalls and DREAM's ADD AUC), errors.csv (per estimate: ADD, ADI, ad,
MSSD, MSPD, RE, TE, Proj, ACPD, VSD per tau; mm, px, degrees) and report.md.

Models: DIR/models_eval when present (as bop_toolkit), else DIR/models; symmetries and diameters from the
folder's models_info.json. Targets: DIR/test_targets_bop19.json for the test split, else every GT instance.
Units are checked, not trusted: models whose vertices disagree with models_info.json's diameters, or a CSV
whose translations are not in mm, stop with one line naming the file.
"""

from __future__ import annotations

import sys
from pathlib import Path

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = (
        "score a BOP'19 results CSV (any method) against a BOP dataset: AR, per-estimate errors, recalls"
    )
    p = cli.add_command(subparsers, "score", summary, __doc__)
    p.add_argument("--results", required=True, help="BOP'19 results CSV (t in mm)")
    p.add_argument("--dataset", required=True, help="BOP dataset folder")
    cli.add_out(p, "report folder (created)")
    p.add_argument("--models", default=None, help="models folder (default DIR/models_eval, else DIR/models)")
    p.add_argument("--targets", help="BOP targets file (default DIR/test_targets_bop19.json, else every GT)")
    p.add_argument("--split", default=None, help="split folder (default: test, or the dataset's only split)")
    p.add_argument(
        "--n-top", type=int, default=-1, help="estimates kept per target (-1: inst_count, BOP'19; 0: all)"
    )
    p.add_argument(
        "--visib-gt-min",
        type=float,
        default=-1,
        help="GT instances valid from this visible fraction (-1: the inst_count most visible, BOP'19)",
    )
    p.add_argument("--vsd-delta-mm", type=float, default=15.0, help="VSD's delta (15 mm; ITODD uses 5)")
    p.add_argument("--no-vsd", action="store_true", help="skip VSD even where the dataset has depth")
    p.set_defaults(func=run)


def run(args) -> int:
    from keyloc.formats.bop_reader import DatasetError
    from keyloc.pixels import MM_PER_M
    from keyloc.score.results import score_results, write_report
    from protocol import keyloc_version

    try:
        rep = score_results(
            args.results,
            args.dataset,
            models_dir=args.models,
            targets_path=args.targets,
            split=args.split,
            n_top=args.n_top,
            visib_gt_min=args.visib_gt_min,
            vsd=not args.no_vsd,
            vsd_delta_m=args.vsd_delta_mm / MM_PER_M,
        )
    except (ValueError, DatasetError, OSError) as e:  # ScoreInputError and BopCsvError are ValueErrors
        print(f"keyloc score: {e}", file=sys.stderr)
        return 1
    rep["keyloc_version"] = keyloc_version()
    for p in write_report(Path(args.out), rep):
        print(f"wrote {p}")
    b = rep["bop19"]
    line = f"AR_MSSD {b['ar_mssd']:.4f}  AR_MSPD {b['ar_mspd']:.4f}"
    if "ar_vsd" in b:
        line += f"  AR_VSD {b['ar_vsd']:.4f}  AR {b['ar']:.4f}"
    ad = rep["thesis"]["recall"]["ad_0.1d"]
    print(
        f"{line}  ({rep['n_estimates']} estimates, {b['n_targets']} targets; ADD(-S) < 0.1 d "
        f"{ad if ad is None else format(ad, '.4f')})"
    )
    for o, r in rep["per_object"].items():
        print(
            f"  obj {o}: AR_MSSD {r['ar_mssd']:.4f}  AR_MSPD {r['ar_mspd']:.4f}  ({r['n_targets']} targets)"
        )
    return 0
