"""Finding the Pipeline to run: its "module:attribute" name (given, $VISEMESH_PIPELINE, or the
``visemesh.stages`` entry point) and loading it, validated once per process.
"""

from __future__ import annotations

import importlib
import os

from . import graph
from .errors import DefinitionError
from .stage import Pipeline

ENTRY_POINT_GROUP = "visemesh.stages"


def pipeline_ref(given: str | None = None) -> str:
    """The "module:attribute" of the Pipeline: given, $VISEMESH_PIPELINE, or the entry point."""
    if given:
        return given
    if os.environ.get("VISEMESH_PIPELINE"):
        return os.environ["VISEMESH_PIPELINE"]
    from importlib.metadata import entry_points

    found = sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)
    if not found:
        raise DefinitionError(
            f"no pipeline registered under the entry point group "
            f"{ENTRY_POINT_GROUP!r}; reinstall visemesh (pip install -e .)"
        )
    by_name = {ep.name: ep for ep in found}
    return (by_name.get("default") or found[0]).value


_loaded: dict[str, Pipeline] = {}


def load_pipeline(ref: str) -> Pipeline:
    if ref not in _loaded:
        module_name, _, attr = ref.partition(":")
        try:
            obj = getattr(importlib.import_module(module_name), attr or "PIPELINE")
        except (ImportError, AttributeError) as exc:
            raise DefinitionError(
                f"pipeline {ref!r} cannot be loaded ({exc}); give it as module:attribute"
            ) from None
        if not isinstance(obj, Pipeline):
            raise DefinitionError(f"pipeline {ref!r} is a {type(obj).__name__}, not a Pipeline")
        graph.validate(obj)
        _loaded[ref] = obj
    return _loaded[ref]
