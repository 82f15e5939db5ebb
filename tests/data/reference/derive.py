"""Derive this folder's files from the output folders of the commands in README.md.

    python tests/data/reference/derive.py /tmp/golden_sweep_native /tmp/golden_sweep_torch /tmp/golden_repro

Each CSV is ``runs.csv`` minus its last field (``seconds``), line by line, nothing re-parsed;
the JSON keeps the machine-independent content of the reproduce folder (README.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BASE = "033b1d9"
ABOUT = (
    f"Regression reference: `fftorch reproduce --seeds 8` at commit {BASE} (before the restructuring) with "
    "boundary_rule.patch applied; see README.md in this folder. Timings, versions, paths and the report's header line are left out."
)


def _strip_seconds(src: Path, dst: Path) -> None:
    lines = src.read_text().splitlines()
    assert lines[0].endswith(",seconds"), src
    dst.write_text("".join(line.rsplit(",", 1)[0] + "\n" for line in lines))


def main(native: str, torch_path: str, repro: str) -> None:
    _strip_seconds(Path(native) / "runs.csv", HERE / "sweep_native.csv")
    _strip_seconds(Path(torch_path) / "runs.csv", HERE / "sweep_torch.csv")
    repro = Path(repro)
    _strip_seconds(repro / "runs.csv", HERE / "reproduce_seeds8_runs.csv")
    summary = json.loads((repro / "summary.json").read_text())
    config = json.loads((repro / "config.json").read_text())
    report = (repro / "report.md").read_text().splitlines()
    start = report.index("| observation | criterion | held | measured |")
    end = report.index("", start)
    out = {
        "about": ABOUT,
        "commit": BASE,
        "command": f"fftorch reproduce --seeds 8 --out {repro}",
        "config_identity": config["identity"],
        "n_rows": sum(1 for _ in (repro / "runs.csv").open()) - 1,
        "n_boot": summary["n_boot"],
        "groups": [{k: v for k, v in g.items() if k != "seconds_total"} for g in summary["groups"]],
        "comparisons": summary["comparisons"],
        "observations": summary["observations"],
        "report_observations_table": report[start:end],
        "summary_md": (repro / "summary.md").read_text(),
    }
    (HERE / "reproduce_seeds8.json").write_text(json.dumps(out, indent=1, ensure_ascii=True, allow_nan=False) + "\n")


if __name__ == "__main__":
    main(*sys.argv[1:4])
