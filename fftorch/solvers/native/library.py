"""The native shared library: build it, find it, load it, describe it (no torch here).

See ``docs/lbfgs.md`` (section 5) for what the library computes; this module only handles the
file. ``lbfgs.c`` is compiled with ``$CC`` (default ``gcc``; ``-O3 -march=native -fopenmp
-ffp-contract=off``, no fast-math, with fallback flag sets for compilers or CPUs that refuse one)
into ``$FFTORCH_CACHE`` (default ``~/.cache/fftorch``) as ``fftorch_native_<key>.so``, the key a
hash of the source, the flags, the compiler binary and the CPU. The compiler writes a temporary
name that is then renamed (``os.replace``), so concurrent processes are safe; a compiler that
refuses a flag set leaves a ``.failed`` note that later processes skip; a build also writes a
``.json`` record (source, CPU, flags, compiler), which lets a machine whose compiler is gone
(or not on ``PATH``) still use the library built for this source and CPU.

Where the build happens, and why there:

- **explicitly**, with :func:`build` (``fftorch native build``; ``force=True`` rebuilds);
- **on the first actual native solve**, with :func:`ensure_built`, which ``fftorch.solve``
  (``backend="auto"`` or ``"native"`` for ``lbfgs``) and the native solver functions call;
- **never in a description**: :func:`available`, :func:`status`, :func:`library_path` and
  :func:`unavailable_reason` only look for a built library and load it; they never run a compiler.

Not at install time: the library is compiled for the CPU that runs it (``-march=native``) and keyed
by that CPU, so it belongs in the cache of the machine that solves, not in a wheel that pip may
build in an isolated environment, another user's account or another machine. Building on the
first solve gives ``pip install -e . && fftorch reproduce`` the native speed with no extra step
wherever a compiler exists, and ``backend="auto"`` picks the same backend as before the build was
made explicit (so no sweep row and no ``fftorch reproduce`` number changes).

``FFTORCH_NATIVE=0`` (or ``off``/``no``/``false``) turns the backend off: :func:`available` is
False and solves take the torch path; :func:`build` still builds (building is explicit).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

from fftorch._io import atomic_json

__all__ = ["available", "unavailable_reason", "status", "build", "ensure_built", "build_log", "library_path", "disabled", "SOURCE", "ABI_VERSION"]

SOURCE = Path(__file__).with_name("lbfgs.c")
ABI_VERSION = 2  # lbfgs.c's FF_ABI_VERSION
#: The status codes of :mod:`fftorch.solvers.base`, in the order ``lbfgs.c``'s
#: ``ff_status_codes`` reports its own: a library whose codes differ is refused.
STATUS_NAMES = ("RUNNING", "GRAD", "CHANGE", "MAX_ITER", "MAX_EVAL", "LS_FAILED", "NON_FINITE")

_lock = threading.RLock()
# "lib", "path", "flags", "built_with" once loaded; "reason" (one line) and "log" (details) of the
# last failure to find or build; "failed": {settings: (reason, log)} of builds that failed in this
# process (not retried by the solve path); "warned": the torch-path fallback was announced
_state: dict = {}


# -- settings -------------------------------------------------------------------------------------
def disabled() -> bool:
    """Whether ``FFTORCH_NATIVE`` turns the backend off (``0``, ``off``, ``no``, ``false``)."""
    return os.environ.get("FFTORCH_NATIVE", "1").strip().lower() in ("0", "off", "no", "false")


def _cache_dir() -> Path:
    env = os.environ.get("FFTORCH_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "fftorch"


def _cc_name() -> str:
    return os.environ.get("CC", "gcc")


def _compiler() -> str | None:
    return shutil.which(_cc_name())


def _flag_sets() -> list[list[str]]:
    """Compiler flags, best first; later sets are fallbacks for compilers or CPUs that refuse one."""
    base = ["-O3", "-ffp-contract=off", "-fPIC", "-shared", "-std=gnu11"]
    sets = []
    if platform.machine().lower() in ("x86_64", "amd64"):
        sets.append(base + ["-march=native", "-mprefer-vector-width=512", "-fopenmp"])
    sets += [base + ["-march=native", "-fopenmp"], base + ["-fopenmp"], base]
    return sets


@functools.lru_cache(maxsize=None)
def _cpu_id() -> str:
    """What ``-march=native`` depends on (a cache folder may be shared between machines)."""
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [line for line in fh if line.startswith(("model name", "flags", "Features", "CPU part"))]
        return "".join(sorted(set(lines)))
    except OSError:
        return f"{platform.machine()} {platform.processor()}"


def _compiler_id(cc: str) -> str:
    st = os.stat(os.path.realpath(cc))
    return f"{os.path.realpath(cc)}:{st.st_size}:{st.st_mtime_ns}"


def _key(source: bytes, cc: str, flags: list[str]) -> str:
    h = hashlib.sha256()
    for part in (source, " ".join(flags).encode(), _compiler_id(cc).encode(), _cpu_id().encode(), sys.platform.encode()):
        h.update(part)
        h.update(b"\0")
    return h.hexdigest()[:20]


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _settings() -> tuple:
    """What a failed build in this process depends on (a change makes the solve path try again)."""
    return (_cc_name(), os.environ.get("PATH", ""), str(_cache_dir()), str(SOURCE))


# -- compiling and loading ------------------------------------------------------------------------
def _compile(cc: str, flags: list[str], out: Path) -> tuple[str | None, bool]:
    """Compile to a temporary name in ``out``'s folder, then rename.

    Returns ``(error text or None, whether the failure is the compiler's verdict)``: only a
    compiler that ran and refused is remembered (a ``.failed`` file, so that later processes skip
    these flags); a timeout or an OS error is retried by the next process.
    """
    fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
    os.close(fd)
    try:
        cmd = [cc, *flags, str(SOURCE), "-o", tmp, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"{exc}\n{' '.join(cmd)}: {exc}", False
        if proc.returncode != 0:
            err = proc.stderr.strip()
            first = next((line.strip() for line in err.splitlines() if "error" in line), f"exit status {proc.returncode}")
            return f"{first}\n{' '.join(cmd)} failed:\n{err[-2000:]}", True
        os.replace(tmp, out)
        return None, False
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _check_status_codes(lib) -> None:
    """The C status codes are those of :mod:`fftorch.solvers.base` (OSError if not)."""
    from fftorch.solvers import base

    n = len(STATUS_NAMES)
    out = (ctypes.c_int32 * n)()
    count = lib.ff_status_codes(out, n)
    ours = {name: getattr(base, name) for name in STATUS_NAMES}
    theirs = dict(zip(STATUS_NAMES, out[:n]))
    if count != n or theirs != ours:
        raise OSError(f"its status codes {theirs} (of {count}) differ from fftorch.solvers.base's {ours}")


def _declare(lib) -> None:
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.ff_abi_version.restype = ctypes.c_int
    lib.ff_abi_version.argtypes = []
    lib.ff_status_codes.restype = ctypes.c_int
    lib.ff_status_codes.argtypes = [p, ctypes.c_int]
    for sfx in ("f64", "f32"):
        f = getattr(lib, f"ff_lbfgs_{sfx}")
        f.restype = ctypes.c_int
        f.argtypes = [p, p, i64, p, p, p, p, p, p, p, p, ctypes.c_int, p, p]
        e = getattr(lib, f"ff_energy_{sfx}")
        e.restype = ctypes.c_int
        e.argtypes = [p, i64, p, p, p, p]


def _open(path: Path):
    """Load and verify a library (ABI version, status codes); OSError or AttributeError if it is not one."""
    lib = ctypes.CDLL(str(path))
    if lib.ff_abi_version() != ABI_VERSION:
        raise OSError(f"ABI version {lib.ff_abi_version()} != {ABI_VERSION}")
    _declare(lib)
    _check_status_codes(lib)
    return lib


def _record(cache: Path, key: str) -> Path:
    return cache / f"fftorch_native_{key}.json"


def _write_record(cache: Path, key: str, source: bytes, cc: str, flags: list[str]) -> None:
    record = {
        "library": f"fftorch_native_{key}.so",
        "abi": ABI_VERSION,
        "source_sha256": _sha(source),
        "cpu_sha256": _sha(_cpu_id().encode()),
        "platform": sys.platform,
        "flags": flags,
        "compiler": os.path.realpath(cc),
        "compiler_id": _compiler_id(cc),
    }
    try:
        atomic_json(_record(cache, key), record)
    except OSError:
        pass  # the record only serves machines without the compiler


def _from_records(cache: Path, source: bytes):
    """The best library recorded for this source, CPU and platform, without a compiler to key it."""
    try:
        paths = sorted(cache.glob("fftorch_native_*.json"))
    except OSError:
        return None
    order = [" ".join(f) for f in _flag_sets()]
    found = []
    for p in paths:
        try:
            rec = json.loads(p.read_text())
            ok = (rec["abi"], rec["source_sha256"], rec["cpu_sha256"], rec["platform"]) == (ABI_VERSION, _sha(source), _sha(_cpu_id().encode()), sys.platform)
            rank = order.index(" ".join(rec["flags"]))
        except (OSError, ValueError, KeyError, TypeError):
            continue
        lib_path = cache / rec["library"]
        if ok and lib_path.is_file():
            found.append((rank, -lib_path.stat().st_mtime_ns, lib_path.name, lib_path, rec))
    for *_, lib_path, rec in sorted(found):
        try:
            return _open(lib_path), lib_path, rec["flags"], rec["compiler"]
        except (OSError, AttributeError):
            continue
    return None


def _locate(build: bool, force: bool = False, announce=None):
    """``(lib, path, flags, compiler)`` of the library for this source, compiler and CPU.

    ``build=False`` never compiles: it returns the library that a build would pick if nothing needs
    compiling (the first flag set, best first, whose library exists, skipping those the compiler
    refused), else raises RuntimeError("not built ..."). ``build=True`` compiles the missing one (``force``:
    recompiles, ignoring existing libraries and ``.failed`` notes; ``announce(cache)`` is called
    once before the first compilation). RuntimeError says why not.
    """
    if not SOURCE.is_file():
        raise RuntimeError(f"native source {SOURCE} not found (installed without package data?)")
    source = SOURCE.read_bytes()
    cache = _cache_dir()
    cc = _compiler()
    if cc is None:
        hit = None if force else _from_records(cache, source)
        if hit is not None:
            return hit
        missing = f"no C compiler: {_cc_name()!r} not found on PATH (set CC)"
        raise RuntimeError(missing if build else f"not built, and {missing}")
    if build:
        try:
            cache.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RuntimeError(f"cannot create the cache folder {cache}: {exc} (set FFTORCH_CACHE)") from None
    errors = []
    for flags in _flag_sets():
        key = _key(source, cc, flags)
        lib_path = cache / f"fftorch_native_{key}.so"
        failed = cache / f"fftorch_native_{key}.failed"
        if force or not lib_path.exists():
            if failed.exists() and not force:
                errors.append(failed.read_text(errors="replace"))
                continue
            if not build:
                raise RuntimeError(f"not built for this source, compiler ({cc}) and CPU in {cache} (`fftorch native build` or the first native solve builds it)")
            if announce is not None:
                announce(cache)
                announce = None
            err, verdict = _compile(cc, flags, lib_path)
            if err is not None:
                errors.append(err)
                if verdict:
                    try:
                        failed.write_text(err)
                    except OSError:
                        pass
                continue
            _write_record(cache, key, source, cc, flags)
        try:
            lib = _open(lib_path)
        except (OSError, AttributeError) as exc:
            errors.append(f"cannot load {lib_path.name}: {exc}")
            continue
        return lib, lib_path, flags, os.path.realpath(cc)
    first = errors[0].splitlines()[0] if errors else "no flags to try"
    raise RuntimeError(f"cannot build the native library with {cc}: {first} (fftorch.solvers.native.build_log() has the details)\n" + "\n".join(errors))


def _keep(found) -> Path:
    lib, path, flags, compiler = found
    if "lib" not in _state:  # a library already loaded stays (same source and flags; ctypes cannot unload)
        _state.update(lib=lib, path=path, flags=list(flags), built_with=compiler)
    return _state["path"]


def _fail(exc: RuntimeError) -> str:
    text = str(exc)
    _state["log"] = text
    _state["reason"] = text.splitlines()[0] if text else "unknown"
    return _state["reason"]


def _find() -> bool:
    """Load the library if a verified one is present (never compiles); records the reason if not."""
    with _lock:
        if "lib" in _state:
            return True
        try:
            _keep(_locate(build=False))
            return True
        except RuntimeError as exc:
            _fail(exc)
            return False


# -- public functions -----------------------------------------------------------------------------
def available() -> bool:
    """Whether the backend is on and a verified library is present and loads. Never compiles, never raises."""
    if disabled():
        _state["reason"] = _state["log"] = "the native backend is disabled (FFTORCH_NATIVE=0)"
        return False
    return _find()


def unavailable_reason() -> str:
    """Why :func:`available` is False, in one line (``""`` when it is True)."""
    return "" if available() else _state.get("reason", "unknown")


def build_log() -> str:
    """The full text of the last failure to find, build or load the library (compiler commands
    and output; ``""`` if none)."""
    if "log" not in _state:
        available()
    return _state.get("log", "")


def library_path() -> Path:
    """Path of the loaded (or present and verified) library; RuntimeError with the reason when
    there is none. Never compiles."""
    if not _find():
        raise RuntimeError(_state["reason"])
    return _state["path"]


def build(force: bool = False) -> Path:
    """Compile the library if no verified one is present (``force``: compile again) and load it.

    Whatever ``FFTORCH_NATIVE`` says (building is explicit; :func:`available` still honours it).

    Returns:
        The library's path.

    Raises:
        RuntimeError: no compiler, the compiler refused every flag set, or the result does not
            load; one line first, the compiler's output after it (also :func:`build_log`).
    """
    return _build(force, announce=None)


def _build(force: bool, announce) -> Path:
    with _lock:
        settings = _settings()
        _state.get("failed", {}).pop(settings, None)
        try:
            found = _locate(build=True, force=force, announce=announce)
        except RuntimeError as exc:
            reason = _fail(exc)
            _state.setdefault("failed", {})[settings] = (reason, _state["log"])
            raise
        _keep(found)
        return found[1]


def ensure_built() -> Path:
    """The library for a native solve: the loaded or present one, else built now, with a note on
    stderr (once per process: a failed build is not retried until ``CC``, ``PATH`` or
    ``FFTORCH_CACHE`` change or :func:`build` is called). RuntimeError with the reason, in one
    line, when the backend is off or cannot be built."""
    with _lock:
        if disabled():
            raise RuntimeError("the native backend is disabled (FFTORCH_NATIVE=0)")
        if _find():
            return _state["path"]
        failed = _state.get("failed", {}).get(_settings())
        if failed is not None:
            _state["reason"], _state["log"] = failed
            raise RuntimeError(failed[0])
        try:
            return _build(False, announce=lambda cache: print(f"fftorch: building the native backend into {cache} (once)", file=sys.stderr, flush=True))
        except RuntimeError as exc:
            raise RuntimeError(str(exc).splitlines()[0]) from None


def loaded_library():
    """The loaded ctypes library (after :func:`ensure_built`, or :func:`available` returning True)."""
    return _state["lib"]


def note_fallback(reason: str) -> None:
    """Say once per process on stderr that ``backend="auto"`` takes the torch path, and why."""
    with _lock:
        if _state.get("warned"):
            return
        _state["warned"] = True
    print(f"fftorch: native backend unavailable ({reason}); using the torch path — run `fftorch native build`", file=sys.stderr, flush=True)


def status() -> dict:
    """Where the backend stands, without compiling: a JSON-ready dict.

    Keys: ``available`` (on, and a verified library loads), ``disabled`` (``FFTORCH_NATIVE``),
    ``built`` (a verified library for this source, compiler and CPU is present), ``path``,
    ``flags`` and ``built_with`` (that library's file, compiler flags and compiler; None when not
    built), ``compiler`` (the ``$CC`` found now, or None), ``cc`` (the name asked for), ``cache``,
    ``source``, ``abi`` and ``reason`` (why it is not available, one line; ``""`` when it is).
    """
    with _lock:
        built = _find()
        on = not disabled()
        return {
            "available": built and on,
            "disabled": not on,
            "built": built,
            "path": str(_state["path"]) if built else None,
            "flags": " ".join(_state["flags"]) if built else None,
            "built_with": _state.get("built_with") if built else None,
            "compiler": _compiler(),
            "cc": _cc_name(),
            "cache": str(_cache_dir()),
            "source": str(SOURCE),
            "abi": ABI_VERSION,
            "reason": "" if built and on else ("the native backend is disabled (FFTORCH_NATIVE=0)" if not on else _state.get("reason", "unknown")),
        }
