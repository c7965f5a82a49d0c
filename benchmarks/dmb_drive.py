"""The README's Dynamic Map Benchmark table in one command: a simulated street drive written
in the benchmark's layout, every method's cleaned cloud exported beside its gt_cloud.pcd,
and SA / DA / AA / HA by the benchmark's point rule (0.05 m) under both objectives.

It runs the two commands a user would run (printed to stderr as they start)::

    dynmap simulate --scene street --scans 70 --seed 11 --format dmb --out OUT/drive
    dynmap compare --data OUT/drive --out OUT/compare --export dmb \\
        --methods dynmap,all-static,em,fused,octomap,dufomap --threads 1

and prints one markdown table (stdout) from ``OUT/compare/metrics.json``: the moving
objective scored against ``gt_cloud.pcd`` (what the benchmark scores), the movable one
against the scans' ``labels/``. The drive's scans carry the benchmark's label in their
intensity field, so compare picks the model without intensity (``light`` → ``light-noint``
where installed, or ``--model-without-intensity``); the model used and any notice go to
stderr. The seed is one the shipped model never saw (its training and validation drives use
seeds 0–3, the demo 7).

    python benchmarks/dmb_drive.py --out dmb-drive [--scans 70] [--seed 11] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

#: the methods of the table, in its order
METHODS = ("dynmap", "all-static", "em", "fused", "octomap", "dufomap")
OBJECTIVES = ("movable", "moving")
FIGURES = ("SA", "DA", "AA", "HA")


def dynmap(*args: object) -> None:
    """Run ``dynmap ARGS`` with this interpreter (its output to stderr); fail on an error."""
    cmd = [sys.executable, "-m", "dynmap", *map(str, args)]
    print("$ dynmap " + " ".join(map(str, args)), file=sys.stderr, flush=True)
    done = subprocess.run(cmd, stdout=sys.stderr, stderr=sys.stderr)
    if done.returncode != 0:
        raise SystemExit(f"dynmap {args[0]} failed (exit code {done.returncode})")


def table(metrics: dict) -> str:
    """The markdown table of ``metrics.json``: one row per method, the point rule's
    SA / DA / AA / HA under the movable, then the moving objective."""
    from dynmap.pipeline.mapping.methods import method_label

    head = ["method"] + [f"{obj}: {f}" if i == 0 else f
                         for obj in OBJECTIVES for i, f in enumerate(FIGURES)]
    lines = ["| " + " | ".join(head) + " |",
             "| --- |" + " ---: |" * (len(head) - 1)]
    for key in METHODS:
        objectives = metrics["methods"][key]["objectives"]
        cells = []
        for obj in OBJECTIVES:
            rule = objectives[obj]["point_rule"]
            cells += ["–" if rule[f] is None else f"{rule[f]:.1f}" for f in FIGURES]
        lines.append(f"| {method_label(key)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True,
                    help="work folder: OUT/drive (the sequence), OUT/compare (the run)")
    ap.add_argument("--scans", type=int, default=70)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--threads", type=int, default=1, help="inference threads")
    ap.add_argument("--model", default="light")
    ap.add_argument("--model-without-intensity", default=None,
                    help="checkpoint for the scans without intensity (default: the shipped "
                         "counterpart of --model)")
    ap.add_argument("--reuse-drive", action="store_true",
                    help="keep OUT/drive if it holds a simulated drive (same seed and scans "
                         "give the same bytes); the exported outputs in it are replaced")
    args = ap.parse_args(argv)
    drive, run = args.out / "drive", args.out / "compare"
    start = time.perf_counter()
    if not (args.reuse_drive and (drive / "gt_cloud.pcd").exists()):
        dynmap("simulate", "--scene", "street", "--scans", args.scans, "--seed", args.seed,
               "--format", "dmb", "--out", drive, "--overwrite")
    for old in drive.glob("dynmap*_output.pcd"):  # an earlier run's exports
        old.unlink()
    if run.exists():
        shutil.rmtree(run)
    extra = ([] if args.model_without_intensity is None else
             ["--model-without-intensity", args.model_without_intensity])
    dynmap("compare", "--data", drive, "--out", run, "--export", "dmb", "--methods",
           ",".join(METHODS), "--model", args.model, *extra, "--threads", args.threads,
           "--no-progress")
    metrics = json.loads((run / "metrics.json").read_text())
    print(f"model: {metrics.get('model')}; scans: {args.scans}, seed {args.seed}; "
          f"{time.perf_counter() - start:.0f} s", file=sys.stderr)
    for note in metrics.get("notices", []):
        print(f"notice: {note}", file=sys.stderr)
    print(table(metrics))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
