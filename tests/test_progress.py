"""jaxsusp._progress on tqdm: a terminal gets tqdm's bar, a log the plain line (its other checks, the
plain line's every ~10 % and the rate without the work done before, are in tests/test_cli.py)."""

from __future__ import annotations

import io

from jaxsusp._progress import NOTEBOOK, Progress


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_a_terminal_gets_tqdms_bar_with_the_work_done_before():
    tty = _Tty()
    with Progress(8, "sweep s", unit="vehicle-s", stream=tty) as p:
        p.skip(7)
        p.update(1, diverged=0)
    out = tty.getvalue()
    final = out.rstrip("\n").split("\r")[-1]
    assert out.endswith("\n") and final.startswith("sweep s: 100%|")
    assert "8/8 [" in final and "vehicle-s/s" in final and "7 done before, diverged=0" in final


def test_a_log_gets_plain_lines_and_a_script_no_widget():
    assert not NOTEBOOK                       # no Jupyter kernel here: tqdm.auto is the terminal bar
    log = io.StringIO()
    with Progress(4, "cases", unit="case", stream=log) as p:
        p.skip(2)
        p.update(2, loss=0.25)
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and lines[-1].startswith("cases: 100% |")
    assert "4/4 case [" in lines[-1] and ", 2 done before]" in lines[-1] and lines[-1].endswith(" loss=0.25")
