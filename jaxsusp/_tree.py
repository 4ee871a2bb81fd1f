"""Immutable parameter pytrees and the batch-last layout used by the fast rollout path.

A parameter class is a frozen dataclass registered as a JAX pytree (like ``flax.struct`` or
``equinox.Module``): its array fields are leaves, so any of them can be differentiated or vmapped,
and fields marked ``static`` are hashable configuration that becomes part of the compiled program.

Every leaf declares its *event* rank: the number of trailing axes that belong to the quantity
itself (0 for a mass, 1 for the three output weights ``Q`` of a controller, ...). Axes in front of
the event axes are batch axes. The rollout engine uses this to move every batch axis to the end
(``batch-last``), the layout in which XLA vectorises the per-car arithmetic over the batch.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["pytree_dataclass", "param", "static", "event_shape", "check_fields", "event_ndims", "batch_shape_of", "to_batch_last",
           "from_batch_last", "tree_cast", "FLOAT_DTYPES", "float_dtype", "dtype_problem"]

#: The floating dtypes a rollout computes in. Narrower floats are refused: every parameter is cast
#: to the road's dtype, and in float16 kt = 250000 N/m overflows (inf, then NaN states) while
#: bfloat16 keeps 8 bits (the accelerations come out several % wrong).
FLOAT_DTYPES = ("float32", "float64")


def dtype_problem(name: str, dtype) -> str | None:
    """Why an array of ``dtype`` cannot enter a rollout, else None.

    Complex and floats other than float32/float64 are refused; integer and bool arrays pass (the
    caller converts them).

    Args:
      name: the array's name, for the message.
      dtype: its dtype.

    Returns:
      The message, or None.
    """
    dt = jnp.dtype(dtype)
    if dt.name in FLOAT_DTYPES or jnp.issubdtype(dt, jnp.integer) or dt == jnp.bool_:
        return None
    why = ("complex values have no meaning here (the imaginary part would be dropped)"
           if jnp.issubdtype(dt, jnp.complexfloating) else
           "too narrow: every parameter would be cast down to it (kt = 250000 N/m overflows float16, "
           "bfloat16 keeps 8 bits)" if jnp.issubdtype(dt, jnp.floating) else "not a number")
    return f"{name} has dtype {dt.name}: {why}; allowed: float32 or float64"


def float_dtype(dtype, name: str = "dtype"):
    """The requested floating dtype (float32 or float64), or JAX's default float for None.

    float64 needs JAX's 64-bit mode (without it JAX silently makes float32 arrays).

    Args:
      dtype: float32, float64 or None.
      name: the parameter's name, for the message.

    Returns:
      The numpy dtype.

    Raises:
      ValueError: not a floating dtype of the two, or float64 while ``jax_enable_x64`` is off
        (the message says how to turn the mode on).
    """
    if dtype is None:
        return jnp.dtype(jnp.result_type(float))
    try:
        dt = jnp.dtype(dtype)
    except TypeError:
        raise ValueError(f"{name} = {dtype!r} is not a dtype; allowed: float32 or float64") from None
    if dt.name not in FLOAT_DTYPES:
        raise ValueError(f"{name} = {dtype!r} must be a floating dtype (float32 or float64)")
    if dt.name == "float64" and not jax.config.jax_enable_x64:
        raise ValueError(f"{name} = {dtype!r} asks for float64, but JAX's 64-bit mode is off (JAX would "
                         f"silently give float32): call jax.config.update(\"jax_enable_x64\", True) "
                         f"(or set JAX_ENABLE_X64=1) before creating any array; allowed with x64 off: "
                         f"float32")
    return dt


def param(default: Any = dataclasses.MISSING, *, shape: tuple | None = None, doc: str = "", **kw):
    """A traced array field: a leaf that ``jax.grad`` and ``jax.vmap`` reach.

    The field's *own* shape per car is fixed, so that leading axes are always batch axes: a gain
    declared per corner (``shape=(4,)``) given as an array of shape (4,) is one car with four
    gains, and (8, 4) is eight cars.

    Args:
      default: the default value (none: required). A number, list or array default gives the
        field its shape when ``shape`` is not given; a list or an array default is handed to each
        instance as a JAX array.
      shape: the field's own shape per car: ``()`` a scalar, ``(4,)`` one value per corner,
        ``(3,)`` one per output, ``(4, 18)`` a matrix; ``None`` in place of a size accepts any size
        there. Leave it out for a field that holds a nested parameter tree (a
        :class:`~jaxsusp.VehicleParams`, a controller) or ``None``.
      doc: the field's meaning and unit.
      **kw: passed to ``dataclasses.field``.

    Returns:
      The dataclass field.

    Raises:
      TypeError: ``shape`` not a tuple of sizes (ints or None).
    """
    if shape is not None:
        if not isinstance(shape, (tuple, list)) or not all(d is None or isinstance(d, (int, np.integer))
                                                          for d in shape):
            raise TypeError(f"param(shape={shape!r}): allowed: a tuple of sizes (ints, or None for any size), "
                            f"e.g. () for a scalar or (4,) per corner")
        shape = tuple(None if d is None else int(d) for d in shape)
    elif default is not dataclasses.MISSING and default is not None and _is_number_array(default):
        shape = tuple(np.shape(default))
    if isinstance(default, (list, tuple, np.ndarray, jax.Array)):   # dataclasses refuse unhashable defaults
        value = default if isinstance(default, jax.Array) else np.asarray(default, dtype=float)
        kw["default_factory"] = lambda: jnp.asarray(value)
        default = dataclasses.MISSING
    return dataclasses.field(default=default, metadata={"shape": shape, "doc": doc}, **kw)


def _is_number_array(value) -> bool:
    if hasattr(value, "shape") and hasattr(value, "dtype"):     # arrays and tracers (np.asarray fails on these)
        return np.dtype(value.dtype).kind in "biuf" or jnp.issubdtype(value.dtype, jax.dtypes.prng_key)
    try:
        return np.asarray(value).dtype.kind in "biuf"
    except (TypeError, ValueError):
        return False


def event_shape(f: dataclasses.Field) -> tuple | None:
    """The declared own shape of a :func:`param` field (None: undeclared, a nested tree or a scalar)."""
    return f.metadata.get("shape")


def static(default: Any = dataclasses.MISSING, *, doc: str = "", **kw):
    """A static (hashable, compile-time) field: not a leaf.

    Args:
      default: the default value (none: required).
      doc: the field's meaning and unit.
      **kw: passed to ``dataclasses.field``.

    Returns:
      The dataclass field.
    """
    return dataclasses.field(default=default, metadata={"static": True, "doc": doc}, **kw)


class _NodeData:
    """A pytree node's static data: its class and its static fields' values, equal only for the same class;
    it prints as the values alone (so a treedef's text, which checkpoint digests hash, names no module)."""

    __slots__ = ("cls", "values")

    def __init__(self, cls, values: tuple):
        self.cls, self.values = cls, values

    def __eq__(self, other):
        return type(other) is _NodeData and self.cls is other.cls and self.values == other.values

    def __hash__(self):
        return hash((self.cls, self.values))

    def __repr__(self):
        return repr(self.values)


def _register(c, data: tuple, meta: tuple) -> None:
    """Registers the frozen dataclass ``c`` as a pytree: the ``data`` fields are children; the class and the
    ``meta`` fields' values are the node's static data.

    The class is in the static data because JAX's treedefs of two dataclasses registered by
    ``register_dataclass`` with equal static values compare equal even when their classes differ, and a
    compiled program of one (a built-in controller) could then be reused for the other (its subclass).
    """
    keys = tuple(jax.tree_util.GetAttrKey(n) for n in data)

    def flatten_with_keys(x):
        return [(k, getattr(x, n)) for k, n in zip(keys, data)], _NodeData(c, tuple(getattr(x, n) for n in meta))

    def flatten(x):
        return [getattr(x, n) for n in data], _NodeData(c, tuple(getattr(x, n) for n in meta))

    def unflatten(aux, children):
        obj = object.__new__(c)        # no __init__: the leaves may be tracers or JAX's placeholders
        for n, v in zip(data, children):
            object.__setattr__(obj, n, v)
        for n, v in zip(meta, aux.values):
            object.__setattr__(obj, n, v)
        return obj

    jax.tree_util.register_pytree_with_keys(c, flatten_with_keys, unflatten, flatten)


def pytree_dataclass(cls=None, /):
    """Make ``cls`` a frozen dataclass registered as a pytree (array fields are children).

    Applying it to a class that already is one (for instance a subclass of
    :class:`jaxsusp.controllers.Controller`, which is made one when it is defined) changes nothing.

    Args:
      cls: the class (or none, for ``@pytree_dataclass()``).

    Returns:
      The class (or the decorator), with a ``replace(**changes)`` method.
    """

    def wrap(c):
        if c.__dict__.get("_jaxsusp_pytree", False):
            return c
        c = dataclasses.dataclass(frozen=True)(c)
        fields = dataclasses.fields(c)
        data = tuple(f.name for f in fields if not f.metadata.get("static", False))
        meta = tuple(f.name for f in fields if f.metadata.get("static", False))
        _register(c, data, meta)
        if not hasattr(c, "replace"):          # a Controller subclass has the base class's
            def replace(self, **changes):
                """Return a copy with the given fields replaced (the instance itself is immutable)."""
                return dataclasses.replace(self, **changes)

            c.replace = replace
        c._jaxsusp_pytree = True
        return c

    return wrap if cls is None else wrap(cls)


def event_ndims(tree) -> Any:
    """A pytree of ints, same structure as ``tree``: the event rank of every leaf.

    Leaves of a :func:`pytree_dataclass` take their rank from the field; nested parameter objects
    are walked recursively; bare arrays outside a dataclass count as scalars per car (rank 0).

    Args:
      tree: a parameter object or pytree.

    Returns:
      The ranks, as a pytree of ``tree``'s structure.
    """
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        out = {}
        for f in dataclasses.fields(tree):
            if f.metadata.get("static", False):
                continue
            value = getattr(tree, f.name)
            if dataclasses.is_dataclass(value) or isinstance(value, (tuple, list, dict)):
                out[f.name] = event_ndims(value)
            else:
                out[f.name] = jax.tree_util.tree_map(lambda _: len(event_shape(f) or ()), value)
        return dataclasses.replace(tree, **out)
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):  # NamedTuple
        return type(tree)(*[event_ndims(t) for t in tree])
    if isinstance(tree, (tuple, list)):
        return type(tree)(event_ndims(t) for t in tree)
    if isinstance(tree, dict):
        return {k: event_ndims(v) for k, v in tree.items()}
    return jax.tree_util.tree_map(lambda _: 0, tree)


def _shape_text(shape) -> str:
    return "(" + ", ".join("any" if d is None else str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"


def check_fields(tree, owner: str, require_shapes: bool = False) -> None:
    """Check every array field of a parameter dataclass (and of the dataclasses nested in it)
    against its declared own shape; concrete and traced values alike (shapes are static).

    Args:
      tree: a :func:`pytree_dataclass` instance.
      owner: the name to report fields under (e.g. ``"controller"`` -> ``controller.gain``).
      require_shapes: an array in a field that declares no shape is an error (controllers must
        say every array field's shape; other parameter classes default to a scalar per car).

    Raises:
      TypeError: a field holds something that is not a number, an array, None or a nested
        parameter tree (e.g. a string, which belongs in a ``static`` field).
      ValueError: an array whose trailing axes contradict its field's declared shape, or (with
        ``require_shapes``) an array in a field that declares none; naming the field.
    """
    if not dataclasses.is_dataclass(tree) or isinstance(tree, type):
        return
    for f in dataclasses.fields(tree):
        if f.metadata.get("static", False):
            continue
        name, value = f"{owner}.{f.name}", getattr(tree, f.name)
        if value is None:
            continue
        if dataclasses.is_dataclass(value):
            check_fields(value, name, require_shapes=_requires_shapes(value))
            continue
        if isinstance(value, (tuple, list, dict)) and not _is_number_array(value):
            for i, item in enumerate(value.values() if isinstance(value, dict) else value):
                check_fields(item, f"{name}[{i}]", require_shapes)
            continue
        if not _is_number_array(value) or isinstance(value, (str, bytes)):
            raise TypeError(f"{name} = {value!r:.60} ({type(value).__name__}) is not a number or an array of "
                            f"numbers: a traced field (param) holds arrays; configuration such as a string or a "
                            f"flag used in Python control flow is declared with static(...)")
        declared, shape = event_shape(f), tuple(np.shape(value))
        if declared is None:
            if require_shapes:
                raise ValueError(f"{name} holds an array of shape {shape} but its field declares no shape: "
                                 f"declare it, param(shape=()) for a scalar per car, param(shape=(4,)) for one "
                                 f"value per corner, ... (leading axes are batch axes)")
            continue
        n = len(declared)
        own = shape[len(shape) - n:] if n else ()
        if len(shape) < n or any(d is not None and d != s for d, s in zip(declared, own)):
            raise ValueError(f"{name} has shape {shape}, but its own shape is {_shape_text(declared)} (per car; "
                             f"any leading axes are batch axes): give it trailing axes {_shape_text(declared)}")


def _requires_shapes(value) -> bool:
    return getattr(type(value), "_require_field_shapes", False)


def _leaf_batch_shape(leaf, nd: int, name: str = "") -> tuple[int, ...]:
    shape = np.shape(leaf)
    if len(shape) < nd:
        raise ValueError(f"parameter {name or 'leaf'} has shape {shape}; it needs at least {nd} "
                         f"trailing axes of its own")
    return tuple(shape[: len(shape) - nd])


def batch_shape_of(*trees_and_ndims, names: tuple[str, ...] | None = None) -> tuple[int, ...]:
    """Broadcast batch shape of several ``(tree, event_ndims_tree)`` pairs.

    Args:
      *trees_and_ndims: ``(tree, event_ndims_tree)`` pairs.
      names: one per pair (e.g. ``("params", "controller", "q", "x0")``), naming the inputs in
        the error.

    Returns:
      The broadcast batch shape.

    Raises:
      ValueError: batch axes that do not broadcast, or a leaf with fewer axes than its event rank.
    """
    per_input = []
    for tree, nds in trees_and_ndims:
        leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
        nd_leaves = jax.tree_util.tree_leaves(nds)
        per_input.append([(jax.tree_util.keystr(path), _leaf_batch_shape(leaf, n))
                          for (path, leaf), n in zip(leaves, nd_leaves)])
    shapes = [shape for one in per_input for _, shape in one]
    try:
        return tuple(np.broadcast_shapes(*shapes)) if shapes else ()
    except ValueError as err:
        names = names or tuple(f"input {i}" for i in range(len(per_input)))
        parts = []
        for name, one in zip(names, per_input):
            batched = [(path, shape) for path, shape in one if shape]
            if not batched:
                parts.append(f"{name} ()")
                continue
            try:
                shape = tuple(np.broadcast_shapes(*(s for _, s in batched)))
            except ValueError:   # the input's own leaves disagree: name each
                parts.append(", ".join(f"{name}{p} {s}" for p, s in batched))
                continue
            leaves = [name + p for p, _ in batched if p]   # the batched fields of a parameter tree
            more = f", ... ({len(leaves)} leaves)" if len(leaves) > 3 else ""
            parts.append(f"{name} {shape}" + (f" (from {', '.join(leaves[:3])}{more})" if leaves else ""))
        raise ValueError(f"batch axes of the inputs do not broadcast: {'; '.join(parts)}. Leading "
                         f"batch axes broadcast like NumPy shapes (equal, or 1, aligned from the "
                         f"right); use one batch shape for every input that has one") from err


def to_batch_last(tree, nds, batch_shape: tuple[int, ...]):
    """Move the batch axes of every leaf to one trailing axis.

    A leaf with event shape ``E`` becomes ``E + (B,)`` if it has batch axes (broadcast to
    ``batch_shape``, B = prod(batch_shape)) and ``E + (1,)`` if it has none, so that it broadcasts
    against batch-last arrays of shape ``(..., B)``.

    Args:
      tree: the pytree.
      nds: its event ranks (:func:`event_ndims`).
      batch_shape: the broadcast batch shape (:func:`batch_shape_of`).

    Returns:
      The tree in the batch-last layout.
    """
    size = int(math.prod(batch_shape))

    def conv(leaf, nd):
        leaf = jnp.asarray(leaf)
        event = leaf.shape[leaf.ndim - nd:] if nd else ()
        if leaf.ndim == nd:
            return leaf[..., None]
        leaf = jnp.broadcast_to(leaf, tuple(batch_shape) + event).reshape((size,) + event)
        return jnp.moveaxis(leaf, 0, -1)

    return jax.tree_util.tree_map(conv, tree, nds)


def from_batch_last(tree, batch_shape: tuple[int, ...], axis: int = 0):
    """Inverse of the layout change for outputs: trailing batch axis ``B`` -> ``batch_shape``.

    The trailing axis is moved to position ``axis`` and unflattened; size-1 trailing axes are
    broadcast first, so every output carries the full batch shape.

    Args:
      tree: the batch-last pytree.
      batch_shape: the batch shape to restore.
      axis: where the batch axes go.

    Returns:
      The tree with ``batch_shape`` at ``axis``.
    """
    size = int(math.prod(batch_shape))

    def conv(leaf):
        leaf = jnp.broadcast_to(leaf, leaf.shape[:-1] + (size,))
        leaf = jnp.moveaxis(leaf, -1, axis)
        return leaf.reshape(leaf.shape[:axis] + tuple(batch_shape) + leaf.shape[axis + 1:])

    return jax.tree_util.tree_map(conv, tree)


def tree_cast(tree, dtype):
    """Cast every floating leaf of ``tree`` to ``dtype``.

    Args:
      tree: any pytree.
      dtype: the float dtype.

    Returns:
      The cast tree (integer and bool leaves unchanged).
    """
    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
    return jax.tree_util.tree_map(cast, tree)

