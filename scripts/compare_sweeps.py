#!/usr/bin/env python
"""Compare the rows of two sweep folders (``runs.csv``), every column but ``seconds``, exactly.

A regression check between two versions of the package: run the same sweep (or ``fftorch
reproduce``) with each, then compare the folders. Energies are compared as written (``repr`` of
the float64: bit for bit). Prints the number of rows on each side, the rows only one side has,
and up to ``--show`` rows that differ with their differing cells; exits 1 when anything differs.

Usage: python scripts/compare_sweeps.py OLD_DIR NEW_DIR [--show K]
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

KEY = ("mesh", "graph", "method", "init", "seed")
IGNORED = ("seconds",)


def read(folder: Path) -> dict:
    path = folder / "runs.csv"
    if not path.is_file():
        raise SystemExit(f"error: {path}: no such file")
    with open(path, newline="", encoding="utf-8") as fh:
        return {tuple(r[k] for k in KEY): {k: v for k, v in r.items() if k not in IGNORED} for r in csv.DictReader(fh)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--show", type=int, default=5, help="differing rows to print (default 5)")
    args = parser.parse_args(argv)
    a, b = read(args.old), read(args.new)
    only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
    differ = [k for k in a if k in b and a[k] != b[k]]
    print(f"{args.old}: {len(a)} rows; {args.new}: {len(b)} rows; only in the first: {len(only_a)}; only in the second: {len(only_b)}")
    print(f"rows in both that differ (all columns but {', '.join(IGNORED)}): {len(differ)}")
    for k in differ[: args.show]:
        print("  ", k, {c: (a[k][c], b[k].get(c)) for c in a[k] if a[k][c] != b[k].get(c)})
    return 1 if (only_a or only_b or differ) else 0


if __name__ == "__main__":
    sys.exit(main())
