"""``jaxsusp tune FILE --out DIR``: a recipe tuned, and its parameters, tables, history and curves written."""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from .. import io
from .._progress import stages
from .optimiser import tune_locked
from .problem import TuningProblem, flat_names, flat_values, parameter_value
from .recipe import check_recipe_length, checked_recipe_problem, load_recipe
from .report import (before_after_markdown, before_after_rows, parameter_rows, parameter_unit, parameters_markdown,
                     variant_rows)
from .tuned import start_configuration

__all__ = ["run_recipe"]

def run_recipe(path, out_dir, *, progress: bool = True, allow_long: bool = False) -> dict:
    """``jaxsusp tune FILE --out DIR``: tune, then write params JSON, the tables, the history and its curves.

    The progress output (with ``progress``) names each stage from the start, compiling included; the
    tables are those ``jaxsusp tune`` prints: the validation metrics before and after, and every tuned
    scalar before and after (``parameters.md``).

    Args:
        path: the recipe (TOML, tuning/README.md).
        out_dir: the output folder, locked for the run (:func:`jaxsusp.io.output_lock`).
        progress: show progress (and warnings) on stderr.
        allow_long: accept a run beyond :data:`jaxsusp.limits.MAX_CAR_STEPS` car-steps (``--allow-long``).

    Returns:
        :func:`tune`'s result, with ``tables``: the text of each markdown file written
        (``before_after.md``, ``variants.md`` with plant variants, ``parameters.md``), as this run wrote
        them, and ``precision``: the rollouts' dtype (``"float32"`` or ``"float64"``, also in
        ``tuned_parameters.json``).

    Raises:
        jaxsusp.config.ConfigError: the recipe is invalid or too large (key and line named).
        jaxsusp.io.OutputLocked: another process is writing into ``out_dir`` (its pid named).
        jaxsusp.io.BrokenFileError: the folder's checkpoint is corrupt or inconsistent.
    """
    # checking the car against the time step compiles its linearisation: a stage of the progress output
    with stages([f"checking {os.path.basename(os.fspath(path))}: the recipe, the car's modes against dt"],
                disable=not progress) as st:
        st.next()
        recipe = load_recipe(path)
        problem = checked_recipe_problem(recipe)      # the sizes the machine cannot hold, then the run's length
        check_recipe_length(recipe, allow_long=allow_long)
    with io.output_lock(out_dir, "jaxsusp tune"):
        return _run_recipe(recipe, problem, out_dir, progress)


def _run_recipe(recipe: dict, problem: TuningProblem, out_dir, progress: bool) -> dict:
    """:func:`run_recipe` with the recipe's problem built (its passive reference computed by the tuning
    loop, under its progress output) and ``out_dir`` locked."""
    from .. import plots

    t = recipe["tune"]
    os.makedirs(out_dir, exist_ok=True)
    res = tune_locked(problem, t["steps"], out_dir, learning_rate=t["learning_rate"], mode=t["mode"],
                eval_every=t["eval_every"], checkpoint_every_steps=5, progress=progress, optimizer=None,
                patience=t["patience"], on_rising=t["on_rising"], stacklevel=4)
    tuned = {n: np.asarray(parameter_value((res["vehicle"], res["controller"]), n)).tolist() for n in problem.names}
    start = {n: np.asarray(parameter_value((problem.base_vehicle, problem.base_controller), n)).tolist()
             for n in problem.names}
    res["precision"] = jnp.dtype(jnp.result_type(problem.base_vehicle.m)).name     # the rollouts' dtype
    io.write_json_atomic(os.path.join(out_dir, "tuned_parameters.json"),
                         dict(recipe=recipe["tune"]["name"], family=problem.family, precision=res["precision"],
                              mode=res["mode"], engine=res["engine"],
                              mode_timings=res["timings"], mode_note=res["mode_note"], start=start,
                              tuned=tuned, raw={n: np.asarray(v).tolist() for n, v in res["raw"].items()},
                              start_configuration=start_configuration(problem, recipe),
                              validation_before=res["before"], validation_after=res["after"],
                              steps_done=res["history"][-1]["step"] if res["history"] else 0,
                              stopped_early=res["stopped"], warnings=res["warnings"],
                              versions=io.versions()))
    rows = before_after_rows(res["before"], res["after"], travel_limit=problem.weights.travel_limit)
    io.write_csv_atomic(os.path.join(out_dir, "before_after.csv"), rows)
    res["tables"] = {"before_after.md": before_after_markdown(rows) + "\n"}
    if problem.variants:
        rows = variant_rows(res["before_by_variant"], res["after_by_variant"], [k for k, _ in problem.variants])
        io.write_csv_atomic(os.path.join(out_dir, "variants.csv"), rows)
        res["tables"]["variants.md"] = io.markdown_table(rows, list(rows[0]))
    start_pair = (problem.base_vehicle, problem.base_controller)
    res["tables"]["parameters.md"] = parameters_markdown(parameter_rows(problem.names, start_pair,
                                                                        (res["vehicle"], res["controller"])))
    for name, text in res["tables"].items():
        io.write_text_atomic(os.path.join(out_dir, name), text)
    hist = res["history"]
    title = f"{recipe['tune']['name']}: {problem.family}, tuning {', '.join(problem.names)}"
    fig = plots.loss_curves([h["step"] for h in hist], [h["train"] for h in hist],
                            [(h["step"], h["val"]) for h in hist if "val" in h], title=title)
    io.save_figure_atomic(fig, os.path.join(out_dir, "loss_curves.png"))
    # from the start (step 0) through each step (NaN where a resumed old checkpoint did not record it)
    first = flat_values(start_pair, problem.names)
    curves = {n: {c: [first[c]] + [h.get("params", {}).get(c, np.nan) for h in hist]
                  for c in flat_names(n, np.shape(parameter_value(start_pair, n)))} for n in problem.names}
    fig = plots.parameter_trajectories([0] + [h["step"] for h in hist], curves,
                                       units={n: parameter_unit(start_pair, n) for n in problem.names}, title=title)
    io.save_figure_atomic(fig, os.path.join(out_dir, "parameter_trajectories.png"))
    return res
