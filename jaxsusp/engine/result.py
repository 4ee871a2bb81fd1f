"""The result of :func:`jaxsusp.simulate_metrics`: the metrics by name, and the engine that ran them."""

from __future__ import annotations

import difflib

import jax

__all__ = ["Metrics"]


class Metrics(dict):
    """Metric name -> array (the batch shape), plus ``engine``: ``"native"`` or ``"xla"``.

    A ``dict`` of arrays in every respect (its keys are the metrics only, so ``pandas.DataFrame(m)``
    and loops over ``m.items()`` see arrays), with the engine that ran the rollout as
    ``m.engine`` and ``m["engine"]``. It is a pytree whose arrays are the leaves and whose engine is
    static, so it passes through ``jax.jit``, ``jax.vmap`` and ``jax.grad`` like the plain dict.

    A missing name raises ``KeyError`` listing the closest metric names. Its ``repr`` is one line
    (engine, count, shape, the mean RMS heave acceleration, how many cars diverged); in a notebook
    it shows a table of each metric's mean and 95% interval (:func:`jaxsusp.tables.metrics_html`).
    """

    def __init__(self, values=(), engine: str = "xla"):
        super().__init__(values)
        self.engine = engine

    def __missing__(self, key):
        if key == "engine":
            return self.engine
        close = difflib.get_close_matches(str(key), [str(k) for k in self], n=3, cutoff=0.5)
        raise KeyError(f"{key!r} is not a metric of this result" + (f"; closest: {', '.join(close)}" if close else
                                                                    f"; the metrics: {', '.join(sorted(self))}"))

    def __repr__(self):
        from ..tables import metrics_repr

        return metrics_repr(self)

    def _repr_html_(self):
        from ..tables import metrics_html

        return metrics_html(self)

    def to_dataframe(self):
        """The metrics as a ``pandas.DataFrame``: one row per car, one column per metric.

        Returns:
          The frame of :func:`jaxsusp.tables.metrics_frame`: index ``car`` (the flat index over the
          batch axes), ``attrs["units"]`` every column's unit, ``attrs["engine"]`` the engine.

        Raises:
          ValueError: the metrics differ in shape.
        """
        from ..tables import metrics_frame

        return metrics_frame(self)

    def __reduce__(self):           # copy and deepcopy keep the engine
        return (Metrics, (dict(self), self.engine))


def _flatten(m: Metrics):
    keys = tuple(sorted(m))
    return [(jax.tree_util.DictKey(k), m[k]) for k in keys], (keys, m.engine)


def _unflatten(aux, values):
    keys, engine = aux
    return Metrics(zip(keys, values), engine=engine)


jax.tree_util.register_pytree_with_keys(Metrics, _flatten, _unflatten)
