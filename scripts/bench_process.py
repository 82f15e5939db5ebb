"""What a user waits for: import, ``fftorch --help``, and a sweep of a thousand seeds.

Each measurement is a fresh process, so it includes what a user pays. With ``--baseline DIR``
(a checkout of another version, e.g. ``git worktree add /tmp/old 033b1d9``) the same commands run
for both trees, interleaved ``--repeat`` times, and the table gives medians side by side with the
ratio; never run it while other work shares the cores.

    python scripts/bench_process.py --baseline /tmp/old --seeds 1024 --repeat 3

Rows:
- ``import fftorch``: wall time of ``python -c 'import fftorch'`` and the cumulative time
  ``python -X importtime`` reports for the ``fftorch`` package;
- ``import fftorch + solve``: ``python -c 'import fftorch; fftorch.solve'`` (what a script that
  uses the library pays, whether or not the package loads lazily);
- ``fftorch --help``: the command's answer time;
- ``sweep``: ``fftorch sweep MESH --graphs G --runs lbfgs:random --seeds N`` into a fresh folder,
  whole process, with the seeds per second it gives.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _env(tree: Path, cache: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(tree)
    env["FFTORCH_CACHE"] = str(cache)
    return env


def _timed(cmd: list[str], env: dict, cwd: Path) -> tuple[float, str]:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-400:]}")
    return dt, proc.stderr


def _importtime(stderr: str) -> float:
    """Cumulative microseconds of the top-level ``fftorch`` import in ``-X importtime`` output."""
    for line in stderr.splitlines():
        m = re.match(r"import time:\s+\d+ \|\s+(\d+) \|\s*fftorch$", line)
        if m:
            return int(m.group(1)) / 1e6
    return float("nan")


def measure(tree: Path, args, work: Path) -> dict:
    cache = work / "cache"
    env = _env(tree, cache)
    py = sys.executable
    mesh = args.mesh if os.path.exists(args.mesh) else args.mesh  # a shipped name resolves in each tree
    out = {}
    t, err = _timed([py, "-X", "importtime", "-c", "import fftorch"], env, work)
    out["import fftorch (-X importtime, s)"] = _importtime(err)
    out["import fftorch (process, s)"] = _timed([py, "-c", "import fftorch"], env, work)[0]
    out["import fftorch + solve (process, s)"] = _timed([py, "-c", "import fftorch; fftorch.solve"], env, work)[0]
    out["fftorch --help (s)"] = _timed([py, "-m", "fftorch", "--help"], env, work)[0]
    folder = work / "sweep"
    shutil.rmtree(folder, ignore_errors=True)
    cmd = [py, "-m", "fftorch", "sweep", mesh, "--graphs", args.graph, "--runs", "lbfgs:random", "--seeds", str(args.seeds), "--quiet", "--out", str(folder)]
    t = _timed(cmd, env, work)[0]
    out["sweep (process, s)"] = t
    out["sweep seeds/s"] = args.seeds / t
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--baseline", type=Path, default=None, help="another checkout to measure side by side")
    p.add_argument("--mesh", default="rocker_coarse", help="mesh file or shipped name (default rocker_coarse)")
    p.add_argument("--graph", default="primal", choices=("primal", "dual"))
    p.add_argument("--seeds", type=int, default=1024)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args(argv)
    trees = {"this tree": ROOT} | ({"baseline": args.baseline.resolve()} if args.baseline else {})
    runs = {name: [] for name in trees}
    with tempfile.TemporaryDirectory() as tmp:
        for name, tree in trees.items():  # warm-up: build native libraries, fill OS caches
            work = Path(tmp) / name.replace(" ", "_")
            work.mkdir()
            measure(tree, argparse.Namespace(**{**vars(args), "seeds": 8}), work)
        for _ in range(args.repeat):
            for name, tree in trees.items():
                runs[name].append(measure(tree, args, Path(tmp) / name.replace(" ", "_")))
    keys = list(next(iter(runs.values()))[0])
    med = {name: {k: statistics.median(r[k] for r in rs) for k in keys} for name, rs in runs.items()}
    print(f"mesh {args.mesh}, graph {args.graph}, {args.seeds} seeds, medians of {args.repeat} interleaved runs")
    head = "| measure | " + " | ".join(trees) + (" | this / baseline |" if args.baseline else " |")
    print(head)
    print("|" + "---|" * (len(trees) + 1 + bool(args.baseline)))
    for k in keys:
        cells = [f"{med[n][k]:.3f}" for n in trees]
        ratio = f" | {med['this tree'][k] / med['baseline'][k]:.2f}" if args.baseline else ""
        print(f"| {k} | " + " | ".join(cells) + ratio + " |")


if __name__ == "__main__":
    main()
