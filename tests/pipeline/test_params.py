"""Stage parameter overrides: parsing, validation, coercion."""

from __future__ import annotations

import pytest

from pipeline import ParamsError
from pipeline.params import make_params, params_json, parse_overrides
from tests.toy_pipeline import CleanParams


def test_parse_overrides_reads_toml_values():
    assert parse_overrides(
        ["clean.repeat=3", "clean.gain=0.5", "words.fail=true", "clean.name=plain text"]
    ) == {"clean": {"repeat": 3, "gain": 0.5, "name": "plain text"}, "words": {"fail": True}}


def test_malformed_override():
    with pytest.raises(ParamsError, match="write --set stage.param=value"):
        parse_overrides(["repeat=3"])


def test_unknown_field_lists_valid_ones():
    with pytest.raises(
        ParamsError, match="unknown parameter 'repeats'; valid parameters are repeat, gain, sleep_s"
    ):
        make_params("clean", CleanParams, {"repeats": 2})


def test_wrong_type():
    with pytest.raises(ParamsError, match=r"clean.repeat: expected an integer, got 'two'"):
        make_params("clean", CleanParams, {"repeat": "two"})


def test_two_and_two_point_zero_are_the_same_params():
    assert params_json(make_params("clean", CleanParams, {"gain": 2})) == params_json(
        make_params("clean", CleanParams, {"gain": 2.0})
    )
