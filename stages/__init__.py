"""The stages of visemesh, one module each, and the `PIPELINE` the engine runs.

The engine finds `PIPELINE` through the ``visemesh.stages`` entry point (pyproject.toml); it
never imports this package by name. Each module ends in ``STAGE = Stage(...)``; the modules keep
their names here (``stages.bake`` is the module, ``stages.bake.STAGE`` its declaration).
`STAGES` and `PIPELINE` are built on first use, so that importing one module of the package (a
plugin command's, say) does not import every stage and numpy and scipy with them.
"""

from __future__ import annotations


def __getattr__(name: str):
    if name not in ("STAGES", "PIPELINE"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from pipeline import Pipeline
    from stages import (
        bake,
        capture,
        cleanup,
        colour,
        contact_sheet,
        encode,
        export,
        fit,
        meshes,
        player,
        render,
        segment,
        teeth,
        template,
        texture,
        timeline,
        uv_atlas,
    )
    from stages.mappings import VISEMES
    from stages.session_schema import SESSION_SCHEMA

    stages = tuple(
        module.STAGE
        for module in (  # in pipeline order
            capture,
            cleanup,
            template,
            fit,
            uv_atlas,
            meshes,
            colour,
            bake,
            teeth,
            texture,
            contact_sheet,
            segment,
            timeline,
            render,
            encode,
            export,
            player,
        )
    )
    globals().update(
        STAGES=stages,
        PIPELINE=Pipeline(stages=stages, session_schema=SESSION_SCHEMA, mappings=(VISEMES,)),
    )
    return globals()[name]
