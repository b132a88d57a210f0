"""The best trial back into the pipeline: a params fragment, a ``dvc exp run`` command, and
``--apply`` into ``params.yaml``.

``--apply`` is a ruamel.yaml round trip: load ``params.yaml``, set the tuned dotted keys,
dump.  Comments, key order, flow mappings and quoting are kept (ruamel does not keep a flow
mapping wrapped by hand over two lines: ``params.yaml`` has none, a test checks that the
file's round trip is byte-identical).  The dotted keys are set with ``OmegaConf.update`` on
the file's tree; the scalars that changed go into the round-trip document.  The new text
is validated with the params schema before it replaces the file (atomically).
"""

from __future__ import annotations

import io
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
    base = OmegaConf.create(dict(base_tree))
    out = OmegaConf.create()
    for key, value in values.items():
        parts = key.split(".")
        idx = next((i for i, p in enumerate(parts) if p.isdigit()), None)
        if idx is not None:
            list_key = ".".join(parts[:idx])
            if OmegaConf.select(out, list_key) is None:
                OmegaConf.update(out, list_key, OmegaConf.select(base, list_key), merge=False)  # a copy
        OmegaConf.update(out, key, value, merge=False)
    return OmegaConf.to_container(out)  # type: ignore[return-value]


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


def round_trip_yaml() -> YAML:
    """The ruamel.yaml round-trip reader/writer of ``params.yaml``'s style: 2-space mappings,
    list items indented by 2 under their key, no re-wrapping of long lines."""
    rt = YAML()
    rt.preserve_quotes = True
    rt.width = 4096
    rt.indent(mapping=2, sequence=4, offset=2)
    return rt


def _yaml_scalar(value: Any) -> Any:
    """``value`` as ruamel loads its :func:`format_value` text (a float keeps ``1.0e-05``)."""
    return YAML().load(format_value(value))


def _set_changed(doc: Any, before: Any, after: Any) -> None:
    """Write into the round-trip tree ``doc`` every scalar where ``after`` differs from
    ``before`` (plain trees of the same shape as ``doc``)."""
    for k in (range(len(after)) if isinstance(after, list) else after):
        if isinstance(after[k], (dict, list)):
            _set_changed(doc[k], before[k], after[k])
        elif after[k] != before[k] or type(after[k]) is not type(before[k]):
            doc[k] = _yaml_scalar(after[k])


_ABSENT = object()


def apply_to_params(root: Path, values: Mapping[str, Any]) -> List[str]:
    """Set ``values`` (dotted key -> value) in ``root/params.yaml`` in place; returns the
    changes as ``key: old -> new``.  Keys must already be in the file, as values."""
    path = Path(root) / PARAMS_FILE
    text = path.read_text()
    rt = round_trip_yaml()
    doc = rt.load(text)
    before = OmegaConf.create(text)
    after = before.copy()
    changed: List[str] = []
    for key, value in values.items():
        old = OmegaConf.select(before, key, default=_ABSENT)
        if old is _ABSENT:
            raise ExportError(f"{path}: '{key}' is not written in the file; add it before --apply")
        if OmegaConf.is_config(old):
            raise ExportError(f"{path}: '{key}' is a section, not a value")
        OmegaConf.update(after, key, value, merge=False)
        changed.append(f"{key}: {format_value(old)} -> {format_value(value)}")
    _set_changed(doc, OmegaConf.to_container(before), OmegaConf.to_container(after))
    buf = io.StringIO()
    rt.dump(doc, buf)
    new_text = buf.getvalue()
    # the new text must mean exactly the tuned values and pass the schema before it is written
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
    return changed
