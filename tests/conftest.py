"""Test configuration: float64 available everywhere (tests choose float32 explicitly)."""

import os
import sys

os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, os.path.dirname(__file__))  # the independent reference model lives here

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
