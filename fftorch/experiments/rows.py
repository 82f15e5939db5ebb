"""The rows of a sweep: the ``runs.csv`` format, reading it back, and appending to it crash-safely.

``runs.csv`` is written by Python's :mod:`csv` (minimal quoting, ``\\n`` line ends: a method label
holding a comma is quoted) and reads cleanly with ``pandas.read_csv`` defaults: no cell is empty
or one of pandas' missing-value words, and every column holds one type. Columns, in order
(:data:`COLUMNS`):

=================  =========  ========================================================================
column             type       meaning
=================  =========  ========================================================================
mesh               text       mesh name (the file's stem)
graph              text       ``primal`` or ``dual``
method             text       method with its parameters, e.g. ``lbfgs``, ``lbfgs[m=5,max_iter=60]``
init               text       start: ``random``, ``front``, ``zero``, ``dedicated``; ``none`` for the
                              ``dedicated`` method, which takes no start
seed               integer    the seed; ``-1`` on the one row of a run that does not depend on the
                              seed (``dedicated``, and any start but ``random``)
energy             float      final energy: the float64 value's shortest round-trip text (``repr``)
iterations         integer    iterations (0 for ``dedicated``)
evaluations        integer    energy and gradient evaluations (0 for ``dedicated``)
converged          boolean    ``true`` or ``false``
status             text       why it stopped (:data:`fftorch.solvers.base.STATUS`; ``solved`` for
                              ``dedicated``)
n_singularities    integer    singular cycles of the final field
n_positive         integer    singular cycles of positive index
n_negative         integer    singular cycles of negative index
index_sum          integer    sum of the indices, in quarter turns
twist              text       per-hole twists (integers) joined by ``;``; ``none`` for a mesh without
                              holes. When every mesh of the file has one hole the cells are plain
                              integers, and pandas reads the column as integers
hole_turning       text       per-hole turning around each hole, in quarter turns
                              (:func:`fftorch.topology.hole_turning`), joined by ``;``; ``none`` for a
                              mesh without holes and on a curved surface (where it is not defined),
                              ``missing`` on rows upgraded from a file written before rows recorded it
n_nodes            integer    nodes of the graph
n_free             integer    free (non-boundary) nodes
backend            text       the backend the row was solved with: ``native`` (the C backend) or
                              ``torch`` for ``lbfgs``, ``gd``, ``adam``, ``smooth`` and ``newton`` runs; ``none`` for methods without a backend
                              choice. Rows of one folder may differ here (a sweep resumed with another
                              backend)
seconds            float      wall time of the solve call, shared equally by its rows (6 decimals)
=================  =========  ========================================================================

:func:`read_rows` gives typed dicts and keeps the in-memory conventions of the statistics:
``seed`` is an int or ``None`` (seedless), ``init`` and ``backend`` are ``""`` where the file says
``none``, ``twist`` and ``hole_turning`` are tuples of ints, ``converged`` a bool. It also reads
the files of older versions: an empty ``seed``, ``init`` and ``twist`` for "none"; no ``backend``
column (the backend of their ``lbfgs`` rows is the ``lbfgs_backend`` their folder's
``config.json`` recorded); no ``hole_turning`` column (read as missing: ``None``).

Files are UTF-8. A row that does not read (a cell that is not a number where one is expected, a
missing or extra cell, a byte that is not UTF-8, a NUL byte) is a :class:`SweepError` that names
the file and the line; a last line without its ``\\n`` is one cut off by a crash and is dropped.
A non-finite energy (``nan``, ``inf``, as a diverged solve gives) is a value like any other.
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path

from fftorch._io import atomic_text
from fftorch.experiments.errors import SweepError

__all__ = ["COLUMNS", "NONE", "PART_GLOB", "RowFile", "done_keys", "format_row", "numbered_rows", "parse_row", "read_rows", "result_rows", "row_files", "upgrade_rows_file"]

#: Columns of ``runs.csv``, in order (see the module docstring).
COLUMNS = (
    "mesh",
    "graph",
    "method",
    "init",
    "seed",
    "energy",
    "iterations",
    "evaluations",
    "converged",
    "status",
    "n_singularities",
    "n_positive",
    "n_negative",
    "index_sum",
    "twist",
    "hole_turning",
    "n_nodes",
    "n_free",
    "backend",
    "seconds",
)
#: Columns that files of older versions lack (rows read without them: see the module docstring).
LATER_COLUMNS = ("backend", "hole_turning")
#: Columns of the files written before rows recorded their backend.
LEGACY_COLUMNS = tuple(c for c in COLUMNS if c not in LATER_COLUMNS)
#: Headers a rows file may have: :data:`COLUMNS`, less any of :data:`LATER_COLUMNS`.
_HEADERS = tuple(tuple(c for c in COLUMNS if c not in drop) for drop in ((), ("hole_turning",), ("backend",), LATER_COLUMNS))
#: The cell text of "no value" (no start, no seed dependence, no hole, no backend choice).
NONE = "none"
#: The ``hole_turning`` cell of a row upgraded from a file that did not record it.
MISSING = "missing"
#: The seed cell of a seedless row.
NO_SEED = -1
#: Row files of a sweep folder: ``runs.csv`` and the parts ``runs.part-*.csv`` (one per rank of a
#: distributed sweep); nothing else in the folder is read as rows.
PART_GLOB = "runs.part-*.csv"
_INTS = ("iterations", "evaluations", "n_singularities", "n_positive", "n_negative", "index_sum", "n_nodes", "n_free")


def result_rows(result, mesh: str, graph, run, seeds: list, seconds: float, backend: str = "") -> list[dict]:
    """The rows of one solve call (a :class:`fftorch.solvers.dispatch.SolveResult` for ``seeds``,
    ``None`` for a seedless run), as :func:`fftorch.experiments.sweep.sweep` yields them:
    ``seed`` ``""`` when seedless, ``twist`` and ``hole_turning`` as their text, ``backend`` ``""``
    without a choice."""
    sing = result.singularities
    cols = {
        "energy": result.energy.double().cpu().tolist(),
        "iterations": result.iterations.cpu().tolist(),
        "evaluations": result.evaluations.cpu().tolist(),
        "converged": result.converged.cpu().tolist(),
        "n_singularities": sing.count.cpu().tolist(),
        "n_positive": sing.n_positive.cpu().tolist(),
        "n_negative": sing.n_negative.cpu().tolist(),
        "index_sum": sing.index_sum.cpu().tolist(),
        "twist": [";".join(str(t) for t in row) for row in result.twist.cpu().tolist()],
        # a surface has no hole turning (fftorch.topology.hole_turning): the cell says none
        "hole_turning": [""] * len(seeds) if result.hole_turning is None else [";".join(str(t) for t in row) for row in result.hole_turning.cpu().tolist()],
    }
    per_row = seconds / len(seeds)
    rows = []
    for k, s in enumerate(seeds):
        rows.append(
            {
                "mesh": mesh,
                "graph": graph.kind,
                "method": run.label,
                "init": run.init or "",
                "seed": "" if s is None else s,
                "energy": cols["energy"][k],
                "iterations": cols["iterations"][k],
                "evaluations": cols["evaluations"][k],
                "converged": bool(cols["converged"][k]),
                "status": result.status[k],
                "n_singularities": cols["n_singularities"][k],
                "n_positive": cols["n_positive"][k],
                "n_negative": cols["n_negative"][k],
                "index_sum": cols["index_sum"][k],
                "twist": cols["twist"][k],
                "hole_turning": cols["hole_turning"][k],
                "n_nodes": graph.n_nodes,
                "n_free": graph.n_free,
                "backend": backend,
                "seconds": per_row,
            }
        )
    return rows


def format_row(row: dict) -> dict:
    """A row (as yielded by a sweep or read by :func:`read_rows`) as the cells of ``runs.csv``."""
    out = dict(row)
    twist = row["twist"] if isinstance(row["twist"], str) else ";".join(str(t) for t in row["twist"])
    out["init"] = row["init"] or NONE
    out["seed"] = str(NO_SEED if row["seed"] is None or row["seed"] == "" else row["seed"])
    out["twist"] = twist or NONE
    turning = row.get("hole_turning")
    if turning is None:
        out["hole_turning"] = MISSING
    else:
        out["hole_turning"] = (turning if isinstance(turning, str) else ";".join(str(t) for t in turning)) or NONE
    out["backend"] = row.get("backend") or NONE
    out["energy"] = repr(float(row["energy"]))
    out["seconds"] = f"{float(row['seconds']):.6f}"
    out["converged"] = "true" if row["converged"] in (True, "true") else "false"
    return out


def parse_row(raw: dict, source: str, legacy_backend: str = "") -> dict:
    """The typed row of the cells ``raw`` (either encoding; see the module docstring).

    ``legacy_backend``: the backend of ``lbfgs`` rows of a file without a ``backend`` column.
    """
    try:
        row = dict(raw)
        row["init"] = "" if raw["init"] == NONE else raw["init"]
        row["seed"] = None if raw["seed"] in ("", str(NO_SEED)) else int(raw["seed"])
        row["energy"] = float(raw["energy"])
        row["seconds"] = float(raw["seconds"])
        row["converged"] = raw["converged"] == "true"
        for key in _INTS:
            row[key] = int(raw[key])
        twist = "" if raw["twist"] == NONE else raw["twist"]
        row["twist"] = tuple(int(t) for t in twist.split(";")) if twist else ()
        turning = raw.get("hole_turning", MISSING)
        row["hole_turning"] = None if turning == MISSING else tuple(int(t) for t in turning.split(";")) if turning != NONE else ()
        if "backend" in raw:
            row["backend"] = "" if raw["backend"] == NONE else raw["backend"]
        else:
            row["backend"] = legacy_backend if raw["method"].split("[")[0] == "lbfgs" else ""
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise SweepError(f"{source}: malformed row {raw!r} ({exc})") from None
    return row


def _legacy_backend(folder: Path) -> str:
    """The ``lbfgs_backend`` an older version recorded in the folder's configuration ("" if none)."""
    try:
        value = json.loads((folder / "config.json").read_text())["identity"].get("lbfgs_backend", "")
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return ""
    return value if isinstance(value, str) else ""


def _complete_text(path: Path) -> str:
    """The text of a rows file without a last line cut off by a crash (cut as bytes, so a torn
    multi-byte character goes with its line); a byte that is not UTF-8 is a :class:`SweepError`
    naming the file and the line."""
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        data = data[: data.rfind(b"\n") + 1]
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise SweepError(f"{path}: line {line}: invalid byte 0x{data[exc.start]:02x} (not UTF-8 text)") from None


def numbered_rows(path, *, legacy_backend: str | None = None) -> list[tuple[int, dict]]:
    """``(line number, row)`` for each row of a rows file, as :func:`read_rows` reads them (the
    header is line 1). Every error names the file and the line."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"{path}: no such file")
    text = _complete_text(path)
    fed = [0]  # physical lines given to the reader so far: the line of a row, or of an error

    def lines():
        for line in io.StringIO(text):
            fed[0] += 1
            yield line

    reader = csv.DictReader(lines())
    try:
        header = tuple(reader.fieldnames or ())
        if text and header not in _HEADERS:
            raise SweepError(f"{path}: unexpected header {reader.fieldnames}, expected {','.join(COLUMNS)}")
        if "backend" not in header and legacy_backend is None:
            legacy_backend = _legacy_backend(path.parent)
        out = []
        for raw in reader:
            where = f"{path}: line {fed[0]}"
            if None in raw:
                raise SweepError(f"{where}: malformed row (more cells than the {len(header)} columns)")
            out.append((fed[0], parse_row(raw, where, legacy_backend or "")))
    except csv.Error as exc:  # an oversized cell, a quote left open
        raise SweepError(f"{path}: line {fed[0]}: malformed row ({exc})") from None
    return out


def read_rows(path, *, legacy_backend: str | None = None) -> list[dict]:
    """Rows of a ``runs.csv`` (or of the ``runs.csv`` in a folder), typed: ``seed`` int or None,
    ``energy`` and ``seconds`` float, ``converged`` bool, counts int, ``twist`` a tuple of ints,
    ``hole_turning`` a tuple of ints (``None`` where the file did not record it), ``init`` and
    ``backend`` text (``""`` for none).

    A last line cut off by a crash is ignored. Files of older versions are read too (see the module
    docstring; ``legacy_backend`` overrides the backend their folder's ``config.json`` recorded).
    A malformed row or a byte that is not UTF-8 is a :class:`SweepError` naming the file and the
    line. A non-finite energy (``nan``, ``inf``: a diverged solve) is a value, not an error.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "runs.csv"
    return [row for _, row in numbered_rows(path, legacy_backend=legacy_backend)]


def write_rows(path: Path, rows) -> None:
    """Write ``rows`` as a whole ``runs.csv`` (header first), atomically."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(format_row(r))
    atomic_text(path, buf.getvalue())


def upgrade_rows_file(path: Path, legacy_backend: str | None = None) -> bool:
    """Rewrite a rows file of an older version in the current encoding (atomically); returns
    whether it was one. Its values are kept; its ``lbfgs`` rows get the recorded backend, and a
    missing ``hole_turning`` is written as ``missing``."""
    path = Path(path)
    with open(path, newline="", encoding="utf-8", errors="replace") as fh:
        header = tuple(next(csv.reader(fh), ()))
    if header == COLUMNS or header not in _HEADERS:
        return False
    write_rows(path, read_rows(path, legacy_backend=legacy_backend))
    return True


def row_files(out: Path) -> list[Path]:
    """The rows files of a sweep folder: ``runs.csv`` first, then the parts (:data:`PART_GLOB`)."""
    out = Path(out)
    main = out / "runs.csv"
    return ([main] if main.exists() else []) + sorted(out.glob(PART_GLOB))


def key_of(row: dict) -> tuple:
    """The key of a row read by :func:`read_rows` (:func:`fftorch.experiments.plan.row_key`)."""
    return (row["mesh"], row["graph"], row["method"], row["init"], "" if row["seed"] is None else str(row["seed"]))


def done_keys(out) -> set:
    """Row keys ``(mesh, graph, method, init, seed-text)`` already in the folder's row files."""
    return {key_of(r) for path in row_files(Path(out)) for r in read_rows(path)}


class RowFile:
    """A rows file opened for appending complete lines (a torn last line is cut on open)."""

    def __init__(self, path: Path):
        self.path = path
        if path.exists():
            data = path.read_bytes()
            cut = data.rfind(b"\n") + 1
            if cut != len(data):
                with open(path, "r+b") as fh:
                    fh.truncate(cut)
            if cut == 0:
                path.unlink()
            elif data[: data.find(b"\n")].decode(errors="replace") != ",".join(COLUMNS):
                raise SweepError(f"{path}: rows in another format than {','.join(COLUMNS)}; a sweep converts them when it sets up its folder: run `fftorch sweep` (or fftorch.experiments.sweep.sweep) on this folder once first")
        new = not path.exists()
        self.fh = open(path, "a", newline="", encoding="utf-8")
        if new:
            self._write([",".join(COLUMNS) + "\n"])

    def _write(self, lines):
        self.fh.write("".join(lines))
        self.fh.flush()
        os.fsync(self.fh.fileno())

    def append(self, rows: list[dict]) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
        for r in rows:
            w.writerow(format_row(r))
        self._write([buf.getvalue()])

    def close(self):
        self.fh.close()
