"""The import graph points one way (design card): native imports nothing of microservo but the errors,
controllers and fmus import neither cosim nor analysis,
cosim never imports analysis, nothing imports the CLI, no module uses the old top-level names, and the
top-level imports have no cycle."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("native", "fmus", "controllers", "cosim", "analysis", "testing")
OLD_NAMES = PACKAGES[1:5]  # the import names before everything moved under ``microservo``


def modules():
    """(dotted name, path) of every module of the package."""
    out = [("microservo", ROOT / "__init__.py"), ("microservo.errors", ROOT / "errors.py"),
           ("microservo.__main__", ROOT / "__main__.py")]
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append(("microservo." + ".".join(parts), path))
    return out


def imports(path: Path, top_level_only: bool = False):
    """Every module name an import statement in ``path`` names (anywhere in the file, or only at the top)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module
            for a in node.names:
                yield f"{node.module}.{a.name}"


def layer(name: str) -> str | None:
    parts = name.split(".")
    if parts[0] != "microservo" or len(parts) < 2:
        return None
    if parts[1] == "analysis" and len(parts) > 2 and parts[2] == "cli":
        return "cli"
    return parts[1] if parts[1] in PACKAGES else None


#: Which layers each layer may import (besides itself and microservo.errors / the root package).
ALLOWED = {
    "native": set(),
    "fmus": {"native"},
    "controllers": {"fmus"},  # the axis names only (fmus.axes)
    "cosim": {"native", "fmus", "controllers"},
    "analysis": {"native", "fmus", "controllers", "cosim"},
    "cli": {"native", "fmus", "controllers", "cosim", "analysis"},
    "testing": {"native", "fmus", "controllers", "cosim", "analysis"},  # the pytest API, on top of analysis.check
}


def test_imports_point_down_and_nothing_imports_the_cli():
    bad = []
    for name, path in modules():
        src = layer(name)
        for target in imports(path):
            dst = layer(target)
            if dst is None or dst == src:
                continue
            if src is None and name == "microservo.__main__" and dst == "cli":
                continue
            if src is None or dst not in ALLOWED[src]:
                bad.append(f"{name} ({src}) imports {target} ({dst})")
    assert not bad, "\n".join(bad)


def test_controllers_may_use_only_the_axis_names_of_fmus():
    used = {t for name, path in modules() if layer(name) == "controllers"
            for t in imports(path) if layer(t) == "fmus"}
    assert used <= {"microservo.fmus.axes", "microservo.fmus.axes.AXES", "microservo.fmus.axes.AXIS_INDEX"}, used


def test_no_module_uses_the_old_top_level_names():
    files = [p for _, p in modules()] + sorted((ROOT / "tests").glob("*.py")) + sorted((ROOT / "bench").glob("*.py"))
    bad = [f"{p.relative_to(ROOT)}: {t}" for p in files for t in imports(p) if t.split(".")[0] in OLD_NAMES]
    assert not bad, "\n".join(bad)


def test_top_level_imports_have_no_cycle():
    names = {n for n, _ in modules()}
    graph = {}
    for name, path in modules():
        deps = set()
        for t in imports(path, top_level_only=True):
            while t and t not in names:
                t = t.rpartition(".")[0]
            if t and t != name:
                deps.add(t)
        graph[name] = deps
    state, stack, cycles = {}, [], []

    def visit(n):
        state[n] = 1
        stack.append(n)
        for m in graph.get(n, ()):
            # importing a package runs its __init__: a parent package is not a cycle
            if n.startswith(m + "."):
                continue
            if state.get(m) == 1:
                cycles.append(stack[stack.index(m):] + [m])
            elif m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in graph:
        if n not in state:
            visit(n)
    assert not cycles, cycles


def test_the_layering_test_sees_a_violation(tmp_path):
    bad = tmp_path / "law.py"
    bad.write_text("def f():\n    from microservo.analysis.design import figures\n")
    assert layer("microservo.controllers.law") == "controllers"
    assert [layer(t) for t in imports(bad)] == ["analysis", "analysis"]
    assert "analysis" not in ALLOWED["controllers"]
