"""Sizes refused before any work: step sizes, speeds, memory and run length.

Every entry point (the CLI, sweep and tuning recipes, :func:`jaxsusp.simulate`,
:func:`jaxsusp.simulate_metrics`, :func:`jaxsusp.road.iso8608`) calls these checks before it
allocates or compiles, so a request that cannot fit the machine or is beyond sane bounds fails at
once with a message naming the parameter and the estimate.
"""

from __future__ import annotations

import math
import os

__all__ = ["DT_MIN", "SPEED_MIN", "SPEED_MAX", "MAX_CAR_STEPS", "LimitError", "check_dt", "check_speed",
           "check_memory", "check_work", "whole_steps", "available_memory"]

#: smallest integration or control step accepted [s]
DT_MIN = 1e-6
#: vehicle speeds accepted [m/s]
SPEED_MIN, SPEED_MAX = 0.1, 100.0
#: largest amount of work one call may request without ``allow_long``: cars x time steps
MAX_CAR_STEPS = 1e11
#: share of the machine's available memory one call may plan to use
MEMORY_SHARE = 0.8


class LimitError(ValueError):
    """A request beyond what the machine can hold or beyond the documented bounds."""


def available_memory() -> float:
    """Memory this process may still allocate.

    Returns:
      ``MemAvailable`` [bytes] where the kernel reports it, else the physical memory (``inf``
      where neither is known).
    """
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return math.inf


def _float(value, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise LimitError(f"{name} = {value!r} must be a number") from None
    return x


def check_dt(dt, name: str = "dt") -> float:
    """``dt`` as a float after checking that it is finite and at least :data:`DT_MIN`.

    Args:
        dt: the step [s].
        name: the parameter's name, for the message.

    Returns:
        The step [s].

    Raises:
        LimitError: naming ``name`` and the allowed range.
    """
    x = _float(dt, name)
    if not (math.isfinite(x) and x >= DT_MIN):
        raise LimitError(f"{name} = {dt!r} s must be a finite step of at least {DT_MIN:g} s")
    return x


def check_speed(speed, name: str = "speed") -> None:
    """Check that every speed lies in [:data:`SPEED_MIN`, :data:`SPEED_MAX`] m/s.

    Args:
        speed: a number or an array of them [m/s]; traced values are not checked.
        name: the parameter's name, for the message.

    Raises:
        LimitError: naming ``name``, the offending value and the allowed range.
    """
    import numpy as np

    try:
        values = np.asarray(speed, dtype=float).ravel()
    except Exception:   # a tracer: checked where it is concrete
        return
    bad = values[~((values >= SPEED_MIN) & (values <= SPEED_MAX))]
    if bad.size:
        raise LimitError(f"{name} = {float(bad[0])!r} m/s is outside the allowed {SPEED_MIN:g}-{SPEED_MAX:g} m/s")


def whole_steps(duration, dt, name: str = "duration") -> int:
    """The number of steps of ``dt`` in ``duration``, which must be a whole number of them.

    Args:
        duration: the run [s].
        dt: the step [s].
        name: the parameter's name, for the message.

    Returns:
        The number of steps, >= 1.

    Raises:
        LimitError: the duration is not positive and finite, or not a whole number of steps.
    """
    d = _float(duration, name)
    if not (math.isfinite(d) and d > 0):
        raise LimitError(f"{name} = {duration!r} s must be a positive, finite time")
    ratio = d / dt
    if not math.isfinite(ratio):     # round() of an infinite ratio would raise OverflowError
        raise LimitError(f"{name} = {d!r} s holds more steps of dt = {dt!r} s than can be counted")
    n = int(round(ratio))
    if n < 1 or abs(n * dt - d) > 1e-9 * max(d, 1.0):
        raise LimitError(f"{name} = {d!r} s is not a whole number of steps of dt = {dt!r} s; use a multiple of dt "
                         f"(e.g. {max(n, 1) * dt:.6g} s)")
    return n


def check_memory(nbytes: float, what: str, name: str, *, advice: str | None = None) -> None:
    """Refuse a plan whose memory would not fit the machine.

    Args:
        nbytes: the estimate [bytes].
        what: what the memory is for (e.g. ``"the trajectory of 1000 cars x 20000 steps"``).
        name: the parameter the user should change.
        advice: what to do instead, where it is not "reduce ``name``" (e.g. "raise speed or dt").

    Raises:
        LimitError: the estimate exceeds :data:`MEMORY_SHARE` of :func:`available_memory`.
    """
    budget = MEMORY_SHARE * available_memory()
    if not nbytes <= budget:
        raise LimitError(f"{name}: {what} needs about {_bytes(nbytes)}, more than the {_bytes(budget)} this machine "
                         f"can give; {advice or f'reduce {name}'}")


def check_work(car_steps: float, name: str, *, allow_long: bool = False) -> None:
    """Refuse a run longer than :data:`MAX_CAR_STEPS` cars x time steps unless ``allow_long``.

    Args:
        car_steps: cars (or realisations) times integration steps of the request.
        name: the parameter the user should change.
        allow_long: accept any length (the CLI's ``--allow-long``).

    Raises:
        LimitError: naming ``name``, the estimate and the override.
    """
    if allow_long:
        return
    if not car_steps <= MAX_CAR_STEPS:
        raise LimitError(f"{name}: the run asks for {car_steps:.3g} car-steps, beyond the limit of "
                         f"{MAX_CAR_STEPS:.0e}; reduce {name}, or pass allow_long=True (--allow-long on the "
                         f"command line) to run it anyway")


def _bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} PB"
