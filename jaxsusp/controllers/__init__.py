"""Suspension controllers: one small interface (:class:`Controller`), pure and differentiable."""

from .base import Controller, Observation
from .passive import Passive, passive
from .skyhook import Skyhook, skyhook

__all__ = ["Controller", "Observation", "Passive", "passive", "Skyhook", "skyhook"]
