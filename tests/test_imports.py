"""The house's import rules (../shared/ARCHITECTURE.md), checked on the package's source.

Every module of the installed package (found through ``fpeval.__path__`` and the mapped
``fpeval.converters`` / ``fpeval.metrics``) is parsed, not imported: module-level imports must
form no cycle, and no import anywhere (functions included) may go in a forbidden direction.
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path

import pytest

import fpeval

LEAVES = ("fpeval.dataset", "fpeval.errors", "fpeval.atomic", "fpeval.quaternion", "fpeval.filetype", "fpeval.jsonio",
          "fpeval.cache", "fpeval.protocol_data", "fpeval.torchpickle", "fpeval.det3d_boxes", "fpeval.lsap",
          "fpeval.zipmember")


def _modules() -> dict[str, Path]:
    """Module name -> source file, for every module of fpeval (mapped folders included)."""
    roots = {"fpeval": Path(fpeval.__path__[0])}
    for sub in ("converters", "metrics"):
        spec = importlib.util.find_spec(f"fpeval.{sub}")
        roots[f"fpeval.{sub}"] = Path(list(spec.submodule_search_locations)[0])
    out: dict[str, Path] = {}
    for prefix, root in roots.items():
        for path in root.rglob("*.py"):
            rel = path.relative_to(root).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if prefix == "fpeval" and parts and parts[0] in ("converters", "metrics"):
                continue  # an installed tree: served by the mapped roots
            out[".".join([prefix, *parts])] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, bool]]:
    """``(imported module, at module level)`` for every import in the file."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    found: list[tuple[str, bool]] = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.If) and isinstance(child.test, ast.Name) and child.test.id == "TYPE_CHECKING":
                continue  # typing-only imports never run
            if isinstance(child, ast.Import):
                found.extend((alias.name, top) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    pkg = pkg[: len(pkg) - child.level + 1]
                    base = ".".join(pkg + ([base] if base else []))
                for alias in child.names:
                    sub = f"{base}.{alias.name}"
                    found.append((sub if sub in MODULES else base, top))
            visit(child, inner)

    visit(tree, True)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def test_the_walk_sees_the_whole_package():
    for expected in ("fpeval.api", "fpeval.protocols.waymo", "fpeval.metrics.iou", "fpeval.converters.waymo_objects",
                     "fpeval.model.network", "fpeval.cli"):
        assert expected in MODULES


def test_no_import_cycle_at_module_level():
    edges = {m: sorted({t for t, top in GRAPH[m] if top and t in MODULES and t != m}) for m in MODULES}
    state: dict[str, int] = {}
    stack: list[str] = []

    def dfs(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in edges[m]:
            if state.get(t) == 1:
                cycle = stack[stack.index(t):] + [t]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if t not in state:
                dfs(t)
        stack.pop()
        state[m] = 2

    for m in sorted(MODULES):
        if m not in state:
            dfs(m)


def _under(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


RULES = [
    # (importer package, forbidden target, why)
    ("fpeval.metrics", "fpeval.converters", "metrics never import converters"),
    ("fpeval.metrics", "fpeval.model", "metrics never import the model"),
    ("fpeval.metrics", "fpeval.engine", "metrics never import the engine"),
    ("fpeval.converters", "fpeval.metrics", "converters never import metrics"),
    ("fpeval.converters", "fpeval.model", "converters never import the model (shared code lives in leaves)"),
    ("fpeval.model", "fpeval.metrics", "the model never imports metrics"),
    ("fpeval.model", "fpeval.converters", "the model never imports converters"),
    ("fpeval.plots", "fpeval.converters", "plots draw results: they read no files"),
    ("fpeval.plots", "fpeval.model", "plots draw results, never run the model"),
    ("fpeval.plots", "fpeval.api", "plots sit below the API (the API calls them)"),
    ("fpeval.plots", "fpeval.cli", "plots never talk to the terminal"),
    ("fpeval.metrics", "fpeval.plots", "metrics know nothing of pictures"),
    ("fpeval.protocols", "fpeval.plots", "protocols know nothing of pictures"),
    ("fpeval.model", "fpeval.engine", "the model never imports the engine"),
    ("fpeval.engine", "fpeval.converters", "the engine runs what it is given: converters come in through the API"),
    ("fpeval.engine", "fpeval.metrics", "the engine never imports metrics"),
    ("fpeval.engine", "fpeval.protocols", "the engine never imports protocols"),
    ("fpeval.engine", "fpeval.api", "the engine sits below the API"),
    ("fpeval.engine", "fpeval.cli", "the engine sits below the CLI"),
    *[("fpeval.tracking", t, "trackers are leaf-level: fpeval.dataset and leaves only")
      for t in ("fpeval.metrics", "fpeval.converters", "fpeval.protocols", "fpeval.model", "fpeval.engine",
                "fpeval.api", "fpeval.cli", "fpeval.plots")],
]

#: Heavy optional packages: imported inside functions only, never at module level.
LAZY_ONLY = ("dask", "distributed")


def test_matplotlib_is_imported_only_inside_functions():
    """The fpeval[plot] extra is optional: no module imports matplotlib at module level."""
    bad = [m for m, imports in GRAPH.items() for target, top in imports if top and target.split(".")[0] == "matplotlib"]
    assert not bad, bad
    assert any(target.split(".")[0] == "matplotlib" for target, _ in GRAPH["fpeval.plots.canvas"])


def test_no_forbidden_direction():
    bad = []
    for m, imports in GRAPH.items():
        for target, _top in imports:
            for src, dst, why in RULES:
                if _under(m, src) and _under(target, dst):
                    bad.append(f"{m} imports {target}: {why}")
            if not _under(m, "fpeval.cli") and target.split(".")[0] in ("typer", "rich", "click"):
                bad.append(f"{m} imports {target}: only fpeval.cli talks to the terminal")
            if _top and target.split(".")[0] in LAZY_ONLY:
                bad.append(f"{m} imports {target} at module level: optional extras are imported inside functions")
            if m in LEAVES and _under(target, "fpeval") and target not in (*LEAVES, "fpeval"):
                bad.append(f"{m} imports {target}: leaves import only numpy and other leaves")
    assert not bad, "\n".join(bad)
