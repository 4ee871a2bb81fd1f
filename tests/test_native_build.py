"""jaxsusp.native.build: the kernel's library built once per key into the cache, written atomically, its
failures passed on (and ``engine="auto"`` falling back to the XLA engine), and its worker threads."""

from __future__ import annotations

import numpy as np
import pytest

import jaxsusp as js
from jaxsusp import native
from native_cases import CAR, DT, NEEDS_KERNEL, PASSIVE, roads
from errors import raises_naming

pytestmark = NEEDS_KERNEL


def test_threads_setting_is_checked(monkeypatch):
    monkeypatch.setenv("JAXSUSP_NUM_THREADS", "zero")
    with pytest.raises(ValueError, match="JAXSUSP_NUM_THREADS"):
        native.cpu_threads()


@pytest.mark.slow
def test_without_a_compiler_auto_falls_back_with_a_warning(monkeypatch, tmp_path):
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    native.available.cache_clear()
    try:
        ok, why = native.available()
        assert not ok and "no C++ compiler" in why
        q = roads(2, 0.3)
        with pytest.warns(RuntimeWarning, match="no-such-compiler"):
            auto = js.simulate_metrics(CAR, PASSIVE, q, DT)
        ref = js.simulate_metrics(CAR, PASSIVE, q, DT, engine="xla")
        for k in ref:
            np.testing.assert_array_equal(np.asarray(auto[k]), np.asarray(ref[k]), err_msg=k)
        with raises_naming(ValueError, "engine", "no-such-compiler"):
            js.simulate_metrics(CAR, PASSIVE, q, DT, engine="native")
    finally:
        monkeypatch.undo()
        native.available.cache_clear()
        assert native.available()[0]


def test_build_is_cached_atomic_and_reports_failures(tmp_path, monkeypatch):
    """The build logic with a stand-in compiler (a script that writes its -o file): cached by key,
    written through a temporary file, and a failing compiler's message passed on."""
    import os
    import stat

    monkeypatch.setenv("JAXSUSP_CACHE_DIR", str(tmp_path / "cache"))
    fake = tmp_path / "fakecxx"
    fake.write_text('#!/bin/sh\n[ "$1" = --version ] && { echo fake 1.0; exit 0; }\n'
                    'while [ $# -gt 0 ]; do [ "$1" = -o ] && echo built > "$2"; shift; done\n')
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    path = native.build_library(str(fake))
    assert path.startswith(str(tmp_path / "cache")) and path.endswith(".so") and open(path).read() == "built\n"
    mtime = os.path.getmtime(path)
    assert native.build_library(str(fake)) == path and os.path.getmtime(path) == mtime     # cached: not rebuilt
    # no temporary file left (the build's lock file stays: a lock, not a library)
    assert sorted(os.listdir(tmp_path / "cache")) == sorted([os.path.basename(path), "build.lock"])
    broken = tmp_path / "brokencxx"
    broken.write_text('#!/bin/sh\n[ "$1" = --version ] && { echo broken 2.0; exit 0; }\necho "no such flag" >&2; exit 1\n')
    broken.chmod(broken.stat().st_mode | stat.S_IEXEC)
    with pytest.raises(RuntimeError, match="no such flag"):
        native.build_library(str(broken))
    assert sorted(os.listdir(tmp_path / "cache")) == sorted([os.path.basename(path), "build.lock"])
