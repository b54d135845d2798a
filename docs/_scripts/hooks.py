"""mkdocs hook: every page's include and generate blocks are filled at build time (``docs/_scripts/blocks.py``),
so the site shows the tables the commands wrote and the code generates, never a stale copy."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import blocks  # noqa: E402


def on_page_markdown(markdown: str, page, config, files) -> str:  # noqa: ANN001 (mkdocs' hook signature)
    return blocks.fill(markdown)
