"""docs/data.md is generated from schemas/ (`make data-dictionary`): this fails when it is stale."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from pipeline.io import data_dictionary, doc_blocks
from pipeline.model.errors import InputError
from pipeline.model.schemas import schema_dir

PAGE = Path(__file__).resolve().parents[1] / "docs" / "data.md"


def test_the_page_is_what_the_schemas_say():
    block = doc_blocks.block(PAGE.read_text(encoding="utf-8"), data_dictionary.BLOCK, page=PAGE)
    assert block == data_dictionary.render(), "docs/data.md is stale: run `make data-dictionary`"


def test_every_table_view_and_column_is_in_it():
    text = data_dictionary.render()
    for folder in ("arrow", "views"):
        for path in sorted((schema_dir() / folder).glob("*.json")):
            spec = json.loads(path.read_text())
            assert f"### `{spec['name']}`" in text
            for column in spec["columns"]:
                assert f"| `{column['name']}` |" in text
                assert column["description"].replace("|", "\\|") in text


def test_a_changed_schema_changes_the_page_and_only_its_block(tmp_path, monkeypatch):
    schemas = tmp_path / "schemas"
    shutil.copytree(schema_dir(), schemas)
    spec = json.loads((schemas / "arrow" / "summary.json").read_text())
    spec["columns"][0]["description"] = "a description nobody wrote before"
    (schemas / "arrow" / "summary.json").write_text(json.dumps(spec))
    monkeypatch.setattr(data_dictionary, "schema_dir", lambda: schemas)
    page = tmp_path / "data.md"
    prose = PAGE.read_text(encoding="utf-8").split(doc_blocks.begin_marker(data_dictionary.BLOCK))[0]
    page.write_text(prose + PAGE.read_text(encoding="utf-8")[len(prose):], encoding="utf-8")
    assert data_dictionary.main([str(page)]) == 0
    text = page.read_text(encoding="utf-8")
    assert text.startswith(prose) and "a description nobody wrote before" in text
    page.write_text("no markers\n")
    with pytest.raises(InputError, match="data dictionary"):
        data_dictionary.main([str(page)])
    assert page.read_text() == "no markers\n"
