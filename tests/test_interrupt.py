"""``dvc repro`` killed (SIGTERM, SIGKILL) during collect, during train and during mpc leaves
no half-written output, and the next ``dvc repro`` completes with the same bytes as an
uninterrupted run (test profile).

The kill goes to the whole process group, as Ctrl-C or a stopped CI job does: DVC and the
stage it runs.  Each kill waits for evidence that the stage is mid-work (a first trial file,
a first epoch line, a first closed-loop trial line).
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import pytest
import torch
from project_copy import OUTPUTS, dvc, make_copy, output_digests, user_env

pytestmark = pytest.mark.slow

# (name, condition on (root, output so far) that says the stage is mid-work)
KILL_POINTS: List[tuple] = [
    ("collect", lambda root, out: (root / "data" / "trials" / "banana" / "train_000.npz").exists()),
    # a first epoch's checkpoint of the first variant (the progress bars are tqdm's, not lines)
    ("train", lambda root, out: any((root / ".cache" / "train").glob("*/*/last.ckpt"))),
    # a first closed-loop trial's result line after a learned variant's mpc stage started
    ("mpc", lambda root, out: (m := re.search(r"Running stage 'mpc@\w+'", out)) is not None
     and re.search(r"^\w+ \w+ #\d+: \w+ after ", out[m.end():], re.M) is not None),
]


def _kill_when(root: Path, ready: Callable[[Path, str], bool], sig: int, timeout_s: float = 900) -> str:
    log = root / f"repro-{time.monotonic_ns()}.log"
    env = dict(user_env(root), PYTHONUNBUFFERED="1")
    with open(log, "w") as fh:
        proc = subprocess.Popen([sys.executable, "-m", "dvc", "repro"], cwd=root, env=env, stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    try:
        while True:
            out = log.read_text()
            if ready(root, out):
                break
            if proc.poll() is not None:
                pytest.fail(f"dvc repro ended (exit {proc.returncode}) before the kill point:\n{out[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"kill point not reached in {timeout_s} s:\n{out[-3000:]}")
            time.sleep(0.05)
        os.killpg(proc.pid, sig)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    out = log.read_text()
    log.unlink()
    return out


def _png_complete(data: bytes) -> None:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    i, kind = 8, b""
    while i < len(data):
        n = int.from_bytes(data[i:i + 4], "big")
        kind, body = data[i + 4:i + 8], data[i + 8:i + 8 + n]
        assert zlib.crc32(kind + body) == int.from_bytes(data[i + 8 + n:i + 12 + n], "big")
        i += 12 + n
    assert kind == b"IEND"


def check_complete(root: Path) -> List[str]:
    """Every visible output file is whole (parses to its end); returns the hidden temporary
    files a SIGKILL may leave (removed by DVC with the stage's outputs before the next run)."""
    hidden = []
    for d in OUTPUTS:
        for p in sorted((root / d).rglob("*")) if (root / d).exists() else []:
            if not p.is_file():
                continue
            if p.name.startswith("."):
                hidden.append(str(p.relative_to(root)))
                continue
            data = p.read_bytes()
            try:
                if p.suffix == ".npz":
                    with np.load(io.BytesIO(data), allow_pickle=False) as z:
                        for k in z.files:
                            z[k]
                elif p.suffix == ".json":
                    json.loads(data)
                elif p.suffix == ".pt":
                    torch.load(io.BytesIO(data), weights_only=True)
                elif p.suffix == ".csv":
                    rows = list(csv.reader(io.StringIO(data.decode())))
                    assert rows and data.endswith(b"\n") and all(len(r) == len(rows[0]) for r in rows)
                elif p.suffix == ".png":
                    _png_complete(data)
                elif p.suffix == ".md":
                    assert data.endswith(b"\n")
            except Exception as exc:  # noqa: BLE001 - report which file is broken
                pytest.fail(f"{p.relative_to(root)}: half-written ({type(exc).__name__}: {exc})")
    return hidden


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Dict[str, str]:
    root = make_copy(tmp_path_factory.mktemp("reference"))
    dvc(root, "repro")
    return output_digests(root)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_killed_repro_resumes_to_the_same_bytes(tmp_path, sig, reference):
    root = make_copy(tmp_path / "project")
    for stage, ready in KILL_POINTS:
        out = _kill_when(root, ready, sig)
        assert f"Running stage '{stage}@" in out, out[-3000:]
        check_complete(root)
    final = dvc(root, "repro").stdout
    assert "Running stage" in final
    assert not check_complete(root), "temporary files left in the outputs"
    got = output_digests(root)
    assert sorted(got) == sorted(reference)
    differ = [f for f in reference if got[f] != reference[f]]
    assert not differ, f"differ from an uninterrupted run: {differ}"
    assert json.loads(dvc(root, "status", "--json").stdout) == {}
