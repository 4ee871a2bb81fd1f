"""The tables of a tuning run: validation metrics before and after, overall and per plant variant, and the
tuned parameters before and after."""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import io
from .._repr import unit_of
from .problem import flat_values

__all__ = ["ZERO_SHARE", "BEFORE_AFTER_METRICS", "VARIANT_COLUMNS", "before_after_rows", "before_after_markdown",
           "variant_rows", "parameter_unit", "parameter_rows", "parameters_markdown"]

#: Values below this share of a metric's scale are shown as 0: ``travel_excess_rms`` (and
#: ``force_excess_rms``) add 1e-30 inside their square root for a smooth gradient, so "none"
#: reads 1e-15.
ZERO_SHARE = 1e-12


BEFORE_AFTER_METRICS = ("loss", "heave_acc_wk_rms", "pitch_acc_we_rms", "roll_acc_we_rms", "heave_acc_rms",
                        "pitch_acc_rms", "roll_acc_rms", "susp_defl_peak", "tyre_load_ratio", "force_rms",
                        "force_rate_rms", "travel_excess_rms")


def before_after_rows(before: dict, after: dict, *, travel_limit: float) -> list[dict]:
    """The rows of before_after.{csv,md}: ``metric, before, after, ratio``.

    ``travel_excess_rms`` below :data:`ZERO_SHARE` of ``travel_limit`` is 0 (the smoothing floor,
    not an excess).

    Args:
        before: the validation metrics at the start.
        after: the validation metrics after tuning.
        travel_limit: the suspension travel limit [m].

    Returns:
        One dict per metric of :data:`BEFORE_AFTER_METRICS` in ``after``; the ratio is None where
        ``before`` is 0.
    """
    floor = {"travel_excess_rms": ZERO_SHARE * travel_limit}
    rows = []
    for k in BEFORE_AFTER_METRICS:
        if k not in after:
            continue
        b, a = (0.0 if abs(v) < floor.get(k, 0.0) else v for v in (float(before[k]), float(after[k])))
        rows.append(dict(metric=k, before=b, after=a, ratio=a / b if b else None))
    return rows


def before_after_markdown(rows: list[dict]) -> str:
    """before_after.md: the rows as a markdown table, a missing ratio shown as "-".

    Args:
        rows: from :func:`before_after_rows`.

    Returns:
        The table's text.
    """
    shown = [dict(r, ratio="-" if r["ratio"] is None else r["ratio"]) for r in rows]
    return io.markdown_table(shown, ["metric", "before", "after", "ratio"])


#: the columns of ``variants.csv``: per plant variant, before and after tuning
VARIANT_COLUMNS = ("loss", "heave_ratio", "pitch_ratio", "roll_ratio", "tyre_load_ratio", "susp_defl_peak",
                    "force_rms")


def variant_rows(before: list, after: list, fields: list) -> list[dict]:
    """One row per plant variant: its fields, then each of :data:`VARIANT_COLUMNS` before and after tuning.

    Args:
        before: per variant, at the start (:meth:`~jaxsusp.tuning.tuner.Tuner.validation_by_variant`).
        after: per variant, after tuning.
        fields: the variant fields.

    Returns:
        The rows (``heave_ratio``: ISO-weighted RMS over that variant's passive car).
    """
    rows = []
    for b, a in zip(before, after):
        row = {k: b[k] for k in fields}
        for c in VARIANT_COLUMNS:
            row[f"{c}_before"], row[f"{c}_after"] = b[c], a[c]
        rows.append(row)
    return rows


def parameter_unit(pair, name: str) -> str:
    """The unit of a tuned parameter, from its field's doc (``vehicle.c1`` -> ``N s/m``).

    Args:
        pair: ``(vehicle, controller)``.
        name: the tuned parameter (``vehicle.<field>``, or a dotted path into the controller).

    Returns:
        The unit, or ``""`` where the field's doc gives none.
    """
    vehicle, owner = pair
    path = name.split(".")
    if path[0] == "vehicle":
        owner, path = vehicle, path[1:]
    for part in path[:-1]:
        owner = getattr(owner, part)
    fields = {f.name: f for f in dataclasses.fields(owner)} if dataclasses.is_dataclass(owner) else {}
    f = fields.get(path[-1])
    return unit_of(f.metadata.get("doc", "")) if f is not None else ""


def parameter_rows(names, before, after, *, max_scalars: int = 64) -> list[dict]:
    """The rows of parameters.md: ``parameter, before, after, unit``, one per tuned scalar.

    Args:
        names: the tuned parameters.
        before: the start ``(vehicle, controller)``.
        after: the tuned ``(vehicle, controller)``.
        max_scalars: a parameter with more scalars (a policy's weights) is one row, ``name (RMS of N)``,
            its before and after the root mean square of its scalars (history.csv and
            tuned_parameters.json keep every value).

    Returns:
        One dict per scalar, named as history.csv's columns (:func:`~jaxsusp.tuning.problem.flat_names`).
    """
    rows = []
    for n in names:
        unit = parameter_unit(before, n)
        b, a = flat_values(before, (n,)), flat_values(after, (n,))
        if len(b) > max_scalars:
            rms = lambda d: float(np.sqrt(np.mean(np.square(list(d.values())))))  # noqa: E731
            rows.append(dict(parameter=f"{n} (RMS of {len(b)})", before=rms(b), after=rms(a), unit=unit))
            continue
        rows += [dict(parameter=c, before=b[c], after=a[c], unit=unit) for c in b]
    return rows


def parameters_markdown(rows: list[dict]) -> str:
    """parameters.md: the rows as a markdown table, six significant digits.

    Args:
        rows: from :func:`parameter_rows`.

    Returns:
        The table's text.
    """
    return io.markdown_table(rows, ["parameter", "before", "after", "unit"], floatfmt=".6g")
