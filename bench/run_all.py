"""`make bench`: run every benchmark in bench/ and rewrite bench/RESULTS.md from their BENCH_RESULT lines.

Each row: keyloc's figure, the baseline measured in the same run, their ratio, and the goal from the issue.
`--quick` runs each script's few-second mode (what the test suite does) and prints the table without writing.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from _common import REPO, machine

BENCH = REPO / "bench"


def scripts() -> list[Path]:
    return sorted(p for p in BENCH.glob("*.py") if not p.name.startswith("_") and p.name != "run_all.py")


def run(script: Path, quick: bool, timeout_s: float) -> tuple[list[dict], str]:
    cmd = [sys.executable, str(script)] + (["--quick"] if quick else [])
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=timeout_s)
    rows = [
        json.loads(line[len("BENCH_RESULT ") :])
        for line in out.stdout.splitlines()
        if line.startswith("BENCH_RESULT ")
    ]
    if out.returncode != 0:
        raise RuntimeError(
            f"{script.name} failed ({out.returncode}):\n{out.stdout[-2000:]}\n{out.stderr[-3000:]}"
        )
    return rows, out.stdout


def table(rows: list[tuple[str, dict]]) -> str:
    lines = [
        "| script | benchmark | keyloc | baseline (same run) | ratio | goal | notes |",
        "|---|---|---|---|---|---|---|",
    ]
    for script, r in rows:
        base = f"{r['baseline']:.4g} {r['unit']}" + (
            f" ({r['baseline_name']})" if r.get("baseline_name") else ""
        )
        lines.append(
            f"| {script} | {r['name']} | {r['figure']:.4g} {r['unit']} | {base} | {r['ratio']:.3f} | {r['goal']} | {r['notes']} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", help="script names (without .py)")
    a = ap.parse_args()
    rows: list[tuple[str, dict]] = []
    for s in scripts():
        if a.only and s.stem not in a.only:
            continue
        t0 = time.time()
        got, _ = run(s, a.quick, 600 if a.quick else 3600)
        print(f"{s.name}: {len(got)} result(s) in {time.time() - t0:.0f} s", flush=True)
        rows += [(s.name, r) for r in got]
    text = table(rows)
    print(text)
    if not a.quick:
        out = BENCH / "RESULTS.md"
        doc = out.read_text()
        begin, end = "<!-- bench:table -->\n", "\n<!-- /bench:table -->"
        i, j = doc.index(begin) + len(begin), doc.index(end)
        stamp = f"Machine: {machine()}; written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n\n"
        out.write_text(doc[:i] + stamp + text + doc[j:])
        print(f"wrote {out} (the table between its markers; the notes below it are kept)")


if __name__ == "__main__":
    main()
