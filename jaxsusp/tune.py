"""Gradient-based tuning of controllers (and passive parameters) through whole rollouts.

Every public name of :mod:`jaxsusp.tuning`, one import away: ``from jaxsusp import tune``, then
``tune.make_problem``, ``tune.tune``, ``tune.run_recipe``, ``tune.load_tuned``. Each is defined in
the module of its job (:mod:`jaxsusp.tuning` lists them); the loss is described in
:mod:`jaxsusp.tuning.loss`, the parameter transforms in :mod:`jaxsusp.tuning.transforms`.
"""

from __future__ import annotations

from .tuning.problem import (COMFORT_METRICS, FAMILIES, TUNABLE, VEHICLE_TUNABLE, TuningError, NonFiniteError,
                             RisingLossWarning, LossWeights, TuningProblem, parameter_value, flat_names, flat_values,
                             start_controller, tunable_names, controller_leaf_paths, road_speeds, variant_cells, road_cells, plant)
from .tuning.transforms import C0, UNCONSTRAINED, IDENTITY, initial_raw, apply, checked_apply
from .tuning.checks import (check_start, check_weights, fraction, finite_numbers, check_problem, memory_estimate,
                            work_estimate, steps_per_road, check_problem_memory, check_run_length)
from .tuning.loss import (validation_key, training_key, draw_roads, evaluate, loss_from_metrics, loss_and_metrics,
                          gradient, passive_reference)
from .tuning.build import make_problem
from .tuning.checkpoint import (digest, weights_identity, run_identity, identity_differences, save_checkpoint,
                                load_checkpoint, parameter_columns, history_rows)
from .tuning.tuner import ProgramKey, forward_mode_can_win, check_tuner_arguments, Tuner
from .tuning.optimiser import tune, tune_locked, random_search
from .tuning.tuned import start_configuration, load_tuned
from .tuning.recipe import (load_recipe, controller_from_recipe, problem_from_recipe, checked_recipe_problem,
                            check_recipe_length)
from .tuning.report import (ZERO_SHARE, BEFORE_AFTER_METRICS, VARIANT_COLUMNS, before_after_rows, before_after_markdown,
                            variant_rows, parameter_unit, parameter_rows, parameters_markdown)
from .tuning.run import run_recipe

__all__ = ["COMFORT_METRICS", "FAMILIES", "TUNABLE", "VEHICLE_TUNABLE", "TuningError", "NonFiniteError",
           "RisingLossWarning", "LossWeights", "TuningProblem", "parameter_value", "flat_names", "flat_values",
           "start_controller", "tunable_names",
           "controller_leaf_paths", "road_speeds", "variant_cells",
           "road_cells", "plant", "C0", "UNCONSTRAINED", "IDENTITY", "initial_raw", "apply", "checked_apply", "check_start",
           "check_weights", "fraction", "finite_numbers", "check_problem", "memory_estimate", "work_estimate",
           "steps_per_road", "check_problem_memory", "check_run_length", "validation_key", "training_key",
           "draw_roads", "evaluate", "loss_from_metrics", "loss_and_metrics", "gradient", "passive_reference",
           "make_problem", "digest", "weights_identity", "run_identity", "identity_differences", "save_checkpoint",
           "load_checkpoint", "parameter_columns", "history_rows", "ProgramKey", "forward_mode_can_win", "check_tuner_arguments", "Tuner", "tune",
           "tune_locked", "random_search", "start_configuration", "load_tuned", "load_recipe",
           "controller_from_recipe", "problem_from_recipe", "checked_recipe_problem", "check_recipe_length",
           "ZERO_SHARE", "BEFORE_AFTER_METRICS", "VARIANT_COLUMNS", "before_after_rows", "before_after_markdown",
           "variant_rows", "parameter_unit", "parameter_rows", "parameters_markdown", "run_recipe"]
