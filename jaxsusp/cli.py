"""The ``jaxsusp`` command line (top floor): ``jaxsusp <command> [options]``.

Each command is two small functions, ``_args_<name>(parser)`` that declares its options and
``_cmd_<name>(args) -> int`` that runs it, listed once in :data:`COMMANDS` at the bottom. Option
groups shared by several commands (road, precision, output, figures) have ``_add_*`` helpers.

Errors: a bad option value, or a ``ValueError`` raised by the library while a command runs, is
printed as ONE line ``jaxsusp: error: <message>`` on stderr and gives exit status 2 (no
traceback); an output file that cannot be written gives status 1. Set the environment variable
``JAXSUSP_TRACEBACK=1`` to get the library's full traceback instead (for debugging). ``main``
returns the exit status; it never calls ``sys.exit`` (``python -m jaxsusp`` and the console
script do).

Start-up: building the parser imports neither JAX nor NumPy (every handler imports what it
needs), so ``--help`` and ``--version`` answer at once. Before a command runs, JAX is asked for one
CPU device per core and its persistent compilation cache is turned on in :func:`jit_cache_dir`
(``$XDG_CACHE_HOME/jaxsusp/jit`` or ``~/.cache/jaxsusp/jit``), so a command run again loads its
compiled programs instead of compiling them; ``JAXSUSP_NO_JIT_CACHE=1`` turns the cache off, and a
cache directory of the user's own (``JAX_COMPILATION_CACHE_DIR``) is left as it is.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import os
import platform
import re
import sys
import tempfile
import time
import warnings
from typing import Callable, NamedTuple, Sequence

__all__ = ["main", "build_parser", "COMMANDS", "CLIError"]

PROG = "jaxsusp"


class CLIError(Exception):
    """A user error: printed as one line ``jaxsusp: error: <message>``, exit status ``code``."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


#: Option values that are numbers, negative ones included (``-1e-3``, ``-.5``, ``-inf``).
_NEGATIVE_NUMBER = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$|^-(inf|infinity|nan)$", re.IGNORECASE)


class _Parser(argparse.ArgumentParser):
    """argparse that raises :class:`CLIError` instead of printing usage and exiting, and reads a
    negative number after an option as its value (``--dt -1e-3``), so that the option's own check
    refuses it by name; argparse's own pattern misses exponents and infinities and reports them as
    a missing value."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        # the pattern argparse consults before taking a token for an option (no option here is
        # spelt like a negative number, so every such token is a value)
        self._negative_number_matcher = _NEGATIVE_NUMBER

    def error(self, message):
        raise CLIError(message)


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the descriptions' line breaks; every help string states its own default."""

    def __init__(self, prog):
        super().__init__(prog, max_help_position=30)


# ------------------------------------------------------------------------------- option types


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} must be finite")
    return value


def positive(unit: str) -> Callable[[str], float]:
    """argparse type: a finite number > 0 (``unit`` shown in the error).

    Args:
      unit: the unit named in the error message.

    Returns:
      The parser: ``parse(text)`` returns a finite number > 0 or raises ``argparse.ArgumentTypeError``.
    """
    def parse(text: str) -> float:
        value = _number(text)
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0 [{unit}]; got {text}")
        return value
    parse.__name__ = "positive number"
    return parse


def step_type(text: str) -> float:
    """argparse type: a time step [s], finite and at least :data:`jaxsusp.limits.DT_MIN`.

    Args:
      text: the option's value as typed.

    Returns:
      The step [s].

    Raises:
      argparse.ArgumentTypeError: not a number, or out of range.
    """
    from .limits import DT_MIN

    value = _number(text)
    if not value >= DT_MIN:
        raise argparse.ArgumentTypeError(f"must be a step of at least {DT_MIN:g} s; got {text}")
    return value


def speed_type(text: str) -> float:
    """argparse type: a vehicle speed [m/s] in [:data:`~jaxsusp.limits.SPEED_MIN`,
    :data:`~jaxsusp.limits.SPEED_MAX`].

    Args:
      text: the option's value as typed.

    Returns:
      The speed [m/s].

    Raises:
      argparse.ArgumentTypeError: not a number, or out of range.
    """
    from .limits import SPEED_MAX, SPEED_MIN

    value = _number(text)
    if not SPEED_MIN <= value <= SPEED_MAX:
        raise argparse.ArgumentTypeError(f"must be a speed in {SPEED_MIN:g}-{SPEED_MAX:g} m/s; got {text}")
    return value


def nonnegative(unit: str) -> Callable[[str], float]:
    """argparse type: a finite number >= 0.

    Args:
      unit: the unit named in the error message.

    Returns:
      The parser: ``parse(text)`` returns a finite number >= 0 or raises ``argparse.ArgumentTypeError``.
    """
    def parse(text: str) -> float:
        value = _number(text)
        if not value >= 0:
            raise argparse.ArgumentTypeError(f"must be >= 0 [{unit}]; got {text}")
        return value
    parse.__name__ = "non-negative number"
    return parse


def seed_type(text: str) -> int:
    """argparse type: an integer in [0, 2^32).

    Args:
      text: the option's value as typed.

    Returns:
      The seed.

    Raises:
      argparse.ArgumentTypeError: not a number, or out of range.
    """
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= value < 2 ** 32:
        raise argparse.ArgumentTypeError(f"must be an integer in [0, 2^32); got {text}")
    return value


def figure_formats_type(text: str) -> tuple[str, ...]:
    """argparse type: a comma list of figure formats, each one of :data:`jaxsusp.io.FIGURE_FORMATS`.

    Args:
      text: the option's value as typed, e.g. ``"png,pdf"``.

    Returns:
      The formats, lower-case, duplicates dropped.

    Raises:
      argparse.ArgumentTypeError: an unknown format, or none.
    """
    from .io import FIGURE_FORMATS, check_figure_formats

    try:
        return check_figure_formats([f for f in text.split(",") if f.strip()])
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma list of figure formats; allowed: "
                                         f"{', '.join(FIGURE_FORMATS)} (e.g. png,pdf)") from None


def dpi_type(text: str) -> int:
    """argparse type: a resolution [dots per inch], an integer > 0.

    Args:
      text: the option's value as typed.

    Returns:
      The resolution [dots per inch].

    Raises:
      argparse.ArgumentTypeError: not an integer > 0.
    """
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (dots per inch)") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer > 0 [dots per inch]; got {text}")
    return value


def window_type(text: str) -> float | None:
    """argparse type: the stretch of a time history [s] after the warm-up, > 0, or ``all``.

    Args:
      text: the option's value as typed.

    Returns:
      The length [s], or None for ``all`` (the whole run).

    Raises:
      argparse.ArgumentTypeError: neither ``all`` nor a finite number > 0.
    """
    if text.strip().lower() == "all":
        return None
    try:
        value = _number(text)
    except argparse.ArgumentTypeError:
        value = -1.0
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be a length > 0 [s] or 'all' (the whole run); got {text}")
    return value


def road_class_type(text: str):
    """argparse type: an ISO 8608 class letter A-H (returned upper-case) or Gd(n0) > 0 [m^3].

    Args:
      text: the option's value as typed.

    Returns:
      The class letter (upper-case) or ``Gd(n0)`` [m^3].

    Raises:
      argparse.ArgumentTypeError: not a number, or out of range.
    """
    from .config import ISO8608_CLASSES

    if text.strip().upper() in ISO8608_CLASSES:
        return text.strip().upper()
    try:
        value = float(text)
    except ValueError:
        value = None
    if value is None or not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not an ISO 8608 class; allowed: a letter "
            f"{'/'.join(ISO8608_CLASSES)} or a number Gd(n0) > 0 [m^3], e.g. 256e-6 (= class C)")
    return value


# ---------------------------------------------------------------------- shared option groups


def _add_road_arguments(p, *, seed: bool = True) -> None:
    from .config import ISO8608_CLASSES, LAYOUTS
    from .limits import SPEED_MAX, SPEED_MIN

    g = p.add_argument_group("road (ISO 8608 random road, see jaxsusp.road.iso8608)")
    classes = ", ".join(f"{k}={v:.6g}" for k, v in ISO8608_CLASSES.items())
    g.add_argument("--road-class", type=road_class_type, default="C", metavar="CLASS",
                   help="ISO 8608 road class A (smooth) .. H (very rough), the geometric mean of "
                        f"the class, Gd(n0) [m^3] at n0 = 0.1 cycles/m: {classes}; or a Gd(n0) "
                        "value > 0 in m^3 directly (default: %(default)s)")
    g.add_argument("--speed", type=speed_type, default=20.0, metavar="M_S",
                   help=f"vehicle speed [m/s], {SPEED_MIN:g} to {SPEED_MAX:g} (default: %(default)s)")
    g.add_argument("--duration", type=positive("s"), default=20.0, metavar="S",
                   help="simulated time [s], > 0; the road is speed x duration long "
                        "(default: %(default)s)")
    g.add_argument("--layout", choices=LAYOUTS, default="delayed",
                   help="wheel layout of the road: 'delayed' = two tracks (left, right), the rear "
                        "wheels follow the front ones a wheelbase later; 'independent' = four "
                        "independent tracks, one per wheel (the article's literal reading) "
                        "(default: %(default)s)")
    if seed:
        g.add_argument("--seed", type=seed_type, default=0,
                       help="random seed of the road, integer in [0, 2^32): "
                            "jax.random.PRNGKey(seed); same seed, same road (default: %(default)s)")


def _add_precision_arguments(p, default: str = "float64") -> None:
    g = p.add_argument_group(
        "precision (the road is always drawn in float64 and then rounded, so a seed names the "
        "same road at either precision)").add_mutually_exclusive_group()
    g.add_argument("--float64", dest="precision", action="store_const", const="float64",
                   help="simulate and compute the metrics in float64"
                        + (" (default: accurate, and cheap for a single case)"
                           if default == "float64" else ""))
    g.add_argument("--float32", dest="precision", action="store_const", const="float32",
                   help="simulate and compute the metrics in float32 (faster on accelerators). On "
                        "the same road the metrics differ from float64 by rounding; the ISO "
                        "2631-weighted ones differ most, because their IIR filters lose digits in "
                        "float32 (see docs/metrics.md#iso-2631-1-frequency-weightings)"
                        + (" (default)" if default == "float32" else ""))
    p.set_defaults(precision=default)


def _add_allow_long(p) -> None:
    from .limits import MAX_CAR_STEPS

    p.add_argument("--allow-long", action="store_true",
                   help=f"run even where the work exceeds {MAX_CAR_STEPS:.0e} car-steps (cars or realisations x "
                        "time steps; beyond it a run is refused before it starts); memory is checked still")


def _add_output_arguments(p, default: str | None = None):
    """``--out`` (required where ``default`` is None) and ``--quiet``; returns the group."""
    g = p.add_argument_group("output")
    g.add_argument("--out", required=default is None, default=default, metavar="DIR",
                   help="output directory (created if missing, and checked to be writable before anything "
                        "runs; files in it are overwritten) "
                        + ("(required)" if default is None else "(default: %(default)s, in the working directory)"))
    g.add_argument("--quiet", action="store_true",
                   help="no progress messages on stderr (the results table still goes to stdout)")
    return g


def _add_figure_arguments(g, window: float | None = None, what: str = "") -> None:
    """``--format`` and ``--dpi`` (and, given a default ``window`` [s], ``--window``) into the group ``g``."""
    from .io import FIGURE_FORMATS

    g.add_argument("--format", type=figure_formats_type, default=("png",), metavar="LIST",
                   help=f"figure file formats, a comma list of {', '.join(FIGURE_FORMATS)}: every figure is "
                        "written once per format (default: png)")
    g.add_argument("--dpi", type=dpi_type, default=None, metavar="N",
                   help="resolution of the figures' raster output [dots per inch], an integer > 0: the PNG "
                        "files' pixel size (default: the figures' own, jaxsusp.plots.DPI)")
    if window is not None:
        g.add_argument("--window", type=window_type, default=window, metavar="S",
                       help=f"length [s] of the stretch of {what} after the warm-up, > 0, or 'all' for the "
                            "whole run; the time axis names it (default: %(default)s)")


def _setup_precision(precision: str):
    """Apply ``--float32/--float64``: return the dtype of the computation.

    Enables ``jax_enable_x64`` in either case, because roads are drawn in float64 (see
    :func:`_road`); float32 computations stay float32 (every input is cast to it).
    """
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    return jnp.float64 if precision == "float64" else jnp.float32


def _road(args, dtype):
    """The ISO 8608 road of ``args`` (seed, class, speed, duration, dt, layout) in ``dtype``.

    Drawn in float64 and then cast: ``jax.random.normal`` draws different numbers for float32 and
    float64 from the same key, so a road drawn in the computation's dtype would change with
    ``--float32`` (by far more than the float32 round-off of the simulation).
    """
    import jax
    import jax.numpy as jnp

    from .road import iso8608

    q = iso8608(jax.random.PRNGKey(args.seed), args.road_class, args.speed, args.duration,
                args.dt, layout=args.layout, dtype=jnp.float64)
    return jax.block_until_ready(q.astype(dtype))


def _output_dir(path: str) -> str:
    """Create the directory ``path`` if missing and check that a file can be written into it (a
    probe file, removed at once), so that an unwritable ``--out`` fails before any simulation.

    Raises:
        CLIError: naming ``--out``; status 2 for a file in the way, 1 for a directory that cannot be
            created or written.
    """
    if os.path.exists(path) and not os.path.isdir(path):
        raise CLIError(f"argument --out: {path!r} exists and is not a directory")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise CLIError(f"argument --out: cannot create {path!r}: {e.strerror}", code=1) from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxsusp-write-probe-", dir=path)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise CLIError(f"argument --out: cannot write into {path!r}: {e.strerror}", code=1) from None
    return path


def environment() -> dict:
    """The machine and JAX backend a command ran on, as saved beside its results.

    Returns:
      ``platform``, ``machine``, ``jax_backend``, ``device`` (the first device's kind) and
      ``device_count``.
    """
    import jax

    dev = jax.devices()[0]
    return {"platform": platform.platform(), "machine": platform.machine(),
            "jax_backend": jax.default_backend(), "device": str(getattr(dev, "device_kind", dev)),
            "device_count": jax.device_count()}


# ---------------------------------------------------------------------------------- simulate

CONTROLLERS = ("passive", "skyhook", "skyhook-ideal", "psmc", "lqr", "preview_lqr", "policy")
#: ``simulate``'s warm-up [s] when --warmup is not given (half of a --duration this short or shorter).
SIMULATE_WARMUP = 2.0

_SIMULATE_DESCRIPTION = """\
Simulate one case: the article's car (VehicleParams.paper(), with anti-roll bars if asked) on an ISO
8608 random road under one controller, with fixed-step RK4, in float64 unless --float32. Prints the
standard metrics (jaxsusp.metrics.summary) and the precision, and writes to --out:
  metrics.csv         one row: the case parameters, the precision and every metric
  time_histories.png  body accelerations, suspension and tyre deflections, actuator forces
                      (the first --window seconds after the warm-up; one file per --format)
  case.json           the inputs (the precision among them), the car's parameters, versions, timings
No option is needed: by default the article's PSMC drives 20 s on an ISO 8608 class C road at
20 m/s (seed 0), and the files go to ./simulate-out.
"""

_SIMULATE_EPILOG = """\
example:
  jaxsusp simulate
  jaxsusp simulate --controller skyhook --c-sky 3000 --road-class C --speed 20 --out results/sky
  jaxsusp simulate --controller passive --duration 60 --window all --format png,pdf --out results/passive
"""


def _add_controller_arguments(p, default: str | None = None) -> None:
    g = p.add_argument_group("controller")
    g.add_argument("--controller", required=default is None, default=default, choices=CONTROLLERS,
                   help=("(required) " if default is None else "(default: %(default)s) ") + "'passive' = no actuator force; 'skyhook' = U_i = -c_sky dz_i on top of "
                        "the passive damper; 'skyhook-ideal' = also cancels the damper's linear "
                        "term c1 (dz_i: absolute vertical velocity of body corner i); 'psmc' = the "
                        "article's predictive sliding-mode controller with fuzzy adaptive "
                        "compensation, its default parameters (jaxsusp.controllers.psmc); 'lqr' = "
                        "the LQR baseline designed for --speed (jaxsusp.controllers.lqr); 'preview_lqr' = "
                        "LQR that previews the rear wheels' road from the front tracks (and --lookahead metres "
                        "ahead of the front wheels), designed for --speed and the control period "
                        "(jaxsusp.controllers.preview_lqr); 'policy' = an untrained learned policy "
                        "(jaxsusp.controllers.policy; jaxsusp tune trains one)")
    g.add_argument("--lookahead", type=nonnegative("m"), default=None, metavar="M",
                   help="look-ahead sensor's distance ahead of the front wheels [m], >= 0 (preview_lqr and "
                        "policy only; default: 0, no sensor)")
    g.add_argument("--c-sky", type=nonnegative("N s/m"), default=None, metavar="NS_M",
                   help="skyhook damping c_sky [N s/m], >= 0 (skyhook and skyhook-ideal only, an "
                        "error with another controller; default: the controller's, "
                        "jaxsusp.controllers.make, docs/controllers.md)")
    g.add_argument("--u-max", type=positive("N"), default=None, metavar="N",
                   help="actuator force limit [N], > 0, forces saturated to [-u_max, u_max] "
                        "(active controllers only: an error with passive; default: the controller's, "
                        "jaxsusp.controllers.make, docs/controllers.md)")


def _add_bar_arguments(g) -> None:
    """The anti-roll bars' options of the car (VehicleParams.arb_front, arb_rear) into the group ``g``."""
    for axle in ("front", "rear"):
        g.add_argument(f"--arb-{axle}", type=nonnegative("N m/rad"), default=0.0, metavar="NM_RAD",
                       help=f"{axle} anti-roll bar's torsional stiffness [N m/rad], >= 0 (VehicleParams.arb_{axle}; "
                            f"it adds to the axle's roll stiffness ks l^2/2); default: 0, none, as the article's car")


def _with_bars(params, args, dtype=None):
    """``params`` with the anti-roll bars of ``--arb-front`` and ``--arb-rear``."""
    import jax.numpy as jnp

    return params.replace(arb_front=jnp.asarray(args.arb_front, dtype), arb_rear=jnp.asarray(args.arb_rear, dtype))


def _args_simulate(p) -> None:
    from .limits import DT_MIN

    _add_controller_arguments(p, default="psmc")
    g = p.add_argument_group("vehicle (the article's Table 1)")
    _add_bar_arguments(g)
    g.add_argument("--tyre-liftoff", action="store_true",
                   help="a tyre that can leave the road (one-sided contact; VehicleParams.tyre_liftoff); "
                        "default: the article's linear two-sided tyre, which pulls a thrown wheel back "
                        "down (the metric tyre_liftoff_fraction says how often)")
    g.add_argument("--actuator-tau", type=nonnegative("s"), default=None, metavar="S",
                   help="actuator time constant [s] of a first-order lag tau dU/dt = U_c - U "
                        "(bandwidth 1/(2 pi tau); VehicleParams.actuator_tau), 0 or >= --dt (active "
                        "controllers only; psmc and lqr are designed for the lag); default: the article's ideal actuator")
    _add_road_arguments(p)
    g = p.add_argument_group("integration and metrics")
    g.add_argument("--dt", type=step_type, default=1e-3, metavar="S",
                   help=f"RK4 integration step [s], at least {DT_MIN:g}; a step too coarse for the car (wheel-hop "
                        "mode, damper at rest) is refused, naming the largest allowed value "
                        "(about 1.5e-3 s for the paper's car) (default: %(default)s)")
    g.add_argument("--control-dt", type=step_type, default=None, metavar="S",
                   help="control period [s], a whole multiple of --dt, force held in between "
                        "(default: --dt)")
    g.add_argument("--warmup", type=nonnegative("s"), default=None, metavar="S",
                   help=f"initial time [s] left out of the metrics (start from rest, filter "
                        f"settling), >= 0 and < --duration (default: {SIMULATE_WARMUP:g}, or half of "
                        f"--duration where that is {SIMULATE_WARMUP:g} s or less)")
    _add_precision_arguments(p, default="float64")
    _add_allow_long(p)
    g = _add_output_arguments(p, default="simulate-out")
    g.add_argument("--no-plot", action="store_true", help="do not write the time_histories figure")
    _add_figure_arguments(g, window=5.0, what="the time_histories figure")


def _validate_car(car, dt: float):
    """``car.validate(dt)`` (:meth:`VehicleParams.validate`, the library's checks), with its
    ``actuator_tau`` error (a lag shorter than the step) as the one-line error of ``--actuator-tau``;
    its other errors are raised as they are. Returns ``car``."""
    try:
        return car.validate(dt)
    except ValueError as e:
        if str(e).startswith("VehicleParams.actuator_tau"):
            raise CLIError(f"argument --actuator-tau: {e}") from None
        raise


def _check_controller_arguments(args) -> bool:
    """The controller options' own checks (one-line errors); returns whether it is a Skyhook."""
    skyhook = args.controller.startswith("skyhook")
    if args.c_sky is not None and not skyhook:
        raise CLIError("argument --c-sky: applies to skyhook and skyhook-ideal only")
    if args.u_max is not None and args.controller == "passive":
        raise CLIError("argument --u-max: applies to the active controllers only (the passive car has no actuator)")
    if args.actuator_tau is not None and args.controller == "passive":
        raise CLIError("argument --actuator-tau: applies to the active controllers only (the passive car has no actuator)")
    if getattr(args, "lookahead", None) is not None and args.controller not in ("preview_lqr", "policy"):
        raise CLIError("argument --lookahead: applies to preview_lqr and policy only")
    return skyhook


def _controller(args, params):
    """The controller of ``--controller`` and its options (:func:`jaxsusp.controllers.make`), built for the
    plant ``params`` (LQR for ``--speed``, a previewing one for ``--speed`` and the control period), validated: ``skyhook-ideal`` is ``make("skyhook", params,
    ideal=True)``, every other choice the kind of its name; an option not given takes the controller's default."""
    from .controllers.make import make

    kind, options = ("skyhook", {"ideal": True}) if args.controller == "skyhook-ideal" else (args.controller, {})
    if kind == "skyhook" and args.c_sky is not None:
        options["c_sky"] = args.c_sky
    if kind != "passive" and args.u_max is not None:
        options["u_max"] = args.u_max
    if kind == "lqr":
        options["speed"] = args.speed
    if kind in ("preview_lqr", "policy") and getattr(args, "lookahead", None) is not None:
        options["lookahead"] = args.lookahead
    if kind == "preview_lqr" or options.get("lookahead"):     # the horizons: the road's speed, the control period
        options.update(speed=args.speed, dt=args.control_dt or args.dt)
    return make(kind, params, **options).validate()


def _check_simulate_size(args, dtype) -> None:
    """Refuse, before the road is drawn, a run whose work exceeds the limit (without
    ``--allow-long``) or whose road (drawn in float64, then cast) and trajectory would not fit the
    machine's memory.

    Raises:
        jaxsusp.limits.LimitError: naming ``--duration``.
    """
    import numpy as np

    from . import limits
    from .road import iso8608_nbytes
    from .simulate import simulate_nbytes

    n_steps = args.duration / args.dt        # may be inf: then refused here, before it is rounded
    limits.check_work(n_steps, "--duration", allow_long=args.allow_long)
    n_samples = n_steps + 1
    lag = args.actuator_tau is not None
    nbytes = (iso8608_nbytes(n_samples, "float64") + n_samples * 4 * np.dtype(dtype).itemsize
              + simulate_nbytes(1, n_samples, dtype, lag))
    limits.check_memory(nbytes, f"the road and trajectory of {n_samples:.0f} samples", "--duration",
                        advice="shorten --duration or raise --dt")


def _cmd_simulate(args) -> int:
    dtype = _setup_precision(args.precision)  # before any array is created

    import jax

    import jaxsusp as js
    from . import io, plots
    from ._progress import stages
    from .metrics import DIVERGENCE_DEFLECTION, SUMMARY_UNITS, summary
    from .road import gd_n0
    from .integrate import time_grid_problem

    wall = {}
    t_start = time.perf_counter()
    if args.warmup is None:
        args.warmup = SIMULATE_WARMUP if args.duration > SIMULATE_WARMUP else args.duration / 2
    # Validation first: every error below is one line, before any progress output.
    skyhook = _check_controller_arguments(args)
    _check_simulate_size(args, dtype)
    problem = time_grid_problem(args.duration, args.dt, args.warmup, args.control_dt)
    if problem:
        raise CLIError(f"argument --{problem[0].replace('_', '-')}: {problem[1]}")
    params = _with_bars(js.VehicleParams.paper(dtype=dtype).replace(tyre_liftoff=args.tyre_liftoff), args, dtype)
    if args.actuator_tau is not None:
        params = params.replace(actuator_tau=jax.numpy.asarray(args.actuator_tau, dtype))
    params = _validate_car(params, args.dt)
    controller = _controller(args, params)
    u_max = getattr(controller, "u_max", None)
    out_dir = _output_dir(args.out)

    case = {"controller": args.controller, "c_sky": float(controller.c_sky) if skyhook else None,
            "u_max": None if u_max is None else float(u_max), "road_class": args.road_class,
            "gd_n0": gd_n0(args.road_class), "speed": args.speed, "duration": args.duration,
            "dt": args.dt, "control_dt": args.control_dt if args.control_dt else args.dt,
            "seed": args.seed, "layout": args.layout, "warmup": args.warmup, "tyre_liftoff": args.tyre_liftoff,
            "actuator_tau": args.actuator_tau, "arb_front": args.arb_front, "arb_rear": args.arb_rear,
            "precision": args.precision, "road_dtype": "float64"}
    case_units = {"c_sky": "N s/m", "u_max": "N", "gd_n0": "m^3", "speed": "m/s", "duration": "s",
                  "dt": "s", "control_dt": "s", "warmup": "s", "actuator_tau": "s", "arb_front": "N m/rad",
                  "arb_rear": "N m/rad"}
    road_name = (f"class {args.road_class}" if isinstance(args.road_class, str)
                 else f"Gd(n0) = {args.road_class:g} m^3")
    names = ["generating the road", f"simulating {args.controller} (compile + run)",
             "computing the metrics", f"writing {out_dir}"]
    with stages(names, disable=args.quiet) as st:
        st.next()
        t0 = time.perf_counter()
        q = _road(args, dtype)
        wall["road"] = time.perf_counter() - t0

        st.next()
        t0 = time.perf_counter()
        with warnings.catch_warnings():     # a diverged car is reported below, in one line
            warnings.filterwarnings("ignore", message="simulate: ", category=RuntimeWarning)
            traj = js.simulate(params, controller, q, args.dt, control_dt=args.control_dt,
                               allow_long=args.allow_long,
                               **({"speed": args.speed} if controller.preview is not None else {}))
        traj = jax.block_until_ready(traj)
        wall["simulate"] = time.perf_counter() - t0

        st.next()
        t0 = time.perf_counter()
        metrics = {k: float(v) for k, v in summary(traj, params, warmup=args.warmup).items()}
        wall["metrics"] = time.perf_counter() - t0

        st.next()
        files = ["metrics.csv", "case.json"]
        io.write_csv_atomic(os.path.join(out_dir, "metrics.csv"), [{**case, **metrics}])
        if not args.no_plot:
            import numpy as np

            fig = plots.simulate_overview(
                np.asarray(traj.t), traj.body_accel, traj.suspension_deflection,
                traj.tyre_deflection, traj.u, warmup=args.warmup, window=args.window,
                command=traj.command if args.actuator_tau else None,
                title=f"{args.controller} on an ISO 8608 {road_name} road at {args.speed:g} m/s "
                      f"({args.layout} tracks, seed {args.seed}), dt = {args.dt:g} s, {args.precision}")
            written = io.save_figure_atomic(fig, os.path.join(out_dir, "time_histories.png"), formats=args.format,
                                            dpi=args.dpi)
            files[1:1] = [os.path.basename(f) for f in written]
        wall["total"] = time.perf_counter() - t_start
        io.write_json_atomic(os.path.join(out_dir, "case.json"), {
            "command": "simulate", "argv": list(getattr(args, "argv", [])),
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "inputs": case, "units": case_units,
            "vehicle": {f.name: getattr(params, f.name) for f in dataclasses.fields(params)},
            "versions": io.versions(), "environment": environment(),
            "wall_time_s": wall, "outputs": files})

    if metrics["diverged"]:
        print(f"jaxsusp: warning: the car diverged at step {int(metrics['diverged_step'])} (t = "
              f"{metrics['diverged_step'] * args.dt:g} s: a state not finite or a suspension deflection beyond "
              f"{DIVERGENCE_DEFLECTION:g} m); its metrics are NaN", file=sys.stderr)
    rows = [{"metric": k, "value": metrics[k], "unit": unit} for k, unit in SUMMARY_UNITS.items()]
    sys.stdout.write(io.format_table(rows, ["metric", "value", "unit"], floatfmt=".6g"))
    print(f"precision: {args.precision}")
    sys.stdout.flush()
    if not args.quiet:
        print(f"wrote {', '.join(os.path.join(out_dir, f) for f in files)}", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------------- reproduce

_REPRODUCE_DESCRIPTION = """\
Reproduce the article's comparison (passive, Skyhook, predictive sliding-mode control; LQR and a
road-holding PSMC as extra rows) on an ISO 8608 road over many realisations, one batched call per
controller, in float64, and write into DIR: table.csv and table.md (mean and 95% interval over
realisations, the ratio to passive and the article's value), per_realisation.csv, the figures
matching the article's Figures 2-12 (fig02..fig12_*.png, one file per --format),
tradeoff_comfort_tyre_load.png, summary.md (which of the article's claims hold, with numbers) and
results.json (its "precision" says float64). No option is needed: the defaults below are the
article's comparison, written to ./results. The article's values apply to its road only, ISO 8608
class C at 20 m/s with delayed rear wheels (the default): on another road (class, speed or layout)
they are left out and the controllers are compared with each other only."""


def _args_reproduce(p) -> None:
    from .reproduce_config import ReproduceConfig

    d = ReproduceConfig()
    g = p.add_argument_group("experiment")
    g.add_argument("--n-roads", type=int, default=d.n_roads, metavar="N",
                   help="road realisations, >= 2 (default: %(default)s)")
    g.add_argument("--n-psd", type=int, default=None, metavar="N",
                   help="realisations recorded in full for the PSD figures, 1 .. --n-roads "
                        f"(default: {d.n_psd}, or --n-roads if fewer)")
    g.add_argument("--n-tradeoff", type=int, default=None, metavar="N",
                   help="realisations for the comfort/tyre-load trade-off of PSMC's R, 1 .. --n-roads "
                        f"(default: {d.n_tradeoff}, or --n-roads if fewer)")
    g.add_argument("--c-sky", type=positive("N s/m"), default=d.c_sky, metavar="NS_M",
                   help="ideal Skyhook damping [N s/m] (default: %(default)s)")
    g.add_argument("--u-max", type=positive("N"), default=d.u_max, metavar="N",
                   help="actuator force limit of every active controller [N] (default: %(default)s)")
    g.add_argument("--warmup", type=nonnegative("s"), default=d.warmup, metavar="S",
                   help="initial time dropped from every statistic [s] (default: %(default)s)")
    g.add_argument("--dt", type=step_type, default=d.dt, metavar="S",
                   help="integration step [s] (default: %(default)s)")
    g.add_argument("--actuator-tau", type=nonnegative("s"), default=None, metavar="S",
                   help="every actuator a first-order lag with this time constant [s], 0 or >= --dt "
                        "(VehicleParams.actuator_tau; the article's values, which assume ideal actuators, "
                        "are then not shown); default: ideal actuators")
    _add_road_arguments(p)
    _add_allow_long(p)
    _add_figure_arguments(_add_output_arguments(p, default="results"), window=3.0,
                          what="Figures 2-9 (time histories)")
    p.set_defaults(road_class=d.road_class, speed=d.speed, duration=d.duration)


def _cmd_reproduce(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from .reproduce import ReproduceConfig, reproduce

    d = ReproduceConfig()
    if args.n_roads < 2:
        raise CLIError(f"argument --n-roads: {args.n_roads} must be >= 2 (intervals need realisations)")
    for name, default in (("n_psd", d.n_psd), ("n_tradeoff", d.n_tradeoff)):
        value = getattr(args, name)
        if value is None:
            setattr(args, name, min(default, args.n_roads))
        elif not 1 <= value <= args.n_roads:
            raise CLIError(f"argument --{name.replace('_', '-')}: {value} must be between 1 and "
                           f"--n-roads = {args.n_roads}")
    cfg = ReproduceConfig(n_roads=args.n_roads, n_psd=args.n_psd, n_tradeoff=args.n_tradeoff, c_sky=args.c_sky,
                          u_max=args.u_max, warmup=args.warmup, dt=args.dt, road_class=args.road_class,
                          speed=args.speed, duration=args.duration, layout=args.layout, seed=args.seed,
                          actuator_tau=args.actuator_tau)
    _validate_car(cfg.vehicle(), args.dt)
    cfg.validate().check_size(allow_long=args.allow_long, names=("--n-roads", "--duration"))
    out_dir = _output_dir(args.out)
    results = reproduce(out_dir, cfg, progress=not args.quiet, allow_long=args.allow_long, formats=args.format,
                        dpi=args.dpi, window=args.window)
    with open(os.path.join(out_dir, "table.md")) as f:
        print(f.read())
    if not args.quiet:
        print(f"wrote {out_dir}/ (summary.md, table.csv, table.md, figures) in "
              f"{results['wall_time_s']:.0f} s", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------------- sweep, plot

_SWEEP_DESCRIPTION = """\
Run a Monte Carlo sweep defined in a TOML file (see docs/sweeps.md): every grid point (controller
configuration x road class x speed x layout x vehicle variant) over its road realisations, in
jitted chunks sharded over all devices, roads and metrics generated inside the rollout. Finished
chunks are written atomically to DIR/chunks; running the same command again resumes where it
stopped. Writes DIR/results.csv (one row per grid point x realisation), DIR/summary.csv (mean, std,
95% interval per point), DIR/diverged.csv, the sweep definition and versions. The sweep file's
[sweep] precision (float32 unless it says float64) is recorded in the manifest, in every row of
results.csv and summary.csv, and under the printed table."""


def _args_poles(p) -> None:
    _add_controller_arguments(p)
    g = p.add_argument_group("car and loop")
    _add_bar_arguments(g)
    g.add_argument("--actuator-tau", type=nonnegative("s"), default=None, metavar="S",
                   help="actuator time constant [s] of a first-order lag, 0 or >= --dt (active controllers "
                        "only; psmc and lqr are designed for it); default: the article's ideal actuator")
    g.add_argument("--speed", type=speed_type, default=20.0, metavar="M_S",
                   help="design speed of the LQR's road model [m/s] (default: %(default)s)")
    g.add_argument("--dt", type=step_type, default=1e-3, metavar="S",
                   help="integration step [s] (default: %(default)s)")
    g.add_argument("--control-dt", type=step_type, default=None, metavar="S",
                   help="control period [s], a whole multiple of --dt (default: --dt)")
    g = p.add_argument_group("output")
    g.add_argument("--rows", type=int, default=10, metavar="N",
                   help="least damped conjugate pairs printed (default: %(default)s)")
    g.add_argument("--out", default=None, metavar="DIR",
                   help="also write every pole to DIR/poles.csv (default: print only)")


def _cmd_poles(args) -> int:
    _setup_precision("float64")    # poles near the unit circle need the precision
    import jax

    import jaxsusp as js
    from . import io
    from .integrate import control_dt_problem

    _check_controller_arguments(args)
    if args.rows < 1:
        raise CLIError(f"argument --rows: {args.rows} must be >= 1")
    problem = control_dt_problem(args.dt, args.control_dt)
    if problem:
        raise CLIError(f"argument --control-dt: {problem}")
    params = _with_bars(js.VehicleParams.paper(), args)
    if args.actuator_tau is not None:
        params = params.replace(actuator_tau=jax.numpy.asarray(args.actuator_tau))
    params = _validate_car(params, args.dt)
    controller = _controller(args, params)
    poles = js.closed_loop_poles(params.linear(), controller, args.dt, control_dt=args.control_dt)
    n_unstable = int(poles.unstable().sum())
    print(f"{args.controller} on the linear car (jaxsusp.closed_loop_poles), control period "
          f"{1e3 * poles.control_dt:g} ms" + (f", actuator lag {1e3 * args.actuator_tau:g} ms" if args.actuator_tau else "")
          + f": {len(poles.s)} poles, {n_unstable} unstable")
    print(poles.table(args.rows, min_frequency=1e-6))
    if args.out:
        out_dir = _output_dir(args.out)
        io.write_csv_atomic(os.path.join(out_dir, "poles.csv"), {
            "frequency_hz": poles.frequency, "damping": poles.damping, "abs_lambda": abs(poles.eigenvalues),
            "lambda_re": poles.eigenvalues.real, "lambda_im": poles.eigenvalues.imag,
            "s_re": poles.s.real, "s_im": poles.s.imag})
        print(f"wrote {os.path.join(out_dir, 'poles.csv')}")
    return 0


def _memory(text: str) -> float:
    """argparse type: a byte count with an optional K/M/G suffix, > 0."""
    t = text.strip().upper().rstrip("B")
    scale = {"K": 1e3, "M": 1e6, "G": 1e9}.get(t[-1:], 1.0)
    try:
        value = float(t[:-1] if t[-1:] in "KMG" else t) * scale
    except ValueError:
        value = -1.0
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a memory size; use e.g. 2G, 500M or 1e9")
    return value


def _shard(text: str):
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        i, n = -1, 0
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"{text!r} must be i/n with 0 <= i < n, e.g. 0/4")
    return i, n


def _args_sweep(p) -> None:
    p.add_argument("file", metavar="FILE", help="sweep definition (TOML), e.g. sweeps/smoke.toml (required)")
    g = p.add_argument_group("execution")
    g.add_argument("--max-memory", type=_memory, default=2e9, metavar="BYTES",
                   help="memory one chunk may use, e.g. 2G (default: 2G); a larger chunk is refused")
    g.add_argument("--chunk-size", type=int, default=None, metavar="N",
                   help="elements per chunk, overriding the sweep file's [sweep] chunk_size (default 1024); a "
                        "directory keeps its manifest's chunk size, so a resume may leave it out")
    g.add_argument("--save-traces", type=int, default=0, metavar="N",
                   help="also keep full trajectories of the first N realisations of every point (traces/)")
    g.add_argument("--shard", type=_shard, default=(0, 1), metavar="I/N",
                   help="run only every N-th chunk starting at I (one process of a multi-host sweep; "
                        "default 0/1: everything); shards of one sweep may run together into one folder")
    g.add_argument("--repair", action="store_true",
                   help="move broken or foreign chunk files (and a broken manifest) aside into DIR/chunks/broken/ "
                        "and compute those chunks again (default: such a file stops the run, naming it)")
    _add_allow_long(p)
    _add_output_arguments(p)


def _cmd_sweep(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)  # float64 sweeps need it; float32 ones stay float32
    from . import io
    from .sweep import run_sweep

    if args.chunk_size is not None and args.chunk_size < 1:
        raise CLIError(f"argument --chunk-size: {args.chunk_size} must be >= 1")
    if args.save_traces < 0:
        raise CLIError(f"argument --save-traces: {args.save_traces} must be >= 0")
    out_dir = _output_dir(args.out)
    rows = run_sweep(args.file, out_dir, max_memory=args.max_memory, chunk_size=args.chunk_size,
                     save_traces=args.save_traces, shard=args.shard, progress=not args.quiet,
                     allow_long=args.allow_long, repair=args.repair)
    if rows is None:
        print(f"shard {args.shard[0]}/{args.shard[1]} done; other shards' chunks are still missing",
              file=sys.stderr)
        return 0
    print(io.format_table(rows, sweep_table_columns(rows)) + f"precision: {rows[0]['precision']}")
    return 0


def sweep_table_columns(rows) -> list[str]:
    """Columns of the printed sweep table.

    The point, its controller, every parameter that varies over the rows (controller parameters,
    vehicle fields, the layout), road, counts and the means of the main metrics. Keys come from
    every row: a parameter absent from some rows (c_sky of a passive row) still varies.

    Args:
      rows: the sweep's summary rows.

    Returns:
      The column names, in order.
    """
    keys = list(dict.fromkeys(k for r in rows for k in r))
    varies = lambda k: len({str(r.get(k)) for r in rows}) > 1  # noqa: E731
    varied = [k for k in keys if k.startswith(("ctrl_", "vehicle_")) and varies(k)]
    cols = (["point", "controller"] + varied + (["layout"] if varies("layout") else [])
            + ["road_class", "speed", "n", "n_diverged", "heave_acc_rms_mean", "pitch_acc_rms_mean",
               "roll_acc_rms_mean", "tyre_load_ratio_mean"])
    return [c for c in cols if c in keys]


def _args_plot(p) -> None:
    p.add_argument("dir", metavar="DIR", help="output directory of a finished `jaxsusp sweep` (required); "
                                              "the figures go to DIR/plots/")
    p.add_argument("--metric", action="append", default=None, metavar="NAME",
                   help="metric to plot (repeatable; default: RMS heave, pitch, roll acceleration "
                        "and the tyre load ratio)")
    _add_figure_arguments(p.add_argument_group("figures"))


def _cmd_plot(args) -> int:
    from .sweep_plots import plot_sweep

    kw = {} if not args.metric else {"metrics": tuple(args.metric)}
    paths = plot_sweep(args.dir, note=lambda text: print(f"{PROG}: {text}", file=sys.stderr), formats=args.format,
                       dpi=args.dpi, **kw)
    print("\n".join(paths))
    return 0


# ---------------------------------------------------------------------------------- tune

_TUNE_DESCRIPTION = """\
Tune a controller's parameters by gradient descent through whole rollouts, as a recipe (TOML, see
docs/tuning.md) says: Adam with gradient clipping on fresh ISO 8608 roads every step, a fixed
held-out validation set, reverse or forward mode chosen by timing. Saves a checkpoint every few
steps (running the same command again resumes exactly; a changed recipe's checkpoint is refused,
saying what differs) and writes tuned_parameters.json (tune.load_tuned(DIR) rebuilds the result;
its "precision" says float64, the command's), history.csv (the losses and every tuned value per step),
loss_curves.png, parameter_trajectories.png, before_after.{csv,md} (the validation roads before and after
tuning) and parameters.md (each tuned value before and after; both tables are printed at the end). A
[variants] table tunes against several plants at once (robust tuning) and adds variants.{csv,md},
each plant before and after. With --pareto, tunes every controller family at several tyre-load bounds instead and plots the
comfort against tyre load and suspension travel fronts (pareto.csv, pareto_*.png); --families picks the families
(preview LQR and the learned policy with and without preview among them)."""


def _tyre_bound(text: str) -> float:
    """argparse type of --bounds: a tyre-load bound in (0, 1) (RMS dynamic / static load)."""
    value = _number(text)
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be in (0, 1) (RMS dynamic tyre load / static load); got {text}")
    return value


def _args_tune(p) -> None:
    p.add_argument("file", metavar="FILE", help="tuning recipe (TOML), e.g. tuning/skyhook_csky.toml (required)")
    p.add_argument("--pareto", action="store_true",
                   help="sweep the tyre-load bound and tune every family at each point (the recipe gives "
                        "the roads, steps and learning rate)")
    p.add_argument("--bounds", type=_tyre_bound, nargs="+", default=None, metavar="B",
                   help="tyre-load bounds of the Pareto sweep, each in (0, 1) (default: 0.25 0.30 0.35 0.45 0.60)")
    p.add_argument("--families", nargs="+", default=None, metavar="F",
                   help="families of the Pareto sweep: passive, skyhook, lqr, psmc, preview_lqr_wheelbase, "
                        "preview_lqr_2m, preview_lqr_5m, preview_lqr_10m, policy, policy_5m (default: the recipe's "
                        "[pareto] families, else passive skyhook lqr psmc)")
    _add_allow_long(p)
    _add_output_arguments(p)


def _cmd_tune(args) -> int:
    for flag in ("bounds", "families"):
        if getattr(args, flag) is not None and not args.pareto:
            raise CLIError(f"--{flag} needs --pareto")
    if not args.quiet:      # at once: importing JAX and checking the recipe take seconds before the bar opens
        print(f"jaxsusp tune: loading {args.file} ...", file=sys.stderr, flush=True)
    import jax

    jax.config.update("jax_enable_x64", True)
    from . import io
    from .tune import run_recipe

    out_dir = _output_dir(args.out)
    if args.pareto:
        from .pareto import run_pareto

        rows = run_pareto(args.file, out_dir, bounds=args.bounds, families=args.families, progress=not args.quiet,
                          allow_long=args.allow_long)
        print(io.format_table(rows, list(rows[0])))
        return 0
    res = run_recipe(args.file, out_dir, progress=not args.quiet, allow_long=args.allow_long)
    # the tables as the run wrote them: the folder's lock is released once run_recipe returns
    for name in ["before_after.md"] + (["variants.md"] if "variants.md" in res["tables"] else []) + ["parameters.md"]:
        print(res["tables"][name])
    print(f"precision: {res['precision']}")
    if not args.quiet:
        why = f" ({res['mode_note']})" if res["mode_note"] else ""
        stopped = f"; stopped early: {res['stopped']}" if res.get("stopped") else ""
        print(f"gradient mode: {res['mode']}{why}{stopped}; wrote {out_dir}/", file=sys.stderr)
    return 0


# ---------------------------------------------------------------------------------- registry


class Command(NamedTuple):
    """One subcommand: its name, help, how it adds its options and how it runs."""

    name: str
    help: str                                   #: one line, shown in ``jaxsusp --help``
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    description: str | None = None              #: shown in ``jaxsusp <name> --help``
    epilog: str | None = None


#: Every subcommand, in the order ``jaxsusp --help`` lists them. Add a command here.
COMMANDS: tuple[Command, ...] = (
    Command("simulate", "simulate one car, controller and road; print and save the metrics",
            _args_simulate, _cmd_simulate, _SIMULATE_DESCRIPTION, _SIMULATE_EPILOG),
    Command("reproduce", "reproduce the article's comparison (the main job): table, figures, summary",
            _args_reproduce, _cmd_reproduce, _REPRODUCE_DESCRIPTION),
    Command("sweep", "run (or resume) a Monte Carlo sweep from a TOML file", _args_sweep, _cmd_sweep,
            _SWEEP_DESCRIPTION),
    Command("plot", "plot a finished sweep: metric against speed, improvement heat maps", _args_plot,
            _cmd_plot),
    Command("tune", "tune controller parameters by gradient descent through rollouts (or --pareto fronts)",
            _args_tune, _cmd_tune, _TUNE_DESCRIPTION),
    Command("poles", "closed-loop poles of a controller on the linear car (stability, wheel-hop damping)",
            _args_poles, _cmd_poles),
)


class _Version(argparse.Action):
    """``--version``: prints ``jaxsusp <version>`` and exits; the version is read only when asked
    for, so that building the parser imports nothing of the package."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS,
                 help="show the version and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        from . import __version__

        print(f"{parser.prog} {__version__}")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    """The ``jaxsusp`` parser with every subcommand.

    It builds without importing JAX (or NumPy), so that ``--help`` answers at once.

    Returns:
      The parser; its errors raise :class:`CLIError`.
    """
    parser = _Parser(prog=PROG, formatter_class=_Formatter,
                     description="jaxsusp: differentiable batch simulator of a 7-DOF nonlinear "
                                 "full-car active suspension, in JAX.")
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True,
                                parser_class=_Parser)
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.description or cmd.help,
                           epilog=cmd.epilog, formatter_class=_Formatter)
        cmd.add_arguments(p)
        p.set_defaults(_run=cmd.run)
    return parser


#: Set to 1 to run without the persistent compilation cache.
NO_JIT_CACHE_ENV = "JAXSUSP_NO_JIT_CACHE"


def jit_cache_dir() -> str:
    """Where the command line keeps compiled programs.

    Returns:
      ``$XDG_CACHE_HOME/jaxsusp/jit``, or ``~/.cache/jaxsusp/jit`` where ``XDG_CACHE_HOME`` is
      unset or not an absolute path.
    """
    base = os.environ.get("XDG_CACHE_HOME", "")
    if not os.path.isabs(base):
        base = os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxsusp", "jit")


def _setup_jax() -> None:
    """Before a command runs: one CPU device per core, and the persistent compilation cache."""
    import jax

    _use_all_cores(jax)
    _enable_compilation_cache(jax)


def _use_all_cores(jax) -> None:
    """On CPU, XLA runs one device's program on one core: ask for one CPU device per core (the
    batch is sharded over them). JAX takes the count until its backends start; after that (a caller
    that ran JAX before :func:`main`) the count stays. A device count the user gave wins
    (``--xla_force_host_platform_device_count`` in ``XLA_FLAGS``, ``JAX_NUM_CPU_DEVICES``)."""
    if ("xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
            or os.environ.get("JAX_NUM_CPU_DEVICES") or jax.config.jax_num_cpu_devices > 0):
        return
    n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:       # the backends have started: the count can no longer change
        pass


def _enable_compilation_cache(jax) -> None:
    """Keep compiled programs in :func:`jit_cache_dir`, so that a command run again loads them
    instead of compiling. Off where ``JAXSUSP_NO_JIT_CACHE`` is set (not 0), and left to the user
    where a cache directory is already configured (``JAX_COMPILATION_CACHE_DIR`` or
    ``jax_compilation_cache_dir``); a directory that cannot be created leaves the cache off."""
    if os.environ.get(NO_JIT_CACHE_ENV, "") not in ("", "0") or os.environ.get("JAX_COMPILATION_CACHE_DIR") \
            or jax.config.jax_compilation_cache_dir:
        return
    path = jit_cache_dir()
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return
    jax.config.update("jax_compilation_cache_dir", path)


def _one_line(message) -> str:
    return " ".join(str(message).split()) or "unknown error"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``jaxsusp`` command line.

    A user error (bad option, bad file, a library ``ValueError``) is printed as one line on stderr
    instead of a traceback (set ``JAXSUSP_TRACEBACK=1`` for the traceback).

    Args:
      argv: the arguments after the program name (default ``sys.argv[1:]``).

    Returns:
      The exit status: 0 on success, 2 for a usage or validation error, 1 for an OS error, 130
      when interrupted.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    traceback = os.environ.get("JAXSUSP_TRACEBACK", "") not in ("", "0")
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as e:  # --help, --version: answered without importing JAX
            return e.code if isinstance(e.code, int) else 0
        args.argv = argv
        _setup_jax()
        return int(args._run(args) or 0)
    except CLIError as e:
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return e.code
    except ValueError as e:  # the library's validation: a clear message naming the parameter
        if traceback:
            raise
        print(f"{PROG}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except OSError as e:
        if traceback:
            raise
        where = f": {e.filename}" if getattr(e, "filename", None) else ""
        print(f"{PROG}: error: {_one_line(e.strerror or e)}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
