from __future__ import annotations

import json
import pickle
import re
from pathlib import Path

import pytest
import torch

from tmsp.checkpoint import META, WEIGHTS, load_checkpoint, save_checkpoint
from tmsp.config import ModelConfig
from tmsp.model import TMSPModel


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = TMSPModel(ModelConfig())
    model.traj_mean.fill_(0.25)
    save_checkpoint(tmp_path / "ck", model, dict(threshold=0.42))
    return tmp_path / "ck", model


def test_round_trip_is_exact(saved):
    folder, model = saved
    loaded, meta = load_checkpoint(folder)
    assert meta["threshold"] == 0.42 and meta["format_version"] == 1
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[k], v, rtol=0, atol=0)
    assert not loaded.training


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing"):
        load_checkpoint(tmp_path)


def test_truncated_weights(saved):
    folder, _ = saved
    data = (folder / WEIGHTS).read_bytes()
    (folder / WEIGHTS).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable safetensors"):
        load_checkpoint(folder)


class Payload:
    """Unpickling this runs code: it creates ``marker``."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_pickle_is_refused_and_its_payload_never_runs(saved, tmp_path):
    folder, model = saved
    marker = tmp_path / "payload_ran"
    (folder / WEIGHTS).write_bytes(pickle.dumps({"weights": model.state_dict(), "payload": Payload(marker)}))
    with pytest.raises(ValueError, match=re.escape(f"{folder / WEIGHTS} is not a readable safetensors file (")):
        load_checkpoint(folder)
    assert not marker.exists()
    pickle.loads((folder / WEIGHTS).read_bytes())  # the payload is real: unpickling would have run it
    assert marker.exists()


def test_config_that_does_not_match_weights(saved):
    folder, _ = saved
    meta = json.loads((folder / META).read_text())
    meta["model"]["d_model"] = 128
    (folder / META).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="does not match its config"):
        load_checkpoint(folder)


def test_a_config_far_larger_than_its_weights_is_refused_before_any_model_is_built(saved, monkeypatch):
    import tmsp.checkpoint as checkpoint

    folder, _ = saved
    meta = json.loads((folder / META).read_text())
    meta["model"]["ff_dim"] = 1_500_000  # ~0.8 billion parameters, ~3 GB if it were built
    (folder / META).write_text(json.dumps(meta))
    built = []

    class Recording(checkpoint.TMSPModel):
        def __init__(self, cfg):
            super().__init__(cfg)
            built.append(next(self.parameters()).device.type)

    monkeypatch.setattr(checkpoint, "TMSPModel", Recording)
    with pytest.raises(ValueError, match="does not match its config: missing \\[\\], unexpected \\[\\], wrong shapes \\["):
        load_checkpoint(folder)
    assert built == ["meta"]  # its shapes were read without memory; no real model was made


def test_newer_format_and_unknown_keys(saved):
    folder, _ = saved
    meta = json.loads((folder / META).read_text())
    (folder / META).write_text(json.dumps({**meta, "format_version": 7}))
    with pytest.raises(ValueError, match="not supported"):
        load_checkpoint(folder)
    meta["model"]["attention_sinks"] = 4
    (folder / META).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="unknown model config keys"):
        load_checkpoint(folder)
