"""Shared fixtures: a toy session folder and a CLI runner bound to the toy pipeline."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from pipeline.cli import main
from tests.paths import SHARED_DATA

TOY = "tests.toy_pipeline:PIPELINE"


def shared_data(*parts: str) -> Path:
    """A path under ../shared/data; skips the test where the folder is absent, but never in CI."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        if os.environ.get("CI") == "true":
            raise AssertionError(f"{path} is missing and CI=true: the shared data must be there")
        pytest.skip(f"{path} is absent (real data from ../shared/data)")
    return path


def pytest_runtest_setup(item: pytest.Item) -> None:
    """`@pytest.mark.shared_data("speech", ...)`: each named folder of ../shared/data must be there."""
    for mark in item.iter_markers("shared_data"):
        for folder in mark.args:
            shared_data(folder)


@pytest.fixture
def toy_session(tmp_path: Path) -> Path:
    session = tmp_path / "toy"
    session.mkdir()
    (session / "session.toml").write_text('[session]\nname = "toy"\nletters = ["a", "b", "c"]\n')
    (session / "words.txt").write_text("hello world\n")
    return session


@pytest.fixture
def visemesh(tmp_path: Path, capsys):
    """Run the CLI on the toy pipeline in a fresh workspace; returns (exit code, stdout, stderr)."""
    workspace = tmp_path / "ws"

    def run(*args: str, pipeline: str = TOY) -> tuple[int, str, str]:
        code = main(["--workspace", str(workspace), "--pipeline", pipeline, *args])
        out, err = capsys.readouterr()
        return code, out, err

    run.workspace = workspace
    return run
