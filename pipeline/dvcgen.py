"""Generate dvc.yaml's top-level ``metrics:`` and ``plots:`` from params.yaml, and each
stage's code dependencies from its script's imports.

DVC cannot glob plot or metrics files, and its overlay plots (several files in one figure)
need every file listed.  So the lists that follow ``models`` (every variant) and
``train.seeds`` are written by this module, not by hand:

* ``metrics``: every seed's DVCLive summary ``plots/train/<model>/seed<s>/metrics.json``
  (``dvc exp show`` lists the validation loss of each variant and seed next to the test MSE
  of ``metrics/evaluate/<model>.json``, a stage metric);
* ``mse_vs_horizon``: ``plots/evaluate/<model>.csv`` of every variant plus every baseline's
  curve that a stage of dvc.yaml declares under ``plots/evaluate/``;
* ``training_curves``: the train and validation loss of the first seed of every variant
  (DVCLive's ``plots/metrics/{train,val}/loss.tsv``, x = optimizer step).

And each stage's code ``deps:`` (:func:`code_deps`): its script and every ``pipeline``
module the script imports, directly or through other modules (imports inside functions
too; not those under ``if TYPE_CHECKING:``), a package listed as its directory when all of
it is used; the stage's data deps follow unchanged.  So a change to any code a stage runs
re-runs it, and no hand-kept list goes stale.

    python -m pipeline.dvcgen            # rewrite dvc.yaml in place (comments kept)
    python -m pipeline.dvcgen --check    # exit 1 if dvc.yaml is not up to date
"""

from __future__ import annotations

import argparse
import ast
import io
import sys
from pathlib import Path
from typing import Any, Dict, Iterator, List, Set

from ruamel.yaml import YAML
from ruamel.yaml.comments import CommentedMap, CommentedSeq

from pipeline.config import PROJECT_ROOT, Params, ParamsError, load_params

DVC_FILE = "dvc.yaml"
EVALUATE_PLOTS = "plots/evaluate/"
OTHER_PLOTS = ["plots/embedding.png"]


def live_dir(model: str, seed: int) -> str:
    """The DVCLive directory of one training run (written by the train stage)."""
    return f"plots/train/{model}/seed{seed}"


def _baseline_curves(stages: Dict[str, Any]) -> List[str]:
    """Non-templated ``plots/evaluate/*.csv`` plots that stages declare (the baselines)."""
    found = []
    for stage in stages.values():
        body = stage.get("do", stage) if isinstance(stage, dict) else {}
        for entry in body.get("plots", []) or []:
            for path in (entry if isinstance(entry, dict) else {entry: None}):
                if str(path).startswith(EVALUATE_PLOTS) and "${" not in str(path):
                    found.append(str(path))
    return found


def sections(params: Params, stages: Dict[str, Any]) -> Dict[str, Any]:
    """The generated ``metrics`` and ``plots`` sections (plain data)."""
    models, seeds = list(params.models), list(params.train.seeds)
    curves = [f"{EVALUATE_PLOTS}{m}.csv" for m in models] + _baseline_curves(stages)
    first = seeds[0]
    training: Dict[str, str] = {}
    for m in models:
        training[f"{live_dir(m, first)}/plots/metrics/train/loss.tsv"] = "loss"
        training[f"{live_dir(m, first)}/plots/metrics/val/loss.tsv"] = "loss"
    return {
        "metrics": [f"{live_dir(m, s)}/metrics.json" for m in models for s in seeds],
        "plots": [
            {"mse_vs_horizon": {
                "template": "linear", "x": "horizon", "y": {c: "mse_mm2" for c in curves},
                "title": "Validation MSE of the relative displacements vs horizon (per block)",
                "x_label": "horizon (blocks of 50 ms)", "y_label": "MSE (mm^2)"}},
            {"training_curves": {
                "template": "linear", "x": "step", "y": training,
                "title": f"Training curves, seed {first} (val at the current curriculum horizon)",
                "x_label": "optimizer step", "y_label": "MSE (normalized)"}},
            *OTHER_PLOTS,
        ],
    }


CODE_ROOTS = ("pipeline/", "stages/")


def _imported_modules(tree: ast.AST) -> Iterator[str]:
    """Every absolute ``pipeline...`` module name an import statement of ``tree`` names
    (``from a import b`` gives ``a`` and ``a.b``), skipping ``if TYPE_CHECKING:`` blocks."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            yield from (m for n in node.orelse for m in _imported_modules(n))
            continue
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)
        yield from _imported_modules(node)


def _module_file(root: Path, name: str) -> Path | None:
    base = root.joinpath(*name.split("."))
    for candidate in (base / "__init__.py", base.with_suffix(".py")):
        if candidate.is_file():
            return candidate
    return None


def _declared_code_deps(tree: ast.AST, path: Path) -> Iterator[Path]:
    """The paths of a module's top-level ``CODE_DEPS = ("dir", ...)`` (relative to its own
    directory): code it runs without importing it (the C++ sources ``native`` compiles)."""
    for node in getattr(tree, "body", []):
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "CODE_DEPS" for t in node.targets):
            for elt in getattr(node.value, "elts", []):
                if isinstance(elt, ast.Constant) and isinstance(elt.value, str):
                    yield path.parent / elt.value


def code_files(root: Path, script: str) -> Set[str]:
    """``script`` and the files of every ``pipeline`` module it imports, transitively
    (importing ``a.b.c`` also runs ``a/__init__.py`` and ``a/b/__init__.py``), with the
    paths each declares in ``CODE_DEPS``."""
    todo, seen = [root / script], set()
    while todo:
        path = todo.pop()
        if path in seen:
            continue
        seen.add(path)
        if path.is_dir():
            continue
        tree = ast.parse(path.read_text(), str(path))
        todo.extend(p for p in _declared_code_deps(tree, path) if p.exists() and p not in seen)
        for name in _imported_modules(tree):
            if name.split(".")[0] != "pipeline":
                continue
            parts = name.split(".")
            for i in range(1, len(parts) + 1):
                found = _module_file(root, ".".join(parts[:i]))
                if found is not None and found not in seen:
                    todo.append(found)
    return {p.relative_to(root).as_posix() for p in seen}


def code_deps(root: Path, script: str) -> List[str]:
    """:func:`code_files`, the script first, each directory whose ``.py`` files are all
    used listed as the directory."""
    files = code_files(root, script)

    def complete(d: Path) -> bool:
        return all(f.relative_to(root).as_posix() in files for f in d.rglob("*.py"))

    out: Set[str] = set()
    for f in files - {script}:
        path = root / f
        top = None
        for parent in path.parents:  # the outermost complete package below the project root
            if parent == root or parent.name == "pipeline" and parent.parent == root:
                break
            if complete(parent):
                top = parent
        out.add((top.relative_to(root).as_posix() if top is not None else f))
    return [script, *sorted(out)]


def stage_deps(root: Path, stages: Dict[str, Any]) -> Dict[str, List[str]]:
    """Per stage, the generated ``deps``: :func:`code_deps` of the script its ``cmd`` runs,
    then its deps that are not code (data, params files), in their order."""
    out: Dict[str, List[str]] = {}
    for name, stage in stages.items():
        body = stage.get("do", stage)
        script = str(body["cmd"]).split()[1]
        data = [str(d) for d in body.get("deps", []) or [] if not str(d).startswith(CODE_ROOTS)]
        out[name] = code_deps(root, script) + data
    return out


def _yaml() -> YAML:
    y = YAML()  # round trip: the stages' comments and order are kept
    y.indent(mapping=2, sequence=4, offset=2)
    y.width = 120
    return y


def render(root: Path | str = PROJECT_ROOT) -> str:
    """dvc.yaml's text with the generated sections (the rest untouched)."""
    root = Path(root)
    y = _yaml()
    doc = y.load((root / DVC_FILE).read_text())
    gen = sections(load_params(root), doc.get("stages", {}))
    note = "generated by `python -m pipeline.dvcgen` from params.yaml: do not edit by hand"
    for pos, key in enumerate(("metrics", "plots")):
        value = _to_ruamel(gen[key])
        if key in doc:
            doc[key] = value
        else:
            doc.insert(pos, key, value)
        doc.yaml_set_comment_before_after_key(key, before=f"{key}: {note}")
    for name, deps in stage_deps(root, doc.get("stages", {})).items():
        body = doc["stages"][name].get("do", doc["stages"][name])
        old = body.get("deps") or CommentedSeq()
        seq = CommentedSeq(deps)
        for i, dep in enumerate(old):  # a data dep keeps its end-of-line comment
            if i in old.ca.items and str(dep) in deps:
                seq.ca.items[deps.index(str(dep))] = old.ca.items[i]
        body["deps"] = seq
    out = io.StringIO()
    y.dump(doc, out)
    lines = out.getvalue().splitlines(keepends=True)
    # ruamel keeps the note of the previous render and adds the new one: keep one
    return "".join(line for i, line in enumerate(lines) if not (i and line == lines[i - 1] and note in line))


def _to_ruamel(value: Any) -> Any:
    if isinstance(value, dict):
        m = CommentedMap()
        for k, v in value.items():
            m[k] = _to_ruamel(v)
        return m
    if isinstance(value, list):
        return CommentedSeq([_to_ruamel(v) for v in value])
    return value


def is_current(root: Path | str = PROJECT_ROOT) -> bool:
    """True if dvc.yaml's generated sections match params.yaml."""
    y = _yaml()
    text = (Path(root) / DVC_FILE).read_text()
    doc = y.load(text)
    stages = doc.get("stages", {})
    gen = sections(load_params(root), stages)
    deps = stage_deps(Path(root), stages)
    return all(_plain(doc.get(k)) == gen[k] for k in gen) and all(
        _plain(stages[n].get("do", stages[n]).get("deps")) == d for n, d in deps.items())


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipeline.dvcgen", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if dvc.yaml is not up to date")
    parser.add_argument("--root", default=".", help="the project directory (default: .)")
    args = parser.parse_args(argv)
    root = Path(args.root)
    try:
        return _run(root, args.check)
    except (ParamsError, OSError) as exc:  # bad params or a missing dvc.yaml: one line, exit 2
        print(f"pipeline.dvcgen: {exc}", file=sys.stderr)
        return 2


def _run(root: Path, check: bool) -> int:
    if check:
        if is_current(root):
            return 0
        print(f"{root / DVC_FILE}: metrics/plots lists or stage code deps are not up to date; "
              "run python -m pipeline.dvcgen",
              file=sys.stderr)
        return 1
    (root / DVC_FILE).write_text(render(root))
    return 0


if __name__ == "__main__":
    sys.exit(main())
