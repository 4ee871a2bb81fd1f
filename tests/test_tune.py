"""The facade jaxsusp.tune: the public names of jaxsusp.tuning, one import away."""

from jaxsusp import tune


def test_public_names_are_exported():
    for name in ("apply", "run_recipe", "initial_raw", "LossWeights", "load_tuned", "start_controller", "flat_names",
                 "flat_values", "history_rows", "parameter_rows", "parameters_markdown"):
        assert name in tune.__all__ and callable(getattr(tune, name))
