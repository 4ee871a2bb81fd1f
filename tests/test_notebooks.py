"""The analysis notebooks run from top to bottom without a cell error."""

import math
import os
import re

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

HERE = os.path.dirname(__file__)
NOTEBOOKS = os.path.join(HERE, "..", "notebooks")


def _run(name, timeout=600):
    path = os.path.join(NOTEBOOKS, name)
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                     resources={"metadata": {"path": NOTEBOOKS}})
    client.execute()   # raises CellExecutionError on the first failing cell
    return nb


# the kernels inherit the environment: the notebooks' size knobs (JAXSUSP_NB_*) are set smaller than
# their defaults, so that the suite stays inside its time budget; the code paths are the same

@pytest.mark.slow
def test_reproduce_notebook_runs(monkeypatch):
    monkeypatch.setenv("JAXSUSP_NB_DURATION", "3")
    nb = _run("01_reproduce_article.ipynb")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {}) for o in outputs)


@pytest.mark.slow
def test_sweep_notebook_runs():
    nb = _run("02_monte_carlo_sweeps.ipynb")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {}) for o in outputs)


@pytest.mark.slow
def test_tuning_notebook_runs(monkeypatch):
    monkeypatch.setenv("JAXSUSP_NB_STEPS", "5")
    monkeypatch.setenv("JAXSUSP_NB_DURATION", "3")
    monkeypatch.setenv("JAXSUSP_NB_BATCH", "4")
    monkeypatch.setenv("JAXSUSP_NB_VAL", "4")       # as many as a batch: one compiled loss for both
    nb = _run("03_gradient_tuning.ipynb", timeout=900)
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert any(o.get("output_type") == "display_data" and "image/png" in o.get("data", {}) for o in outputs)
    # the robust-tuning section: three controllers on two plants, each with a finite loss
    robust = next(c for c in nb.cells if c.cell_type == "code" and "variants=" in c.source)
    text = "".join(o.get("text", "") for o in robust.outputs if o.get("output_type") == "stream")
    line = next(ln for ln in text.splitlines() if ln.startswith("mean loss over the plants:"))
    losses = [float(v) for v in re.findall(r": ([-0-9.e+]+|nan|inf)[,}]", line)]
    assert len(losses) == 3 and all(math.isfinite(v) and v > 0 for v in losses), line


@pytest.mark.slow
def test_your_own_controller_notebook_runs(monkeypatch):
    root = os.path.abspath(os.path.join(HERE, ".."))
    # the notebook's jaxsusp commands run this checkout's package, as its kernel does
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    for knob, value in dict(ROADS="4", GRAD_ROADS="4", DURATION="1.5", WARMUP="0.5", TUNE_STEPS="2", TUNE_ROADS="2",
                            SWEEP_ROADS="2", RECIPE_DURATION="1.0", RECIPE_WARMUP="0.25").items():
        monkeypatch.setenv(f"JAXSUSP_NB_{knob}", value)
    nb = _run("04_your_own_controller.ipynb")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert sum(o.get("output_type") == "display_data" and "image/png" in o.get("data", {}) for o in outputs) >= 3
    text = lambda cell: "".join(o.get("text", "") for o in cell.outputs if o.get("output_type") == "stream")  # noqa: E731
    tables = lambda cell: [o["data"]["text/markdown"] for o in cell.outputs  # noqa: E731
                           if o.get("output_type") == "display_data" and "text/markdown" in o.get("data", {})]
    cell = {key: next(c for c in nb.cells if c.cell_type == "code" and key in c.source)
            for key in ("CONTROLLERS = ", "value_and_grad", "load_tuned", "load_summary")}
    # the comparison: a user's controller runs on the XLA engine; every mean is a finite number
    assert "hybrid-hook  engine = 'xla'" in text(cell["CONTROLLERS = "])
    for key in ("CONTROLLERS = ", "value_and_grad", "load_tuned", "load_summary"):
        numbers = [float(v) for t in tables(cell[key]) for line in t.splitlines()[2:]
                   for v in re.findall(r"\| *([-+0-9.e]+|nan|inf) *(?=\|)", line)]
        assert numbers and all(math.isfinite(v) for v in numbers), (key, tables(cell[key]))
    # the gradient: eight finite derivatives, not all zero, one of them matching its central difference
    grad, fd = map(float, re.search(r"gradient ([-+0-9.e]+), central difference ([-+0-9.e]+)",
                                    text(cell["value_and_grad"])).groups())
    assert math.isfinite(grad) and grad != 0.0 and abs(grad - fd) <= 1e-4 * abs(grad), (grad, fd)
