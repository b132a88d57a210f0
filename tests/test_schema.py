"""The params schema agrees with params.yaml, the split totals come from the classes, and
every imported package is declared in pyproject.toml."""

import ast
import importlib.metadata as md
import re
import sys
import tomllib

from omegaconf import OmegaConf

from pipeline.config import PROJECT_ROOT, Params, load_params, split_totals

PER_ENTRY = ("classes", "models")  # dicts of user entries: their schema is per entry


def _leaves(node, prefix=""):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, f"{prefix}{k}.")
    else:
        yield prefix[:-1], node


def test_schema_defaults_equal_params_yaml():
    schema = dict(_leaves(OmegaConf.to_container(OmegaConf.structured(Params))))
    given = OmegaConf.to_container(OmegaConf.load(PROJECT_ROOT / "params.yaml"))
    differ = {}
    for key, value in _leaves({k: v for k, v in given.items() if k not in PER_ENTRY}):
        if key in schema and schema[key] != value:
            differ[key] = (value, schema[key])
    # an empty schema dict (e.g. roles {}) is a leaf; a key params.yaml sets inside it is a default too
    for key, value in _leaves(given.get("preprocess", {}).get("recordings", {}), "preprocess.recordings."):
        if key.startswith("preprocess.recordings.roles.") and key not in schema:
            differ[key] = (value, "missing")
    assert not differ, f"params.yaml vs schema default: {differ}"


def test_split_totals_are_the_classes_own_counts():
    p = load_params(PROJECT_ROOT)
    assert split_totals(p) == {"train": 34, "val": 15}  # the paper's split sizes
    assert split_totals(p)["train"] == sum(c.trials.train for c in p.classes.values())
    small = load_params(PROJECT_ROOT, profiles=["test"])
    assert split_totals(small) == {"train": 6, "val": 3}


def _imports(paths):
    for f in paths:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            else:
                continue
            for name in names:
                yield f, name.split(".")[0]


def _norm(name):
    return re.sub(r"[-_.]+", "-", name).lower()


def test_every_imported_package_is_declared():
    project = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())["project"]
    requirement = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")
    core = {_norm(requirement.match(r).group(1)) for r in project["dependencies"]}
    extras = {g: {_norm(requirement.match(r).group(1)) for r in rs}
              for g, rs in project.get("optional-dependencies", {}).items()}
    local = {"pipeline"} | {f.stem for f in (PROJECT_ROOT / "tests").glob("*.py")}
    dists = md.packages_distributions()
    files = [*PROJECT_ROOT.glob("pipeline/**/*.py"), *PROJECT_ROOT.glob("stages/*.py"),
             *PROJECT_ROOT.glob("tests/*.py")]
    missing = set()
    for f, top in _imports(files):
        if top in sys.stdlib_module_names or top in local:
            continue
        rel = f.relative_to(PROJECT_ROOT).as_posix()
        allowed = set(core)
        if rel.startswith("tests/"):
            allowed |= extras.get("test", set())
        if rel.startswith("pipeline/bench/"):
            allowed |= extras.get("bench", set())
        names = {_norm(d) for d in dists.get(top, [top])}
        if not names & allowed:
            missing.add(f"{rel}: {top} ({', '.join(sorted(names))})")
    assert not missing, "imported but not declared in pyproject.toml:\n" + "\n".join(sorted(missing))
