"""The package's layout, read from the source with ``ast`` (nothing is imported):

* the package stands on four floors and imports run one way, down, ``runs`` → ``ours`` → ``paper``
  → ``base``: the ground floor ``base`` imports nothing of the package outside itself, the paper's
  wing only ``base`` and itself, ours nothing of ``runs`` nor the package root, and the root at
  module level only ``base``;
* no module reaches into another's private names (``from x import _y``, ``module._y``);
* the package's import graph, counting imports inside functions as well, has no cycle;
* every module a wing's table of contents lists exists.

Every ``import`` and ``from ... import`` statement counts, wherever it stands (module level, in a
function, in a ``try``); relative imports are resolved against the importing module's package, and a
name imported from the package root is followed to the module that defines it (the root's lazy
``_EXPORTS``). Imports by ``importlib`` with computed names are invisible to this reading.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE_DIR = Path(__file__).resolve().parent.parent / "chaos_naf"
ROOT = "chaos_naf"
#: The floors, lowest first: a module of one imports its own floor and those below it.
FLOORS = ("base", "paper", "ours", "runs")
WINGS = FLOORS


def _module_name(path: Path) -> str:
    parts = (ROOT, *path.relative_to(PACKAGE_DIR).with_suffix("").parts)
    return ".".join(parts[:-1]) if parts[-1] == "__init__" else ".".join(parts)


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


MODULES = {_module_name(p): p for p in sorted(PACKAGE_DIR.rglob("*.py"))}
PACKAGES = {_module_name(p) for p in PACKAGE_DIR.rglob("__init__.py")}
TREES = {name: ast.parse(path.read_text(encoding="utf-8"), filename=str(path)) for name, path in MODULES.items()}


def _root_exports() -> dict:
    """The package root's ``_EXPORTS``: public name → the module that defines it."""
    for node in TREES[ROOT].body:
        targets = [node.target] if isinstance(node, ast.AnnAssign) else getattr(node, "targets", [])
        if any(isinstance(t, ast.Name) and t.id == "_EXPORTS" for t in targets):
            return {name: f"{ROOT}.{module}" for name, module in ast.literal_eval(node.value).items()}
    raise AssertionError("chaos_naf/__init__.py has no _EXPORTS")


EXPORTS = _root_exports()


class Import:
    """One imported thing: ``module`` (absolute), and ``name`` when it is ``from module import name``."""

    def __init__(self, importer: str, module: str, name: str | None, line: int):
        self.importer, self.module, self.name, self.line = importer, module, name, line

    def targets(self) -> set[str]:
        """The package modules this import executes or reads from (empty for other packages)."""
        if not (self.module == ROOT or self.module.startswith(ROOT + ".")):
            return set()
        found = {self.module} if self.module in MODULES else set()
        if self.name is not None:
            submodule = f"{self.module}.{self.name}"
            if submodule in MODULES:
                found.add(submodule)
            if self.module == ROOT and self.name in EXPORTS:
                found.add(EXPORTS[self.name])
        return found

    def __repr__(self) -> str:
        what = self.module if self.name is None else f"{self.module}:{self.name}"
        return f"{MODULES[self.importer].relative_to(PACKAGE_DIR.parent)}:{self.line} imports {what}"


def _resolve(importer: str, level: int, module: str | None) -> str:
    """The absolute module of ``from <level dots><module> import ...`` written in ``importer``."""
    if level == 0:
        return module
    package = importer if importer in PACKAGES else importer.rsplit(".", 1)[0]
    parts = package.split(".")
    if level - 1 >= len(parts):
        raise AssertionError(f"{importer}: a relative import beyond the top-level package")
    base = parts[: len(parts) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def imports_of(name: str) -> list[Import]:
    found = []
    for node in ast.walk(TREES[name]):
        if isinstance(node, ast.Import):
            found += [Import(name, alias.name, None, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(name, node.level, node.module)
            found += [Import(name, module, alias.name, node.lineno) for alias in node.names]
    return found


IMPORTS = {name: imports_of(name) for name in MODULES}


def _wing(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in WINGS else None


def _graph() -> dict[str, set[str]]:
    return {name: set().union(*(i.targets() for i in imports), set()) - {name} for name, imports in IMPORTS.items()}


# ------------------------------------------------------------------------------- the reading itself
def test_the_reading_sees_the_packages_imports():
    """Guards against a vacuous pass: known imports of every kind are found and resolved."""
    graph = _graph()
    assert {"chaos_naf.paper", "chaos_naf.ours", "chaos_naf.runs", "chaos_naf.paper.algorithm",
            "chaos_naf.ours.bias_removal", "chaos_naf.runs.cache"} <= set(MODULES)
    assert "chaos_naf.paper.evaluation" in graph["chaos_naf.paper.algorithm"]           # from .evaluation import
    assert "chaos_naf.paper.algorithm" in graph["chaos_naf.ours.methods"]               # from ..paper import algorithm
    assert "chaos_naf.ours.methods" in graph["chaos_naf.runs.cache"]                    # from ..ours.methods import
    assert "chaos_naf.base.version" in graph["chaos_naf.paper.controller"]              # in a function: from ..base.version
    assert "chaos_naf.base.validation" in graph["chaos_naf.paper.config"]               # from ..base.validation import
    assert "chaos_naf.base.version" in graph[ROOT]                                      # the root: from .base.version
    assert _resolve("chaos_naf.paper", 1, "algorithm") == "chaos_naf.paper.algorithm"   # in a package's __init__
    assert _resolve("chaos_naf.paper.controller", 2, None) == ROOT
    assert Import("chaos_naf.ours.methods", ROOT, "cached_train", 1).targets() == {ROOT, "chaos_naf.runs.cache"}


# ------------------------------------------------------------------------------- (a) one direction
def _imports_beyond(floor: str, allowed: set) -> list[str]:
    """The imports of ``floor``'s modules whose targets lie outside the floors ``allowed`` (the
    package root is none of them)."""
    return [f"{i} ({target})" for name, imports in IMPORTS.items() if _wing(name) == floor
            for i in imports for target in i.targets() if _wing(target) not in allowed]


def test_the_ground_floor_imports_nothing_of_the_package():
    bad = _imports_beyond("base", {"base"})
    assert not bad, "chaos_naf.base may import nothing of the package outside itself:\n" + "\n".join(bad)


def test_the_papers_wing_imports_only_the_ground_floor_and_itself():
    bad = _imports_beyond("paper", {"base", "paper"})
    assert not bad, "chaos_naf.paper may import only chaos_naf.base and itself:\n" + "\n".join(bad)


def test_our_wing_imports_nothing_of_the_runs():
    bad = _imports_beyond("ours", {"base", "paper", "ours"})
    assert not bad, "chaos_naf.ours may import only chaos_naf.base, chaos_naf.paper and itself:\n" + "\n".join(bad)


def test_no_floor_imports_one_above_it():
    bad = [f"{i} ({target})" for name, imports in IMPORTS.items() if _wing(name) is not None
           for i in imports for target in i.targets()
           if _wing(target) is not None and FLOORS.index(_wing(target)) > FLOORS.index(_wing(name))]
    assert not bad, "imports that run up a floor:\n" + "\n".join(bad)


def test_the_root_imports_only_the_ground_floor_at_module_level():
    """The root's statements outside its functions import no floor but ``base`` (the names of its
    lazy ``_EXPORTS`` are imported by ``importlib`` on first use, which this reading does not see;
    the imports inside its functions run when they are called)."""
    module_level = []

    def visit(node):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
            return
        module_level.append(node)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(TREES[ROOT])
    lines = {node.lineno for node in module_level if isinstance(node, (ast.Import, ast.ImportFrom))}
    bad = [f"{i} ({target})" for i in IMPORTS[ROOT] if i.line in lines
           for target in i.targets() if _wing(target) != "base"]
    assert not bad, "the package root may import only chaos_naf.base at module level:\n" + "\n".join(bad)
    assert any(_wing(target) == "base" for i in IMPORTS[ROOT] if i.line in lines for target in i.targets())


# ------------------------------------------------------------------------------- (b) privacy
def test_no_module_imports_a_private_name_of_another():
    def private(i: Import) -> bool:
        names = i.module.split(".") + ([] if i.name is None else [i.name])
        return bool(i.targets()) and any(_is_private(part) for part in names)

    bad = [repr(i) for imports in IMPORTS.values() for i in imports if private(i)]
    assert not bad, "private names imported from another module:\n" + "\n".join(bad)


def _module_aliases(name: str) -> dict[str, str]:
    """Local names that stand for package modules in ``name``: ``import chaos_naf.x as m``,
    ``from . import algorithm``, ``import chaos_naf`` (the dotted path is followed below)."""
    aliases = {}
    for node in ast.walk(TREES[name]):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == ROOT or alias.name.startswith(ROOT + "."):
                    if alias.asname:
                        aliases[alias.asname] = alias.name
                    else:
                        aliases[alias.name.split(".")[0]] = alias.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            module = _resolve(name, node.level, node.module)
            for alias in node.names:
                if f"{module}.{alias.name}" in MODULES:
                    aliases[alias.asname or alias.name] = f"{module}.{alias.name}"
    return aliases


def _dotted(node) -> list[str] | None:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        return [node.id, *reversed(parts)]
    return None


def test_no_module_reads_a_private_attribute_of_another_module():
    bad = []
    for name in MODULES:
        aliases = _module_aliases(name)
        for node in ast.walk(TREES[name]):
            if not (isinstance(node, ast.Attribute) and _is_private(node.attr)):
                continue
            path = _dotted(node.value)
            if not path or path[0] not in aliases:
                continue
            module = ".".join([aliases[path[0]], *path[1:]])
            if module in MODULES and module != name:
                bad.append(f"{MODULES[name].relative_to(PACKAGE_DIR.parent)}:{node.lineno} reads "
                           f"{module}.{node.attr}")
    assert not bad, "private attributes of other modules:\n" + "\n".join(bad)


# ------------------------------------------------------------------------------- (c) no cycle
def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of ``graph`` as a path [a, b, ..., a], or None (depth-first search, white/grey/black)."""
    colour, stack = {node: 0 for node in graph}, []

    def visit(node):
        colour[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if colour.get(nxt, 2) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if colour.get(nxt) == 0:
                found = visit(nxt)
                if found:
                    return found
        stack.pop()
        colour[node] = 2
        return None

    for node in sorted(graph):
        if colour[node] == 0:
            found = visit(node)
            if found:
                return found
    return None


def test_find_cycle_finds_cycles():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "d"}, "b": set(), "d": {"d2"}, "d2": {"d"}}) == ["d", "d2", "d"]


def test_the_import_graph_has_no_cycle():
    cycle = find_cycle(_graph())
    assert cycle is None, "import cycle (top-level and function-level imports): " + " -> ".join(cycle)


# ------------------------------------------------------------------------------- tables of contents
@pytest.mark.parametrize("wing", WINGS)
def test_every_module_a_wing_lists_exists(wing):
    docstring = ast.get_docstring(TREES[f"{ROOT}.{wing}"]) or ""
    listed = re.findall(r"^``(\w+)``\s", docstring, flags=re.MULTILINE)
    assert listed, f"chaos_naf/{wing}/__init__.py lists no modules"
    missing = [name for name in listed if f"{ROOT}.{wing}.{name}" not in MODULES]
    assert not missing, f"chaos_naf/{wing}/__init__.py lists modules that do not exist: {missing}"


def test_every_name_the_root_exports_is_defined_where_it_says():
    missing = []
    for name, module in EXPORTS.items():
        assert module in MODULES, f"_EXPORTS[{name!r}]: no module {module}"
        defined = set()
        for node in TREES[module].body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                defined.add(node.name)
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                for target in ([node.target] if isinstance(node, ast.AnnAssign) else node.targets):
                    defined |= {n.id for n in ast.walk(target) if isinstance(n, ast.Name)}
            elif isinstance(node, ast.ImportFrom):
                defined |= {alias.asname or alias.name for alias in node.names}
        if name not in defined:
            missing.append(f"{name} ({module})")
    assert not missing, f"the root exports names its modules do not define: {missing}"
