"""Short reprs and Jupyter tables of parameter dataclasses (a car, a controller): kind, key numbers, shapes.

A scalar leaf shows its value (a range ``lo..hi`` where it has batch axes), with the unit its field's doc
gives in brackets (``doc="skyhook damping c_sky [N s/m]"``); an array leaf shows its own shape per car; a
nested parameter tree its class; a static field its value where it differs from its default. The batch
shape of the leaves closes the line where there is one. Nothing here prints an array's values.
"""

from __future__ import annotations

import dataclasses
import html
import re
from typing import Mapping, NamedTuple

import jax
import numpy as np

from ._tree import batch_shape_of, event_ndims, event_shape

__all__ = ["MAX_CHARS", "unit_of", "meaning_of", "one_line", "html_table"]

#: a one-line repr stays below 200 characters: the units, then whole fields make way
MAX_CHARS = 199

_UNIT = re.compile(r"\s*\[([^\[\]]+)\]")


def unit_of(doc: str) -> str:
    """The unit of a field from its doc: the first bracketed text (``"damping c_1 [N s/m]"`` -> ``"N s/m"``).

    Args:
      doc: the field's ``doc``.

    Returns:
      The unit, or ``""`` where the doc gives none.
    """
    found = _UNIT.search(doc or "")
    return found.group(1).strip() if found else ""


def meaning_of(doc: str) -> str:
    """A field's doc without its unit: what the field is."""
    return " ".join(_UNIT.sub("", doc or "", count=1).split())


class _Item(NamedTuple):
    """One field as the repr and the table show it."""

    name: str
    kind: str          #: "scalar", "array", "tree", "static" or "none"
    text: str          #: the value, range or shape, without unit
    unit: str
    doc: str
    default: bool      #: a static field or a car's scalar at its field's default (left out of the line)


def _number(x) -> str:
    return f"{float(x):.6g}"


def _shape_text(shape) -> str:
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def _leaf_text(value, nd: int) -> tuple[str, str]:
    """``(kind, text)`` of an array leaf with ``nd`` axes of its own."""
    shape = tuple(np.shape(value))
    own, batch = shape[len(shape) - nd:] if nd else (), shape[: len(shape) - nd]
    if own:
        return "array", _shape_text(own)
    if isinstance(value, jax.core.Tracer):
        return "scalar", "traced"
    a = np.asarray(value)
    if a.dtype.kind not in "biuf":
        return "array", f"{a.dtype} {_shape_text(shape)}"
    if not batch or a.size == 0:
        return "scalar", _number(a.reshape(-1)[0]) if a.size else "empty"
    lo, hi = np.min(a), np.max(a)
    return "scalar", _number(lo) if lo == hi else f"{_number(lo)}..{_number(hi)}"


def _item(obj, f: dataclasses.Field) -> _Item:
    value, doc = getattr(obj, f.name), f.metadata.get("doc", "")
    unit = unit_of(doc)
    if f.metadata.get("static", False):
        shown = _number(value) if isinstance(value, (float, np.floating)) else repr(value)
        return _Item(f.name, "static", shown, unit, doc, _is_default(value, f))
    if value is None:
        return _Item(f.name, "none", "None", unit, doc, True)
    if dataclasses.is_dataclass(value):
        return _Item(f.name, "tree", type(value).__name__, unit, doc, False)
    if isinstance(value, (tuple, list, dict)):
        n = len(jax.tree_util.tree_leaves(value))
        return _Item(f.name, "tree", f"{type(value).__name__} of {n} leaves", unit, doc, False)
    try:
        kind, text = _leaf_text(value, len(event_shape(f) or ()))
    except (TypeError, ValueError):     # not an array (check_controller refuses it): say what it is
        kind, text = "array", type(value).__name__
    return _Item(f.name, kind, text, unit, doc, kind == "scalar" and _is_default(value, f))


def _is_default(value, f: dataclasses.Field) -> bool:
    """Whether a static field, or a scalar leaf of one car, holds its field's (number) default."""
    if f.default is dataclasses.MISSING or f.default is None or isinstance(value, jax.core.Tracer):
        return False
    try:
        return bool(np.shape(value) == () and value == f.default)
    except (TypeError, ValueError):
        return False


def _batch_text(obj) -> str:
    """The leaves' batch shape (``""`` where they have none)."""
    try:
        batch = batch_shape_of((obj, event_ndims(obj)))
    except (TypeError, ValueError):      # leaves whose batch axes do not broadcast (the engine refuses them)
        return "batch shapes differ"
    return f"batch shape {_shape_text(batch)}" if batch else ""


def _parts(items: list, units: bool, group: bool) -> list[str]:
    """The fields of the one-line repr: scalars, arrays (grouped by shape), changed statics, nested trees."""
    parts = [f"{i.name}={i.text}" + (f" {i.unit}" if units and i.unit and i.text != "traced" else "")
             for i in items if i.kind == "scalar" and not i.default]
    arrays = [i for i in items if i.kind == "array"]
    if group:
        shapes: dict[str, list[str]] = {}
        for i in arrays:
            shapes.setdefault(i.text, []).append(i.name)
        parts += [f"{' '.join(names)}: {shape}" for shape, names in shapes.items()]
    else:
        parts += [f"{i.name}: {i.text}" for i in arrays]
    parts += [f"{i.name}={i.text}" for i in items if i.kind == "static" and not i.default]
    parts += [f"{i.name}: {i.text}" for i in items if i.kind == "tree"]
    return parts


def one_line(obj, limit: int = MAX_CHARS) -> str:
    """The one-line repr of a parameter dataclass: ``Skyhook(c_sky=3000 N s/m, u_max=3000 N, model: VehicleParams)``.

    Where the whole line would be longer than ``limit``, arrays of one shape are named together
    (``k1 k0 Q: (3,)``), then the units are left out, then the last fields (``+3 more``).

    Args:
      obj: a :func:`~jaxsusp._tree.pytree_dataclass` instance (a car, a controller).
      limit: the most characters of the line.

    Returns:
      The line.
    """
    items = [_item(obj, f) for f in dataclasses.fields(obj)]
    batch = _batch_text(obj)
    close = [batch] if batch else []
    line = ""
    for units, group in ((True, False), (True, True), (False, True)):
        parts = _parts(items, units, group)
        line = f"{type(obj).__name__}({', '.join(parts + close)})"
        if len(line) <= limit:
            return line
    while parts:
        parts.pop()
        more = f"+{len(_parts(items, False, True)) - len(parts)} more"
        line = f"{type(obj).__name__}({', '.join(parts + [more] + close)})"
        if len(line) <= limit:
            break
    return line


def _symbol_html(symbol: str) -> str:
    """``"m_u"`` as m<sub>u</sub>."""
    base, _, sub = symbol.partition("_")
    return html.escape(base) + (f"<sub>{html.escape(sub)}</sub>" if sub else "")


def html_table(obj, symbols: Mapping[str, str] | None = None) -> str:
    """A Jupyter table of a parameter dataclass's fields: field, symbol, value or shape, unit, meaning.

    Args:
      obj: a :func:`~jaxsusp._tree.pytree_dataclass` instance (a car, a controller).
      symbols: field -> its symbol (``"m_u"``: a subscript after the underscore); None: no symbol column.

    Returns:
      The HTML of the table, its caption the class and the batch shape.
    """
    items = [_item(obj, f) for f in dataclasses.fields(obj)]
    batch = _batch_text(obj)
    heads = ["field"] + (["symbol"] if symbols is not None else []) + ["value or shape", "unit", "meaning"]
    rows = []
    for i in items:
        shown = f"shape {i.text}" if i.kind == "array" else i.text
        cells = [f"<code>{html.escape(i.name)}</code>"]
        if symbols is not None:
            cells.append(_symbol_html(symbols.get(i.name, "")))
        cells += [html.escape(shown), html.escape(i.unit), html.escape(meaning_of(i.doc))]
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    caption = html.escape(type(obj).__name__ + (f", {batch}" if batch else ""))
    return (f"<table><caption>{caption}</caption><thead><tr>" + "".join(f"<th>{h}</th>" for h in heads)
            + "</tr></thead><tbody>" + "".join(rows) + "</tbody></table>")
