"""commands: the ``visemesh visemes`` command."""

from __future__ import annotations

import argparse
import re

from stages.commands import register_visemes


def test_visemes_command_prints_table(capsys):
    parser = argparse.ArgumentParser()
    register_visemes(parser.add_subparsers())
    args = parser.parse_args(["visemes", "--inventory", "preston-blair"])
    assert args.handler(args) == 0
    out = capsys.readouterr().out
    assert re.search(r"^MBP +B M P$", out, re.M) and "neutral rest" in out
    args = parser.parse_args(["visemes", "--inventory", "nope.toml"])
    assert args.handler(args) == 2
