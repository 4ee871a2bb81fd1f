"""MkDocs hook: fit files included from outside docs/ into the page that includes them.

A region of a page between ``<!-- included: DIR -->`` and ``<!-- /included -->`` holds a file of the
repository folder DIR pulled in by ``pymdownx.snippets`` (``--8<-- "DIR/FILE.md"``). Its relative
links point at files next to it in DIR, which are not pages of the site, so they become plain text
naming the repository path (``bench_rollout.py`` -> ``DIR/bench_rollout.py``), images included.
Its headings move down one level, under the including page's own title.
"""

from __future__ import annotations

import re

from markdown import Extension
from markdown.preprocessors import Preprocessor

_START = re.compile(r"^\s*<!--\s*included:\s*(\S+)\s*-->\s*$")
_END = re.compile(r"^\s*<!--\s*/included\s*-->\s*$")
_LINK = re.compile(r"(!?)\[([^\]]*)\]\(([^)\s]+)\)")


def _relink(line: str, folder: str) -> str:
    def fix(m: re.Match) -> str:
        bang, text, target = m.groups()
        if re.match(r"^[a-z][a-z0-9+.-]*:|^#|^/", target):
            return m.group(0)                       # absolute URL, anchor or site path: keep
        path = f"{folder.rstrip('/')}/{target}"
        if bang:
            return f"(figure: `{path}`)"
        return text if path in text or target in text else f"{text} (`{path}`)"
    return _LINK.sub(fix, line)


class _Included(Preprocessor):
    def run(self, lines):
        out, folder = [], None
        for line in lines:
            start = _START.match(line)
            if start:
                folder = start.group(1)
                continue
            if _END.match(line):
                folder = None
                continue
            if folder is not None:
                line = _relink(line, folder)
                if line.startswith("#"):
                    line = "#" + line
            out.append(line)
        return out


class IncludedExtension(Extension):
    def extendMarkdown(self, md):
        # after pymdownx.snippets (priority 32), before the raw-HTML block stash (20)
        md.preprocessors.register(_Included(md), "jaxsusp_included", 25)


def on_config(config):
    config.markdown_extensions.append(IncludedExtension())
    return config
