"""The package's import structure, read from its source with ``ast``: no import cycle among its
modules, no import deferred into a function without a listed reason, no private name taken
from another module."""
import ast
import importlib.util
from collections import defaultdict
from pathlib import Path

PACKAGE = "warp_metaboly"

_CLI = ("the command line: `warp-metaboly --help` and a mistyped option load neither Warp, "
        "zarr nor matplotlib, so the commands import what they run inside their functions")
_KERNEL = "owned by the kernel work (batch, solver, reference, jaxstep are left as they are)"

#: importer -> (imported modules, or "*" for any, and why they are imported in a function)
DEFERRED = {
    "cli": ("*", _CLI),
    "cli_common": ("*", _CLI),
    "cli_bench": ("*", _CLI),
    "cli_check": ("*", _CLI),
    "cli_fit": ("*", _CLI),
    "cli_plot": ("*", _CLI),
    "cli_sweep": ("*", _CLI),
    "batch": (("activation",), _KERNEL),
    "solver": (("batch",), _KERNEL),
    "reference": (("batch",), _KERNEL),
    "jaxstep": (("reference",), _KERNEL),
}

#: (importer, imported module, private name): why it is taken across modules. Keep it empty.
PRIVATE = {}


def _sources() -> dict[str, Path]:
    """module name relative to the package ("" for the package itself) -> source file."""
    out = {}
    for pkg in (PACKAGE, f"{PACKAGE}.kernels"):
        folder = Path(importlib.util.find_spec(pkg).origin).parent
        prefix = pkg[len(PACKAGE) + 1:]
        for p in sorted(folder.glob("*.py")):
            name = prefix if p.stem == "__init__" else ".".join(filter(None, (prefix, p.stem)))
            out[name] = p
    return out


def _is_type_checking(node) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(name: str, path: Path, modules) -> list[tuple[str, str | None, bool, int]]:
    """(imported module, name taken from it or None, in a function?, line) of every import of
    a package module by module ``name``; imports under ``if TYPE_CHECKING:`` do not run."""
    is_pkg = path.stem == "__init__"
    here = name.split(".") if name else []
    base_parts = here if is_pkg else here[:-1]
    found = []

    def resolve(node):
        if isinstance(node, ast.Import):
            return [(a.name[len(PACKAGE) + 1:], None) for a in node.names
                    if a.name.startswith(PACKAGE + ".") and a.name[len(PACKAGE) + 1:] in modules]
        if node.level:
            parts = base_parts[:len(base_parts) - (node.level - 1)]
            target = ".".join(parts + (node.module.split(".") if node.module else []))
        elif node.module == PACKAGE or (node.module or "").startswith(PACKAGE + "."):
            target = node.module[len(PACKAGE) + 1:]
        else:
            return []
        out = []
        for a in node.names:
            sub = ".".join(filter(None, (target, a.name)))
            if sub in modules:
                out.append((sub, None))             # from .kernels import assemble
            elif target in modules:
                out.append((target, a.name))
        return out

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            if _is_type_checking(child):
                continue
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                      ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                found.extend((t, n, inner, child.lineno) for t, n in resolve(child) if t != name)
            visit(child, inner)

    visit(ast.parse(path.read_text(encoding="utf-8")), False)
    return found


def _graph():
    modules = _sources()
    return modules, {m: _imports(m, p, modules) for m, p in modules.items()}


def _label(m: str) -> str:
    return m or PACKAGE


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(map(_label, comp)))

    for v in sorted(edges):
        if v not in index:
            strong(v)
    return out


def _allowed(importer: str, imported: str) -> bool:
    targets, _ = DEFERRED.get(importer, ((), ""))
    return targets == "*" or imported in targets


def test_the_walk_sees_the_package():
    modules, imports = _graph()
    assert {"", "params", "simulate", "cli", "kernels.assemble"} <= set(modules)
    assert ("params", "Cell", False) in {(t, n, f) for t, n, f, _ in imports["simulate"]}


def test_no_import_cycle_among_the_modules():
    _, imports = _graph()
    edges = defaultdict(set)
    for m, found in imports.items():
        edges[m] |= {t for t, _, in_function, _ in found if not in_function}
    assert _cycles(edges) == []


def test_every_deferred_import_is_listed_with_its_reason_and_closes_no_cycle():
    """An import inside a function needs an entry in DEFERRED; and even a listed one must not
    be what keeps a cycle from showing: the graph with the deferred imports has none either."""
    _, imports = _graph()
    unlisted = sorted(f"{_label(m)}:{line} imports {t}" for m, found in imports.items()
                      for t, _, in_function, line in found
                      if in_function and not _allowed(m, t))
    assert unlisted == []
    edges = defaultdict(set)
    for m, found in imports.items():
        edges[m] |= {t for t, *_ in found}
    assert _cycles(edges) == []


def test_the_deferred_list_names_only_what_exists():
    _, imports = _graph()
    for importer, (targets, reason) in DEFERRED.items():
        assert reason
        used = {t for t, _, in_function, _ in imports[importer] if in_function}
        assert used, f"{importer} defers no import any more: drop its entry"
        if targets != "*":
            assert set(targets) <= used, f"{importer}: {set(targets) - used} no longer deferred"


def test_no_private_name_is_imported_from_another_module():
    _, imports = _graph()
    private = sorted((_label(m), _label(t), n) for m, found in imports.items()
                     for t, n, _, _ in found
                     if n and n.startswith("_") and not n.startswith("__"))
    assert [p for p in private if p not in PRIVATE] == []
    assert set(PRIVATE) <= set(private), "a PRIVATE entry is no longer imported: drop it"
