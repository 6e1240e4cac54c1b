"""The layer rule of docs/architecture.md, read from the source (imports inside functions too).

- ``fusionlab`` (the core) imports none of the packages above it;
- ``baselines`` and ``deep`` import the core only (not each other, not ``evaluation``);
- ``evaluation`` imports the core and the methods, never the command line;
- ``fusionlab_cli`` is the only package that knows every layer;
- no two modules import each other, directly or around a cycle;
- every document a module cites is in the repository.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("fusionlab", "baselines", "deep", "evaluation", "fusionlab_cli")
#: package -> the packages it may import (besides itself)
ALLOWED = {
    "fusionlab": set(),
    "baselines": {"fusionlab"},
    "deep": {"fusionlab"},
    "evaluation": {"fusionlab", "baselines", "deep"},
    "fusionlab_cli": {"fusionlab", "baselines", "deep", "evaluation"},
}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = f
    return mods


def _imports(name: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Project modules ``name`` imports anywhere in its source (``from x import y`` counts
    ``x`` and, when it is a module, ``x.y``)."""
    out: set[str] = set()
    is_pkg = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                here = name.split(".") if is_pkg else name.split(".")[:-1]
                here = here[:len(here) - (node.level - 1)]
                base = ".".join(here + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        for t in targets:
            # the deepest project module this import names
            while t and t not in mods:
                t = t.rpartition(".")[0]
            if t and t != name:
                out.add(t)
    return out


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    mods = _modules()
    out = {}
    for m, f in mods.items():
        targets = _imports(m, f, mods)
        if f.name == "__init__.py":  # a package re-exporting its own modules is no dependency
            targets = {t for t in targets if not t.startswith(m + ".")}
        out[m] = targets
    return out


def test_the_import_scan_sees_function_level_imports(graph: dict[str, set[str]]) -> None:
    # evaluation.harness imports baselines.calibration only inside a function: the scan must
    # see it
    assert "baselines.calibration" in graph["evaluation.harness"]


def test_the_harness_fits_every_method_through_one_protocol(graph: dict[str, set[str]]) -> None:
    # Fuser.fit_with: the deep methods get their weights from deep.provider through their own
    # fit_with, so the harness imports nothing of deep
    assert not {m for m in graph["evaluation.harness"] if m.split(".")[0] == "deep"}
    assert "fusionlab.types" in graph["baselines.single"]


def test_each_package_imports_only_the_layers_below(graph: dict[str, set[str]]) -> None:
    bad = []
    for mod, targets in graph.items():
        pkg = mod.split(".")[0]
        for t in targets:
            other = t.split(".")[0]
            if other != pkg and other not in ALLOWED[pkg]:
                bad.append(f"{mod} -> {t}")
    assert not bad, "layer rule broken (docs/architecture.md):\n" + "\n".join(sorted(bad))


def test_no_import_cycles(graph: dict[str, set[str]]) -> None:
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_every_document_a_module_cites_is_in_the_repository() -> None:
    """A user of the package has the repository, not the documents it was first planned in:
    each document a module cites (``docs/<name>.md``, or an upper-case ``NAME.md`` such as the
    README) must be a file here. Lower-case names such as ``report.md`` are outputs the code
    writes, not citations."""
    cited = re.compile(r"\b(docs/[\w./-]+\.md|[A-Z][A-Z0-9_]*\.md)\b")
    bad = []
    for f in _modules().values():
        for name in set(cited.findall(f.read_text(encoding="utf-8"))):
            if not ((ROOT / name).is_file() or (ROOT / "docs" / name).is_file()):
                bad.append(f"{f.relative_to(ROOT)}: {name}")
    assert not bad, "cite files of this repository (docs/, README.md):\n" + "\n".join(bad)
