"""The rollout engine behind :func:`jaxsusp.simulate` and :func:`jaxsusp.simulate_metrics`.

Its modules, each one job: :mod:`~jaxsusp.engine.trajectory` (the result type),
:mod:`~jaxsusp.engine.scan` (the ``lax.scan`` rollout, batch last), :mod:`~jaxsusp.engine.preview`
(the coming road a controller with a road preview sees), :mod:`~jaxsusp.engine.checks`
(the checks made before anything compiles), :mod:`~jaxsusp.engine.batching` (the batch-last layout
and the device sharding), :mod:`~jaxsusp.engine.continuation` (a run continued from a trajectory)
and :mod:`~jaxsusp.engine.select` (the native kernel or XLA). The entry points live in
:mod:`jaxsusp.simulate`.
"""
