"""Benchmark of the L-BFGS paths: seeds per second, whole-process comparison, profile, chunk sizes.

    python scripts/bench_lbfgs.py [--section paths,schedules,throughput,process,profile,chunks,evals,native,agreement,sources,heap] [--device cpu]

Meshes: ../shared/meshes/rocker_arm_profile.obj (2,810 vertices / 5,184 triangles) and its
midpoint subdivisions once (11k / 21k) and twice (44k / 83k): about 2k, 10k and 50k nodes per
graph. All runs use the default LBFGSOptions (history 10, strong Wolfe, max_iter 2000) from the
same random starts (seeds 0..B-1), float64.

Sections:
  paths       the three CPU paths of a user's sweep on the same seeds 0..B-1, B in --batches: the
              torch path as `solve(..., backend="torch")` runs it (fftorch.solvers.lbfgs.lbfgs_field:
              the per-node objective, the default working set, the compact schedule), the native C
              backend (`backend="native"`, all threads), and SciPy L-BFGS-B seed by seed (measured
              on --baseline-seeds seeds; its seeds/s does not depend on B), with mean iterations and
              us per seed-iteration; the rule of issue 13 is torch path >= 3x SciPy, and native is
              kept only while it is >= 2x the torch path.
  schedules   the torch path's two schedules (`schedule="compact"`, the CPU's default, and
              `"masked"`, a GPU's) on the same seeds, B in --batches, --repeat alternating runs
              each: us per seed-iteration and whether the results are bitwise the same.
  throughput  seeds/s of the batched per-seed L-BFGS for B in --batches, against torch.optim.LBFGS
              and SciPy L-BFGS-B run seed by seed (measured on --baseline-seeds seeds; a seed-by-seed
              method's seeds/s does not depend on B). Combinations with B * free nodes above
              --max-work are skipped (they take minutes on 2 cores) and say so.
  process     whole processes (imports, mesh load, solve, write): `fftorch solve --batch B
              --backend torch` (the batched torch path; section native has the C backend) against
              `scripts/scipy_baseline.py --seeds B` on the 2k-node mesh, side by side.
  profile     where the time goes (objective, direction (pair update and compact direction), line search, the rest), time per
              iteration, and peak memory against the history size B*m*n*2*8 bytes (subprocess RSS).
  chunks      the torch path's seeds/s against the history kept in flight (--history-mib, MiB of
              S and Y; the seeds in flight follow from it), B = the largest of --batches, best of
              --repeat interleaved runs: how CACHE_BYTES, the default working set, was chosen.
  evals       cost of one objective evaluation per seed: batched torch against the NumPy baseline.
  native      the native C backend (fftorch.solvers.native) in one run: whole processes side by side
              (scripts/scipy_baseline.py; `fftorch solve --backend native --batch B`; a python
              process that imports fftorch, loads the mesh, builds the graph and solves
              --process-batches seeds with backend native, and the same with backend torch),
              where the python processes spend their time, then native seeds/s for B in
              --batches and microseconds per seed-iteration, on the 2k-node mesh.
              --wait-idle S waits up to S seconds for an idle CPU before each timed measurement
              (the machine may be shared); the library is built first (the build time is shown,
              measured in a fresh process with an empty cache).
  agreement   native against torch backend on --agreement-seeds seeds per mesh (duck, rocker) and
              graph, full default runs from the same starts: how many end in the same topology
              (singularity count and twists), with the same energy, and the iteration counts.
  sources     the native solver built from this lbfgs.c against --baseline-source FILE (another
              version, e.g. `git show REV:fftorch/solvers/native/lbfgs.c > old.c`), in separate
              processes on the same starts, best of 3. Each process sets
              fftorch.solvers.native.library.SOURCE to its copy and calls library.build(). The
              loader refuses a library whose ABI version is not this one's (2: lbfgs.c with
              ff_status_codes), so a baseline source older than ABI 2 (FF_ABI_VERSION 1, e.g. every
              fftorch/_native/lbfgs.c) cannot be timed: the section says so and stops.
  heap        the torch path with the C heap kept during a solve (fftorch._heap, the default) and
              with glibc's own settings (FFTORCH_KEEP_HEAP=0), in fresh processes, --repeat
              alternating runs each (best): solving time, minor page faults during the solve and
              peak RSS, for L-BFGS at the largest of --batches on both graphs, and the other
              optimisers of the torch path on 64 seeds (Adam and smoothing 300 steps, Newton 8
              iterations, gd and torch.optim.LBFGS seed by seed in full), with whether the fields
              are bitwise the same.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

import fftorch
from fftorch.mesh import subdivide
from fftorch.solvers import lbfgs as lbfgs_module
from fftorch.solvers import native as _native
from fftorch.solvers.lbfgs import auto_chunk_size
from fftorch.solvers.native import library
from fftorch.solvers.objective import field_objective
from fftorch.solvers.torch_lbfgs import torch_lbfgs

HERE = Path(__file__).resolve().parent
SHARED = HERE.parent.parent / "shared" / "meshes"
sys.path.insert(0, str(HERE))
from scipy_baseline import run_scipy  # noqa: E402


def meshes(levels):
    base = fftorch.load_mesh(SHARED / "rocker_arm_profile.obj")
    return {lv: (base if lv == 0 else subdivide(base, lv)) for lv in levels}


def problem(mesh, kind, b, device="cpu"):
    g = fftorch.build_graph(mesh, kind, device=device)
    objective, _ = field_objective(g)
    x0 = fftorch.initial_field(g, "random", range(b))[:, g.free_index]
    return g, objective, x0


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def median_time(fn, repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t, _ = timed(fn)
        times.append(t)
    return sorted(times)[len(times) // 2]


def section_paths(args):
    from fftorch.solvers.lbfgs import lbfgs_field

    why = _native_unavailable()
    print("\n## The CPU paths side by side (solve only, float64, default options, same seeds)\n")
    print(f"{torch.get_num_threads()} threads; native: {why or 'built'}\n")
    print("| mesh nodes | graph | free | B | torch path s | torch seeds/s | us per seed-it | native s | native seeds/s | us per seed-it | SciPy seeds/s | us per seed-it | torch / SciPy | native / torch |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for lv, mesh in meshes(args.levels).items():
        for kind in ("primal", "dual"):
            g, _, xb = problem(mesh, kind, args.baseline_seeds, args.device)
            t_sp, sp = timed(lambda: run_scipy(g, xb.cpu().numpy()))
            sp_rate = args.baseline_seeds / t_sp
            sp_it = float(sp[2].sum())  # (x, fun, nit, nfev)
            for b in args.batches:
                _, _, x0 = problem(mesh, kind, b, args.device)
                lbfgs_field(g, x0[:2], fftorch.LBFGSOptions(max_iter=3))  # warm
                t, res = timed(lambda: lbfgs_field(g, x0))
                its = int(res.nit.sum())
                cells = [f"{t:.2f}", f"{b / t:.2f}", f"{1e6 * t / its:.0f}"]
                if not why:
                    _native.lbfgs_field(g, x0[:2])
                    tn, rn = timed(lambda: _native.lbfgs_field(g, x0))
                    cells += [f"{tn:.2f}", f"{b / tn:.1f}", f"{1e6 * tn / int(rn.nit.sum()):.0f}"]
                else:
                    cells += ["", "", ""]
                sp_cell = f"{1e6 * t_sp / sp_it:.0f}"
                ratio_n = f"{t / tn:.1f}" if not why else ""
                print(f"| {g.n_nodes} | {kind} | {g.n_free} | {b} | {' | '.join(cells)} | {sp_rate:.2f} | {sp_cell} | {(b / t) / sp_rate:.2f} | {ratio_n} |")
                sys.stdout.flush()


def section_schedules(args):
    from fftorch.solvers.lbfgs import lbfgs_field

    print("\n## The torch path's schedules on the CPU (solve only, float64, default options, same seeds)\n")
    print("| mesh nodes | graph | free | B | compact us per seed-iteration | masked us per seed-iteration | masked / compact | same results |")
    print("|---|---|---|---|---|---|---|---|")
    for lv, mesh in meshes(args.levels).items():
        for kind in ("primal", "dual"):
            for b in args.batches:
                g, _, x0 = problem(mesh, kind, b, args.device)
                lbfgs_field(g, x0[:2], fftorch.LBFGSOptions(max_iter=3))  # warm
                times, results = {}, {}
                for _ in range(args.repeat):
                    for schedule in ("compact", "masked"):
                        t, res = timed(lambda: lbfgs_field(g, x0, schedule=schedule))
                        times.setdefault(schedule, []).append(1e6 * t / int(res.nit.sum()))
                        results[schedule] = res
                same = all(torch.equal(getattr(results["compact"], k), getattr(results["masked"], k)) for k in ("x", "fun", "nit", "nfev", "status"))
                c, m = (f"{min(times[k]):.0f}-{max(times[k]):.0f}" for k in ("compact", "masked"))
                ratio = min(times["masked"]) / min(times["compact"])
                print(f"| {g.n_nodes} | {kind} | {g.n_free} | {b} | {c} | {m} | {ratio:.2f} | {'yes' if same else 'no'} |")
                sys.stdout.flush()


def section_throughput(args):
    print("\n## Seeds per second (solve only, float64, 2 CPU threads)\n")
    print("| mesh nodes | graph | free | B | batched s | batched seeds/s | torch seed-by-seed seeds/s | SciPy seed-by-seed seeds/s | batched / SciPy | batched / torch |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for lv, mesh in meshes(args.levels).items():
        for kind in ("primal", "dual"):
            g, objective, xb = problem(mesh, kind, args.baseline_seeds, args.device)
            t_torch, _ = timed(lambda: torch_lbfgs(objective, xb))
            torch_rate = args.baseline_seeds / t_torch
            x_np = xb.cpu().numpy()
            t_sp, _ = timed(lambda: run_scipy(g, x_np))
            sp_rate = args.baseline_seeds / t_sp
            for b in args.batches:
                if b * g.n_free > args.max_work:
                    print(f"| {g.n_nodes} | {kind} | {g.n_free} | {b} | skipped (B x free > {args.max_work:.0e}) | | {torch_rate:.2f} | {sp_rate:.2f} | | |")
                    continue
                _, objective, x0 = problem(mesh, kind, b, args.device)
                t, res = timed(lambda: fftorch.lbfgs(objective, x0))
                rate = b / t
                print(f"| {g.n_nodes} | {kind} | {g.n_free} | {b} | {t:.2f} | {rate:.2f} | {torch_rate:.2f} | {sp_rate:.2f} | {rate / sp_rate:.2f} | {rate / torch_rate:.2f} |")
            sys.stdout.flush()


def section_process(args):
    print("\n## Whole process, side by side (2k-node mesh, seeds 0..B-1)\n")
    mesh = SHARED / "rocker_arm_profile.obj"
    print("| graph | B | `fftorch solve --backend torch` s | SciPy script s | ratio (SciPy / fftorch) |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("primal", "dual"):
            for b in args.process_batches:
                out = os.path.join(tmp, "r.npz")
                cmd_ff = [sys.executable, "-m", "fftorch", "solve", str(mesh), "--graph", kind, "--batch", str(b), "--backend", "torch", "--out", out, "--quiet"]
                cmd_sp = [sys.executable, str(HERE / "scipy_baseline.py"), str(mesh), "--graph", kind, "--seeds", str(b)]
                t_ff, _ = timed(lambda: subprocess.run(cmd_ff, check=True, capture_output=True))
                t_sp, _ = timed(lambda: subprocess.run(cmd_sp, check=True, capture_output=True))
                print(f"| {kind} | {b} | {t_ff:.2f} | {t_sp:.2f} | {t_sp / t_ff:.2f} |")
                sys.stdout.flush()


PROFILE_CHILD = """
import sys, threading, time, torch, fftorch
from fftorch.solvers.objective import field_objective
def rss():
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) for l in fh if l.startswith("VmRSS"))  # KiB
kind, b = {kind!r}, {b}
g = fftorch.build_graph(fftorch.load_mesh({mesh!r}), kind)
objective, _ = field_objective(g)
x0 = fftorch.initial_field(g, "random", range(b))[:, g.free_index]
fftorch.lbfgs(objective, x0[:1], fftorch.LBFGSOptions(max_iter=2))  # warm the allocator
before, peak, done = rss(), [0], []
def watch():
    while not done:
        peak[0] = max(peak[0], rss())
        time.sleep(0.01)
th = threading.Thread(target=watch)
th.start()
fftorch.lbfgs(objective, x0, chunk_size={chunk})
done.append(1)
th.join()
print(before, peak[0], g.n_free)
"""


def section_profile(args):
    print("\n## Where the time goes (2k-node mesh, B = 256, all seeds in flight and cache-sized)\n")
    mesh = fftorch.load_mesh(SHARED / "rocker_arm_profile.obj")
    print("| graph | seeds in flight | total s | iterations (working-set steps) | ms per step | objective | direction | line search (excl. objective) | rest |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        g, objective, x0 = problem(mesh, kind, 256)
        for chunk in (None, "auto"):
            calls = {"steps": 0}
            orig = lbfgs_module._Run._iterate

            def counting(self, _orig=orig):
                calls["steps"] += 1
                return _orig(self)

            lbfgs_module._Run._iterate = counting
            prof = cProfile.Profile()
            t = time.perf_counter()
            prof.enable()
            fftorch.lbfgs(objective, x0, chunk_size=chunk)
            prof.disable()
            total = time.perf_counter() - t
            lbfgs_module._Run._iterate = orig
            st = pstats.Stats(prof)
            cum = {}
            for (file, _, name), (_, _, _, ct, _) in st.stats.items():
                if file.endswith("objective.py") and name == "objective":
                    cum["objective"] = cum.get("objective", 0) + ct
                if name == "_direction":
                    cum["two_loop"] = ct
                if file.endswith("line_search.py") and name == "strong_wolfe":
                    cum["line_search"] = ct
            ls_objective = sum(ct for (file, _, name), (_, _, _, ct, _) in st.stats.items() if name == "_evaluate_rows")
            ls = cum["line_search"] - ls_objective
            rest = total - cum["objective"] - cum["two_loop"] - ls
            flight = 256 if chunk is None else auto_chunk_size(g.n_free, 10, 8, torch.device("cpu"))
            print(
                f"| {kind} | {flight} | {total:.2f} | {calls['steps']} | {1e3 * total / calls['steps']:.2f} | "
                f"{cum['objective']:.2f} s ({100 * cum['objective'] / total:.0f}%) | {cum['two_loop']:.2f} s ({100 * cum['two_loop'] / total:.0f}%) | "
                f"{ls:.2f} s ({100 * ls / total:.0f}%) | {rest:.2f} s ({100 * rest / total:.0f}%) |"
            )
    print("\n| graph | B | seeds in flight | history of the seeds in flight (W*m*n*2*8) | peak RSS increase during the run |")
    print("|---|---|---|---|---|")
    for kind in ("primal", "dual"):
        for b, chunk in ((64, None), (256, None), (256, '"auto"')):
            code = PROFILE_CHILD.format(kind=kind, b=b, chunk=chunk, mesh=str(SHARED / "rocker_arm_profile.obj"))
            out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.split()
            before, peak, n_free = (int(v) for v in out[-3:])
            flight = b if chunk is None else min(b, auto_chunk_size(n_free, 10, 8, torch.device("cpu")))
            hist = flight * 10 * n_free * 2 * 8
            print(f"| {kind} | {b} | {flight} | {hist / 2**20:.1f} MiB | {(peak - before) / 1024:.1f} MiB |")


def section_evals(args):
    print("\n## One objective evaluation (energy + gradient of the free angles), 2k-node mesh\n")
    print("| graph | seeds per call | torch us per seed | NumPy (SciPy baseline) us per seed | NumPy / torch |")
    print("|---|---|---|---|---|")
    from scipy_baseline import numpy_objective

    mesh = fftorch.load_mesh(SHARED / "rocker_arm_profile.obj")
    for kind in ("primal", "dual"):
        g, objective, x0 = problem(mesh, kind, 256)
        fg = numpy_objective(g)
        x_np = x0[0].numpy()
        us_np = 1e6 * median_time(lambda: fg(x_np), 101)
        for w in (1, 16, 44, 256):
            x = x0[:w]
            us = 1e6 * median_time(lambda: objective(x), 31) / w
            print(f"| {kind} | {w} | {us:.1f} | {us_np:.1f} | {us_np / us:.1f} |")


def section_chunks(args):
    """The torch path's working set: seeds in flight sized by their history, interleaved repeats."""
    from fftorch.solvers.lbfgs import CACHE_BYTES, lbfgs_field

    b = max(args.batches)
    sizes = [int(v) for v in args.history_mib.split(",")]
    print(f"\n## Seeds in flight: the torch path (lbfgs_field, compact schedule), rocker profile, B = {b}, float64, default options\n")
    print(f"{torch.get_num_threads()} threads; the default keeps {CACHE_BYTES / 2**20:.0f} MiB of history in flight; best of {args.repeat} interleaved runs\n")
    print("| graph | free | history in flight MiB | seeds in flight | s | seeds/s | us per seed-iteration |")
    print("|---|---|---|---|---|---|---|")
    mesh = fftorch.load_mesh(SHARED / "rocker_arm_profile.obj")
    for kind in ("primal", "dual"):
        g, _, x0 = problem(mesh, kind, b, args.device)
        lbfgs_field(g, x0[:2], fftorch.LBFGSOptions(max_iter=3))  # warm
        per_seed = 2 * fftorch.LBFGSOptions().history_size * g.n_free * 8  # S and Y, float64, the default history
        chunks = {mib: max(1, mib * 2**20 // per_seed) for mib in sizes}
        best = {}
        for _ in range(args.repeat):
            for mib, chunk in chunks.items():
                t, res = timed(lambda: lbfgs_field(g, x0, chunk_size=chunk))
                if mib not in best or t < best[mib][0]:
                    best[mib] = (t, int(res.nit.sum()))
        for mib, chunk in chunks.items():
            t, its = best[mib]
            print(f"| {kind} | {g.n_free} | {mib} | {chunk} | {t:.2f} | {b / t:.2f} | {1e6 * t / its:.0f} |")
            sys.stdout.flush()


NATIVE_CHILD = """
import time
t0 = time.perf_counter()
import fftorch
import torch  # fftorch loads its modules lazily: the import phase still includes torch, as it always did
t1 = time.perf_counter()
mesh = fftorch.load_mesh({mesh!r})
g = fftorch.build_graph(mesh, {kind!r})
t2 = time.perf_counter()
r = fftorch.solve(g, "lbfgs", "random", range({b}), backend={backend!r})
t3 = time.perf_counter()
print("PHASES", t1 - t0, t2 - t1, t3 - t2, int(r.iterations.sum()), float(r.energy.mean()), " ".join(sorted(set(r.status))), flush=True)
"""


def _busy_fraction(dt: float = 0.25) -> float:
    """Share of the CPUs busy over ``dt`` seconds (/proc/stat; 0 where it cannot be read)."""
    try:
        def snap():
            with open("/proc/stat") as fh:
                v = [int(x) for x in fh.readline().split()[1:]]
            return sum(v), v[3] + v[4]

        t0, i0 = snap()
        time.sleep(dt)
        t1, i1 = snap()
        return 1.0 - (i1 - i0) / max(t1 - t0, 1)
    except OSError:
        return 0.0


def _wait_idle(seconds: float, threshold: float = 0.1) -> str:
    """Wait until the CPUs are idle (another process would skew the timing); returns a note."""
    if seconds <= 0:
        return ""
    t = time.monotonic()
    while time.monotonic() - t < seconds:
        if _busy_fraction() < threshold:
            return ""
    return " (CPU busy)"


def _native_unavailable() -> str:
    """``""`` when the native library is loaded (built now if need be), else why not, in one line."""
    try:
        _native.ensure_built()
    except RuntimeError as exc:
        return str(exc)
    return ""


BUILD_CHILD = """
import time
from fftorch.solvers import native as n
t = time.perf_counter()
try:
    n.ensure_built()
    ok, why = True, ""
except RuntimeError as exc:
    ok, why = False, str(exc)
print(ok, time.perf_counter() - t, why)
"""


HEAP_CHILD = """
import hashlib, resource, sys, time, fftorch
g = fftorch.build_graph(fftorch.load_mesh({mesh!r}), {kind!r})
usage = lambda: resource.getrusage(resource.RUSAGE_SELF)
before = usage().ru_minflt
t = time.perf_counter()
r = fftorch.solve(g, {method!r}, "random", range({b}), backend={backend!r}, **{params!r})
t = time.perf_counter() - t
print("HEAP", t, usage().ru_minflt - before, usage().ru_maxrss, hashlib.sha256(r.theta.numpy().tobytes()).hexdigest())
"""


def section_heap(args):
    from fftorch._heap import heap_tuning

    print("\n## The C heap kept during a solve (fftorch._heap) against glibc's own settings, torch path, 2k-node mesh\n")
    why = heap_tuning()
    print(f"kept heap: {'active' if why is None else 'inactive here: ' + why}; best of {args.repeat} alternating runs, fresh processes\n")
    mesh = str(SHARED / "rocker_arm_profile.obj")
    runs = [("lbfgs", max(args.batches), {})]
    runs += [("gd", 64, {}), ("adam", 64, dict(iters=300)), ("smooth", 64, dict(iters=300)), ("newton", 64, dict(max_iter=8)), ("torch-lbfgs-seedwise", 64, {})]
    print("| graph | method | B | glibc s | kept s | glibc / kept | glibc minor faults | kept minor faults | glibc peak RSS MiB | kept peak RSS MiB | same bits |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    base = {k: v for k, v in os.environ.items() if k != "FFTORCH_KEEP_HEAP"}
    for kind in ("primal", "dual"):
        for method, b, params in runs:
            backend = "auto" if method.startswith("torch-") else "torch"
            code = HEAP_CHILD.format(mesh=mesh, kind=kind, method=method, b=b, backend=backend, params=params)
            best = {}
            for _ in range(args.repeat):
                for name, env in (("glibc", {**base, "FFTORCH_KEEP_HEAP": "0"}), ("kept", base)):
                    out = subprocess.run([sys.executable, "-c", code], env=env, check=True, capture_output=True, text=True).stdout
                    _, t, faults, rss, bits = next(line for line in out.splitlines() if line.startswith("HEAP")).split()
                    row = (float(t), int(faults), int(rss) / 1024, bits)
                    best[name] = min(best.get(name, row), row)
            g, k = best["glibc"], best["kept"]
            print(f"| {kind} | {method} | {b} | {g[0]:.2f} | {k[0]:.2f} | {g[0] / k[0]:.2f} | {g[1]} | {k[1]} | {g[2]:.0f} | {k[2]:.0f} | {'yes' if g[3] == k[3] else 'NO'} |")
            sys.stdout.flush()


def section_native(args):
    print("\n## Native backend (fftorch.solvers.native): whole processes and throughput, 2k-node mesh\n")
    with tempfile.TemporaryDirectory() as tmp:  # build time, in an empty cache
        env = {**os.environ, "FFTORCH_CACHE": tmp}
        out = subprocess.run([sys.executable, "-c", BUILD_CHILD], env=env, capture_output=True, text=True).stdout.split(maxsplit=2)
        print(f"library build at first use: {float(out[1]):.2f} s (cached afterwards in $FFTORCH_CACHE or ~/.cache/fftorch)")
    why = _native_unavailable()
    if why:
        print(f"native backend unavailable: {why}")
        return
    print(f"library: {_native.library_path()}; {torch.get_num_threads()} threads\n")
    mesh = SHARED / "rocker_arm_profile.obj"
    print("| graph | B | process | s | seeds/s | SciPy s / this s | solve part s | iterations |")
    print("|---|---|---|---|---|---|---|---|")
    breakdown = []
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "r.npz")
        for kind in ("primal", "dual"):
            for b in args.process_batches:
                rows = []
                sp_cmd = [sys.executable, str(HERE / "scipy_baseline.py"), str(mesh), "--graph", kind, "--seeds", str(b)]
                cli_cmd = [sys.executable, "-m", "fftorch", "solve", str(mesh), "--graph", kind, "--batch", str(b), "--backend", "native", "--out", out, "--quiet"]
                sp_times, cli_times, notes = [], [], ""
                for _ in range(args.process_repeat):  # interleaved: a slow spell hits both alike
                    notes += _wait_idle(args.wait_idle)
                    t, p = timed(lambda: subprocess.run(sp_cmd, check=True, capture_output=True, text=True))
                    sp_times.append(t)
                    sp_solve = p.stdout.split("solve ")[1].split(" s")[0] if "solve " in p.stdout else ""
                    notes += _wait_idle(args.wait_idle)
                    t, _ = timed(lambda: subprocess.run(cli_cmd, check=True, capture_output=True))
                    cli_times.append(t)
                note = " (CPU busy)" if notes else ""
                t_sp = sorted(sp_times)[len(sp_times) // 2]
                spread = lambda ts: f" (median of {len(ts)}: {', '.join(f'{v:.2f}' for v in ts)})" if len(ts) > 1 else ""
                rows.append(("`scripts/scipy_baseline.py` (L-BFGS-B seed by seed)" + spread(sp_times) + note, t_sp, sp_solve, ""))
                rows.append(("**`fftorch solve --batch %d`** (native; writes the .npz)" % b + spread(cli_times) + note, sorted(cli_times)[len(cli_times) // 2], "", ""))
                for backend, label in (("native", "python: import, load, `solve(backend='native')`"), ("torch", "python: import, load, `solve(backend='torch')`")):
                    note = _wait_idle(args.wait_idle)
                    code = NATIVE_CHILD.format(mesh=str(mesh), kind=kind, b=b, backend=backend)
                    t, p = timed(lambda: subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True))
                    ph = next(line for line in p.stdout.splitlines() if line.startswith("PHASES")).split()
                    imp, load, solve_s, its = float(ph[1]), float(ph[2]), float(ph[3]), int(ph[4])
                    rows.append((label + note, t, f"{solve_s:.2f}", str(its)))
                    breakdown.append((kind, b, label, t, imp, load, solve_s))
                for name, t, solve_s, its in rows:
                    print(f"| {kind} | {b} | {name} | {t:.2f} | {b / t:.1f} | {t_sp / t:.2f} | {solve_s} | {its} |")
                sys.stdout.flush()
    print("\nWhere the python processes spend their time (seconds; `solve` includes the initial fields, the")
    print("L-BFGS runs, energies, singularities and twists of the results; the rest is interpreter start and exit):\n")
    print("| graph | B | process | total | import fftorch (torch) | load mesh + graph | solve | start + exit |")
    print("|---|---|---|---|---|---|---|---|")
    for kind, b, label, t, imp, load, solve_s in breakdown:
        print(f"| {kind} | {b} | {label} | {t:.2f} | {imp:.2f} | {load:.2f} | {solve_s:.2f} | {t - imp - load - solve_s:.2f} |")
    print("\n| graph | free | B | native solve s | seeds/s | us per seed-iteration (wall) | CPU us per seed-iteration | mean iterations |")
    print("|---|---|---|---|---|---|---|---|")
    base = fftorch.load_mesh(mesh)
    threads = torch.get_num_threads()
    for kind in ("primal", "dual"):
        g, _, x0 = problem(base, kind, max(args.batches))
        _native.lbfgs_field(g, x0[:1])  # graph arrays, warm
        for b in args.batches:
            _wait_idle(args.wait_idle)
            t, res = timed(lambda: _native.lbfgs_field(g, x0[:b]))
            its = int(res.nit.sum())
            print(f"| {kind} | {g.n_free} | {b} | {t:.3f} | {b / t:.1f} | {1e6 * t / its:.1f} | {1e6 * t * min(threads, b) / its:.1f} | {its / b:.0f} |")
            sys.stdout.flush()


SOURCE_CHILD = """
import time
from pathlib import Path
import fftorch
from fftorch.solvers import native as _native
from fftorch.solvers.native import library
def _timed(fn):
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t
library.SOURCE = Path({source!r})  # read by library.build(); must be set before the first build
library.build()  # RuntimeError with the reason (no compiler, an ABI version other than library.ABI_VERSION)
mesh = fftorch.load_mesh({mesh!r})
for kind in ("primal", "dual"):
    g = fftorch.build_graph(mesh, kind)
    x0 = fftorch.initial_field(g, "random", range({b}))[:, g.free_index]
    _native.lbfgs_field(g, x0[:2])
    best = min(_timed(lambda: _native.lbfgs_field(g, x0)) for _ in range({repeat}))
    print("TIME", kind, best, flush=True)
"""


def section_sources(args):
    """The native solver built from this lbfgs.c against --baseline-source, side by side.

    Each side runs in its own process, which sets ``fftorch.solvers.native.library.SOURCE`` to its
    copy of the file and calls ``library.build()``. The loader refuses a library whose ABI version
    differs from ``library.ABI_VERSION`` (2), so a baseline source older than ABI 2
    (``FF_ABI_VERSION 1``, every ``fftorch/_native/lbfgs.c``) cannot be compared.
    """
    if not args.baseline_source:
        print("sources: give --baseline-source FILE (e.g. `git show REV:fftorch/solvers/native/lbfgs.c > old.c`)", file=sys.stderr)
        return
    import re
    import shutil

    m = re.search(r"^#define FF_ABI_VERSION (\d+)", Path(args.baseline_source).read_text(errors="replace"), re.M)
    if m is None or int(m.group(1)) != library.ABI_VERSION:
        found = f"ABI {m.group(1)}" if m else "no FF_ABI_VERSION"
        print(f"sources: {args.baseline_source} has {found}; the loader accepts ABI {library.ABI_VERSION} only (older sources are refused)", file=sys.stderr)
        return
    b = max(args.process_batches)
    print(f"\n## Native solver: this lbfgs.c against {args.baseline_source}, {b} seeds, rocker profile, best of 3\n")
    print("| graph | baseline s | this s | this / baseline |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        times = {}
        for label, src in (("baseline", args.baseline_source), ("this", str(library.SOURCE))):
            folder = Path(tmp) / label  # the file includes itself as "lbfgs.c"
            folder.mkdir()
            shutil.copy(src, folder / "lbfgs.c")
            code = SOURCE_CHILD.format(source=str(folder / "lbfgs.c"), mesh=str(SHARED / "rocker_arm_profile.obj"), b=b, repeat=3)
            env = {**os.environ, "FFTORCH_CACHE": str(Path(tmp) / f"cache-{label}")}
            _wait_idle(args.wait_idle)
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
            if proc.returncode:
                print(f"sources: the {label} process failed: {(proc.stderr.strip().splitlines() or ['?'])[-1]}", file=sys.stderr)
                return
            out = proc.stdout
            for line in out.splitlines():
                if line.startswith("TIME"):
                    _, kind, t = line.split()
                    times[label, kind] = float(t)
        for kind in ("primal", "dual"):
            a, c = times["baseline", kind], times["this", kind]
            print(f"| {kind} | {a:.3f} | {c:.3f} | {c / a:.2f} |")


def section_agreement(args):
    """Native against torch backend, full default runs from the same starts: same topology?"""
    why = _native_unavailable()
    if why:
        print(f"native backend unavailable: {why}")
        return
    seeds = args.agreement_seeds
    print(f"\n## Native and torch backends from the same {seeds} random starts, default options, to the end\n")
    print("Same algorithm, different rounding (native: sin/cos per node and difference formulas; torch:")
    print("sin/cos per edge). Seeds whose runs agree on the singularity count and every twist:\n")
    print("| mesh | graph | seeds | same count and twist | same count | energy within 1e-6 (rel.) | energy within 1e-2 (rel.) | mean iterations native / torch | max iteration difference |")
    print("|---|---|---|---|---|---|---|---|---|")
    total = same_total = 0
    for name in ("duck", "rocker_arm_profile"):
        mesh = fftorch.load_mesh(SHARED / f"{name}.obj")
        for kind in ("primal", "dual"):
            g, objective, x0 = problem(mesh, kind, seeds)
            _, to_full = field_objective(g)
            ours = _native.lbfgs_field(g, x0)
            ref = fftorch.lbfgs(objective, x0)
            t_ours, t_ref = to_full(ours.x), to_full(ref.x)
            count = fftorch.singularities(t_ours, g).count == fftorch.singularities(t_ref, g).count
            same = count & (fftorch.twist(t_ours, g) == fftorch.twist(t_ref, g)).all(1)
            rel = (ours.fun - ref.fun).abs() / ref.fun
            total += seeds
            same_total += int(same.sum())
            print(f"| {name} | {kind} | {seeds} | {int(same.sum())} | {int(count.sum())} | {int((rel < 1e-6).sum())} | {int((rel < 1e-2).sum())} | "
                  f"{ours.nit.double().mean():.1f} / {ref.nit.double().mean():.1f} | {int((ours.nit - ref.nit).abs().max())} |")
            sys.stdout.flush()
    print(f"\nIn all: {same_total} of {total} seeds end in the same topology on both backends.")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--section", default="throughput,process,profile,chunks,evals")
    p.add_argument("--device", default="cpu")
    p.add_argument("--levels", default="0,1,2", help="subdivision levels of the rocker profile (0 = as is)")
    p.add_argument("--batches", default="1,16,64,256")
    p.add_argument("--process-batches", default="256")
    p.add_argument("--baseline-seeds", type=int, default=8)
    p.add_argument("--max-work", type=float, default=3e6)
    p.add_argument("--repeat", type=int, default=2, help="schedules and chunks sections: alternating runs of each variant")
    p.add_argument("--history-mib", default="16,32,64,96,128,192", help="chunks section: MiB of history in flight to try")
    p.add_argument("--process-repeat", type=int, default=3, help="native section: runs of the SciPy and command-line processes (medians)")
    p.add_argument("--baseline-source", help="sources section: another lbfgs.c to time against this one")
    p.add_argument("--agreement-seeds", type=int, default=32, help="agreement section: seeds per mesh and graph")
    p.add_argument("--wait-idle", type=float, default=60.0, help="native section: wait up to this many seconds for an idle CPU before each measurement")
    args = p.parse_args(argv)
    args.levels = [int(v) for v in args.levels.split(",")]
    args.batches = [int(v) for v in args.batches.split(",")]
    args.process_batches = [int(v) for v in args.process_batches.split(",")]
    if not SHARED.is_dir():
        print(f"error: {SHARED} not found", file=sys.stderr)
        return 2
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    if args.device.startswith("cuda"):
        print(f"card: {torch.cuda.get_device_name(torch.device(args.device))}")
    sections = {
        "paths": section_paths,
        "schedules": section_schedules,
        "throughput": section_throughput,
        "process": section_process,
        "profile": section_profile,
        "chunks": section_chunks,
        "evals": section_evals,
        "native": section_native,
        "agreement": section_agreement,
        "sources": section_sources,
        "heap": section_heap,
    }
    for name in args.section.split(","):
        if name not in sections:
            print(f"error: unknown section {name!r}, expected {', '.join(sections)}", file=sys.stderr)
            return 2
        sections[name](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
