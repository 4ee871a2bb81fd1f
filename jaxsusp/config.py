"""TOML experiment files (sweeps, tuning recipes): loading, and errors that name key and line.

``load(path)`` parses the file with the standard library's ``tomllib`` and also records the line
of every key, so semantic validation elsewhere can say ``sweeps/x.toml:12: road.speeds: ...``.
:class:`Spec` describes the allowed keys of a table; :meth:`Spec.check` rejects unknown keys,
wrong types and impossible values with that message, before anything is compiled.

Also the names that experiments and the command line use, importable without JAX (this module
imports none at load, so ``jaxsusp --help`` answers at once): the ISO 8608 road classes and wheel
layouts (re-exported by :mod:`jaxsusp.road`).
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Callable, Mapping

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["ConfigError", "Document", "load", "loads", "Field", "Spec", "repeated", "vehicle_spec", "vehicle_from_table",
           "ISO8608_CLASSES", "LAYOUTS", "is_of_types"]

#: ISO 8608 road classes: class letter -> displacement PSD coefficient Gd(n0) [m^3] at
#: n0 = 0.1 cycles/m. These are the GEOMETRIC MEANS of the classes; the class boundaries are half
#: and double these values (some public code uses a boundary by mistake).
ISO8608_CLASSES: dict[str, float] = {
    "A": 16e-6,
    "B": 64e-6,
    "C": 256e-6,
    "D": 1024e-6,
    "E": 4096e-6,
    "F": 16384e-6,
    "G": 65536e-6,
    "H": 262144e-6,
}

#: Wheel layouts of the random road: ``"delayed"`` (two tracks, rear wheels follow the front ones)
#: and ``"independent"`` (four independent tracks, the article's literal reading).
LAYOUTS = ("delayed", "independent")

class ConfigError(ValueError):
    """A bad experiment file: the message starts with ``file:line: key:``."""


_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-\"'.]+)\s*=")


def _split_key(text: str) -> tuple[str, ...]:
    return tuple(part.strip().strip("\"'") for part in text.split("."))


@dataclasses.dataclass
class Document:
    """A parsed TOML file: ``data`` and the line of each key path (array tables indexed)."""

    path: str
    data: dict
    lines: dict

    def line(self, key_path: tuple) -> int:
        """Line of ``key_path`` (or of its closest recorded parent; 0 if unknown)."""
        key_path = tuple(key_path)
        while key_path:
            if key_path in self.lines:
                return self.lines[key_path]
            key_path = key_path[:-1]
        return 0

    def error(self, key_path: tuple, message: str) -> ConfigError:
        """The error for ``key_path``: ``file:line: key: message``, to raise."""
        name = ".".join(str(k) if not isinstance(k, int) else f"[{k}]" for k in key_path).replace(".[", "[")
        return ConfigError(f"{self.path}:{self.line(key_path)}: {name or '(top level)'}: {message}")


def loads(text: str, path: str = "<string>") -> Document:
    """Parse TOML ``text``; a syntax error becomes a :class:`ConfigError` with its line.

    Args:
      text: the TOML text.
      path: the file name the messages give.

    Returns:
      The document.

    Raises:
      ConfigError: the text is not valid TOML.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        line = getattr(e, "lineno", None)
        if line is None:
            m = re.search(r"line (\d+)", str(e))
            line = int(m.group(1)) if m else 0
        raise ConfigError(f"{path}:{line}: not valid TOML: {e}") from None
    lines: dict[tuple, int] = {}
    table: tuple = ()
    counts: dict[tuple, int] = {}
    for number, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.split("#", 1)[0] if '"' not in raw and "'" not in raw else raw
        m = _HEADER.match(stripped)
        if m and not _KEY.match(stripped):
            name = _split_key(m.group(2))
            if m.group(1) == "[[":
                i = counts.get(name, 0)
                counts[name] = i + 1
                table = name + (i,)
            else:
                table = name
            lines.setdefault(table, number)
            continue
        m = _KEY.match(stripped)
        if m:   # a dotted key also defines its tables: `a.b = 1` gives the line of ("a",) too
            key = table + _split_key(m.group(1))
            for end in range(len(table) + 1, len(key) + 1):
                lines.setdefault(key[:end], number)
    return Document(path=path, data=data, lines=lines)


def load(path) -> Document:
    """Read and parse a TOML file (see :func:`loads`).

    Args:
      path: the file.

    Returns:
      The document.

    Raises:
      ConfigError: the file is not UTF-8 or not valid TOML.
      OSError: the file cannot be read.
    """
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}:0: not UTF-8 text: {e}") from None
    return loads(text, str(path))


@dataclasses.dataclass(frozen=True)
class Field:
    """One allowed key: its type(s), whether a list of them is accepted, and a value check."""

    types: tuple
    doc: str = ""
    required: bool = False
    default: Any = None
    list_ok: bool = False                       #: a list of values (a grid axis) is accepted
    check: Callable[[Any], str | None] | None = None   #: returns an error message or None

    def describe(self) -> str:
        """The allowed types in words, for messages."""
        names = "/".join(t.__name__ for t in self.types)
        return f"{names} or a list of them" if self.list_ok else names


@dataclasses.dataclass(frozen=True)
class Spec:
    """The allowed keys of one table."""

    fields: Mapping[str, Field]
    allow_extra: bool = False

    def check(self, doc: Document, table: Mapping, where: tuple) -> dict:
        """Validate ``table``; return it with defaults filled in.

        Args:
          doc: the document, for the messages' lines.
          table: the table to check.
          where: its key path in ``doc``.

        Returns:
          The table, every field present.

        Raises:
          ConfigError: an unknown or missing key, a value of the wrong type, or one its check
            refuses.
        """
        if not isinstance(table, Mapping):
            raise doc.error(where, f"must be a table, got {type(table).__name__}")
        for key in table:
            if key not in self.fields and not self.allow_extra:
                raise doc.error(where + (key,), f"unknown key; allowed here: {', '.join(sorted(self.fields))}")
        out = {}
        for key, f in self.fields.items():
            if key not in table:
                if f.required:
                    raise doc.error(where, f"missing required key '{key}' ({f.doc})")
                out[key] = f.default
                continue
            value = table[key]
            values = value if (f.list_ok and isinstance(value, list)) else [value]
            if f.list_ok and isinstance(value, list) and not value:
                raise doc.error(where + (key,), "an empty list has no values to sweep")
            for v in values:
                if not is_of_types(v, f.types):
                    raise doc.error(where + (key,), f"expected {f.describe()}, got {type(v).__name__} {v!r}")
                if f.check is not None:
                    problem = f.check(v)
                    if problem:
                        raise doc.error(where + (key,), problem)
            if f.list_ok and isinstance(value, list):
                problem = repeated(value)
                if problem:
                    raise doc.error(where + (key,), problem)
            out[key] = value
        for key in table:
            if key not in out:
                out[key] = table[key]
        return out


def is_of_types(v, types) -> bool:
    """Whether ``v`` is one of ``types`` as a TOML value reads: a bool only where ``bool`` is allowed,
    an int wherever ``float`` is.

    Args:
      v: a value read from TOML.
      types: the allowed types.

    Returns:
      True where ``v`` is allowed.
    """
    if isinstance(v, bool):
        return bool in types
    if isinstance(v, int) and float in types:
        return True
    return isinstance(v, types)


def repeated(values, show=repr) -> str | None:
    """An error message if a value occurs twice in ``values`` (a grid axis), else None.

    Args:
      values: the values of a grid axis.
      show: how a value is written in the message.

    Returns:
      The message, or None.
    """
    for i, v in enumerate(values):
        for j in range(i):
            if values[j] == v:
                first, again = show(values[j]), show(v)
                same = first if first == again else f"{first} and {again}"
                return (f"{same} is given twice (entries {j} and {i}); every value of a grid axis "
                        f"must differ")
    return None


def positive(v) -> str | None:
    """A :class:`Field` check: an error message unless ``v`` is a finite number > 0."""
    return None if (isinstance(v, (int, float)) and math.isfinite(v) and v > 0) else f"{v!r} must be > 0"


def nonnegative(v) -> str | None:
    """A :class:`Field` check: an error message unless ``v`` is a finite number >= 0."""
    return None if (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) else f"{v!r} must be >= 0"


def one_of(*allowed) -> Callable[[Any], str | None]:
    """A :class:`Field` check: an error message unless the value is one of ``allowed``."""
    return lambda v: None if v in allowed else f"{v!r} is not allowed; choose one of {', '.join(map(repr, allowed))}"


def vehicle_spec(*, list_ok: bool) -> Spec:
    """The ``[vehicle]`` table of sweep files and tuning recipes.

    Any :class:`~jaxsusp.VehicleParams` leaf (``kn``, ``c1``, ``c2``, ``c3``, the anti-roll bars
    ``arb_front``, ``arb_rear`` and ``actuator_tau`` >= 0, the rest > 0:
    :data:`~jaxsusp.params.NONNEGATIVE_FIELDS`) and ``tyre_liftoff``.

    Args:
      list_ok: a list is a grid axis (sweep files); False for one car (tuning recipes).

    Returns:
      The table's spec.
    """
    from .params import NONNEGATIVE_FIELDS as nonneg
    from .params import VehicleParams
    fields = {f.name: Field((float,), f"VehicleParams.{f.name}", list_ok=list_ok,
                            check=nonnegative if f.name in nonneg else positive)
              for f in dataclasses.fields(VehicleParams) if not f.metadata.get("static")}
    fields["tyre_liftoff"] = Field((bool,), "a tyre that can leave the road (VehicleParams.tyre_liftoff)",
                                   list_ok=list_ok)
    return Spec(fields)


def vehicle_from_table(table: Mapping):
    """The article's car with the fields of a checked ``[vehicle]`` table replaced.

    Args:
      table: a checked ``[vehicle]`` table, one value per key.

    Returns:
      :meth:`~jaxsusp.VehicleParams.paper` with those fields replaced.
    """
    import jax.numpy as jnp

    from .params import VehicleParams
    car = VehicleParams.paper()
    return car.replace(**{k: v if isinstance(v, bool) else jnp.asarray(v) for k, v in table.items()}) if table else car
