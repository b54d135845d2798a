"""Fill the generated blocks of the README and the documentation pages, so what they show is what the code and
the commands wrote, on GitHub as on the built site.

Two kinds of block:

- ``<!-- include: PATH -->`` ... ``<!-- end include -->``: the text of PATH (relative to the repository's root),
  a file a command wrote (``agents/models/headline.md`` by ``python -m agents.report``,
  ``docs/figures/robustness/robustness.md`` by ``python -m agents.robustness``, ...), its title line dropped and its
  headings one level deeper (:func:`agents.report.include_text`);
- ``<!-- generate: NAME -->`` ... ``<!-- end generate -->``: a table generated from the code by
  ``docs/_scripts/gen_env.py`` (:data:`gen_env.GENERATORS`).

``python docs/_scripts/blocks.py`` rewrites the blocks in place (``make docs`` runs it); ``--check`` only says
which files are stale and exits 1 if any is. The mkdocs hook (``docs/_scripts/hooks.py``) fills the same blocks
in memory at build time, so the site is never stale even where the sources are.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(ROOT))

from gen_env import GENERATORS  # noqa: E402

from agents.report import fill_includes  # noqa: E402

GENERATE = re.compile(r"(<!-- generate: (?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- end generate -->)", re.S)


def fill_generated(text: str) -> str:
    """Every ``<!-- generate: NAME -->`` block of ``text`` with :data:`GENERATORS` ``[NAME]``'s markdown.

    :raises KeyError: an unknown NAME.
    """

    def render(m: re.Match) -> str:
        name = m.group("name")
        if name not in GENERATORS:
            raise KeyError(f"<!-- generate: {name} -->: no such generator; known: {sorted(GENERATORS)}")
        return m.group(1) + GENERATORS[name]().rstrip("\n") + "\n" + m.group(4)

    return GENERATE.sub(render, text)


def fill(text: str) -> str:
    """``text`` with every include and generate block filled."""
    return fill_generated(fill_includes(text, ROOT))


def sources() -> list[Path]:
    """The files with blocks: README.md and every page under docs/ (not the included files themselves)."""
    pages = sorted(p for p in (ROOT / "docs").rglob("*.md") if "_scripts" not in p.parts)
    return [
        ROOT / "README.md",
        *[p for p in pages if "<!-- include:" in p.read_text() or "<!-- generate:" in p.read_text()],
    ]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python docs/_scripts/blocks.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--check", action="store_true", help="only report stale files (exit 1 if any)")
    args = p.parse_args(argv)
    stale = []
    for path in sources():
        text = path.read_text()
        filled = fill(text)
        if filled != text:
            stale.append(path)
            if not args.check:
                path.write_text(filled)
    for path in stale:
        print(("stale: " if args.check else "filled: ") + str(path.relative_to(ROOT)))
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    raise SystemExit(main())
