"""The package's layering: the pure layer imports neither nerfstudio nor viser, and no module imports itself back.

The math (geometry, file formats, lifting, the weight-free growth, traits, depth refinement)
must be usable and testable without the training framework or the viewer; glue and viewer
sit on top. Checked in fresh interpreters, since this test process has imported everything.
"""

import ast
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Set

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {"ipens_plugin": ROOT / "ipens_plugin", "ipens_plugin.method_configs": ROOT / "method_configs",
                "ipens_plugin.exporters": ROOT / "exporters"}

PURE = {
    "geometry": ["ipens_plugin.geometry.boxes", "ipens_plugin.geometry.cameras", "ipens_plugin.geometry.frames",
                 "ipens_plugin.geometry.units"],
    "formats": ["ipens_plugin.formats.atomic", "ipens_plugin.formats.dataset", "ipens_plugin.formats.instances",
                "ipens_plugin.formats.label_images", "ipens_plugin.formats.palette", "ipens_plugin.formats.prompts",
                "ipens_plugin.formats.traits_csv"],
    "lifting": ["ipens_plugin.lifting.grid", "ipens_plugin.lifting.lift"],
    "weight-free growth": ["ipens_plugin.segmenters.weightfree.growth", "ipens_plugin.segmenters.residual"],
    "traits": ["ipens_plugin.traits.table", "ipens_plugin.traits.cli"],
    "surface math": ["ipens_plugin.surface.refine", "ipens_plugin.surface.frame_surface",
                     "ipens_plugin.surface.box_depth"],
    "prompting": ["ipens_plugin.prompting.rear_frames", "ipens_plugin.prompting.editor",
                  "ipens_plugin.prompting.autoprompt.generate"],
    "checks": ["ipens_plugin.checks.cli", "ipens_plugin.checks.preflight"],
    "sam2 planning": ["ipens_plugin.segmenters.capture_order", "ipens_plugin.segmenters.propagation_plan"],
    "trial": ["ipens_plugin.trial.cli", "ipens_plugin.trial.run"],
}
HEAVY = ("nerfstudio", "viser")
NO_TORCH = ["ipens_plugin.checks.cli", "ipens_plugin.checks.preflight", "ipens_plugin.trial.cli"]
"""`ipens-check` must answer in a second or two, and `ipens-trial`'s client holds hundreds of plants in a
small, flat memory: neither imports torch."""


@pytest.mark.parametrize("layer", sorted(PURE))
def test_pure_layer_imports_no_framework(layer: str) -> None:
    modules = PURE[layer]
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        f"print(' '.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r}))))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert result.stdout.strip() == "", f"{layer} ({', '.join(modules)}) pulls in {result.stdout.strip()}"


def test_checks_and_trial_client_import_no_torch() -> None:
    code = f"import importlib, sys\nfor name in {NO_TORCH!r}: importlib.import_module(name)\nprint('torch' in sys.modules)\n"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert result.stdout.strip() == "False", f"{', '.join(NO_TORCH)} pull in torch"


def module_files() -> Dict[str, Path]:
    """Every module of the installed package, by dotted name."""
    files: Dict[str, Path] = {}
    for prefix, folder in PACKAGE_DIRS.items():
        for path in folder.rglob("*.py"):
            parts = list(path.relative_to(folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            files[".".join([prefix, *parts])] = path
    return files


def imports_of(path: Path, name: str, known: Set[str]) -> Set[str]:
    """The package's modules that `path` imports anywhere in it (lazy and TYPE_CHECKING imports count too)."""
    found: Set[str] = set()
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            targets = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in known else base for alias in node.names]
        else:
            continue
        found.update(t for t in targets if t in known and t != name)
    return found


def test_no_import_cycles() -> None:
    files = module_files()
    graph = {name: imports_of(path, name, set(files)) for name, path in files.items()}
    cycles: List[List[str]] = []
    state: Dict[str, int] = {}
    stack: List[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(cycle) for cycle in cycles)


def test_the_cycle_check_sees_a_cycle(tmp_path: Path) -> None:
    """The graph reading itself: two modules importing each other, lazily, are found."""
    (tmp_path / "a.py").write_text("def f():\n    from pkg import b\n")
    (tmp_path / "b.py").write_text("from pkg.a import f\n")
    known = {"pkg.a", "pkg.b"}
    assert imports_of(tmp_path / "a.py", "pkg.a", known) == {"pkg.b"}
    assert imports_of(tmp_path / "b.py", "pkg.b", known) == {"pkg.a"}
