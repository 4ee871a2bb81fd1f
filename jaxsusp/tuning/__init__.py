"""Gradient-based tuning of controllers (and passive parameters) through whole rollouts.

The layers, each importing only those above it in this list:

* :mod:`~jaxsusp.tuning.problem`: the problem, its loss weights and errors, the starting controllers, the road cells;
* :mod:`~jaxsusp.tuning.transforms`: the unconstrained variables and the parameters they map to;
* :mod:`~jaxsusp.tuning.checks`: a problem checked before anything is compiled;
* :mod:`~jaxsusp.tuning.loss`: the roads of a step, the loss and its gradient;
* :mod:`~jaxsusp.tuning.build`: :func:`~jaxsusp.tuning.build.make_problem`;
* :mod:`~jaxsusp.tuning.checkpoint`: a run's identity and its checkpoint file;
* :mod:`~jaxsusp.tuning.tuner`: one optimiser step and the validation;
* :mod:`~jaxsusp.tuning.optimiser`: the loop, :func:`~jaxsusp.tuning.optimiser.tune`;
* :mod:`~jaxsusp.tuning.tuned`: the tuned result as JSON, and rebuilt from it;
* :mod:`~jaxsusp.tuning.recipe`: TOML recipes;
* :mod:`~jaxsusp.tuning.report`: the before/after tables;
* :mod:`~jaxsusp.tuning.run`: ``jaxsusp tune FILE --out DIR``.

:mod:`jaxsusp.tune` re-exports their public names.
"""
