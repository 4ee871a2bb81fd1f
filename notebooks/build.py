"""Builds the stored notebooks: each source ``notebooks/NN_*.py`` executed into ``NN_*.ipynb`` with its outputs.

The sources are Python files in jupytext's percent format (``# %%`` starts a code cell, ``# %% [markdown]`` a
text cell); the ``.ipynb`` files are generated from them and stored executed, so that their figures show
wherever notebooks are browsed. Each stored notebook records the SHA-256 of the source it was executed from.

    python3 notebooks/build.py              # execute every source, store each notebook with its outputs
    python3 notebooks/build.py 03 04        # only the notebooks whose names start with these prefixes
    python3 notebooks/build.py --check      # CI: every stored notebook is current and every source still runs

``--check`` fails when a stored notebook is missing, was executed from another version of its source, has a
cell that was not executed or that raised; it then executes every source afresh and fails if a cell raises or a
cell that stored a figure no longer draws one. Nothing tracked is written by ``--check``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import tempfile

import jupytext
import nbclient
import nbformat

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
TIMEOUT = 900   # seconds a cell may run


def sources(prefixes=()) -> list[str]:
    """The notebook sources ``NN_*.py`` in this folder, in order, those starting with one of ``prefixes``."""
    names = sorted(n for n in os.listdir(HERE) if n[:2].isdigit() and n.endswith(".py"))
    return [os.path.join(HERE, n) for n in names if not prefixes or n.startswith(tuple(prefixes))]


def source_digest(path: str) -> str:
    """The SHA-256 of a source file's bytes."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def stored_path(source: str) -> str:
    """The stored notebook of a source: the same name with ``.ipynb``."""
    return source[:-3] + ".ipynb"


def execute(source: str):
    """Executes a source from top to bottom in a fresh kernel (working directory: this folder).

    Returns:
      the executed ``nbformat`` notebook, with its outputs and the source's digest in its metadata.

    Raises:
      nbclient.exceptions.CellExecutionError: a cell raised.
    """
    nb = jupytext.read(source, fmt="py:percent")
    nb.metadata = {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"},
                   "language_info": {"name": "python"},
                   "jaxsusp": {"source_sha256": source_digest(source)}}
    nbclient.NotebookClient(nb, timeout=TIMEOUT, kernel_name="python3",
                            resources={"metadata": {"path": HERE}}).execute()
    return nb


def write_atomic(nb, path: str) -> None:
    """Writes a notebook to ``path`` through a temporary file in the same folder."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".tmp-", suffix=".ipynb")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            nbformat.write(nb, f)
        os.chmod(tmp, 0o644)        # mkstemp's 0600 is for secrets, not a notebook
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _draws(cell) -> bool:
    return any("image/png" in o.get("data", {}) for o in cell.get("outputs", []))


def stored_problems(source: str) -> list[str]:
    """What makes a source's stored notebook not current: missing, stale, or with a cell unexecuted or raising."""
    path = stored_path(source)
    name = os.path.basename(path)
    if not os.path.exists(path):
        return [f"{name} is missing"]
    nb = nbformat.read(path, as_version=4)
    problems = []
    if nb.metadata.get("jaxsusp", {}).get("source_sha256") != source_digest(source):
        problems.append(f"{name} was not executed from the current {os.path.basename(source)}")
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        if cell.get("execution_count") is None:
            problems.append(f"{name}: code cell {i} was not executed")
        if any(o.get("output_type") == "error" for o in cell.get("outputs", [])):
            problems.append(f"{name}: code cell {i} raised")
    return problems


def check(paths) -> list[str]:
    """The problems of ``--check``: stored notebooks not current, and sources that no longer run as stored."""
    problems = [p for s in paths for p in stored_problems(s)]
    for source in paths:
        name = os.path.basename(source)
        try:
            fresh = execute(source)
        except nbclient.exceptions.CellExecutionError as e:
            problems.append(f"{name} raised: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
            continue
        if os.path.exists(stored_path(source)):
            stored = nbformat.read(stored_path(source), as_version=4)
            if len(stored.cells) == len(fresh.cells):
                lost = [i for i, (a, b) in enumerate(zip(stored.cells, fresh.cells)) if _draws(a) and not _draws(b)]
                problems += [f"{name}: cell {i} no longer draws its figure" for i in lost]
        print(f"ran {name}", file=sys.stderr)
    return problems


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Execute the notebook sources and store the notebooks.")
    parser.add_argument("prefixes", nargs="*", metavar="NN", help="only the notebooks starting with these")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; fail unless every stored notebook is current and every source runs")
    args = parser.parse_args(argv)
    # the kernels inherit this environment: they import this checkout's package, and so do the notebooks'
    # `jaxsusp` commands
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, os.environ.get("PYTHONPATH")) if p)
    paths = sources(args.prefixes)
    if not paths:
        parser.error(f"no notebook source starts with {' or '.join(args.prefixes)}")
    if args.check:
        problems = check(paths)
        for p in problems:
            print(p, file=sys.stderr)
        return 1 if problems else 0
    for source in paths:
        write_atomic(execute(source), stored_path(source))
        print(f"wrote {os.path.basename(stored_path(source))}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
