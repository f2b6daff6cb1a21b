"""The README and the docs site: short, linked, and the real-data page complete."""

from __future__ import annotations

import importlib.util
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2]
_LINK = re.compile(r"\]\(([^)\s]+)\)")


def _hooks():
    # mkdocs_hooks.py sits beside mkdocs.yml, outside the packages; its text functions need no MkDocs.
    spec = importlib.util.spec_from_file_location("mkdocs_hooks", ROOT / "mkdocs_hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_is_short_and_its_links_reach_files():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    targets = [t.split("#", 1)[0] for t in _LINK.findall(text) if not t.startswith(("http://", "https://", "#"))]
    assert "docs/deploy.md" in targets and "docs/development.md" in targets
    missing = [t for t in targets if not (ROOT / t).exists()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


def test_the_real_data_page_names_every_test_file_that_reads_the_data():
    page = (ROOT / "docs" / "development.md").read_text(encoding="utf-8")
    readers = sorted(
        str(p.relative_to(ROOT))
        for p in (ROOT / "tests").rglob("test_*.py")
        if re.search(r"\bshared_data\b", p.read_text(encoding="utf-8"))
    )
    assert len(readers) >= 10  # the scan itself works: the envmap, ball-finder, demo ... tests read it
    unnamed = [r for r in readers if f"`{r}`" not in page]
    assert not unnamed, f"docs/development.md's real-data table does not name {unnamed}"


def test_included_pages_keep_their_title_first_and_say_where_they_come_from():
    hooks = _hooks()
    for page, source in hooks.INCLUDED_PAGES.items():
        text = hooks.included_page_text(ROOT, source)
        original = (ROOT / source).read_text(encoding="utf-8")
        assert text.splitlines()[0] == original.splitlines()[0] and text.startswith("# ")
        assert f"`{source}`" in text.splitlines()[2]
        assert text.endswith(original.partition("\n")[2]), page


def test_remote_scripts_stylesheets_and_images_are_found_and_local_ones_and_links_are_not():
    hooks = _hooks()
    html = (
        '<link rel="stylesheet" href="css/theme.css"><script src="js/theme.js"></script>'
        '<a href="https://www.mkdocs.org/">MkDocs</a><img src="comparison.png">'
    )
    assert hooks.remote_assets(html) == []
    assert len(hooks.remote_assets(html + '<img alt="x" src="https://example.org/x.png">')) == 1
    assert len(hooks.remote_assets(html + '<script src="https://cdnjs.cloudflare.com/hl.js"></script>')) == 1
    assert len(hooks.remote_assets(html + "<LINK REL=stylesheet HREF='//fonts.example.com/a.css'>")) == 1


def test_a_list_right_after_a_paragraph_gets_the_blank_line_python_markdown_needs():
    hooks = _hooks()
    text = "Relay.\n- one\n- two\n  more of two\n\n```\ntext\n- not an item\n```\n"
    assert hooks.separate_lists(text) == "Relay.\n\n- one\n- two\n  more of two\n\n```\ntext\n- not an item\n```\n"
    # An item after a paragraph that a blank line and less than 4 spaces took out of the list.
    assert hooks.separate_lists("- a\n\n  para\n- b\n") == "- a\n\n  para\n\n- b\n"
    already = "Para.\n\n- a\n- b\n"
    assert hooks.separate_lists(already) == already
