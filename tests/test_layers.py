"""The package's layers: no import circle, no upward or sideways import, and docs/architecture.md's
drawing of the import graph up to date (tools/import_graph.py)."""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import import_graph  # noqa: E402


def test_no_import_circle():
    assert import_graph.cycles(import_graph.graph()) == []


def test_no_import_goes_up_a_layer_or_across_parts():
    assert import_graph.violations(import_graph.graph()) == []


def test_every_module_is_in_a_layer():
    for module in import_graph.modules():
        import_graph.part(module)  # Raises for a module no layer names.


def test_the_drawing_in_docs_architecture_is_current():
    text = import_graph.DOC.read_text()
    assert import_graph.doc_with_drawing(text, import_graph.graph()) == text, \
        "run python tools/import_graph.py --write"


def test_the_checks_catch_a_circle_and_an_upward_import():
    g = {"avtd_dist.learner": {"avtd_dist.runners.serial"}, "avtd_dist.runners.serial": {"avtd_dist.learner"},
         "avtd_dist.service.driver": {"avtd_dist.runners.serial"}}
    assert import_graph.cycles(g) == [["avtd_dist.learner", "avtd_dist.runners.serial", "avtd_dist.learner"]]
    assert import_graph.violations(g) == [
        "avtd_dist.learner (components) imports avtd_dist.runners.serial (runners)",
        "avtd_dist.service.driver (runners) imports avtd_dist.runners.serial (runners)",  # Across parts.
    ]


def test_a_function_level_import_counts(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def g():\n    from avtd_dist import rundir\n    import avtd_dist.cli\n")
    assert import_graph.imports(f, {"avtd_dist", "avtd_dist.rundir", "avtd_dist.cli"}) == {"avtd_dist.rundir",
                                                                                       "avtd_dist.cli"}
