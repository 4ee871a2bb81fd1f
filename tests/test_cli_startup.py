"""The command line's start-up: help without importing JAX, and the persistent compilation cache."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMANDS = ("simulate", "reproduce", "sweep", "plot", "tune", "poles")
HEAVY = ("jax", "jaxlib", "numpy", "pandas", "xarray")

# every help of the command line, then the heavy modules that were imported (printed as a list)
_HELPS = f"""
import contextlib, io, sys
import jaxsusp.cli as cli
for argv in [["--help"], ["--version"]] + [[name, "--help"] for name in {COMMANDS!r}]:
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(argv) == 0, argv
print(sorted(m for m in sys.modules if m.split(".")[0] in {HEAVY!r}))
"""


def _python(code: str, env=None, cwd=ROOT):
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, timeout=300,
                          env=env)


def test_the_parser_and_every_help_import_neither_jax_nor_numpy():
    # the package's own __init__ left out: what the command line imports itself
    bare = ("import sys, types; pkg = types.ModuleType('jaxsusp'); pkg.__path__ = ['jaxsusp']; "
            "pkg.__version__ = '0'; sys.modules['jaxsusp'] = pkg\n")
    r = _python(bare + _HELPS)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_jaxsusp_help_answers_without_importing_jax():
    probe = _python("import sys, jaxsusp; print('jax' in sys.modules)")
    assert probe.returncode == 0, probe.stderr
    if probe.stdout.strip() == "True":
        pytest.skip("jaxsusp/__init__.py imports JAX when the package is imported (the console script "
                    "imports the package before the command line)")
    r = _python(_HELPS)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_the_first_public_name_used_loads_what_it_needs():
    # a fresh process whose first use is the car: VehicleParams.validate(dt) has its step check
    r = _python("import jaxsusp as js; js.VehicleParams.paper().validate(1e-3); print(sorted(n for n in dir(js) "
                "if n in ('importlib', 'sys', 'types')))")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def _env(tmp_path, **changes):
    env = {k: v for k, v in os.environ.items() if k not in ("JAX_COMPILATION_CACHE_DIR", "JAXSUSP_NO_JIT_CACHE")}
    env.update(XDG_CACHE_HOME=str(tmp_path / "cache"), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **changes)
    return env


# what main does before a command runs, then one compiled program; prints the cache directory
_COMPILE = """
import jaxsusp.cli as cli
cli._setup_jax()
import jax
jax.jit(lambda x: 2.0 * x + 1.0)(1.0).block_until_ready()
print(jax.config.jax_compilation_cache_dir)
"""


@pytest.mark.slow
def test_a_command_keeps_its_compiled_programs_in_the_user_cache(tmp_path):
    r = _python(_COMPILE, env=_env(tmp_path))
    assert r.returncode == 0, r.stderr
    cache = tmp_path / "cache" / "jaxsusp" / "jit"
    assert r.stdout.strip() == str(cache) and any(cache.iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("changes", [dict(JAXSUSP_NO_JIT_CACHE="1"), dict(JAX_COMPILATION_CACHE_DIR="")])
def test_the_cache_is_off_with_jaxsusp_no_jit_cache_and_the_users_own_is_kept(tmp_path, changes):
    if "JAX_COMPILATION_CACHE_DIR" in changes:
        changes = dict(JAX_COMPILATION_CACHE_DIR=str(tmp_path / "own"))
    r = _python(_COMPILE, env=_env(tmp_path, **changes))
    assert r.returncode == 0, r.stderr
    assert not (tmp_path / "cache").exists()
    assert r.stdout.strip() == changes.get("JAX_COMPILATION_CACHE_DIR", "None")
