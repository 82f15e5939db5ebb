"""The native shared library: build it, find it, check it, load it, describe it (no torch here).

See ``docs/lbfgs.md`` (section 5) for what the library computes; this module only handles the
file. ``lbfgs.c`` is compiled with ``$CC`` (default ``gcc``; ``-O3 -march=native -fopenmp
-ffp-contract=off``, no fast-math, with fallback flag sets for compilers or CPUs that refuse one)
into ``$FFTORCH_CACHE`` (default ``~/.cache/fftorch``) as ``fftorch_native_<key>.so``, the key a
hash of the source, the flags, the compiler binary and the CPU. Every flag set gives bitwise the
same results (``lbfgs.c`` spells out the order of every sum; ``tests/test_native.py`` compares
them), so a fallback set changes speed only.

Each build writes a ``.json`` record beside the library (its SHA-256, the source, CPU, flags and
compiler); a library is loaded only after its bytes match that checksum. One that does not (a
truncated, overwritten or empty file, a missing or unreadable record) is rebuilt with the same
flags by the next build or solve, and refused by the descriptions and where no compiler can
rebuild it, in one line naming the file. The record also lets a machine whose compiler is gone
(or not on ``PATH``) use the library built for this source and CPU. The compiler writes a
temporary name that is then renamed (``os.replace``), and builds hold a lock on the cache folder,
so concurrent processes are safe. Only a compiler that refuses an option of a flag set leaves a
``.failed`` note (with its message) that later processes skip; a full disk, a killed or timed-out
compiler or an unwritable cache note nothing, stop the build, and say the compiler's own cause
(``No space left on device``, not ``ld returned 1 exit status``).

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

import contextlib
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
ABI_VERSION = 4  # lbfgs.c's FF_ABI_VERSION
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
#: stderr text of a failure that says nothing about the flags (the machine's state): never a ``.failed`` note
_TRANSIENT = ("no space left", "disk quota", "quota exceeded", "read-only file system", "permission denied", "killed", "terminated program",
              "cannot allocate memory", "out of memory", "resource temporarily unavailable", "too many open files", "interrupted",
              "input/output error", "bus error", "segmentation fault", "internal compiler error")
#: stderr text of a compiler that refuses an option (or the library an option needs): a ``.failed`` note
_REFUSAL = ("unrecognized command-line option", "unrecognized command line option", "unrecognised command-line option", "unknown argument",
            "unknown option", "unsupported option", "unsupported argument", "bad value", "invalid value", "unknown target cpu",
            "cannot find -l", "library not found for -l")


def _headline(err: str, returncode: int) -> str:
    """The most informative line of a compiler's stderr: the cause (disk full, killed, ...), else
    the first fatal error, a refused option, an error or a linker message that is not the
    linker's summary (``collect2: error: ld returned 1 exit status``), else any error, else the
    first line."""
    if returncode < 0:
        return f"the compiler was killed by signal {-returncode}"
    lines = [line.strip() for line in err.splitlines() if line.strip()]
    low = [line.lower() for line in lines]
    for pick in (
        lambda t: any(m in t for m in _TRANSIENT),
        lambda t: "fatal error" in t,
        lambda t: any(m in t for m in _REFUSAL),
        lambda t: "error" in t and "returned" not in t,
        lambda t: "ld:" in t and "returned" not in t,  # a linker's message without the word
        lambda t: "error" in t,
        lambda t: True,
    ):
        hit = next((line for line, t in zip(lines, low) if pick(t)), None)
        if hit is not None:
            return hit
    return f"exit status {returncode}"


def _verdict(err: str, returncode: int, flags: list[str]) -> str:
    """``"refused"`` (the compiler rejects an option of this set: deterministic, worth a ``.failed``
    note), ``"transient"`` (a killed compiler, a full disk, ...: stop and say so, note nothing) or
    ``"failed"`` (another error: try the next set, note nothing)."""
    low = err.lower()
    if returncode < 0 or any(m in low for m in _TRANSIENT):
        return "transient"
    errors = [line for line in low.splitlines() if "error" in line]
    options = {part for f in flags if f.startswith(("-m", "-f")) for part in (f.lower(), f.lower().split("=")[0])}
    if any(m in low for m in _REFUSAL) or any(opt in line for line in errors for opt in options):
        return "refused"
    return "failed"


def _compile(cc: str, flags: list[str], out: Path, record: Path, source: bytes) -> tuple[str | None, str]:
    """Compile ``flags`` into ``out``: a temporary name in its folder, its checksum written into the
    build ``record``, then renamed (``os.replace``).

    Returns ``(None, "")`` or ``(error text, kind)``, ``kind`` as :func:`_verdict` says (a timeout,
    an OS error and a cache that cannot be written are ``"transient"``). The text's first line is
    the cause (:func:`_headline`), the command and the compiler's stderr follow.
    """
    try:
        fd, tmp = tempfile.mkstemp(prefix=out.name + ".", suffix=".tmp", dir=out.parent)
    except OSError as exc:
        return f"cannot write in the cache folder {out.parent}: {exc.strerror or exc} (set FFTORCH_CACHE)", "transient"
    os.close(fd)
    try:
        cmd = [cc, *flags, str(SOURCE), "-o", tmp, "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except subprocess.TimeoutExpired:
            return f"the compiler ran over 300 s\n{' '.join(cmd)}", "transient"
        except OSError as exc:
            return f"cannot run the compiler {cc}: {exc.strerror or exc}\n{' '.join(cmd)}", "transient"
        if proc.returncode != 0:
            err = proc.stderr.strip()
            return f"{_headline(err, proc.returncode)}\n{' '.join(cmd)} failed (exit status {proc.returncode}):\n{err[-4000:]}", _verdict(err, proc.returncode, flags)
        try:
            data = Path(tmp).read_bytes()
            if not data:
                return f"the compiler wrote an empty library\n{' '.join(cmd)}", "transient"
            _write_record(record, out.name, source, cc, flags, _sha(data))
            os.replace(tmp, out)
        except OSError as exc:
            return f"cannot write {exc.filename or out}: {exc.strerror or exc}", "transient"
        return None, ""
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
        f = getattr(lib, f"ff_solve_{sfx}")
        f.restype = ctypes.c_int
        f.argtypes = [p, p, i64, p, p, p, p, p, p, p, p, ctypes.c_int, p, p]
        sm = getattr(lib, f"ff_smooth_{sfx}")
        sm.restype = ctypes.c_int
        sm.argtypes = [p, ctypes.c_int32, ctypes.c_double, i64, p, p, p, p, p, ctypes.c_int, p, p]
        e = getattr(lib, f"ff_energy_{sfx}")
        e.restype = ctypes.c_int
        e.argtypes = [p, i64, p, p, p, p]


class _Unverified(RuntimeError):
    """A library file that does not match the checksum of its build record (or has no readable
    record): never loaded."""


def _open(path: Path, record: Path | None = None):
    """Load a library and check it (ABI version, status codes); OSError or AttributeError if it is
    not one. With ``record``, its bytes must first have the record's SHA-256 (:class:`_Unverified`
    if not, and nothing is loaded), and the file loaded is the one hashed (same inode after
    ``dlopen``)."""
    with open(path, "rb") as fh:
        if record is not None:
            problem = _unverified(fh.read(), path, record)
            if problem:
                raise _Unverified(f"{path}: {problem}")
        lib = ctypes.CDLL(str(path))
        hashed, now = os.fstat(fh.fileno()), os.stat(path)
    if (hashed.st_dev, hashed.st_ino) != (now.st_dev, now.st_ino):
        raise _Unverified(f"{path}: replaced while it was being loaded")
    if lib.ff_abi_version() != ABI_VERSION:
        raise OSError(f"ABI version {lib.ff_abi_version()} != {ABI_VERSION}")
    _declare(lib)
    _check_status_codes(lib)
    return lib


def _unverified(data: bytes, path: Path, record: Path) -> str:
    """Why ``data`` (the bytes of ``path``) is not the library ``record`` describes ("" if it is)."""
    try:
        rec = json.loads(record.read_text())
        want, name = rec.get("sha256"), rec["library"]
    except FileNotFoundError:
        return f"no build record {record.name}"
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return f"unreadable build record {record.name}"
    if want is None:
        return f"no checksum in its build record {record.name}"
    if name != path.name or not isinstance(want, str):
        return f"build record {record.name} describes another file"
    if _sha(data) != want:
        return f"checksum mismatch ({len(data)} bytes, not the library its record {record.name} describes)"
    return ""


def _record(cache: Path, key: str) -> Path:
    return cache / f"fftorch_native_{key}.json"


def _write_record(path: Path, library: str, source: bytes, cc: str, flags: list[str], sha256: str) -> None:
    """The build record: what the library was built from, and its checksum (checked before every load)."""
    record = {
        "library": library,
        "sha256": sha256,
        "abi": ABI_VERSION,
        "source_sha256": _sha(source),
        "cpu_sha256": _sha(_cpu_id().encode()),
        "platform": sys.platform,
        "flags": flags,
        "compiler": os.path.realpath(cc),
        "compiler_id": _compiler_id(cc),
    }
    atomic_json(path, record)


REBUILD = "rebuild with `fftorch native build --force`"


def _from_records(cache: Path, source: bytes):
    """The best library recorded for this source, CPU and platform, without a compiler to key it.

    RuntimeError when that library fails its checksum (no compiler to rebuild it; another flag
    set's library is not taken instead)."""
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
            lib_path = cache / rec["library"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
        if ok and lib_path.is_file():
            found.append((rank, -lib_path.stat().st_mtime_ns, lib_path.name, lib_path, p, rec))
    for *_, lib_path, record, rec in sorted(found):
        try:
            return _open(lib_path, record), lib_path, rec["flags"], rec["compiler"]
        except _Unverified as exc:
            raise RuntimeError(f"{exc}; {REBUILD} (no C compiler: {_cc_name()!r} not found on PATH)") from None
        except (OSError, AttributeError):
            continue
    return None


@contextlib.contextmanager
def _cache_lock(cache: Path):
    """Hold an exclusive lock on the cache folder (flock on the folder itself: no lock file) while
    libraries are checked and built, so that processes do not rebuild over each other; no lock
    where the platform or the folder does not allow one (the checksums still keep them safe)."""
    fd = None
    try:
        import fcntl

        fd = os.open(cache, os.O_RDONLY)
        fcntl.flock(fd, fcntl.LOCK_EX)
    except (ImportError, OSError):
        pass
    try:
        yield
    finally:
        if fd is not None:
            os.close(fd)  # releases the lock


def _locate(build: bool, force: bool = False, announce=None):
    """``(lib, path, flags, compiler)`` of the library for this source, compiler and CPU.

    Every library is checked against the SHA-256 in its build record before it is loaded.
    ``build=False`` never compiles: it returns the library that a build would pick if nothing needs
    compiling (the first flag set, best first, whose library exists, skipping those the compiler
    refused), else raises RuntimeError ("not built ...", or the file that fails its checksum).
    ``build=True`` compiles the missing one, and rebuilds with the same flags one that fails its
    checksum or does not load (``force``: recompiles, ignoring existing libraries and ``.failed``
    notes; ``announce(cache, why)`` is called once before the first compilation). RuntimeError says
    why not.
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
            raise RuntimeError(f"cannot create the cache folder {cache}: {exc.strerror or exc} (set FFTORCH_CACHE)") from None
    errors = []
    with _cache_lock(cache) if build else contextlib.nullcontext():
        for flags in _flag_sets():
            key = _key(source, cc, flags)
            lib_path = cache / f"fftorch_native_{key}.so"
            record = _record(cache, key)
            failed = cache / f"fftorch_native_{key}.failed"
            why = ""
            if not force and lib_path.exists():
                try:
                    return _open(lib_path, record), lib_path, flags, os.path.realpath(cc)
                except _Unverified as exc:
                    if not build:
                        raise RuntimeError(f"{exc}; {REBUILD}") from None
                    why = str(exc)
                except (OSError, AttributeError) as exc:
                    if not build:
                        raise RuntimeError(f"cannot load {lib_path}: {exc}; {REBUILD}") from None
                    why = f"cannot load {lib_path}: {exc}"
            elif not force and failed.exists():
                errors.append(failed.read_text(errors="replace"))
                continue
            elif not build:
                raise RuntimeError(f"not built for this source, compiler ({cc}) and CPU in {cache} (`fftorch native build` or the first native solve builds it)")
            # missing, damaged or forced: (re)build with these flags
            if announce is not None:
                announce(cache, why)
                announce = None
            err, kind = _compile(cc, flags, lib_path, record, source)
            if err is not None:
                if kind == "transient":  # the machine's state, not the flags: no note, no other flag set
                    raise RuntimeError(f"cannot build the native library with {cc}: {err.splitlines()[0]} (fftorch.solvers.native.build_log() has the details)\n{err}")
                errors.append(err)
                if kind == "refused":
                    try:
                        failed.write_text(err + "\n")
                        if why:  # a damaged library of a set the compiler now refuses
                            lib_path.unlink()
                    except OSError:
                        pass
                continue
            try:
                return _open(lib_path, record), lib_path, flags, os.path.realpath(cc)
            except (_Unverified, OSError, AttributeError) as exc:
                errors.append(f"cannot load {lib_path}: {exc}")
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
            return _build(False, announce=_announce)
        except RuntimeError as exc:
            raise RuntimeError(str(exc).splitlines()[0]) from None


def _announce(cache: Path, why: str) -> None:
    text = f"rebuilding the native backend in {cache} ({why})" if why else f"building the native backend into {cache} (once)"
    print(f"fftorch: {text}", file=sys.stderr, flush=True)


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
