"""Suspension controllers: one small interface (:class:`Controller`), pure and differentiable.

A user's controller is written exactly as the built-in ones are: subclass :class:`Controller`,
declare its numbers with :func:`param` and its configuration with :func:`static`, write
``update`` (see :mod:`jaxsusp.controllers.base` and the docs page "Your own controller").
"""

from .base import Controller, Designed, Observation, Preview, check_controller, designed, param, static
from .lqr import LQR, lqr
from .make import BUILT_IN, is_import_path, make
from .passive import Passive, passive
from .policy import Policy, PreviewPolicy, policy
from .preview_lqr import PreviewLQR, preview_lqr
from .psmc import PSMC, PSMCState, psmc
from .skyhook import Skyhook, skyhook

__all__ = ["Controller", "param", "static", "check_controller", "make", "BUILT_IN", "is_import_path", "Observation",
           "Preview", "Designed", "designed", "LQR", "lqr", "PreviewLQR", "preview_lqr", "Passive", "passive",
           "Policy", "PreviewPolicy", "policy", "PSMC", "PSMCState", "psmc", "Skyhook", "skyhook"]
