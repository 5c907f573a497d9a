"""session.toml validation: unknown keys, wrong types, missing files, defaults in one place."""

from __future__ import annotations

import pytest

from pipeline import InputError
from pipeline.session import load_session
from tests.toy_pipeline import SCHEMA


def write(folder, text):
    folder.mkdir(exist_ok=True)
    (folder / "session.toml").write_text(text)
    return folder


def test_defaults_fill_every_key(tmp_path):
    session = load_session(write(tmp_path / "s", ""), SCHEMA)
    assert session.name == "s"  # the folder's name by default
    assert session.values["render.fps"] == 30
    assert session.values["session.letters"] == ("a", "b", "c")


def test_unknown_key_names_it_and_lists_valid_keys(tmp_path):
    with pytest.raises(
        InputError, match=r"unknown key 'fsp' in \[render\]; valid keys are fps, scale"
    ):
        load_session(write(tmp_path / "s", "[render]\nfsp = 25\n"), SCHEMA)


def test_unknown_section(tmp_path):
    with pytest.raises(
        InputError, match=r"unknown section \[rendr\]; valid sections are render, session, text"
    ):
        load_session(write(tmp_path / "s", "[rendr]\nfps = 25\n"), SCHEMA)


def test_wrong_type_names_key_and_expected_type(tmp_path):
    with pytest.raises(
        InputError, match=r"\[render\] fps: expected an integer, got 'fast' \(str\)"
    ):
        load_session(write(tmp_path / "s", '[render]\nfps = "fast"\n'), SCHEMA)
    with pytest.raises(InputError, match=r"\[session\] letters: expected a list"):
        load_session(write(tmp_path / "t", '[session]\nletters = "abc"\n'), SCHEMA)


def test_int_for_float_is_accepted_and_equal(tmp_path):
    a = load_session(write(tmp_path / "a", "[render]\nscale = 2\n"), SCHEMA)
    b = load_session(write(tmp_path / "b", "[render]\nscale = 2.0\n"), SCHEMA)
    assert a.values["render.scale"] == b.values["render.scale"] == 2.0
    assert isinstance(a.values["render.scale"], float)


def test_missing_file_is_named_as_written(tmp_path):
    session = load_session(write(tmp_path / "s", '[text]\nwords = "in/words.txt"\n'), SCHEMA)
    with pytest.raises(
        InputError, match=r"\[text\] words = 'in/words.txt': file 'in/words.txt' not found"
    ):
        session.file("text.words")


def test_bad_toml_and_absent_session(tmp_path):
    with pytest.raises(InputError, match="not valid TOML"):
        load_session(write(tmp_path / "s", "[render\n"), SCHEMA)
    with pytest.raises(InputError, match="no session file here"):
        load_session(tmp_path / "nothing", SCHEMA)
