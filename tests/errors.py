"""Assertions on errors that check behaviour, not wording: the exception's type and the names a
user relies on to find what to fix (a parameter, a key, a file:line, the offending value)."""

import contextlib

import pytest


@contextlib.contextmanager
def raises_naming(exc_type, *names):
    """Expect the block to raise ``exc_type`` (a type or a tuple of types, as ``pytest.raises``)
    whose message names each of ``names``: every one must occur in ``str(error)`` as a plain
    substring (not a regular expression, so ``"controller[0].run"`` or ``"s.toml:15"`` need no
    escaping). The rest of the message is free to change. Yields the ``pytest.ExceptionInfo``
    (filled in once the block has raised), so a test can check more where it must::

        with raises_naming(ValueError, "x0", "nan") as e:
            js.simulate(car, controller, q, dt, x0=bad)
        assert "\\n" not in str(e.value)
    """
    with pytest.raises(exc_type) as info:
        yield info
    message = str(info.value)
    missing = [name for name in names if name not in message]
    if missing:
        pytest.fail(f"{info.typename} does not name {', '.join(map(repr, missing))}: {message!r}", pytrace=False)
