"""The shape of the code, checked from its syntax trees: the layers of the data path import only downwards, no
module imports itself round a circle, imports sit at the top of files, files and functions stay readable, every
module says what it is for, and pyproject.toml packages every package."""

from __future__ import annotations

import ast
import tomllib
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Source folders and the package they import as (pyproject.toml's package-dir).
SOURCES = {"saft_warp": ROOT / "saft_warp", "saft_warp.kernels": ROOT / "kernels", "saft_warp.assets": ROOT / "assets"}
#: The data path, lowest first: a module may import its own layer and those below, never one above.
LAYERS = [
    ("base", ["saft_warp", "saft_warp._compat", "saft_warp.settings", "saft_warp.devices", "saft_warp.files",
              "saft_warp.epic", "saft_warp.distributed"]),
    ("kernels and assets", ["saft_warp.kernels", "saft_warp.assets"]),
    ("render", ["saft_warp.render"]),
    ("augment", ["saft_warp.augment"]),
    ("envs", ["saft_warp.envs"]),
    ("vlm", ["saft_warp.vlm"]),
    ("saft", ["saft_warp.saft"]),
    ("rl", ["saft_warp.rl"]),
    ("train", ["saft_warp.train"]),
    ("eval", ["saft_warp.eval"]),
    ("tiny and experiments", ["saft_warp.tiny", "saft_warp.experiments"]),
]
LONG_FILES_ALLOWED = {"kernels/raster.py"}  # the rasteriser's kernels
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80


def modules() -> dict[str, Path]:
    found = {}
    for package, folder in SOURCES.items():
        for path in folder.rglob("*.py"):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join([package, *parts])] = path
    return found


def layer_of(module: str) -> int:
    best, level = -1, None
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > best:
                best, level = len(prefix), index
    assert level is not None, f"{module} is in no layer: add it to LAYERS"
    return level


def imports(path: Path, known: set[str]) -> list[tuple[str, int, bool]]:
    """(module imported, line, inside a function) of every saft_warp import in the file."""
    tree = ast.parse(path.read_text())
    inner = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
             for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
    out = []
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            # "from saft_warp.render import Camera" imports saft_warp.render; "from saft_warp import augment" the
            # submodule augment.
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known else node.module
                     for a in node.names]
        out += [(n, node.lineno, id(node) in inner) for n in names if n.startswith("saft_warp")]
    return out


def is_entry_point(module: str) -> bool:
    return module.endswith(".__main__") or module == "saft_warp.train"


def test_no_lower_layer_imports_a_higher_one():
    known = set(modules())
    wrong = []
    for module, path in modules().items():
        if module.endswith(".__main__"):
            continue  # a command line sits on top of everything it drives
        for target, line, _ in imports(path, known):
            if target in known and layer_of(target) > layer_of(module):
                wrong.append(f"{path.relative_to(ROOT)}:{line} ({LAYERS[layer_of(module)][0]}) imports {target} "
                             f"({LAYERS[layer_of(target)][0]})")
    assert not wrong, "\n".join(wrong)


def test_no_import_circles():
    known = set(modules())
    graph = defaultdict(set)
    for module, path in modules().items():
        for target, _, _ in imports(path, known):
            if target in known and target != module:
                graph[module].add(target)
    # Tarjan's strongly connected components: a component of more than one module is a circle.
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(known):
        if v not in index:
            visit(v)
    assert not circles, circles


def test_imports_are_at_the_top_of_files():
    known = set(modules())
    inner = [f"{path.relative_to(ROOT)}:{line} imports {target}" for module, path in modules().items()
             for target, line, in_function in imports(path, known) if in_function]
    assert not inner, "\n".join(inner)


def test_files_and_functions_stay_short():
    long_files, long_functions = [], []
    for path in [*modules().values(), *(ROOT / "bench").glob("*.py")]:
        rel = str(path.relative_to(ROOT))
        text = path.read_text()
        if len(text.splitlines()) > MAX_FILE_LINES and rel not in LONG_FILES_ALLOWED:
            long_files.append(f"{rel}: {len(text.splitlines())} lines")
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            kernel = any("kernel" in ast.unparse(d) or "wp.func" in ast.unparse(d) for d in node.decorator_list)
            length = node.end_lineno - node.lineno + 1
            if length > MAX_FUNCTION_LINES and not kernel:
                long_functions.append(f"{rel}:{node.lineno} {node.name}: {length} lines")
    assert not long_files, long_files
    assert not long_functions, long_functions


@pytest.mark.parametrize("module", sorted(modules()))
def test_every_module_says_what_it_is_for(module):
    path = modules()[module]
    if not path.read_text().strip():
        pytest.fail(f"{path.relative_to(ROOT)} is empty")
    doc = ast.get_docstring(ast.parse(path.read_text()))
    assert doc and len(doc) > 20, f"{path.relative_to(ROOT)} has no module docstring"


def test_pyproject_packages_every_package():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = set(project["tool"]["setuptools"]["packages"])
    packages = {m for m, p in modules().items() if p.name == "__init__.py"}
    assert listed == packages, f"missing {sorted(packages - listed)}, stale {sorted(listed - packages)}"
    scripts = project["project"]["scripts"]
    assert set(scripts) == {"saft-train", "saft-render", "saft-eval", "saft-experiments", "saft-tiny"}
    for target in scripts.values():
        module, _, function = target.partition(":")
        assert module in modules() and function == "main", target
