"""The package as a user installs it: a wheel built from this tree, installed into a fresh virtual environment
(``--no-deps``, on top of this environment's packages), imports every subpackage and runs every entry point's
``--help`` from outside the repository, by its script name and as ``python -m``."""

from __future__ import annotations

import os
import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["saft_warp", "saft_warp.kernels", "saft_warp.assets", "saft_warp.render", "saft_warp.envs", "saft_warp.vlm",
            "saft_warp.saft", "saft_warp.rl", "saft_warp.eval", "saft_warp.tiny", "saft_warp.experiments"]
ENTRY_POINTS = {"saft-train": "saft_warp.train", "saft-render": "saft_warp.render", "saft-eval": "saft_warp.eval",
                "saft-experiments": "saft_warp.experiments", "saft-tiny": "saft_warp.tiny"}


def run(cmd: list[str], cwd: Path, env: dict) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, f"{' '.join(cmd)}:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}"
    return done


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict]:
    """(python of a fresh venv holding the wheel, the environment to run it in)."""
    root = tmp_path_factory.mktemp("packaging")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", str(ROOT),
         "-w", str(root / "dist")], root, env)
    wheels = list((root / "dist").glob("saft_warp-*.whl"))
    assert len(wheels) == 1, wheels
    venv.EnvBuilder(system_site_packages=True, with_pip=False).create(root / "venv")
    python = root / "venv" / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", str(python), "install", "--quiet", "--no-deps", "--no-index",
         str(wheels[0])], root, env)
    return python, env


def test_every_subpackage_imports_and_every_python_m_form_answers_help(installed, tmp_path):
    """Every subpackage comes from the wheel (not this tree), the shipped weights came along, and ``python -m
    MODULE --help`` of each entry point runs as the interpreter runs it (runpy, as __main__), in one process."""
    python, env = installed
    code = ("import contextlib, importlib, io, runpy, sys; from pathlib import Path\n"
            f"for name in {PACKAGES!r}:\n"
            "    module = importlib.import_module(name)\n"
            "    assert Path(module.__file__).resolve().is_relative_to(Path(sys.prefix).resolve()), module.__file__\n"
            "import saft_warp.vlm.tiny as tiny; assert tiny.weights_available(), tiny.default_weights_file()\n"
            f"for module in {sorted(set(ENTRY_POINTS.values()))!r}:\n"
            "    sys.argv = [module, '--help']\n"
            "    out = io.StringIO()\n"
            "    with contextlib.redirect_stdout(out):\n"
            "        try:\n"
            "            runpy.run_module(module, run_name='__main__', alter_sys=True)\n"
            "        except SystemExit as stop:\n"
            "            assert stop.code == 0, (module, stop.code)\n"
            "    assert out.getvalue().startswith('usage: python -m ' + module), (module, out.getvalue()[:200])\n"
            "print('ok')")
    assert run([str(python), "-c", code], tmp_path, env).stdout.strip() == "ok"


@pytest.mark.parametrize("script", sorted(ENTRY_POINTS))
def test_every_entry_point_answers_help(installed, tmp_path, script):
    python, env = installed
    text = run([str(python.parent / script), "--help"], tmp_path, env).stdout
    assert text.startswith("usage: python -m " + ENTRY_POINTS[script]) and "--help" in text
