"""The package's layout: no import cycles (function-level imports included), no huge modules,
and every design-note citation points at a section of docs/design.md."""

import ast
import re
from pathlib import Path

import isojax

PKG = Path(isojax.__file__).parent
DESIGN = PKG.parent / "docs" / "design.md"
MAX_LINES = 800


def _modules():
    return {p.stem: p for p in PKG.glob("*.py")}


def _imports(path: Path, names) -> set[str]:
    """isojax modules imported anywhere in ``path`` (any depth, relative or absolute)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            if node.level == 1 or mod.startswith("isojax"):
                base = mod.removeprefix("isojax").lstrip(".")
                if base:
                    out.add(base.split(".")[0])
                else:  # from . import a, b
                    out.update(a.name for a in node.names if a.name in names)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("isojax."):
                    out.add(a.name.split(".")[1])
    return out & set(names)


def _graph():
    mods = _modules()
    return {m: _imports(p, mods) - {m} for m, p in mods.items() if m != "__init__"}


def _cycle(graph):
    """One import cycle as a list of modules, or None."""
    state = {}

    def visit(m, stack):
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if d == "__init__":
                continue
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state:
                found = visit(d, stack)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m, [])
            if found:
                return found
    return None


def test_no_import_cycle():
    assert _cycle(_graph()) is None, " -> ".join(_cycle(_graph()))


def test_cycle_detector_sees_a_cycle():
    # negative control: the detector finds a planted cycle, function-level import or not
    g = _graph()
    g["integrate"] = g["integrate"] | {"gradients"}
    g["gradients"] = g["gradients"] | {"integrate"}
    assert _cycle(g) is not None


def test_no_module_is_huge():
    sizes = {m: len(p.read_text().splitlines()) for m, p in _modules().items()}
    big = {m: n for m, n in sizes.items() if n > MAX_LINES}
    assert not big, big


def test_design_citations_resolve():
    sections = set(re.findall(r"^## (\d+)\.", DESIGN.read_text(), re.M))
    assert sections, "docs/design.md has no numbered sections"
    cited = []
    for p in _modules().values():
        text = p.read_text()
        assert "DESIGN §" not in text, f"{p.name} cites the external DESIGN document"
        cited += [(p.name, s) for s in re.findall(r"design\.md §(\d+)", text)]
    assert cited
    missing = [(f, s) for f, s in cited if s not in sections]
    assert not missing, missing
