"""jaxsusp._progress on tqdm: a terminal gets tqdm's bar, a log the plain line (its other checks, the
plain line's every ~10 % and the rate without the work done before, are in tests/test_cli.py)."""

from __future__ import annotations

import io

from jaxsusp._progress import Progress, in_notebook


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
    assert not in_notebook()                  # no Jupyter kernel here: tqdm.auto is the terminal bar
    log = io.StringIO()
    with Progress(4, "cases", unit="case", stream=log) as p:
        p.skip(2)
        p.update(2, loss=0.25)
    lines = log.getvalue().splitlines()
    assert "\r" not in log.getvalue() and lines[-1].startswith("cases: 100% |")
    assert "4/4 case [" in lines[-1] and ", 2 done before]" in lines[-1] and lines[-1].endswith(" loss=0.25")


def test_a_notebook_gets_tqdm_autos_bar_on_the_default_stream(monkeypatch):
    """In a notebook (stderr there is no terminal) the default stream gets tqdm.auto's bar (a widget)."""
    from jaxsusp import _progress

    made = []

    class Widget:
        def __init__(self, **kw):
            made.append(self)
            self.kw, self.initial, self.n, self.closed = kw, 0, 0, False

        def set_postfix_str(self, text, refresh=True):
            self.postfix = text

        def update(self, n):
            self.n += n

        def close(self):
            self.closed = True

    monkeypatch.setattr(_progress, "in_notebook", lambda: True)
    monkeypatch.setattr(_progress, "auto_tqdm", lambda: Widget)
    monkeypatch.setattr("sys.stderr", io.StringIO())
    with Progress(5, "tune", unit="step") as p:
        p.skip(2)
        p.update(3, train=0.5)
    (bar,) = made
    assert bar.kw["total"] == 5 and bar.kw["unit"] == "step" and bar.kw["desc"] == "tune"
    assert bar.n == 5 and bar.initial == 2 and bar.closed and bar.postfix == "2 done before, train=0.5"
    assert _progress.sys.stderr.getvalue() == ""          # no plain line beside the widget


def test_a_status_before_the_first_unit_is_a_line_of_a_log_until_the_next_update():
    log = io.StringIO()
    with Progress(2, "tune", unit="step", stream=log) as p:
        p.status("compiling the loss ...")
        p.update(1, train=0.5)
    lines = log.getvalue().splitlines()
    assert lines[1].endswith(" compiling the loss ...") and "0/2 step" in lines[1]
    assert all("compiling" not in line for line in lines[2:]) and lines[-1].endswith(" train=0.5")
    tty = _Tty()
    with Progress(2, "tune", unit="step", stream=tty) as p:
        p.status("compiling the loss ...")
        shown = tty.getvalue().split("\r")[-1]
        p.update(2)
    assert "0/2" in shown and "compiling the loss ..." in shown and "compiling" not in tty.getvalue().split("\r")[-1]
