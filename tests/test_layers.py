"""The package's layers import downward only, Flose modules are imported at module top, and there is no cycle.

Layers, bottom to top (a module may import from its own layer and the ones below): see docs/architecture.md.
"""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
LAYERS = ["conventions errors types", "geometry", "io", "samples viz", "features flow registration",
          "config model checkpoint", "training inference synth", "eval", "cli demo __init__ __main__"]
RANK = {name: i for i, row in enumerate(LAYERS) for name in row.split()}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    if parts[-1] == "__init__" and len(parts) > 2:
        parts = parts[:-1]
    return ".".join(parts)


def _layer(mod: str) -> int:
    parts = mod.split(".")
    return RANK[parts[1] if len(parts) > 1 else "__init__"]


def _flose_imports(path: Path, me: str | None = None):
    """(lineno, imported module, is_top_level) for every import of a flose module in ``path`` (module ``me``)."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    me = me or _module_name(path)
    pkg = me.split(".") if path.name == "__init__.py" else me.split(".")[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)]
                mod = ".".join(base + ([mod] if mod else []))
            if mod == "flose" or mod.startswith("flose."):
                yield node.lineno, mod, id(node) in top
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("flose"):
                    yield node.lineno, a.name, id(node) in top


def _all_modules():
    return sorted(SRC.joinpath("flose").rglob("*.py"))


def test_every_module_has_a_layer():
    for path in _all_modules():
        _layer(_module_name(path))  # KeyError names a package missing from LAYERS


def test_imports_point_down_and_are_top_level():
    bad = []
    for path in _all_modules():
        me = _module_name(path)
        for line, mod, top in _flose_imports(path):
            if not top:
                bad.append(f"{path.relative_to(SRC)}:{line}: function-local import of {mod}")
            elif mod != "flose" and _layer(mod) > _layer(me):
                bad.append(f"{path.relative_to(SRC)}:{line}: {me} (layer {_layer(me)}) imports {mod} (layer {_layer(mod)})")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    graph: dict[str, set[str]] = {}
    names = {_module_name(p) for p in _all_modules()}
    for path in _all_modules():
        me = _module_name(path)
        deps = set()
        for _, mod, _ in _flose_imports(path):
            while mod not in names and "." in mod:  # `from flose.x import name`: the module is flose.x
                mod = mod.rsplit(".", 1)[0]
            if mod in names and mod != me:
                deps.add(mod)
        graph[me] = deps
    # a package's __init__ re-exports its submodules; a submodule importing a sibling goes through the package
    # only by its full name, so package -> submodule edges are the only ones allowed to point "into" a package
    index, low, stack, on, cycles, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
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
                cycles.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    assert not cycles, f"import cycles: {cycles}"


def test_the_check_catches_a_violation(tmp_path):
    """Negative control: an upward import and a local import are both reported by the walker."""
    p = tmp_path / "probe.py"
    p.write_text("from flose.inference.estimator import PoseEstimator\n\ndef f():\n    from flose.io.files import read_json\n")
    found = list(_flose_imports(p, "flose.geometry.probe"))
    assert (1, "flose.inference.estimator", True) in found and (4, "flose.io.files", False) in found
    assert _layer("flose.inference.estimator") > _layer("flose.geometry.probe")


def test_the_lazy_public_names_match_all_and_the_stub():
    """flose/__init__.py loads its public names on first use; __all__, the loader's table and the type stub
    (__init__.pyi) name the same objects, and every one of them loads."""
    import flose

    stub = ast.parse(SRC.joinpath("flose", "__init__.pyi").read_text())
    stubbed = {a.asname for n in stub.body if isinstance(n, ast.ImportFrom) for a in n.names}
    assert set(flose.__all__) == set(flose._EXPORTS) | {"__version__"} == stubbed | {"__version__"}
    for name in flose.__all__:
        assert getattr(flose, name) is not None
