"""The tables of the README and the docs are what the committed result files render to."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("render", ROOT / "benchmarks" / "render.py")
render = importlib.util.module_from_spec(spec)
spec.loader.exec_module(render)


@pytest.mark.parametrize("path", render.marked_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_tables_equal_what_the_result_files_render(path):
    text = path.read_text()
    assert render.rendered(text, str(path)) == text, (
        f"{path.relative_to(ROOT)}: a table differs from its result files; run "
        "python benchmarks/render.py"
    )


def test_the_readme_has_its_headline_table():
    text = (ROOT / "README.md").read_text()
    assert "<!-- render: headline -->" in text
    assert "saclib" in text.split("<!-- render: headline -->")[1]


def test_every_marker_names_a_table():
    with pytest.raises(KeyError, match="unknown table"):
        render.rendered("<!-- render: no-such-table -->\n<!-- end render -->\n")
    filled = render.rendered("a\n<!-- render: cart-pendulum -->\nstale\n<!-- end render -->\nb\n")
    assert "stale" not in filled and "saclib" in filled and filled.startswith("a\n")
    assert render.rendered(filled) == filled  # rendering is idempotent
