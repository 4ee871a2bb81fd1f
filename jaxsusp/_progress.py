"""Progress bars and a stage printer.

An interactive display gets tqdm's bar (:mod:`tqdm.auto`): redrawn in place on a terminal, a widget in a
Jupyter notebook. Any other stream (a CI log, a file) gets a plain line every ~10 % and at the end,
since a bar redrawn with ``\\r`` turns a log into one unreadable line.
"""

from __future__ import annotations

import functools
import sys
import time

from tqdm.std import tqdm as std_tqdm

__all__ = ["Progress", "stages", "auto_tqdm", "in_notebook"]

#: the plain line: tqdm's fields, the rate and the work done before in the project's wording
LINE_FORMAT = ("{desc}: {percentage:3.0f}% |{bar:{bar_width}a}| {n}/{total}{unit_text} "
               "[{elapsed}<{remaining}, {rate_text}{before}]{post}")


@functools.cache
def auto_tqdm():
    """tqdm.auto's bar class: a notebook widget in a Jupyter kernel with ipywidgets, else the terminal's.

    Imported on first use: in a kernel without ipywidgets the import warns, which a run that shows no
    bar should not.
    """
    from tqdm.auto import tqdm

    return tqdm


def in_notebook() -> bool:
    """Whether :func:`auto_tqdm` renders as a notebook widget here."""
    return any(c.__module__ == "tqdm.notebook" for c in auto_tqdm().__mro__)


class Progress:
    """``with Progress(total, "rollouts", unit="case") as p: ... p.update(1, loss=0.3)``.

    A log gets ``rollouts:  42% |##########   | 42/100 case [00:03<00:04, 12.3 case/s] loss=0.3``
    (the unit after the count too, so the count says what it counts); a terminal or a notebook gets
    tqdm's bar with the same numbers. Work done before (a resumed run) is counted with :meth:`skip`:
    it fills the bar, but the rate and the ETA measure only the work done now (shown as
    ``, 40 done before``). A stage before the first unit (compiling) is shown with :meth:`status`.

    Args:
      total: units of work in all, including those done before.
      desc: the bar's label.
      unit: what a unit is (``"case"``, ``"vehicle-s"``); empty: ``it``.
      stream: where the bar goes (default ``sys.stderr``; a notebook shows a widget instead).
      disable: show nothing (the counts and :meth:`line` still work).
      width: characters of the plain line's bar.
    """

    def __init__(self, total: int, desc: str = "", unit: str = "", stream=None,
                 disable: bool = False, width: int = 24):
        self.total, self.desc, self.unit, self.width = max(int(total), 0), desc, unit, width
        self.stream = sys.stderr if stream is None else stream
        self.disable, self.n, self.skipped, self.postfix, self.note = disable, 0, 0, {}, ""
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._decile, self._printed, self._closed = -1, -1, False
        self.start = time.perf_counter()
        self._bar = None
        if not disable and (self.tty or (stream is None and in_notebook())):
            # smoothing=0: the rate is the average since the start over the work done now (n - initial)
            self._bar = auto_tqdm()(total=self.total, desc=desc or None, unit=unit or "it", file=self.stream,
                                  smoothing=0, mininterval=0.1, dynamic_ncols=True, leave=True)

    def __enter__(self):
        self.start = time.perf_counter()
        self._draw(force=True)
        return self

    def __exit__(self, *exc):
        self.close()

    def update(self, n: int = 1, **postfix) -> None:
        """Advance by ``n`` units; keyword arguments are shown after the bar (``loss=0.12``)."""
        self.n += n
        self.postfix.update(postfix)
        self.note = ""
        if self._bar is not None:
            self._bar.set_postfix_str(self._postfix_text(", "), refresh=False)
            self._bar.update(n)
        self._draw()

    def skip(self, n: int = 1) -> None:
        """Advance by ``n`` units done before (a resumed run): left out of the rate and the ETA."""
        self.n += n
        self.skipped += n
        self.note = ""
        if self._bar is not None:
            self._bar.initial += n                  # tqdm's rate counts from `initial` on
            self._bar.set_postfix_str(self._postfix_text(", "), refresh=False)
            self._bar.update(n)
        self._draw()

    def status(self, text: str) -> None:
        """Show ``text`` after the bar until the next :meth:`update` or :meth:`skip`: what runs before
        the next unit (``"compiling the loss ..."``); a log gets a line of it at once.

        Args:
          text: the stage, one line.
        """
        self.note = text
        if self._bar is not None:
            self._bar.set_postfix_str(self._postfix_text(", "), refresh=True)
        self._draw(force=True)

    def _postfix_text(self, sep: str) -> str:
        """The work done before, the postfix values and the status, for tqdm's bar (``sep`` between them)."""
        parts = [f"{self.skipped} done before"] if self.skipped else []
        parts += [f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.postfix.items()]
        return sep.join(parts + ([self.note] if self.note else []))

    def line(self) -> str:
        """The plain line of the bar as it stands (what a log gets)."""
        elapsed = time.perf_counter() - self.start
        rate = (self.n - self.skipped) / elapsed if elapsed > 0 else 0.0
        post = "".join(f" {k}={v:.4g}" if isinstance(v, float) else f" {k}={v}" for k, v in self.postfix.items())
        post += f" {self.note}" if self.note else ""
        return std_tqdm.format_meter(
            self.n, self.total, elapsed, prefix=self.desc, rate=rate, initial=self.skipped,
            bar_format=LINE_FORMAT if self.desc else LINE_FORMAT.replace("{desc}: ", ""),
            bar_width=self.width, unit_text=f" {self.unit}" if self.unit else "",
            rate_text=f"{rate:.3g} {self.unit or 'it'}/s", post=post,
            before=f", {self.skipped} done before" if self.skipped else "")

    def _draw(self, force: bool = False, final: bool = False) -> None:
        if self.disable or self._bar is not None:       # tqdm draws its own bar
            return
        decile = int(10 * self.n / self.total) if self.total else 0
        if force or decile > self._decile or (final and self.n != self._printed):
            print(self.line(), file=self.stream, flush=True)
            self._printed = self.n
        self._decile = max(self._decile, decile)

    def close(self) -> None:
        """Draw the final state (once)."""
        if not self._closed:
            self._closed = True
            if self._bar is not None:
                self._bar.close()
            self._draw(final=True)


class stages:
    """Announce the steps of a multi-stage job: ``[2/5] rolling out PSMC ... 3.1 s``.

    ``with stages(["road", "rollout"]) as st: st.next(); ...; st.next(); ...`` (or iterate:
    ``for name in stages(names): ...``). A stage's time is printed when it ends.
    """

    def __init__(self, names, stream=None, disable: bool = False):
        self.names, self.disable, self.i, self._t0 = list(names), disable, 0, None
        self.stream = sys.stderr if stream is None else stream

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        self._finish("" if exc_type is None else " failed")

    def _finish(self, note: str = "") -> None:
        if self._t0 is not None and not self.disable:
            print(f" {time.perf_counter() - self._t0:.1f} s{note}", file=self.stream, flush=True)
        self._t0 = None

    def next(self, name: str | None = None) -> str:
        """End the current stage (print its time) and start the next one; returns its name."""
        self._finish()
        name = name if name is not None else self.names[min(self.i, len(self.names) - 1)]
        self.i += 1
        if not self.disable:
            print(f"[{self.i}/{max(len(self.names), self.i)}] {name} ...", end="",
                  file=self.stream, flush=True)
        self._t0 = time.perf_counter()
        return name

    def __iter__(self):
        with self:
            for _ in self.names:
                yield self.next()
