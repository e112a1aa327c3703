"""The dataset probes under a folder (``clarify data probe``'s ``probe.json``): one row per probed file,
the regime figures of docs/datasets.md."""

from __future__ import annotations

import json
from pathlib import Path

from clarify.report.tables import Table

PROBE_ROWS = ("true", "zero", "bc", "mr")


def _score(probe: dict, row: str) -> str:
    entry = probe.get("rows", {}).get(row)
    if entry is None:
        return "–"
    spread = f" ± {entry['std']:.1f}" if len(entry["scores"]) > 1 else ""
    return f"{entry['mean']:.1f}{spread} ({len(entry['scores'])})"


def probe_table(root: Path, skip: tuple[Path, ...] = ()) -> Table | None:
    """One row per ``probe.json`` under ``root`` (none: no table)."""
    files = sorted(p for p in root.rglob("probe.json") if not any(p.is_relative_to(s) for s in skip))
    rows, csv_rows = [], []
    for path in files:
        probe = json.loads(path.read_text())
        success = probe.get("episode_success_rate")
        ratio, paper = probe.get("mr_ratio"), probe.get("paper_mr_ratio")
        regime = probe.get("regime")
        row = [
            str(path.parent.relative_to(root)) if path.parent != root else ".",
            probe["task"], str(probe.get("source")), f"{probe.get('quality'):g}", str(probe.get("episodes")),
            "–" if success is None else f"{100 * success:.1f}",
            *(_score(probe, r) for r in PROBE_ROWS),
            "–" if ratio is None else f"{ratio:.2f}" + ("" if paper is None else f" ({paper:.3f})"),
            "–" if "headroom" not in probe else f"{probe['headroom']:.1f}",
            "–" if regime is None else "no" if not regime else "yes" if ratio is not None else "yes (mr not run)",
        ]
        rows.append(row)
        for name in PROBE_ROWS:  # the long CSV layout of every table: one value per line
            entry = probe.get("rows", {}).get(name)
            if entry is not None:
                csv_rows.append({"table": "probes", "block": row[0], "row": name, "column": probe.get("metric"),
                                 "mean": entry["mean"], "std": entry["std"], "seeds_finished": len(entry["scores"]),
                                 "status": "finished"})
        for name, value, reference in (("mr_ratio", ratio, paper), ("headroom", probe.get("headroom"), None)):
            if value is not None:
                csv_rows.append({"table": "probes", "block": row[0], "row": name, "column": "value", "mean": value,
                                 "paper_mean": reference, "status": "finished"})
    if not rows:
        return None
    header = ["Probe", "Task", "Source", "Quality", "Episodes", "Success %", "True (iql-gt)", "Zero (iql-zero)",
              "BC", "MR (task budget, ε 0.5)", "MR / true (paper)", "Headroom", "Regime"]
    notes = ["Each row is one `clarify data probe` folder: mean (± std over seeds) and (seeds) of each training's "
             "last-5 evaluation mean; headroom = true − max(zero, bc); regime: docs/datasets.md (issue 18)."]
    return Table("probes", "Dataset probes: does the reward matter?", header, rows, csv_rows, notes)
