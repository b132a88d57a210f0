"""Imports go one way: a module of ``pipeline/`` imports only its own package and lower layers.

The layers are the ones ``docs/architecture.md`` draws in its "Layout" block (the README's
"Layout" block is the same text): each line ``<n> ...  unit, unit/ (what), ...`` puts the
listed units (a top-level module such as ``config`` or a package such as ``sim/``) in layer
``n``.  Every ``import`` and ``from ... import`` of every module is checked, also the ones
inside functions and under ``TYPE_CHECKING``.  Units of one layer do not import each other.
Command lines (``__main__.py``) are entry points like ``stages/``: they may import any layer,
and nothing imports them.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import Dict, Iterator, List, Tuple

import pytest

from pipeline.config import PROJECT_ROOT

PACKAGE = PROJECT_ROOT / "pipeline"
ARCHITECTURE = PROJECT_ROOT / "docs" / "architecture.md"
README = PROJECT_ROOT / "README.md"
LAYER_LINE = re.compile(r"^\s+(\d+)\s+(?:(?:top|bottom)\s+)?(.*)$")  # "  3         data/ (...), ..." / "  0 bottom  config, ..."


def layout_block(path: Path) -> str:
    """The first code block after the ``## Layout`` heading of a markdown file."""
    m = re.search(r"^## Layout\n.*?^```\n(.*?)^```", path.read_text(), flags=re.S | re.M)
    assert m, f"{path}: no code block under '## Layout'"
    return m.group(1)


def layers_from_doc(block: str) -> Dict[str, int]:
    """``{unit: layer}`` from the numbered lines of the layout block."""
    layers: Dict[str, int] = {}
    for line in block.splitlines():
        m = LAYER_LINE.match(line)
        if not m:
            continue
        names = re.sub(r"\([^)]*\)", "", m.group(2))  # drop the descriptions
        assert "(" not in names and ")" not in names, f"one layer per line, its descriptions closed: {line!r}"
        for name in (n.strip() for n in names.split(",")):
            if re.fullmatch(r"[a-z_]+/?", name):
                assert name.rstrip("/") not in layers, f"{name} is in two layers"
                layers[name.rstrip("/")] = int(m.group(1))
    return layers


LAYERS = layers_from_doc(layout_block(ARCHITECTURE))


def module_name(path: Path, root: Path = PROJECT_ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path, root: Path = PROJECT_ROOT) -> Iterator[Tuple[int, str]]:
    """``(line, module)`` of every import in the file, at any depth (relative ones resolved)."""
    name = module_name(path, root)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against the importing package
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield node.lineno, target
            for alias in node.names:  # "from pipeline import sim" imports the unit sim
                if target == "pipeline":
                    yield node.lineno, f"pipeline.{alias.name}"


def unit_of(module: str) -> str:
    """The layered unit of a ``pipeline`` module: ``pipeline.data.tracking`` -> ``data``."""
    return module.split(".")[1]


def modules() -> List[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def violations(layers: Dict[str, int], files: List[Path], root: Path = PROJECT_ROOT) -> List[str]:
    """Every import that goes up or sideways, as ``file:line: a (layer i) imports b (layer j)``;
    ``files`` are below ``root/pipeline``."""
    out = []
    for path in files:
        src = module_name(path, root)
        if src == "pipeline":
            continue
        for line, target in imported_modules(path, root):
            if target != "pipeline" and not target.startswith("pipeline."):
                continue
            where = f"{path.relative_to(root)}:{line}"
            if target.endswith(".__main__") or target == "pipeline.__main__":
                out.append(f"{where}: imports the command line {target}")
                continue
            if target == "pipeline" or path.name == "__main__.py":
                continue
            a, b = unit_of(src), unit_of(target)
            if a != b and layers[b] >= layers[a]:
                out.append(f"{where}: {a} (layer {layers[a]}) imports {target} ({b}, layer {layers[b]})")
    return out


def test_every_unit_of_pipeline_has_a_layer():
    units = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    units |= {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    assert sorted(units - set(LAYERS)) == [], "add these to the Layout block of docs/architecture.md"
    assert sorted(set(LAYERS) - units) == [], "the Layout block names units that do not exist"


def test_no_import_goes_up_or_sideways():
    assert violations(LAYERS, modules()) == []


def test_readme_layout_is_the_architecture_layout():
    assert layout_block(README) == layout_block(ARCHITECTURE)


@pytest.mark.parametrize("source, line, expected", [
    ("sim/knife.py", "from pipeline.data.trial import Trial", "sim (layer 1) imports pipeline.data.trial"),
    ("data/blocks.py", "def f():\n    from pipeline.mpc import cost\n", "data (layer 3) imports pipeline.mpc"),
    ("models/io.py", "from pipeline import evaluation", "models (layer 4) imports pipeline.evaluation"),
    ("data/trial.py", "from ..evaluation.report import write_report", "imports pipeline.evaluation.report"),
    ("tune/cli.py", "import pipeline.bench.sim", "tune (layer 7) imports pipeline.bench.sim (bench, layer 7)"),
    ("evaluation/report.py", "from pipeline.sim.__main__ import main", "imports the command line"),
])
def test_an_upward_import_is_caught(tmp_path, source, line, expected):
    """The check itself: one import added to a copy of a real module is reported."""
    copy = tmp_path / "pipeline" / source
    copy.parent.mkdir(parents=True)
    copy.write_text((PACKAGE / source).read_text())
    assert violations(LAYERS, [copy], tmp_path) == []
    copy.write_text((PACKAGE / source).read_text() + "\n" + line + "\n")
    found = violations(LAYERS, [copy], tmp_path)
    assert len(found) == 1 and expected in found[0], found
