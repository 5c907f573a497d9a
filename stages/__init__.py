"""The stages of visemesh, one module each, and the `PIPELINE` the engine runs.

The engine finds `PIPELINE` through the ``visemesh.stages`` entry point (pyproject.toml); it
never imports this package by name. Each module ends in ``STAGE = Stage(...)``; the modules keep
their names here (``stages.bake`` is the module, ``stages.bake.STAGE`` its declaration).
"""
from __future__ import annotations

from pipeline import Pipeline

from . import (bake, capture, cleanup, colour, contact_sheet, encode, export, fit, meshes,
               render, segment, template, timeline, uv_atlas)
from .session_schema import SESSION_SCHEMA
from .visemes import VISEMES

# In pipeline order.
STAGES: tuple = tuple(module.STAGE for module in (
    capture, cleanup, template, fit, uv_atlas, meshes,
    colour, bake, contact_sheet,
    segment, timeline,
    render, encode, export,
))

PIPELINE = Pipeline(stages=STAGES, session_schema=SESSION_SCHEMA, mappings=(VISEMES,))
