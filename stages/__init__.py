"""The stages of visemesh, one module each, and the `PIPELINE` the engine runs.

The engine finds `PIPELINE` through the ``visemesh.stages`` entry point (pyproject.toml); it
never imports this package by name.
"""
from __future__ import annotations

from pipeline import Pipeline

from .session_schema import SESSION_SCHEMA
from .visemes import VISEMES

# One line per stage module, in pipeline order.
STAGES: tuple = ()

PIPELINE = Pipeline(stages=STAGES, session_schema=SESSION_SCHEMA, mappings=(VISEMES,))
