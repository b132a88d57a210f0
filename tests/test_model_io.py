"""Model files are loaded as weights and plain data only: a pickled payload is refused."""

from __future__ import annotations

import pytest
import torch

from pipeline.models.io import ModelFormatError, load_model, save_model
from pipeline.models.registry import build_model


class Payload:
    """Unpickling this runs ``open(marker, "w")``: what a malicious checkpoint would do."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture
def good_file(tmp_path):
    model = build_model("rnn", 10)
    return save_model(tmp_path / "good", model, {"name": "rnn", "label": "RNN", "seed": 0, "history_blocks": 1})


def test_a_saved_model_loads(good_file):
    model, info = load_model(good_file)
    assert info["arch"] == "rnn" and not model.training


def test_a_pickled_payload_is_refused(good_file, tmp_path):
    blob = torch.load(good_file, weights_only=True)
    marker = tmp_path / "pwned"
    blob["info"]["note"] = Payload(str(marker))
    evil = tmp_path / "evil" / "model.pt"
    evil.parent.mkdir()
    torch.save(blob, evil)
    with pytest.raises(ModelFormatError) as err:
        load_model(evil)
    assert str(err.value).startswith(f"{evil}: not a readable model file")
    assert not marker.exists(), "the payload ran"
