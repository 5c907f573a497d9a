"""Graph validation: every mistake is caught before anything runs, with the valid choices."""

from __future__ import annotations

from dataclasses import replace

import pytest

from pipeline import DefinitionError, InputError, Pipeline, Stage
from pipeline.graph import validate
from tests.toy_pipeline import CLEAN, FIT, LETTERS, SCHEMA, STAGES, SUMMARY, NoParams, run_fit


def pipeline_with(*stages):
    return Pipeline(stages=tuple(stages), session_schema=SCHEMA, mappings=(LETTERS,))


def test_the_toy_pipeline_is_valid():
    validate(pipeline_with(*STAGES))


def test_unknown_stage_reference():
    bad = replace(FIT, inputs={"clean": "cleen.clean"})
    with pytest.raises(
        DefinitionError,
        match=r"stage 'fit', input 'clean' = 'cleen.clean': no stage 'cleen'; stages are \[",
    ):
        validate(pipeline_with(*[bad if s is FIT else s for s in STAGES]))


def test_unknown_output_lists_outputs():
    bad = replace(FIT, inputs={"clean": "clean.cleaned"})
    with pytest.raises(
        DefinitionError, match=r"has no output 'cleaned'; its outputs are \['clean'\]"
    ):
        validate(pipeline_with(*[bad if s is FIT else s for s in STAGES]))


def test_item_of_an_unmapped_stage():
    bad = replace(SUMMARY, inputs={"fits": "fit.fit", "words": "words[a].words"})
    with pytest.raises(DefinitionError, match="is not mapped, so it has no items"):
        validate(pipeline_with(*[bad if s is SUMMARY else s for s in STAGES]))


def test_cycle_is_named():
    looping = replace(CLEAN, inputs={"raw": "fit.fit"})
    with pytest.raises(DefinitionError, match="closes a cycle"):
        validate(pipeline_with(*[looping if s is CLEAN else s for s in STAGES]))


def test_duplicate_name():
    with pytest.raises(DefinitionError, match="'fit' is declared twice"):
        validate(pipeline_with(*STAGES, FIT))


def test_clashing_publish_paths():
    other = Stage(
        name="fit2",
        version=1,
        params=NoParams,
        run=run_fit,
        over="letters",
        inputs={"clean": "clean.clean", "neutral": "fit[neutral].fit"},
        outputs={"fit": "fit.txt"},
        publish={"fit": "fits/{letter}.txt"},
    )
    with pytest.raises(
        DefinitionError, match="publishes 'fits/{letter}.txt', which stage 'fit' publishes too"
    ):
        validate(pipeline_with(*STAGES, other))


def test_unknown_session_key_and_mapping():
    bad = replace(SUMMARY, settings=("render.fsp",))
    with pytest.raises(
        DefinitionError, match=r"no key 'fsp' in \[render\]; keys are \['fps', 'scale'\]"
    ):
        validate(pipeline_with(*[bad if s is SUMMARY else s for s in STAGES]))
    with pytest.raises(DefinitionError, match="over='visemes' is not a mapping"):
        validate(pipeline_with(*STAGES, replace(FIT, name="fit3", over="visemes")))


def test_stage_declaration_checks():
    with pytest.raises(DefinitionError, match="declares no outputs"):
        Stage(name="x", version=1, params=NoParams, run=run_fit)
    with pytest.raises(DefinitionError, match="malformed"):
        replace(FIT, inputs={"clean": "clean"}).refs
    with pytest.raises(DefinitionError, match="params must be a frozen dataclass"):
        Stage(name="x", version=1, params=dict, run=run_fit, outputs={"a": "a.txt"})


def test_a_session_file_optional_for_one_stage(toy_session):
    """`session:text.words?`: the stage gets None where the file is not there, and the run goes
    on; `session:text.words` (another stage's) still refuses its absence."""
    from pipeline.graph import expand
    from pipeline.session import load_session

    peek = replace(SUMMARY, name="peek", inputs={"words": "session:text.words?"}, publish={})
    pipeline = pipeline_with(*STAGES, peek)
    letters = {"letters": ("a", "b", "c")}
    aliases = {"letters": {"neutral": "a"}}

    def peek_input():
        session = load_session(toy_session, SCHEMA)
        node = next(n for n in expand(pipeline, session, letters, aliases, ["peek"]))
        return node.inputs["words"]

    assert peek_input() == toy_session / "words.txt"
    (toy_session / "words.txt").unlink()
    assert peek_input() is None
    with pytest.raises(InputError, match="'words.txt' not found"):
        expand(pipeline, load_session(toy_session, SCHEMA), letters, aliases, ["words"])
