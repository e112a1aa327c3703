"""Copy a sweep's small files (what `clarify report` reads) into a folder that is committed under results/.

    python benchmarks/collect_results.py SWEEP_DIR results/NAME

Copies ``sweep.json``, ``cells.jsonl`` (``probe.json`` for a probe folder; also those of every sweep in a
subfolder) and, for every finished
run (a ``summary.json`` beside its ``config.json``), ``config.json``, ``summary.json``,
``metrics.jsonl`` and ``labels.npz``; never checkpoints, datasets or figures. Run it again as more
cells finish: files are overwritten.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

SWEEP_FILES = ("sweep.json", "cells.jsonl", "probe.json")
RUN_FILES = ("config.json", "summary.json", "metrics.jsonl", "labels.npz")


def collect(sweep: Path, dest: Path) -> int:
    copied = 0
    dest.mkdir(parents=True, exist_ok=True)
    for name in SWEEP_FILES:  # the sweep's own, and those of sweeps (or probes) in its subfolders
        for found in sorted(sweep.rglob(name)):
            if "checkpoints" not in found.parts:
                target = dest / found.relative_to(sweep)
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(found, target)
    for summary in sorted(sweep.rglob("summary.json")):
        run = summary.parent
        if "checkpoints" in run.parts or not (run / "config.json").is_file():
            continue
        target = dest / run.relative_to(sweep)
        target.mkdir(parents=True, exist_ok=True)
        for name in RUN_FILES:
            if (run / name).is_file():
                shutil.copy2(run / name, target / name)
        copied += 1
    return copied


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweep", type=Path, help="the sweep directory (clarify sweep --out)")
    parser.add_argument("dest", type=Path, help="where the small files go (e.g. results/NAME)")
    args = parser.parse_args()
    print(f"{collect(args.sweep, args.dest)} finished run(s) copied to {args.dest}")


if __name__ == "__main__":
    main()
