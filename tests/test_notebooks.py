"""The stored notebooks are current, executed, short and on the public API.

Executing them is CI's job (``python3 notebooks/build.py --check`` in ``.ci/run``): each needs a kernel and
a minute of compiling, which this suite does not spend. Here: every source has its stored notebook, executed
from the current source, with no error and with its figures; prose within ~800 words; no private name of
jaxsusp used.
"""

import importlib.util
import os
import re

import pytest

nbformat = pytest.importorskip("nbformat")
pytest.importorskip("jupytext")

HERE = os.path.dirname(__file__)
NOTEBOOKS = os.path.join(HERE, "..", "notebooks")
_spec = importlib.util.spec_from_file_location("notebook_build", os.path.join(NOTEBOOKS, "build.py"))
build = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(build)

SOURCES = build.sources()
MAX_WORDS = 800


def _code(nb) -> str:
    return "\n".join(c.source for c in nb.cells if c.cell_type == "code")


def test_there_are_notebooks():
    assert len(SOURCES) >= 4


@pytest.mark.parametrize("source", SOURCES, ids=os.path.basename)
def test_the_stored_notebook_is_executed_from_the_current_source(source):
    assert build.stored_problems(source) == []
    nb = nbformat.read(build.stored_path(source), as_version=4)
    # the stored cells are the source's cells
    fresh = build.jupytext.read(source, fmt="py:percent")
    assert [(c.cell_type, c.source) for c in nb.cells] == [(c.cell_type, c.source) for c in fresh.cells]
    # and it shows figures
    assert any("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code" for o in c.outputs)


@pytest.mark.parametrize("source", SOURCES, ids=os.path.basename)
def test_prose_is_short_and_the_code_uses_the_public_api(source):
    nb = build.jupytext.read(source, fmt="py:percent")
    words = sum(len(c.source.split()) for c in nb.cells if c.cell_type == "markdown")
    assert words <= MAX_WORDS, words
    code = _code(nb)
    private = re.findall(r"\b(?:js|jaxsusp)(?:\.[A-Za-z]\w*)*\._\w+|from jaxsusp[\w.]*\._\w+|import jaxsusp[\w.]*\._\w+"
                         r"|from jaxsusp[\w.]* import [^\n]*\b_\w+", code)
    assert private == []


def test_the_check_finds_a_stale_notebook(tmp_path, monkeypatch):
    source = tmp_path / "01_example.py"
    source.write_text("# %% [markdown]\n# A title\n\n# %%\nx = 1\n")
    monkeypatch.setattr(build, "HERE", str(tmp_path))
    assert build.stored_problems(str(source))           # missing
    nb = build.jupytext.read(str(source), fmt="py:percent")
    nb.metadata["jaxsusp"] = {"source_sha256": build.source_digest(str(source))}
    nb.cells[1].execution_count = 1
    build.write_atomic(nb, build.stored_path(str(source)))
    assert build.stored_problems(str(source)) == []
    source.write_text("# %% [markdown]\n# A title\n\n# %%\nx = 2\n")
    assert build.stored_problems(str(source))           # the source changed since
