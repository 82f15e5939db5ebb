"""Replay the faults of a hostile user and print one table: what was done, what a user must see,
what happened.

    python scripts/fault_injection.py [--keep DIR]

Three groups, each case in a fresh temporary folder with its own native cache
(``FFTORCH_CACHE``), through the command line as a user runs it:

* **concurrency**: two sweeps in one folder (the second refused at once, naming the holder; the
  first unharmed), a sweep killed with SIGKILL and resumed (the same rows as an uninterrupted one);
* **cache and folder corruption**: the native library truncated, overwritten in the middle,
  emptied, its build record removed (each time the next solve rebuilds it and gives the same
  result), a truncated fields file and a truncated mesh copy in a sweep folder (solved or copied
  again), a ``config.json`` of the wrong shape (refused, the file unchanged);
* **memory**: a history of 1e8 (runs: a history longer than ``max_iter`` is capped, with the
  same result), a million seeds (refused in one line with the sizes), a stacked torch.optim.LBFGS
  run under an address-space limit (``ulimit -v``; refused in one line), a batched run under a
  limit (smaller chunks in flight, bitwise the same result), a native history that no memory holds
  (refused in one line).

A case passes when the exit status and the output match what a user must see. Exit status 1 when
any case fails. Nothing here is timed.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PY = [sys.executable, "-m", "fftorch"]
MESH = "duck_coarse"
SWEEP = ["sweep", MESH, "--graphs", "primal,dual", "--runs", "dedicated,lbfgs:random", "--seeds", "16", "--batch", "2", "--quiet"]


def run(args, env, timeout=600, limit_as=None, **kw):
    """``fftorch ARGS``: (exit status, stdout + stderr)."""
    pre = None
    if limit_as is not None:
        def pre():  # noqa: E306 (an address-space cap for the child only)
            resource.setrlimit(resource.RLIMIT_AS, (limit_as, limit_as))
    p = subprocess.run(PY + list(args), env=env, capture_output=True, text=True, timeout=timeout, preexec_fn=pre, **kw)
    return p.returncode, (p.stdout + p.stderr).strip()


def one_error_line(rc: int, out: str, *needles: str) -> bool:
    lines = out.splitlines()
    return rc == 2 and len(lines) >= 1 and lines[-1].startswith("error: ") and "Traceback" not in out and all(n in out for n in needles)


def rows_without_seconds(folder: Path) -> list[str]:
    lines = (folder / "runs.csv").read_text().splitlines()
    return [line.rsplit(",", 1)[0] for line in lines]


def solve_result(env, out: Path) -> tuple[int, str, str | None]:
    """A native solve of 4 seeds: (exit status, output, digest of its fields or None)."""
    out.unlink(missing_ok=True)
    rc, text = run(["solve", MESH, "--method", "lbfgs", "--backend", "native", "--batch", "4", "--out", str(out), "--quiet"], env)
    return rc, text, digest_theta(out) if rc == 0 else None


# ----------------------------------------------------------------------------------------------


def concurrency(tmp: Path, env) -> list[tuple]:
    out = []
    folder = tmp / "two"
    first = subprocess.Popen(PY + SWEEP + ["--out", str(folder)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 120
    while not (folder / "config.json").exists() and first.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    config_before = (folder / "config.json").read_bytes() if (folder / "config.json").exists() else None
    rc, text = run(SWEEP + ["--max-iter", "50", "--out", str(folder)], env)
    refused = one_error_line(rc, text, "in use by another sweep", f"pid {first.pid}")
    untouched = config_before is not None and (folder / "config.json").read_bytes() == config_before
    first.communicate(timeout=600)
    out.append(("concurrency", "second sweep (other settings) while one runs", "exit 2, one line naming the holder's pid, config.json untouched", f"exit {rc}: {text.splitlines()[-1] if text else ''}", refused and untouched))
    ref = tmp / "reference"
    run(SWEEP + ["--out", str(ref)], env)
    same = first.returncode == 0 and rows_without_seconds(folder) == rows_without_seconds(ref)
    out.append(("concurrency", "the first sweep, after the refused one", "exit 0, rows as an undisturbed sweep", f"exit {first.returncode}, rows {'equal' if same else 'DIFFER'}", same))

    killed = tmp / "killed"
    p = subprocess.Popen(PY + SWEEP + ["--out", str(killed)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None:
        parts = list(killed.glob("runs*.csv"))
        if parts and sum(len(x.read_text().splitlines()) for x in parts) > 8:
            break
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    rc, text = run(SWEEP + ["--out", str(killed)], env)
    same = rc == 0 and rows_without_seconds(killed) == rows_without_seconds(ref)
    out.append(("concurrency", "sweep killed with SIGKILL, then run again", "exit 0, rows as an uninterrupted sweep", f"exit {rc}, rows {'equal' if same else 'DIFFER'}", same))
    return out


def corruption(tmp: Path, env) -> list[tuple]:
    out = []
    rc, text = run(["native", "build"], env)
    cache = Path(env["FFTORCH_CACHE"])
    libs = sorted(cache.glob("fftorch_native_*.so"))
    if rc != 0 or not libs:
        return [("cache", "native build", "a library to damage", f"exit {rc}: {text[-200:]}", False)]
    lib = libs[0]
    rc, text, good = solve_result(env, tmp / "good.npz")
    damages = {
        "truncated to half": lambda b: b[: len(b) // 2],
        "4 KiB overwritten in the middle": lambda b: b[: len(b) // 2] + bytes(4096) + b[len(b) // 2 + 4096 :],
        "emptied": lambda b: b"",
    }
    for name, damage in damages.items():
        lib.write_bytes(damage(lib.read_bytes()))
        rc, text, theta = solve_result(env, tmp / "after.npz")
        ok = rc == 0 and theta == good
        out.append(("cache", f"native library {name}", "rebuilt, same result", f"exit {rc}, result {'equal' if theta == good else 'DIFFERS'}", ok))
    for record in cache.glob("fftorch_native_*.json"):
        record.unlink()
    rc, text, theta = solve_result(env, tmp / "after.npz")
    out.append(("cache", "native build record removed", "rebuilt or verified, same result", f"exit {rc}, result {'equal' if theta == good else 'DIFFERS'}", rc == 0 and theta == good))

    folder = tmp / "sweep"
    run(SWEEP + ["--out", str(folder)], env)
    before = rows_without_seconds(folder)
    target = sorted((folder / "fields").glob("*.npz"))[0]
    target.write_bytes(target.read_bytes()[:100])
    rc, text = run(SWEEP + ["--out", str(folder)], env)
    ok = rc == 0 and rows_without_seconds(folder) == before and target.stat().st_size > 100
    out.append(("folder", "fields file truncated, sweep run again", "warning, its rows solved again, same rows", f"exit {rc}, rows {'equal' if rows_without_seconds(folder) == before else 'DIFFER'}", ok))

    copy = folder / "meshes" / f"{MESH}.npz"
    copy.write_bytes(copy.read_bytes()[:64])
    rc_fig, text_fig = run(["figure", str(folder)], env)
    rc, text = run(SWEEP + ["--out", str(folder)], env)
    rc2, text2 = run(["figure", str(folder)], env)
    ok = one_error_line(rc_fig, text_fig, f"{MESH}.npz") and rc == 0 and rc2 == 0
    out.append(("folder", "mesh copy truncated: figure, sweep, figure", "one error line; copy rewritten; figure drawn", f"exit {rc_fig}/{rc}/{rc2}", ok))

    config = folder / "config.json"
    saved = config.read_bytes()
    config.write_text('[{}]')
    rc, text = run(SWEEP + ["--out", str(folder)], env)
    ok = one_error_line(rc, text, "config.json", "not a configuration") and config.read_text() == "[{}]"
    out.append(("folder", "config.json of the wrong shape ([{}])", "exit 2, one line, file unchanged", f"exit {rc}: {text.splitlines()[-1] if text else ''}", ok))
    config.write_bytes(saved)
    return out


def memory(tmp: Path, env) -> list[tuple]:
    out = []
    base = ["solve", MESH, "--method", "lbfgs", "--max-iter", "200", "--out"]
    rc, text = run(base + [str(tmp / "h10.npz"), "--history", "200", "--quiet"], env)
    rc2, text2 = run(base + [str(tmp / "h1e8.npz"), "--history", "100000000", "--quiet"], env)
    same = rc == 0 and rc2 == 0 and digest_theta(tmp / "h10.npz") == digest_theta(tmp / "h1e8.npz")
    out.append(("memory", "--history 100000000 (max-iter 200)", "runs as history 200, same result", f"exit {rc2}, result {'equal' if same else 'DIFFERS'}", same))

    rc, text = run(["solve", MESH, "--method", "lbfgs", "--batch", "1000000", "--out", str(tmp / "big.npz")], env)
    ok = one_error_line(rc, text, "needs about", "GiB", "available") and not (tmp / "big.npz").exists()
    out.append(("memory", "--batch 1000000", "exit 2, one line with needed and available sizes, no file", f"exit {rc}: {text.splitlines()[-1][:90] if text else ''}", ok))

    cap = 2 * 2**30
    rc, text = run(["solve", MESH, "--method", "torch-lbfgs", "--batch", "20000", "--out", str(tmp / "stack.npz")], env, limit_as=cap)
    ok = one_error_line(rc, text, "needs about", "available") and not (tmp / "stack.npz").exists()
    out.append(("memory", "torch-lbfgs (one stack) --batch 20000 under a 2 GiB address-space cap", "exit 2, one line, no file", f"exit {rc}: {text.splitlines()[-1][:90] if text else ''}", ok))

    chunked = ["solve", MESH, "--method", "lbfgs", "--backend", "torch", "--batch", "2048", "--max-iter", "10", "--quiet", "--out"]
    rc, text = run(chunked + [str(tmp / "free.npz")], env)
    # 1.8 GiB: about 1 GiB left after the interpreter and torch, more than the 0.56 GiB of the
    # 2048 fields and results, less than that plus 0.75 GiB of L-BFGS state for all 2048 at once
    rc2, text2 = run(chunked + [str(tmp / "capped.npz")], env, limit_as=int(1.8 * 2**30))
    same = rc == 0 and rc2 == 0 and digest_theta(tmp / "free.npz") == digest_theta(tmp / "capped.npz")
    out.append(("memory", "lbfgs (torch) --batch 2048 under a 1.8 GiB cap", "runs in smaller chunks, bitwise the same result", f"exit {rc2}, result {'equal' if same else 'DIFFERS'}", same))

    rc, text = run(["solve", MESH, "--method", "lbfgs", "--backend", "native", "--history", "3000000", "--max-iter", "3000000", "--out", str(tmp / "n.npz")], env)
    ok = one_error_line(rc, text, "needs about", "available") and not (tmp / "n.npz").exists()
    out.append(("memory", "native --history 3000000 --max-iter 3000000", "exit 2, one line with the sizes, no file", f"exit {rc}: {text.splitlines()[-1][:90] if text else ''}", ok))
    return out


def digest_theta(path: Path) -> str | None:
    if not path.exists():
        return None
    with np.load(path) as z:
        return hashlib.sha256(np.ascontiguousarray(z["theta"]).tobytes()).hexdigest()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", help="run in this folder and keep it (default: a temporary folder, removed)")
    args = parser.parse_args(argv)
    tmp = Path(args.keep or tempfile.mkdtemp(prefix="fftorch-faults-"))
    tmp.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, FFTORCH_CACHE=str(tmp / "cache"), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    rows = []
    try:
        for group in (concurrency, corruption, memory):
            sub = tmp / group.__name__
            sub.mkdir(exist_ok=True)
            rows += group(sub, env)
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    print("| group | case | a user must see | observed | ok |")
    print("|---|---|---|---|---|")
    for group, case, expected, observed, ok in rows:
        print(f"| {group} | {case} | {expected} | {observed.replace('|', '/')} | {'yes' if ok else '**NO**'} |")
    failed = sum(not r[-1] for r in rows)
    print(f"\n{len(rows) - failed} of {len(rows)} cases as a user must see them")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
