"""MkDocs hooks for the docs site (mkdocs.yml `hooks:`).

Two documents live next to the code they describe and are not copied into docs/ by hand:
protocol/PROTOCOL.md (beside the wire code and its golden vectors) and bench/RESULTS.md (rewritten
by bench/run_all.py). They become pages of the site at build time. And the site must work offline,
like the viewer page: a page that loads a script, a stylesheet or an image from another host fails
the build.
The functions on text need no MkDocs (tests/unit/test_docs.py imports them without the docs extra).
"""

from __future__ import annotations

import re
from pathlib import Path

# page in the site -> the repository file it is built from
INCLUDED_PAGES = {
    "protocol.md": "protocol/PROTOCOL.md",
    "bench-results.md": "bench/RESULTS.md",
}

_REMOTE_ASSET = re.compile(
    r"<(?:script|link|img|iframe|source)\b[^>]*\b(?:src|href)=[\"'](?:https?:)?//[^\"']*", re.IGNORECASE
)


def included_page_text(repository_root: Path, source_path: str) -> str:
    """The text of the page built from `source_path`, with a note saying where it comes from."""
    text = (repository_root / source_path).read_text(encoding="utf-8")
    title, _, body = text.partition("\n")
    note = f"\n\n*This page is `{source_path}` of the repository, included when the site is built.*\n"
    return title + note + body


_LIST_ITEM = re.compile(r"(?:[-*+]|\d+\.) ")


def separate_lists(markdown: str) -> str:
    """A blank line before every list that follows a paragraph line directly.

    GitHub starts a list there; Python-Markdown (MkDocs) reads the items as more of the paragraph.
    The pages are written for both, so the site gets the blank line GitHub does without. Code
    fences are left alone, and so are lines that continue a list item.
    """
    out: list[str] = []
    in_fence = in_list = False
    previous_blank = True
    for line in markdown.splitlines(keepends=True):
        if line.lstrip().startswith(("```", "~~~")):
            in_fence = not in_fence
        elif not in_fence:
            if _LIST_ITEM.match(line):
                if not previous_blank and not in_list:
                    out.append("\n")
                in_list = True
            elif line.strip() and previous_blank and len(line) - len(line.lstrip()) < 4:
                in_list = False  # after a blank line Python-Markdown continues an item only at 4 spaces
        previous_blank = not line.strip()
        out.append(line)
    return "".join(out)


def remote_assets(html: str) -> list[str]:
    """Scripts, stylesheets and images that a page would load from another host."""
    return _REMOTE_ASSET.findall(html)


def on_files(files, config):
    from mkdocs.structure.files import File

    repository_root = Path(config["config_file_path"]).parent
    for page, source_path in INCLUDED_PAGES.items():
        files.append(File.generated(config, page, content=included_page_text(repository_root, source_path)))
    return files


def on_page_markdown(markdown, page, config, files):
    return separate_lists(markdown)


def on_post_page(output, page, config):
    from mkdocs.exceptions import PluginError

    found = remote_assets(output)
    if found:
        raise PluginError(f"{page.file.src_uri}: loads from another host (the site must work offline): {found[0]}")
    return output
