"""The best trial back into the pipeline: a params fragment, a ``dvc exp run`` command, and
``--apply`` into ``params.yaml``.

``--apply`` is a line edit: ruamel (round-trip) finds where each tuned value sits in the
file and only that scalar's text is replaced, so comments, order, flow mappings and line
wrapping of every other line stay byte for byte.  The edited text is validated with the
params schema before it replaces the file (atomically).
"""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import Any, Dict, List, Mapping, Tuple

import yaml
from omegaconf import OmegaConf
from ruamel.yaml import YAML

from pipeline.atomic import atomic_write_text
from pipeline.config import PARAMS_FILE, ParamsError, load_params, params_from_layers, to_dict


class ExportError(RuntimeError):
    """The best parameters cannot be exported or applied."""


def format_value(value: Any) -> str:
    """YAML / override text (``load_params``, ``dvc exp run -S``, ``params.yaml``) of a
    value; floats round-trip exactly and always carry a dot (``1.0e-05``), which YAML 1.1
    readers need to see a float."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        text = repr(value)
        if "e" in text and "." not in text.split("e")[0]:
            mantissa, exp = text.split("e")
            text = f"{mantissa}.0e{exp}"
        return text
    if isinstance(value, (list, dict)):  # a whole list override (see spaces.to_overrides)
        return yaml.safe_dump(value, default_flow_style=True, width=10_000).strip()
    if isinstance(value, str):
        return yaml.safe_dump(value, default_style=None).strip().removesuffix("...").strip()
    return str(value)


def nested_fragment(values: Mapping[str, Any], base_tree: Mapping[str, Any]) -> Dict[str, Any]:
    """Dotted keys -> a nested dict of just those keys.  A key inside a list
    (``models.rnn.stages.0.lr``) brings its whole list, from ``base_tree`` with the tuned
    entries set, because merging a partial list would replace the rest of it."""
    out: Dict[str, Any] = {}
    for key, value in values.items():
        parts = key.split(".")
        idx = next((i for i, p in enumerate(parts) if p.isdigit()), None)
        node = out
        stop = len(parts) - 1 if idx is None else idx - 1
        for part in parts[:stop]:
            node = node.setdefault(part, {})
        if idx is None:
            node[parts[-1]] = value
            continue
        lst_key = parts[idx - 1]
        if lst_key not in node:
            src = base_tree
            for part in parts[:idx]:
                src = src[part]
            node[lst_key] = yaml.safe_load(yaml.safe_dump(list(src)))  # deep copy
        target = node[lst_key]
        for part in parts[idx:-1]:
            target = target[int(part)] if isinstance(target, list) else target[part]
        if isinstance(target, list):
            target[int(parts[-1])] = value
        else:
            target[parts[-1]] = value
    return out


def dvc_command(values: Mapping[str, Any]) -> str:
    """``dvc exp run -S 'key=value' ...`` applying ``values`` (DVC indexes lists by ``.0.``)."""
    return "dvc exp run " + " ".join(f"-S {shlex.quote(f'{k}={format_value(v)}')}" for k, v in values.items())


def write_best(root: Path, study: str, values: Mapping[str, Any], value: float) -> Tuple[Path, Path]:
    """Write ``root/optuna/<study>-best.yaml`` (the fragment) and ``<study>-best.sh`` (the
    dvc command).  Lists in the fragment come from ``params.yaml`` itself, not from the
    profiles / overrides / budget the trials ran with: the fragment goes onto the file."""
    try:
        base_tree = to_dict(load_params(root))
    except ParamsError as exc:
        raise ExportError(f"cannot export: {exc}") from None
    out_dir = Path(root) / "optuna"
    out_dir.mkdir(parents=True, exist_ok=True)
    frag = out_dir / f"{study}-best.yaml"
    body = yaml.safe_dump(nested_fragment(values, base_tree), sort_keys=False, default_flow_style=False)
    frag.write_text(f"# best trial of study '{study}': value {value!r}\n"
                    f"# merge with: load_params(root, profiles=['optuna/{frag.name}']) or apply with --apply\n{body}")
    cmd = out_dir / f"{study}-best.sh"
    cmd.write_text(f"#!/bin/sh\n# best trial of study '{study}': value {value!r}\n{dvc_command(values)}\n")
    return frag, cmd


def _value_span(text_lines: List[str], line: int, col: int) -> Tuple[int, int]:
    """Columns [start, end) of the plain scalar (a number, a word) starting at (line, col):
    it ends at a flow separator, a space (before a comment) or the end of the line."""
    src = text_lines[line]
    end = col
    while end < len(src) and src[end] not in ",}] \t\r\n#":
        end += 1
    return col, end


def apply_to_params(root: Path, values: Mapping[str, Any]) -> List[str]:
    """Set ``values`` (dotted key -> value) in ``root/params.yaml`` in place; returns the
    changed lines as ``old -> new`` descriptions.  Keys must already be in the file."""
    path = Path(root) / PARAMS_FILE
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    doc = YAML().load(text)
    edits: List[Tuple[int, int, int, str, str]] = []
    for key, value in values.items():
        parts = key.split(".")
        node: Any = doc
        try:
            for part in parts[:-1]:
                node = node[int(part)] if isinstance(node, list) else node[part]
            last: Any = int(parts[-1]) if isinstance(node, list) else parts[-1]
            node[last]  # noqa: B018 - must exist in the file
            line, col = node.lc.item(last) if isinstance(node, list) else node.lc.value(last)
        except (KeyError, IndexError, ValueError, TypeError):
            raise ExportError(f"{path}: '{key}' is not written in the file; add it before --apply") from None
        if isinstance(node[last], (dict, list)):
            raise ExportError(f"{path}: '{key}' is a section, not a value")
        start, end = _value_span(lines, line, col)
        new = format_value(value)
        edits.append((line, start, end, lines[line][start:end], new))
    for line, start, end, _old, new in sorted(edits, key=lambda e: (e[0], -e[1])):
        lines[line] = lines[line][:start] + new + lines[line][end:]
    new_text = "".join(lines)
    # the edit must mean exactly the tuned values and pass the schema before it is written
    check = OmegaConf.create(new_text)
    for key, value in values.items():
        got = OmegaConf.select(check, key)
        if got != value and not (isinstance(value, float) and isinstance(got, float) and abs(got - value) <= 1e-12 * abs(value)):
            raise ExportError(f"{path}: '{key}' did not read back as {value!r} after the edit (got {got!r})")
    try:
        params_from_layers([check])
    except ParamsError as exc:
        raise ExportError(f"{path}: the tuned values do not validate: {exc}") from None
    atomic_write_text(path, new_text)
    return [f"{k}: {old} -> {new}" for (line, s, e, old, new), k in zip(edits, values)]
