"""visemes: built-in and user inventories, their phoneme tables and coverage."""

from __future__ import annotations

import pytest

from pipeline import InputError
from visemesh.speech.phonemes import PHONES, TABLES, viseme_table
from visemesh.speech.visemes import INVENTORIES, check_coverage, inventory_table, load_inventory


@pytest.mark.parametrize("name", sorted(INVENTORIES))
def test_builtin_tables_cover_every_phone_with_inventory_visemes(name):
    visemes, neutral, table = inventory_table(name)
    assert set(table) == set(PHONES)
    assert set(table.values()) == set(visemes)
    assert table["sil"] == neutral
    assert table["M"] == table["B"] == table["P"]  # bilabials always share a shape


def test_user_inventory_with_base_reports_missing_visemes(tmp_path):
    path = tmp_path / "inv.toml"
    path.write_text('visemes = ["sil", "PP", "aa"]\nbase = "mpeg4"\n', encoding="utf-8")
    visemes, neutral, table = inventory_table(path)
    assert visemes == ("sil", "PP", "aa") and neutral == "sil"
    with pytest.raises(InputError, match=r"missing .*FF \(F V\)"):
        check_coverage(table, visemes, str(path))


def test_user_inventory_own_table(tmp_path):
    path = tmp_path / "inv.toml"
    rows = {"open": [p for p in PHONES[1:] if p not in ("M", "B", "P")], "closed": ["M", "B", "P"]}
    body = "\n".join(f"{k} = {v!r}".replace("'", '"') for k, v in rows.items())
    path.write_text(f'visemes = ["rest", "open", "closed"]\n[phonemes]\n{body}\n', encoding="utf-8")
    _, _, table = inventory_table(path)
    assert table["sil"] == "rest" and table["B"] == "closed" and table["AA"] == "open"
    check_coverage(table, ("rest", "open", "closed"), str(path))


def test_user_inventory_incomplete_table_is_an_error(tmp_path):
    path = tmp_path / "inv.toml"
    path.write_text('visemes = ["rest", "closed"]\n[phonemes]\nclosed = ["M"]\n', encoding="utf-8")
    with pytest.raises(InputError, match="have no viseme"):
        inventory_table(path)
    with pytest.raises(InputError, match="not an ARPAbet phone"):
        viseme_table("x.toml", ("a",), base="mpeg4", overrides={"a": ["Q9"]})


def test_load_inventory_api_kept():
    assert load_inventory("mpeg4") == (INVENTORIES["mpeg4"], "sil")
    assert set(TABLES) == set(INVENTORIES)
