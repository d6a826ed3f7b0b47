"""The package's import graph, its layers, and the Mermaid drawing in docs/architecture.md.

    python tools/import_graph.py           check: no circle, no upward import, the drawing up to date
    python tools/import_graph.py --write   redraw the graph in docs/architecture.md

tests/test_layers.py runs the check.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "avtd_dist"
DOC = ROOT / "docs" / "architecture.md"
BEGIN, END = "<!-- import-graph:begin (tools/import_graph.py --write) -->", "<!-- import-graph:end -->"

# Layers, lowest first, each of parts (a label and the modules or packages in it). A module may import
# modules of a lower layer and of its own part; the parts of one layer do not import each other.
LAYERS: list[tuple[str, list[tuple[str, list[str]]]]] = [
    ("foundation", [("config", ["avtd_dist.types", "avtd_dist.runtime", "avtd_dist.allocator",
                                "avtd_dist.regularizers", "avtd_dist.specs", "avtd_dist.config", "avtd_dist.envs",
                                "avtd_dist.rundir", "avtd_dist.checkpoint", "avtd_dist.version"])]),
    ("math", [("math", ["avtd_dist.losses", "avtd_dist.optim", "avtd_dist.products", "avtd_dist.networks",
                        "avtd_dist.agent"])]),
    ("components", [("components", ["avtd_dist.replay", "avtd_dist.schedule", "avtd_dist.collector",
                                    "avtd_dist.selection", "avtd_dist.learner", "avtd_dist.evaluation",
                                    "avtd_dist.algorithm", "avtd_dist.pruning", "avtd_dist.telemetry",
                                    "avtd_dist.plots", "avtd_dist.export"])]),
    ("runners", [("runners", ["avtd_dist.runners"]), ("service", ["avtd_dist.service"])]),
    ("api", [("api", ["avtd_dist.api"])]),
    ("rpc", [("rpc", ["avtd_dist.rpc"])]),
    ("tools", [("analysis", ["avtd_dist.analysis"]), ("bench", ["avtd_dist.bench"])]),
    ("cli", [("cli", ["avtd_dist.cli"])]),
    # The package's __init__: the public names (`from avtd_dist import AVTD`), re-exported lazily.
    ("package", [("package", ["avtd_dist"])]),
]


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        if "gen" in rel.parts:  # Generated protobuf code.
            continue
        name = ".".join(rel.parts)
        out[name.removesuffix(".__init__")] = path
    return out


def imports(path: Path, known: Iterable[str]) -> set[str]:
    """The package modules `path` imports anywhere in it (module level or inside a function)."""
    known = set(known)
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from avtd_dist import rundir` imports the module avtd_dist.rundir.
            names = [f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known else node.module
                     for a in node.names]
        else:
            continue
        found.update(n for n in names if n in known)
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    return {m: imports(p, mods) - {m} for m, p in mods.items()}


def part(module: str) -> tuple[int, str]:
    """(layer index, part label) of a module: the part whose prefix names it most closely."""
    best = (-1, "", -1)
    for i, (_, parts) in enumerate(LAYERS):
        for label, prefixes in parts:
            for p in prefixes:
                exact = module == p
                if (exact or (p != "avtd_dist" and module.startswith(p + "."))) and len(p) > best[2]:
                    best = (i, label, len(p))
    if best[0] < 0:
        raise ValueError(f"{module} is in no layer: add it to LAYERS in tools/import_graph.py")
    return best[0], best[1]


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle (as one path through it), by depth-first search."""
    out, state, stack = [], {}, []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for n in sorted(g.get(m, ())):
            # Importing a module runs its package's __init__ first: that edge is not a circle.
            if m.startswith(n + "."):
                continue
            if state.get(n) == 1:
                out.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            visit(m)
    return out


def violations(g: dict[str, set[str]]) -> list[str]:
    """Imports that go up a layer or across parts of one layer."""
    bad = []
    for m, targets in sorted(g.items()):
        lm, pm = part(m)
        for t in sorted(targets):
            lt, pt = part(t)
            if lt > lm or (lt == lm and pt != pm):
                bad.append(f"{m} ({LAYERS[lm][0]}) imports {t} ({LAYERS[lt][0]})")
    return bad


def drawing(g: dict[str, set[str]]) -> str:
    """Mermaid graph of the parts, by layer: which part imports which."""
    edges = sorted({(part(m)[1], part(t)[1]) for m, ts in g.items() for t in ts if part(m)[1] != part(t)[1]})
    lines = ["```mermaid", "graph TD"]
    for i in reversed(range(len(LAYERS))):
        layer, parts = LAYERS[i]
        lines.append(f"  subgraph L{i}[{layer}]")
        lines += [f"    {label}" for label, _ in parts]
        lines.append("  end")
    lines += [f"  {a} --> {b}" for a, b in edges]
    lines.append("```")
    return "\n".join(lines)


def doc_with_drawing(text: str, g: dict[str, set[str]]) -> str:
    head, _, rest = text.partition(BEGIN)
    _, _, tail = rest.partition(END)
    return f"{head}{BEGIN}\n{drawing(g)}\n{END}{tail}"


def main(argv: list[str]) -> int:
    g = graph()
    problems = [" -> ".join(c) for c in cycles(g)] + violations(g)
    text = DOC.read_text()
    if "--write" in argv:
        DOC.write_text(doc_with_drawing(text, g))
    elif doc_with_drawing(text, g) != text:
        problems.append(f"{DOC} is out of date: run python tools/import_graph.py --write")
    for p in problems:
        print(p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
