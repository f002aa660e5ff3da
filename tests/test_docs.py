"""The documentation runs as written, and the site lists every page.

Every fenced block whose info string is ``python``, in ``README.md`` and in every
``docs/**/*.md`` page, is executed: the blocks of one file in order, in one namespace (a
block may use what the blocks above it on the same page defined), in a temporary working
directory. Blocks that are not meant to run are fenced as ``text``, ``toml`` or ``bash``.

A page that sets up JAX's CPU backend itself (``asap.compilation.configure_cpu`` must
come before a process's first computation) carries the marker ``<!-- docs-test:
fresh-process -->`` and runs in a fresh interpreter instead.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MKDOCS = ROOT / "mkdocs.yml"
FRESH_PROCESS = "<!-- docs-test: fresh-process -->"
FRESH_PROCESS_TIMEOUT_S = 300

_OPENING = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^`]*?)[ \t]*$")


def python_blocks(text: str) -> list[tuple[int, str]]:
    """``(first line, code)`` of every fenced block whose info string is ``python``.

    Lines are 1-based and point at the block's first line of code. Blocks inside list
    items are dedented by their fence's indentation.
    """
    blocks = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        opening = _OPENING.match(lines[i])
        if opening is None:
            i += 1
            continue
        fence, indent = opening["fence"], len(opening["indent"])
        closing = re.compile(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}[ \t]*$")
        end = i + 1
        while end < len(lines) and not closing.match(lines[end]):
            end += 1
        info = opening["info"].split()
        if info and info[0] == "python":
            body = [line[indent:] if line[:indent].strip() == "" else line
                    for line in lines[i + 1 : end]]
            blocks.append((i + 2, textwrap.dedent("\n".join(body)) + "\n"))
        i = end + 1
    return blocks


def documentation_files() -> list[Path]:
    """``README.md`` and every page of the site."""
    return [ROOT / "README.md", *sorted(DOCS.rglob("*.md"))]


def _with_python(paths: list[Path]) -> list[Path]:
    return [p for p in paths if p.exists() and python_blocks(p.read_text(encoding="utf-8"))]


PAGES = _with_python(documentation_files())


def _relative(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _source(blocks: list[tuple[int, str]]) -> str:
    """The blocks as one script, each at its own line numbers in the page."""
    lines: list[str] = []
    for first, code in blocks:
        lines += [""] * (first - 1 - len(lines))
        lines += code.splitlines()
    return "\n".join(lines) + "\n"


def _asap_path() -> str:
    """Where the ``asap`` this process imports lives, for a fresh interpreter."""
    import asap

    return str(Path(asap.__file__).resolve().parents[1])


@pytest.mark.parametrize("path", PAGES, ids=[_relative(p) for p in PAGES])
def test_python_blocks_run(path: Path, tmp_path, monkeypatch):
    text = path.read_text(encoding="utf-8")
    blocks = python_blocks(text)
    name = _relative(path)
    monkeypatch.chdir(tmp_path)
    if FRESH_PROCESS in text:
        script = tmp_path / "page.py"
        script.write_text(_source(blocks), encoding="utf-8")
        env = dict(os.environ, MPLBACKEND="Agg")
        env["PYTHONPATH"] = os.pathsep.join(
            [_asap_path(), *filter(None, [env.get("PYTHONPATH")])]
        )
        done = subprocess.run(
            [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True,
            text=True, timeout=FRESH_PROCESS_TIMEOUT_S,
        )
        assert done.returncode == 0, (
            f"{name} (run as {script}) failed:\n{done.stdout}\n{done.stderr}"
        )
        return
    import matplotlib.pyplot as plt

    namespace: dict = {"__name__": "__main__"}
    try:
        for first, code in blocks:
            # padded so that a traceback gives the line of the page
            exec(compile("\n" * (first - 1) + code, name, "exec"), namespace)  # noqa: S102
    finally:
        plt.close("all")


def _nav_pages(entries) -> list[str]:
    """Every page file named in a mkdocs ``nav`` (nested sections flattened)."""
    pages: list[str] = []
    for entry in entries:
        if isinstance(entry, str):
            pages.append(entry)
        elif isinstance(entry, dict):
            for value in entry.values():
                pages += _nav_pages(value) if isinstance(value, list) else [value]
    return [p for p in pages if not re.match(r"^[a-z]+://", p)]


def test_every_page_is_in_the_nav_and_exists():
    yaml = pytest.importorskip("yaml")
    config = yaml.safe_load(MKDOCS.read_text(encoding="utf-8"))
    nav = _nav_pages(config["nav"])
    assert len(nav) == len(set(nav)), "a page is listed twice in mkdocs.yml's nav"
    missing = [p for p in nav if not (DOCS / p).is_file()]
    assert not missing, f"pages in mkdocs.yml's nav that do not exist: {missing}"
    pages = {p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md")}
    unlisted = sorted(pages - set(nav))
    assert not unlisted, f"pages that mkdocs.yml's nav does not list: {unlisted}"


HISTORY = re.compile(r"\b(sessions?|issues?|helpers?|agents?)\b", re.IGNORECASE)


def test_pages_tell_no_history():
    """The site describes the library as it is: no account of how it was developed."""
    found = [
        f"{p.relative_to(ROOT).as_posix()}:{n}: {line.strip()}"
        for p in sorted(DOCS.rglob("*.md"))
        for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1)
        if HISTORY.search(line)
    ]
    assert not found, "\n".join(found)


def test_block_parser():
    text = (
        "intro\n```python\na = 1\n```\n\n- item\n\n    ```python\n    b = a + 1\n    ```\n"
        "```bash\nnot python\n```\n````python\nc = '```'\n````\n"
    )
    assert python_blocks(text) == [(3, "a = 1\n"), (9, "b = a + 1\n"), (15, "c = '```'\n")]
