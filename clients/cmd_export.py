"""keyloc export --model m.pt --out DIR [--opset N] [--no-check] [--overwrite]

Writes a two-stage checkpoint's networks as ONNX graphs for runtimes without torch (docs/formats.md "ONNX
export"): DIR/localizer.onnx, DIR/keypoints_prefix.onnx, DIR/keypoints_head.onnx (the keypoint network's MC
dropout head with the dropout mask as an input) and DIR/keyloc_onnx.json (sizes, normalisation, crop and decode
rules, dropout, calibration, keypoint set, object geometry). `keyloc predict --runtime onnx --model DIR` runs
them with onnxruntime.

Each export is checked: onnxruntime must reproduce fp32 torch to 1e-4 on random inputs (--no-check skips it).

Exit status: 0 on success, 1 on errors (one line naming the file), 2 when --out exists and is not empty
(--overwrite replaces it).
"""

from __future__ import annotations

import sys
from pathlib import Path

from clients import args as cli


def add_parser(subparsers) -> None:
    summary = "two-stage checkpoint -> ONNX graphs + keyloc_onnx.json (onnxruntime, no torch)"
    p = cli.add_command(subparsers, "export", summary, __doc__)
    p.add_argument("--model", required=True, help="two-stage checkpoint (keyloc.ckpt)")
    cli.add_out(p, "export folder (created)")
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default 17)")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime-vs-torch check")
    cli.add_overwrite(p, "non-empty --out folder")
    p.set_defaults(func=run)


def run(args) -> int:
    out = Path(args.out)
    if cli.refuse_existing_out("export", out, args.overwrite):
        return 2
    from protocol.threads import configure_threads

    configure_threads(use_torch=True)
    from nn_server.checkpoint import CheckpointError
    from nn_server.export import DEFAULT_OPSET, MANIFEST, ExportError, export_checkpoint

    try:
        man = export_checkpoint(args.model, out, args.opset or DEFAULT_OPSET, check=not args.no_check)
    except (CheckpointError, ExportError, ValueError, OSError) as e:
        print(f"keyloc export: {args.model}: {e}" if str(args.model) not in str(e) else f"keyloc export: {e}",
              file=sys.stderr)  # fmt: skip
        return 1
    for f in man["files"].values():
        print(f"wrote {out / f['path']}")
    print(f"wrote {out / MANIFEST}")
    if "check" in man:
        worst = max(man["check"]["max_abs_diff"].values())
        print(
            f"check: onnxruntime vs torch fp32, max |diff| {worst:.2g} (tolerance {man['check']['tolerance']:g})"
        )
    return 0
