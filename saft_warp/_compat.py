"""Keep this repository's ``kernels/`` folder from shadowing an installed top-level ``kernels`` package.

The Warp kernels live in ``kernels/`` at the repository root and import as ``saft_warp.kernels`` (a
package-dir mapping). When the repository root itself is on ``sys.path`` (``python -m pytest`` or
``python -m saft_warp.train`` run from there), ``import kernels`` would find that folder instead of Hugging
Face's ``kernels`` package, which transformers (and so peft) imports when it is installed. Importing the
installed package once, with the repository root off ``sys.path``, settles ``sys.modules["kernels"]``.
"""

from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path


def prefer_installed_kernels() -> None:
    """Import the installed ``kernels`` package if the repository root would shadow it; else do nothing."""
    if "kernels" in sys.modules:
        return
    repo_root = Path(__file__).resolve().parents[1]
    if not (repo_root / "kernels" / "__init__.py").exists():
        return
    shadowing = [p for p in sys.path if Path(p or os.getcwd()).resolve() == repo_root]
    if not shadowing:
        return
    saved = list(sys.path)
    sys.path[:] = [p for p in sys.path if p not in shadowing]
    try:
        importlib.import_module("kernels")
    except ImportError:
        pass  # not installed: then transformers does not import it either
    finally:
        sys.path[:] = saved
