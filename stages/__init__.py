"""The stages of visemesh, one module each, and the `PIPELINE` the engine runs.

The engine finds `PIPELINE` through the ``visemesh.stages`` entry point (pyproject.toml); it
never imports this package by name.
"""
from __future__ import annotations

from pipeline import Pipeline

from .segment import STAGE as segment
from .session_schema import SESSION_SCHEMA
from .timeline import STAGE as timeline
from .visemes import VISEMES

# One line per stage module, in pipeline order.
STAGES: tuple = (segment, timeline)

PIPELINE = Pipeline(stages=STAGES, session_schema=SESSION_SCHEMA, mappings=(VISEMES,))
