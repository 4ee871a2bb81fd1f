"""Suspension controllers: one small interface (:class:`Controller`), pure and differentiable."""

from .base import Controller, Designed, Observation, designed
from .lqr import LQR, lqr
from .make import BUILT_IN, is_import_path, make
from .passive import Passive, passive
from .psmc import PSMC, PSMCState, psmc
from .skyhook import Skyhook, skyhook

__all__ = ["Controller", "Designed", "designed", "Observation", "LQR", "lqr", "Passive", "passive", "PSMC", "PSMCState", "psmc", "Skyhook",
           "skyhook", "make", "BUILT_IN", "is_import_path"]
