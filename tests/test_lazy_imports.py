"""Start-up stays light, and numba caches its kernels in a user cache folder.

Each check runs in a fresh interpreter (a subprocess): the test process has imported everything
already. No wall-clock assertions: what is imported is the measure.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import lt3d
from lt3d.runtime import numba_cache_dir

#: What no command may import before it runs (help included).
HEAVY = ("torch", "scipy", "scipy.optimize", "numba", "prefect", "duckdb", "cv2", "matplotlib",
         "distributed")

PACKAGE = Path(lt3d.__file__).resolve().parent


def _run(code: str, env: dict[str, str] | None = None) -> str:
    res = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                         text=True, timeout=300, env=env, check=False)
    assert res.returncode == 0, res.stdout + res.stderr
    return res.stdout


_HELP_SCRIPT = """
    import json, sys
    import lt3d.cli
    import typer.main
    from typer.testing import CliRunner

    heavy = {heavy!r}
    loaded = {{"import lt3d.cli": [m for m in heavy if m in sys.modules]}}
    app = lt3d.cli.app
    group = typer.main.get_command(app)

    def paths(cmd, prefix):
        yield prefix
        for name, sub in sorted(getattr(cmd, "commands", {{}}).items()):
            yield from paths(sub, [*prefix, name])

    runner = CliRunner()
    for path in paths(group, []):
        res = runner.invoke(app, [*path, "--help"])
        assert res.exit_code == 0, (path, res.output)
        loaded[" ".join(["lt3d", *path, "--help"])] = [m for m in heavy if m in sys.modules]
    print(json.dumps(loaded))
"""


def test_cli_and_every_help_import_nothing_heavy() -> None:
    loaded = json.loads(_run(_HELP_SCRIPT.format(heavy=HEAVY)))
    assert "lt3d evaluate --help" in loaded and "lt3d detections import --help" in loaded
    assert len(loaded) > 20  # every command was walked
    assert {k: v for k, v in loaded.items() if v} == {}


def test_python_m_lt3d_help_imports_nothing_heavy() -> None:
    """The entry point itself (``python -m lt3d --help``, as the ``lt3d`` script runs it)."""
    out = _run(f"""
        import json, runpy, sys
        sys.argv = ["lt3d", "--help"]
        try:
            runpy.run_module("lt3d", run_name="__main__", alter_sys=True)
        except SystemExit as exc:
            assert exc.code in (0, None), exc.code
        print("\\n" + json.dumps([m for m in {HEAVY!r} if m in sys.modules]))
    """)
    assert "evaluate" in out  # the help was printed
    assert json.loads(out.strip().splitlines()[-1]) == []


@pytest.mark.parametrize("package", ["lt3d.detections", "lt3d.detectors", "lt3d.geometry",
                                     "lt3d.fusion"])
def test_package_faces_are_lazy(package: str) -> None:
    """Importing a package loads none of its kernels; its re-exported names still resolve."""
    out = _run(f"""
        import importlib, json, sys
        pkg = importlib.import_module({package!r})
        before = [m for m in ("numba", "scipy", "duckdb", "cv2") if m in sys.modules]
        missing = [n for n in pkg.__all__ if getattr(pkg, n, None) is None]
        exec("from {package} import " + ", ".join(pkg.__all__))
        print(json.dumps({{"before": before, "missing": missing,
                          "dir": sorted(set(pkg.__all__) - set(dir(pkg)))}}))
    """)
    assert json.loads(out) == {"before": [], "missing": [], "dir": []}


def _clean_env(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_CACHE_DIR", "LT3D_CACHE_DIR", "XDG_CACHE_HOME")}
    env["HOME"] = str(home)
    return env


def _package_cache_files() -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in PACKAGE.rglob("__pycache__/*.nb[ic]")}


@pytest.mark.parametrize("where", ["xdg", "home", "lt3d"])
def test_numba_cache_goes_to_the_user_cache_folder(tmp_path: Path, where: str) -> None:
    home = tmp_path / "home"
    env = _clean_env(home)
    if where == "xdg":
        env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
        expected = tmp_path / "xdg" / "lt3d" / "numba"
    elif where == "lt3d":
        env["LT3D_CACHE_DIR"] = str(tmp_path / "lt3d-cache")
        env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
        expected = tmp_path / "lt3d-cache" / "numba"
    else:
        expected = home / ".cache" / "lt3d" / "numba"
    before = _package_cache_files()
    out = _run("""
        import os
        import numpy as np
        from lt3d.metrics.arith import norm2_array  # its import compiles norm2 (cache=True)
        norm2_array(np.array([3.0]), np.array([4.0]))
        import numba.core.config
        print(os.environ["NUMBA_CACHE_DIR"] + "\\n" + numba.core.config.CACHE_DIR)
    """, env)
    assert out.split() == [str(expected)] * 2
    written = sorted(p.name for p in expected.rglob("*.nb[ic]"))
    assert any(n.startswith("arith.norm2-") for n in written), written
    assert any(n.startswith("arith._norm2_array-") for n in written), written
    assert _package_cache_files() == before  # nothing new or rewritten next to the package


def test_numba_cache_dir_already_set_wins(tmp_path: Path) -> None:
    env = _clean_env(tmp_path / "home")
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    env["LT3D_CACHE_DIR"] = str(tmp_path / "lt3d-cache")
    out = _run("import os, lt3d; print(os.environ['NUMBA_CACHE_DIR'])", env)
    assert out.strip() == str(tmp_path / "mine")


def test_numba_cache_dir_order() -> None:
    assert numba_cache_dir({"LT3D_CACHE_DIR": "/c", "XDG_CACHE_HOME": "/x"}) == Path("/c/numba")
    assert numba_cache_dir({"LT3D_CACHE_DIR": "", "XDG_CACHE_HOME": "/x"}) == Path(
        "/x/lt3d/numba")
    assert numba_cache_dir({}) == Path.home() / ".cache" / "lt3d" / "numba"
