"""Result files and tables: atomic writers (CSV, JSON, text, figures) and table formatting.

Floor 1: no physics. Every writer puts the content in a temporary file in the target's directory
and then ``os.replace``-s it onto the target, so a reader (or a crash, or a parallel job) never
sees a half-written file; the temporary file is removed if writing fails. Parent directories are
created as needed. Nothing here pickles.

CSV files have one header row and plain numbers (floats at ``repr`` precision, so they round-trip
exactly) and booleans as ``true``/``false``; they load with ``numpy.genfromtxt(path, names=True,
delimiter=",", dtype=None, encoding="utf-8")`` and ``pandas.read_csv(path)``, which both read those
as booleans. ``None`` is written as an empty field.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import numbers
import os
import tempfile
from typing import Any, Iterable, Mapping, Sequence

__all__ = ["write_csv_atomic", "write_text_atomic", "write_json_atomic", "save_figure_atomic", "FIGURE_FORMATS",
           "check_figure_formats", "check_dpi",
           "markdown_table", "format_table", "to_plain", "CSV_FORBIDDEN", "BrokenFileError", "OutputLocked",
           "output_lock", "save_npz_atomic", "load_npz", "read_json"]

#: Characters a CSV text field may not contain (numpy.genfromtxt does not read quoted fields).
CSV_FORBIDDEN = ',"\n\r'

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextlib.contextmanager
def _atomic_path(path, mode: str = "w"):
    """Yield an open temporary file next to ``path``; on success it replaces ``path`` atomically."""
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".",
                               suffix=".tmp")
    try:
        kwargs = {"encoding": "utf-8", "newline": ""} if "b" not in mode else {}
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f, tmp
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp makes 0600; give the file the usual mode
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def to_plain(x: Any) -> Any:
    """``x`` with numpy / JAX scalars and arrays turned into Python numbers and lists.

    Args:
      x: any value (nested dicts, lists and tuples are converted throughout).

    Returns:
      The plain value.
    """
    if isinstance(x, Mapping):
        return {str(k): to_plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_plain(v) for v in x]
    if type(x) in (str, bool, int, float) or x is None:   # exact types: np.float64 subclasses float
        return x
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    if hasattr(x, "__array__") or hasattr(x, "item"):
        import numpy as np

        a = np.asarray(x)
        return a.item() if a.ndim == 0 else a.tolist()
    return str(x)


def _csv_field(x: Any) -> str:
    x = to_plain(x)
    if x is None:
        return ""
    if isinstance(x, bool):
        return "true" if x else "false"
    if isinstance(x, float):
        return repr(x)  # shortest string that round-trips; 'nan', 'inf', '-inf' as numpy reads them
    if isinstance(x, list):
        raise TypeError(f"CSV fields must be scalars, got a sequence {x!r:.60}")
    text = str(x)
    if any(c in text for c in CSV_FORBIDDEN):
        # numpy.genfromtxt does not read quoted fields: keep the files plain instead of quoting
        raise ValueError(f"CSV text field {text!r:.60} contains a comma, quote or newline")
    return text


def _columns_of(rows) -> tuple[list[str], list[Mapping]]:
    """Header and row dicts from a list of dicts or a dict of equal-length columns."""
    if isinstance(rows, Mapping):
        cols = {str(k): to_plain(v) for k, v in rows.items()}
        cols = {k: (v if isinstance(v, list) else [v]) for k, v in cols.items()}
        lengths = {len(v) for v in cols.values()}
        if len(lengths) > 1:
            raise ValueError("columns have different lengths: "
                             + ", ".join(f"{k}: {len(v)}" for k, v in cols.items()))
        n = lengths.pop() if lengths else 0
        return list(cols), [{k: v[i] for k, v in cols.items()} for i in range(n)]
    rows = list(rows)
    header: dict[str, None] = {}
    for r in rows:
        header.update((str(k), None) for k in r)
    return list(header), [{str(k): v for k, v in r.items()} for r in rows]


def write_csv_atomic(path, rows, columns: Sequence[str] | None = None) -> None:
    """Write ``rows`` (a list of dicts, or a dict of columns) as CSV with a header row.

    The header is ``columns``, or the union of the keys in first-seen order; a missing key is an
    empty field. Floats are written at ``repr`` precision, booleans as ``true``/``false``, ``None``
    as empty. No rows with ``columns`` given: the header line alone.

    Args:
      path: the target file (replaced atomically).
      rows: a list of dicts, or a dict of equal-length columns.
      columns: the header (it must hold every key of the rows), or None.

    Raises:
      ValueError: a row has a key that ``columns`` lacks (named).
    """
    header, dict_rows = _columns_of(rows)
    if columns is not None:
        extra = [k for k in header if k not in columns]
        if extra:
            raise ValueError(f"columns lacks the rows' key(s) {', '.join(map(repr, extra))}")
        header = [str(c) for c in columns]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for r in dict_rows:
        w.writerow([_csv_field(r.get(k)) for k in header])
    write_text_atomic(path, buf.getvalue())


def write_text_atomic(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically.

    Args:
      path: the target file (replaced atomically).
      text: the content.
    """
    with _atomic_path(path) as (f, _):
        f.write(text)


def _finite_or_none(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite_or_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite_or_none(v) for v in x]
    return x


def write_json_atomic(path, obj) -> None:
    """Write ``obj`` as indented, strict JSON (numpy/JAX values converted; NaN/inf -> null).

    Args:
      path: the target file (replaced atomically).
      obj: a JSON-able value (numpy / JAX values allowed).
    """
    text = json.dumps(_finite_or_none(to_plain(obj)), indent=2, allow_nan=False)
    write_text_atomic(path, text + "\n")


#: The figure formats :func:`save_figure_atomic` writes.
FIGURE_FORMATS = ("png", "pdf", "svg")


def check_figure_formats(formats: Sequence[str]) -> tuple[str, ...]:
    """``formats`` checked against :data:`FIGURE_FORMATS`, lower-cased, duplicates dropped.

    Args:
      formats: figure formats, e.g. ``("png", "pdf")``.

    Returns:
      The formats, in the order given.

    Raises:
      ValueError: no format, or one outside :data:`FIGURE_FORMATS` (named with the allowed ones).
    """
    if isinstance(formats, str):
        formats = (formats,)
    out = tuple(dict.fromkeys(str(f).strip().lower() for f in formats))
    bad = [f for f in out if f not in FIGURE_FORMATS]
    if not out or bad:
        raise ValueError(f"formats = {list(formats)!r}: {'unknown ' + ', '.join(map(repr, bad)) if bad else 'none given'}; "
                         f"allowed: one or more of {', '.join(FIGURE_FORMATS)}")
    return out


def check_dpi(dpi) -> float | None:
    """``dpi`` checked: None (the figure's own resolution) or a finite number > 0 [dots per inch].

    Args:
      dpi: the resolution of raster output [dots per inch], or None.

    Returns:
      ``dpi`` as a float, or None.

    Raises:
      ValueError: a ``dpi`` that is not a finite number > 0.
    """
    if dpi is None:
        return None
    if isinstance(dpi, bool) or not isinstance(dpi, numbers.Real) or not (math.isfinite(dpi) and dpi > 0):
        raise ValueError(f"dpi = {dpi!r} must be a finite number > 0 [dots per inch]")
    return float(dpi)


def save_figure_atomic(fig, path, *, formats: Sequence[str] | None = None, dpi: float | None = None,
                       **savefig_kwargs) -> list[str]:
    """``fig.savefig`` atomically, once per format.

    Args:
      fig: a matplotlib figure.
      path: the target file (replaced atomically). Without ``formats`` its extension names the
        format (png without one); with ``formats`` the extension is replaced by each format's
        (``out/fig02.png`` and ``("png", "pdf")`` write ``out/fig02.png`` and ``out/fig02.pdf``).
      formats: the formats to write, each one of :data:`FIGURE_FORMATS`.
      dpi: resolution of raster output [dots per inch], > 0 (a PNG's pixel size; default: the
        figure's own, :data:`jaxsusp.plots.DPI` for the package's figures).
      **savefig_kwargs: passed to ``fig.savefig``.

    Returns:
      The paths written, in the order of ``formats``.

    Raises:
      ValueError: a format outside :data:`FIGURE_FORMATS` or a ``dpi`` that is not > 0, before
        any file is written.
    """
    path = os.fspath(path)
    root, ext = os.path.splitext(path)
    if formats is None:
        targets = [(path, ext.lstrip(".").lower() or "png")]
    else:
        targets = [(f"{root}.{f}", f) for f in check_figure_formats(formats)]
    dpi = check_dpi(dpi)
    if dpi is not None:
        savefig_kwargs["dpi"] = dpi
    for target, fmt in targets:
        with _atomic_path(target, "wb") as (f, _):
            fig.savefig(f, **{"format": fmt, **savefig_kwargs})
    return [t for t, _ in targets]


# ---------------------------------------------------------------------------------------- tables


def _cell(x, floatfmt: str) -> tuple[str, bool]:
    """Text of a table cell and whether it is numeric (right-aligned)."""
    x = to_plain(x)
    if x is None:
        return "", False
    if isinstance(x, bool):
        return str(x), False
    if isinstance(x, float):
        return format(x, floatfmt), True
    if isinstance(x, int):
        return str(x), True
    return str(x), False


def _numeric_columns(cells, n: int) -> list[bool]:
    """Columns whose non-empty cells are all numbers or "-" (no value) (right-aligned)."""
    return [bool(cells) and all(c[i][1] or c[i][0] in ("", "-") for c in cells) for i in range(n)]


def _normalise(rows, columns) -> tuple[list[str], list[str], list[Sequence]]:
    """Keys, headers and row values; ``columns`` is a list of keys or a {key: header} dict."""
    if isinstance(columns, Mapping):
        keys, headers = [str(k) for k in columns], [str(v) for v in columns.values()]
    else:
        keys = headers = [str(c) for c in columns]
    out = []
    for r in rows:
        out.append([r.get(k) for k in keys] if isinstance(r, Mapping) else list(r))
    return keys, headers, out


def markdown_table(rows: Iterable, columns, floatfmt: str = ".4g") -> str:
    """A GitHub-markdown table; numeric columns right-aligned.

    Args:
      rows: dicts (or sequences in column order).
      columns: the keys (or ``{key: header}``).
      floatfmt: the format of floats.

    Returns:
      The table, one line per row after the header.
    """
    _, headers, values = _normalise(rows, columns)
    cells = [[_cell(v, floatfmt) for v in r] for r in values]
    numeric = _numeric_columns(cells, len(headers))
    esc = lambda s: s.replace("|", "\\|")  # noqa: E731
    lines = ["| " + " | ".join(esc(h) for h in headers) + " |",
             "|" + "|".join(" ---: " if n else " --- " for n in numeric) + "|"]
    lines += ["| " + " | ".join(esc(c[0]) for c in r) + " |" for r in cells]
    return "\n".join(lines) + "\n"


def format_table(rows: Iterable, columns, floatfmt: str = ".6g") -> str:
    """A fixed-width text table for the terminal.

    Args:
      rows: dicts (or sequences in column order).
      columns: the keys (or ``{key: header}``).
      floatfmt: the format of floats.

    Returns:
      The table.
    """
    _, headers, values = _normalise(rows, columns)
    cells = [[_cell(v, floatfmt) for v in r] for r in values]
    widths = [max([len(h)] + [len(r[i][0]) for r in cells]) for i, h in enumerate(headers)]
    numeric = _numeric_columns(cells, len(headers))

    def line(texts, nums):
        return "  ".join(t.rjust(w) if n else t.ljust(w)
                         for t, w, n in zip(texts, widths, nums)).rstrip()

    out = [line(headers, numeric), "  ".join("-" * w for w in widths)]
    out += [line([c[0] for c in r], numeric) for r in cells]
    return "\n".join(out) + "\n"


def versions() -> dict:
    """Versions of Python and the packages a result depends on (recorded beside every result).

    Returns:
      ``{name: version}`` for Python, jaxsusp and its dependencies.
    """
    import platform
    from importlib import metadata

    from . import __version__

    out = {"python": platform.python_version(), "jaxsusp": __version__}
    for name in ("jax", "jaxlib", "numpy", "optax", "matplotlib"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


class BrokenFileError(ValueError):
    """A file the run needs is corrupt, truncated, empty or foreign.

    The message is one line: the file's path, what is wrong with it, and what to do.

    Attributes:
        path: the file.
        problem: what is wrong with it.
        fix: what to do about it.
    """

    def __init__(self, path, problem: str, fix: str):
        self.path, self.problem, self.fix = os.fspath(path), problem, fix
        super().__init__(f"{self.path}: {problem}; {fix}")


class OutputLocked(ValueError):
    """Another live process holds the output folder's lock (:func:`output_lock`)."""


#: the key under which :func:`save_npz_atomic` stores the checksum of the other arrays
_CHECKSUM_KEY = "__sha256__"


def _arrays_digest(arrays: Mapping) -> bytes:
    """SHA-256 over every array's name, dtype, shape and bytes, in sorted name order."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.digest()


def save_npz_atomic(path, arrays: Mapping) -> None:
    """Write numeric arrays as a plain ``.npz`` with a checksum of their contents, atomically.

    Args:
        path: the target file.
        arrays: name -> numeric array (no object arrays: the file is read back without pickle).
    """
    import numpy as np

    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    if _CHECKSUM_KEY in arrays:
        raise ValueError(f"arrays: the name {_CHECKSUM_KEY!r} is reserved for the checksum")
    digest = np.frombuffer(_arrays_digest(arrays), dtype=np.uint8)
    with _atomic_path(path, "wb") as (f, _):
        np.savez(f, **arrays, **{_CHECKSUM_KEY: digest})


def load_npz(path, *, fix: str = "delete the file and run again") -> dict:
    """All arrays of an ``.npz`` written by :func:`save_npz_atomic`, checked against its checksum.

    Never unpickles.

    Args:
        path: the file.
        fix: what the error tells the user to do when the file is broken.

    Returns:
        name -> numpy array, without the checksum.

    Raises:
        BrokenFileError: the file is empty, truncated, not an npz, holds object arrays, has no
            checksum or fails it.
    """
    import zipfile
    import zlib

    import numpy as np

    path = os.fspath(path)
    try:
        if os.path.getsize(path) == 0:
            raise BrokenFileError(path, "is empty", fix)
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except BrokenFileError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError, KeyError) as e:
        raise BrokenFileError(path, f"is not a readable npz file ({type(e).__name__}: {_first_line(e)})",
                              fix) from None
    stored = arrays.pop(_CHECKSUM_KEY, None)
    if stored is None:
        raise BrokenFileError(path, "carries no checksum (written by another program or an older jaxsusp)", fix)
    if bytes(np.asarray(stored, dtype=np.uint8)) != _arrays_digest(arrays):
        raise BrokenFileError(path, "fails its checksum (its contents changed after it was written)", fix)
    return arrays


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [""])[0][:200]


def read_json(path, *, expect: type = dict, fix: str = "delete the file and run again"):
    """Parse a JSON file written by this package.

    Args:
        path: the file.
        expect: the type its top-level value must have.
        fix: what the error tells the user to do when the file is broken.

    Returns:
        The parsed value.

    Raises:
        BrokenFileError: the file is unreadable as UTF-8, not JSON, or its top level is not ``expect``.
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            value = json.load(f)
    except UnicodeDecodeError:
        raise BrokenFileError(path, "is not UTF-8 text", fix) from None
    except json.JSONDecodeError as e:
        raise BrokenFileError(path, f"is not valid JSON ({e.msg} at line {e.lineno} column {e.colno})",
                              fix) from None
    if not isinstance(value, expect):
        raise BrokenFileError(path, f"holds a JSON {type(value).__name__}, not the {expect.__name__} expected",
                              fix)
    return value


@contextlib.contextmanager
def output_lock(out_dir, what: str, *, shared: bool = False):
    """Hold an advisory lock on an output folder: exclusive for one writer, or shared.

    The lock is an ``fcntl`` lock on ``out_dir/.lock``: the kernel releases it when its process
    dies, so a killed run leaves no stale lock. Shared holders (the shards of one sweep) run side by
    side, and an exclusive holder and a shared one exclude each other.

    Args:
        out_dir: the output folder (created if missing).
        what: the command holding it, recorded in the lock file (e.g. ``"jaxsusp tune"``); of several
            shared holders, the last to start is the one recorded.
        shared: take a shared lock instead of an exclusive one.

    Returns:
        A context manager holding the lock.

    Raises:
        OutputLocked: another live process holds the lock; the message names its process id and command.
    """
    import fcntl

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, ".lock")
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666 & ~_UMASK)
    try:
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = " ".join(os.pread(fd, 4096, 0).decode("utf-8", "replace").split()) or "another process"
            raise OutputLocked(f"{out_dir} is in use by {holder}: wait for it to finish, or give another "
                               f"output folder") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"process {os.getpid()} ({what})\n".encode(), 0)
        yield
    finally:
        os.close(fd)   # closing the descriptor releases the lock
