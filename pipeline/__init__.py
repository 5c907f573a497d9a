"""visemesh's engine: stage declarations, the DAG, the content-addressed cache, dask, the CLI.

It knows nothing about faces, meshes or audio: a `Pipeline` of `Stage`s comes in through the
``visemesh.stages`` entry point (or a ``module:attribute`` name).
"""

from __future__ import annotations

from .errors import (
    DefinitionError,
    DeviceError,
    InputError,
    ParamsError,
    PipelineError,
    StageFailed,
    WorkspaceBusy,
    WorkspaceFault,
)
from .stage import Over, Pipeline, Stage, StageContext, session_file, setting

__all__ = [
    "DefinitionError",
    "DeviceError",
    "InputError",
    "ParamsError",
    "PipelineError",
    "StageFailed",
    "WorkspaceBusy",
    "WorkspaceFault",
    "Over",
    "Pipeline",
    "Stage",
    "StageContext",
    "session_file",
    "setting",
]
