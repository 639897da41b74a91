"""MkDocs hook: links from a page into the repository's ``examples/`` folder.

The pages under ``docs/`` link the example figures as ``../examples/...`` (with one more
``../`` per sub-folder), which is right on GitHub; in the site the figures are mirrored to
``examples/`` inside the docs (``scripts/gen_ref_pages.py``), one level up less.
"""

from __future__ import annotations

import re

_LINK = re.compile(r"\]\(((?:\.\./)+)examples/")


def on_page_markdown(markdown: str, page, config, files) -> str:
    depth = page.file.src_uri.count("/")

    def fix(match: re.Match) -> str:
        ups = match.group(1)
        if ups.count("../") == depth + 1:
            return "](" + "../" * depth + "examples/"
        return match.group(0)

    return _LINK.sub(fix, markdown)
