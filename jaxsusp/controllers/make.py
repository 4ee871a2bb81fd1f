"""One name-to-controller factory for every job: :func:`make`.

A controller is named by its *kind*: one of the built-ins (:data:`BUILT_IN`), or an import path
``"package.module:factory"`` to a user's factory, which is called as ``factory(car, **options)``
and must return a :class:`~jaxsusp.controllers.Controller`. Every built-in is built for ``car``:
its model (the car it computes with) defaults to ``car``, the plant. The defaults of the options
are tabled once, on the controllers page of the documentation (docs/controllers.md).

An import path is looked up first in a given folder (``base_dir``: a recipe's or a sweep file's
own folder), then on ``sys.path``. A module file found in the folder is imported by its location,
under a module name unique to that file (``_jaxsusp_user_<name>_<digest of the path>``), once per
process: two folders that each hold a ``user_controllers.py`` give two modules, and neither
shadows a ``user_controllers`` module found on ``sys.path`` (prepending the folder to
``sys.path`` instead would leave the first folder's module cached under the plain name, where a
later import from another folder would silently get it).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import os
import re
import sys
import threading

from ..params import VehicleParams
from .base import Controller, check_model

__all__ = ["make", "BUILT_IN", "is_import_path", "resolve", "factory_source"]

#: the built-in kinds, in the order the errors list them
BUILT_IN = ("passive", "skyhook", "lqr", "psmc", "preview_lqr", "policy")

_IMPORT_PATH = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*(\.[A-Za-z_]\w*)*$")
_FORM = "an import path 'package.module:factory' to a factory called as factory(car, **options)"

#: modules imported by file location: absolute file path -> module (Python's import system keeps
#: one module per name; this keeps one per file)
_FILE_MODULES: dict = {}
_LOCK = threading.Lock()


def is_import_path(kind) -> bool:
    """Whether ``kind`` has the form ``"package.module:factory"``.

    Args:
      kind: the kind, any value.

    Returns:
      True for a string of that form (the module and the factory are not looked up).
    """
    return isinstance(kind, str) and bool(_IMPORT_PATH.match(kind))


def _kind_problem(kind) -> str:
    return f"kind = {kind!r}; allowed: {', '.join(map(repr, BUILT_IN))}, or {_FORM}"


def _module_file(base_dir: str, module: str) -> str | None:
    """The file of ``module`` (dotted: sub-folders) in ``base_dir``, or None."""
    stem = os.path.join(os.path.abspath(os.fspath(base_dir)), *module.split("."))
    for path in (stem + ".py", os.path.join(stem, "__init__.py")):
        if os.path.isfile(path):
            return os.path.realpath(path)
    return None


def _import_file(path: str, module: str):
    """The module of the file ``path``, imported once under a name unique to the file."""
    with _LOCK:
        if path in _FILE_MODULES:
            return _FILE_MODULES[path]
        digest = hashlib.sha256(path.encode()).hexdigest()[:12]
        name = f"_jaxsusp_user_{module.replace('.', '_')}_{digest}"
        spec = importlib.util.spec_from_file_location(name, path)
        mod = importlib.util.module_from_spec(spec)
        # registered under its unique name while it runs, as an import does (dataclasses and pickle
        # look the module of a class up there); no other name is touched
        sys.modules[name] = mod
        try:
            spec.loader.exec_module(mod)
        except BaseException:
            del sys.modules[name]
            raise
        _FILE_MODULES[path] = mod
        return mod


def _find_module(kind: str, base_dir):
    """The module of the import path ``kind``: from ``base_dir`` first, then ``sys.path``."""
    module = kind.split(":", 1)[0]
    if base_dir is not None:
        path = _module_file(base_dir, module)
        if path is not None:
            return _import_file(path, module)
    try:
        found = importlib.util.find_spec(module) is not None
    except (ModuleNotFoundError, ValueError):      # a parent package that does not exist
        found = False
    if not found:
        where = f"in {os.path.abspath(os.fspath(base_dir))} or on sys.path" if base_dir is not None else "on sys.path"
        raise ValueError(f"kind = {kind!r}: no module {module!r} {where}; allowed: a module file "
                         f"{module.replace('.', '/')}.py in the folder of the file that names it, or a module on "
                         f"sys.path")
    return importlib.import_module(module)


def resolve(kind: str, base_dir=None):
    """The factory an import path names.

    Args:
      kind: ``"package.module:factory"`` (the factory may be a dotted attribute path).
      base_dir: a folder looked in before ``sys.path`` (None: ``sys.path`` only).

    Returns:
      The factory, a callable.

    Raises:
      ValueError: ``kind`` is not an import path, its module is in neither place, or the module
        lacks the attribute (the message names which).
      TypeError: the attribute is not callable.
    """
    if not is_import_path(kind):
        raise ValueError(_kind_problem(kind))
    module, attr = kind.split(":", 1)
    obj = _find_module(kind, base_dir)
    for i, part in enumerate(attr.split(".")):
        if not hasattr(obj, part):
            owner = module + "".join("." + p for p in attr.split(".")[:i])
            file = getattr(obj, "__file__", None)
            raise ValueError(f"kind = {kind!r}: {owner!r}{f' ({file})' if file else ''} has no attribute {part!r}; "
                             f"allowed: a factory defined in module {module!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise TypeError(f"kind = {kind!r}: {attr!r} is a {type(obj).__name__}, not a factory; allowed: a callable "
                        f"factory(car, **options) that returns a jaxsusp.controllers.Controller")
    return obj


def factory_source(kind: str, base_dir=None) -> tuple[str, str] | None:
    """The file that defines an import path's factory and its text, for a job's digest.

    Args:
      kind: a kind (built-ins have none).
      base_dir: as :func:`resolve`'s.

    Returns:
      ``(path, text)``, or None for a built-in or a factory without a readable source file.
    """
    if kind in BUILT_IN:
        return None
    factory = resolve(kind, base_dir)
    try:
        path = inspect.getsourcefile(factory) or inspect.getfile(factory)
        with open(path, encoding="utf-8") as f:
            return path, f.read()
    except (TypeError, OSError):
        return None


def _keywords(fn, skip: int) -> tuple:
    """The keyword parameters of ``fn`` after its first ``skip`` parameters."""
    return tuple(p.name for p in list(inspect.signature(fn).parameters.values())[skip:]
                 if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def _check_options(kind: str, options: dict, allowed: tuple) -> None:
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        raise ValueError(f"{kind} option {unknown[0]!r} is unknown; allowed: {', '.join(allowed) or 'none'}")


def make(kind: str, car: VehicleParams | None, *, base_dir=None, **options) -> Controller:
    """The controller of ``kind``, built for the plant ``car``.

    The one mapping from a name to a controller that every job uses (the command line, sweeps,
    tuning recipes, Pareto fronts, ``reproduce``, ``load_tuned``). The built-ins:

    * ``"passive"``: :func:`~jaxsusp.controllers.passive` (no options);
    * ``"skyhook"``: :func:`~jaxsusp.controllers.skyhook` with ``model = car`` unless given;
    * ``"lqr"``: ``lqr(car, **options)`` (:func:`~jaxsusp.controllers.lqr`);
    * ``"psmc"``: ``psmc(car, **options)`` (:func:`~jaxsusp.controllers.psmc`);
    * ``"preview_lqr"``: ``preview_lqr(car, **options)`` (:func:`~jaxsusp.controllers.preview_lqr`);
    * ``"policy"``: ``policy(car, **options)`` (:func:`~jaxsusp.controllers.policy`, an untrained network);

    and an import path ``"package.module:factory"``: ``factory(car, **options)``, looked up in
    ``base_dir`` and then on ``sys.path`` (the module docstring says how). The options' defaults
    are those of the table on the controllers page (docs/controllers.md).

    Args:
      kind: a built-in kind or an import path.
      car: the plant the controller is built for (None: :meth:`VehicleParams.paper`).
      base_dir: the folder an import path is looked up in first (a recipe's or sweep file's
        folder; None: ``sys.path`` only).
      **options: the factory's keyword arguments.

    Returns:
      The controller (not validated: call its ``validate()``).

    Raises:
      ValueError: an unknown kind (the built-ins and the import-path form listed), an import path
        whose module or attribute is missing (named), or an option a built-in does not have
        (named, with the allowed ones).
      TypeError: ``kind`` not a string, ``car`` not a ``VehicleParams``, a user factory's result
        not a :class:`~jaxsusp.controllers.Controller`; a user factory's own ``TypeError`` for an
        option it does not take propagates as it is (it names the option).
    """
    from . import lqr, passive, policy, preview_lqr, psmc, skyhook

    if not isinstance(kind, str):
        raise TypeError(f"kind = {kind!r} must be a string; allowed: {', '.join(map(repr, BUILT_IN))}, or {_FORM}")
    car = VehicleParams.paper() if car is None else check_model(f"make({kind!r})", car, "car")
    if kind == "passive":
        _check_options(kind, options, ())
        return passive()
    if kind == "skyhook":
        _check_options(kind, options, _keywords(skyhook, 0))
        return skyhook(**{"model": car, **options})
    if kind == "lqr":
        _check_options(kind, options, _keywords(lqr, 1))
        return lqr(car, **options)
    if kind == "psmc":          # psmc() names an unknown option itself, with the allowed ones
        return psmc(car, **options)
    if kind == "preview_lqr":
        _check_options(kind, options, _keywords(preview_lqr, 1))
        return preview_lqr(car, **options)
    if kind == "policy":
        _check_options(kind, options, _keywords(policy, 1))
        return policy(car, **options)
    factory = resolve(kind, base_dir)
    controller = factory(car, **options)
    if not isinstance(controller, Controller):
        raise TypeError(f"kind = {kind!r}: the factory returned a {type(controller).__name__}, not a "
                        f"jaxsusp.controllers.Controller; allowed: a factory that returns a Controller subclass "
                        f"instance")
    return controller
