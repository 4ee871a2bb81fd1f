"""A tiny progress bar and stage printer (no dependencies). On a terminal the bar is redrawn in
place with ``\\r``; elsewhere (a CI log) a plain line is printed every ~10 % and at the end."""

from __future__ import annotations

import sys
import time

__all__ = ["Progress", "stages"]


def _hms(seconds: float) -> str:
    if not seconds < float("inf"):  # nan or inf
        return "?"
    m, s = divmod(int(round(seconds)), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """``with Progress(total, "rollouts", unit="case") as p: ... p.update(1, loss=0.3)``.

    Shows ``rollouts:  42% |##########   | 42/100 case [00:03<00:04, 12.3 case/s] loss=0.3``
    (the unit after the count too, so the count says what it counts).
    Work done before (a resumed run) is counted with :meth:`skip`: it fills the bar, but the rate
    and the ETA measure only the work done now (shown as ``, 40 done before``).
    """

    def __init__(self, total: int, desc: str = "", unit: str = "", stream=None,
                 disable: bool = False, width: int = 24):
        self.total, self.desc, self.unit, self.width = max(int(total), 0), desc, unit, width
        self.stream = sys.stderr if stream is None else stream
        self.disable, self.n, self.skipped, self.postfix = disable, 0, 0, {}
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._decile, self._printed, self._closed = -1, -1, False
        self._drawn = self.start = time.perf_counter()

    def __enter__(self):
        self.start = time.perf_counter()
        self._draw(force=True)
        return self

    def __exit__(self, *exc):
        self.close()

    def update(self, n: int = 1, **postfix) -> None:
        """Advance by ``n``; keyword arguments are shown after the bar (``loss=0.12``)."""
        self.n += n
        self.postfix.update(postfix)
        self._draw()

    def skip(self, n: int = 1) -> None:
        """Advance by ``n`` units done before (a resumed run): left out of the rate and the ETA."""
        self.n += n
        self.skipped += n
        self._draw()

    def line(self) -> str:  # the text of the bar
        elapsed = time.perf_counter() - self.start
        rate = (self.n - self.skipped) / elapsed if elapsed > 0 else 0.0
        frac = min(self.n / self.total, 1.0) if self.total else 0.0
        eta = (self.total - self.n) / rate if rate > 0 else float("nan")
        bar = ("#" * int(frac * self.width)).ljust(self.width)
        post = "".join(f" {k}={v:.4g}" if isinstance(v, float) else f" {k}={v}"
                       for k, v in self.postfix.items())
        head = f"{self.desc}: " if self.desc else ""
        before = f", {self.skipped} done before" if self.skipped else ""
        unit = f" {self.unit}" if self.unit else ""
        return (f"{head}{frac * 100:3.0f}% |{bar}| {self.n}/{self.total}{unit} [{_hms(elapsed)}<"
                f"{_hms(eta)}, {rate:.3g} {self.unit or 'it'}/s{before}]{post}")

    def _draw(self, force: bool = False, final: bool = False) -> None:
        if self.disable:
            return
        if self.tty:  # redraw in place, at most every 0.1 s
            if force or final or time.perf_counter() - self._drawn > 0.1:
                self._drawn = time.perf_counter()
                self.stream.write("\r" + self.line() + "\x1b[K" + ("\n" if final else ""))
                self.stream.flush()
            return
        decile = int(10 * self.n / self.total) if self.total else 0
        if force or decile > self._decile or (final and self.n != self._printed):
            print(self.line(), file=self.stream, flush=True)
            self._printed = self.n
        self._decile = max(self._decile, decile)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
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
