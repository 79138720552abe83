"""The resumable train state: an exact round trip without pickle, and refusals that say why."""

from __future__ import annotations

import pickle

import pytest
import torch
from safetensors import safe_open

from tmsp.config import ModelConfig, TrainConfig, config_to_dict
from tmsp.model import TMSPModel
from tmsp.train_state import (
    META_KEY,
    STATE_FILE,
    TrainState,
    config_differences,
    has_train_state,
    load_train_state,
    save_train_state,
)

SMALL = ModelConfig(d_model=16, n_heads=2, encoder_layers=1, decoder_layers=1, ff_dim=32)


def parts(seed: int = 0):
    """A model, AdamW, cosine schedule and generator, as train() builds them."""
    torch.manual_seed(seed)
    model = TMSPModel(SMALL)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=5)
    return model, opt, sched, torch.Generator().manual_seed(seed)


def step(model, opt, sched) -> None:
    """One optimisation step on a loss touching every parameter, then a scheduler step."""
    loss = sum((p.float() ** 2).sum() for p in model.parameters())
    opt.zero_grad()
    loss.backward()
    opt.step()
    sched.step()


def state_for(cfg: TrainConfig, **kwargs) -> TrainState:
    return TrainState(config=config_to_dict(cfg), data_sha256=["a" * 64], **kwargs)


@pytest.fixture
def cfg(tmp_path) -> TrainConfig:
    return TrainConfig(data="d", out=str(tmp_path / "run"), epochs=5, model=SMALL)


def test_round_trip_is_exact(tmp_path, cfg):
    model, opt, sched, gen = parts()
    for _ in range(2):
        step(model, opt, sched)
    torch.randperm(10, generator=gen), torch.rand(3)  # both RNGs moved on
    best = {k: v.clone() + 1 for k, v in model.state_dict().items()}
    saved = state_for(cfg, epoch=1, best_loss=0.25, best_epoch=0, best_weights=best)
    save_train_state(tmp_path / "last", saved, model, opt, sched, gen)
    assert has_train_state(tmp_path / "last") and not (tmp_path / "last" / (STATE_FILE + ".tmp")).exists()
    expected_rng, expected_gen = torch.get_rng_state(), gen.get_state()

    model2, opt2, sched2, gen2 = parts(seed=1)
    torch.manual_seed(123)
    back = load_train_state(tmp_path / "last", state_for(cfg), model2, opt2, sched2, gen2)
    assert (back.epoch, back.best_loss, back.best_epoch, back.stopped) == (1, 0.25, 0, False)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(model2.state_dict()[k], v, rtol=0, atol=0)
        torch.testing.assert_close(back.best_weights[k], best[k], rtol=0, atol=0)
    assert torch.equal(torch.get_rng_state(), expected_rng) and torch.equal(gen2.get_state(), expected_gen)
    assert sched2.state_dict() == sched.state_dict()
    assert opt2.param_groups[0]["betas"] == (0.9, 0.999)  # a tuple again, after JSON
    a, b = opt.state_dict(), opt2.state_dict()
    assert a["param_groups"] == b["param_groups"]
    for pid, entries in a["state"].items():
        for name, value in entries.items():
            torch.testing.assert_close(b["state"][pid][name], value, rtol=0, atol=0)
    # ... so the next steps are the same too.
    step(model, opt, sched)
    step(model2, opt2, sched2)
    for k, v in model.state_dict().items():
        torch.testing.assert_close(model2.state_dict()[k], v, rtol=0, atol=0)


def test_the_file_is_safetensors_with_json_metadata(tmp_path, cfg):
    model, opt, sched, gen = parts()
    path = save_train_state(tmp_path, state_for(cfg), model, opt, sched, gen)
    with safe_open(str(path), framework="pt") as f:
        assert '"epoch": -1' in f.metadata()[META_KEY]
        assert {k.split("/")[0] for k in f.keys()} == {"model", "rng"}  # no optimizer moments before a step
    with pytest.raises(pickle.UnpicklingError):
        pickle.loads(path.read_bytes())


def test_another_config_is_refused_naming_the_fields(tmp_path, cfg):
    model, opt, sched, gen = parts()
    save_train_state(tmp_path, state_for(cfg), model, opt, sched, gen)
    other = TrainConfig(data="d", out="elsewhere", epochs=6, lr=1e-3, num_threads=7, progress=False,
                        model=ModelConfig(**{**config_to_dict(SMALL), "dropout": 0.2}))
    with pytest.raises(ValueError, match="another train config") as info:
        load_train_state(tmp_path, state_for(other), *parts())
    message = str(info.value)
    assert "epochs (saved 5, now 6)" in message and "lr (saved 0.0003, now 0.001)" in message
    assert "model.dropout (saved 0.1, now 0.2)" in message
    fields = message.split("differing fields: ")[1].split(". Resume")[0].split("; ")
    assert [f.split(" (")[0] for f in fields] == ["epochs", "lr", "model.dropout"]  # not out, threads, progress


def test_changed_data_is_refused(tmp_path, cfg):
    model, opt, sched, gen = parts()
    save_train_state(tmp_path, state_for(cfg), model, opt, sched, gen)
    changed = TrainState(config=config_to_dict(cfg), data_sha256=["b" * 64])
    with pytest.raises(ValueError, match="datasets changed"):
        load_train_state(tmp_path, changed, *parts())


def test_truncated_state_is_refused(tmp_path, cfg):
    model, opt, sched, gen = parts()
    path = save_train_state(tmp_path, state_for(cfg), model, opt, sched, gen)
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match="not a readable train state.*--no-resume"):
        load_train_state(tmp_path, state_for(cfg), *parts())


def test_a_save_killed_at_any_step_leaves_the_last_epochs_state_or_this_ones(tmp_path, cfg, monkeypatch):
    """Tensors and JSON are one file: one rename writes them as a pair, synced before and after it."""
    from tests.test_checkpoint import Killed, kill_at

    folder = tmp_path / "last"
    model, opt, sched, gen = parts()
    steps_of = ("tmsp.train_state.save_file", "tmsp.storage.fsync_path", "os.replace")
    with monkeypatch.context() as m:
        steps = kill_at(m, -1, steps_of)
        save_train_state(folder, state_for(cfg, epoch=0), model, opt, sched, gen)
    assert steps == ["tmsp.train_state.save_file", "tmsp.storage.fsync_path", "os.replace", "tmsp.storage.fsync_path"]
    epochs = []
    for k in range(len(steps)):
        save_train_state(folder, state_for(cfg, epoch=0), model, opt, sched, gen)
        with monkeypatch.context() as m:
            kill_at(m, k, steps_of)
            with pytest.raises(Killed):
                save_train_state(folder, state_for(cfg, epoch=1), model, opt, sched, gen)
        epochs.append(load_train_state(folder, state_for(cfg), *parts()).epoch)
        save_train_state(folder, state_for(cfg, epoch=2), model, opt, sched, gen)  # a leftover .tmp is replaced
        assert load_train_state(folder, state_for(cfg), *parts()).epoch == 2
        assert sorted(p.name for p in folder.iterdir()) == [STATE_FILE]
    assert epochs == [0, 0, 0, 1]  # killed before the rename: the last epoch's state; after it: this one's


def test_config_differences_compare_as_json():
    a = dict(extra_data=("x",), model=dict(d_model=64), out="a", resume=True)
    assert config_differences(a, dict(extra_data=["x"], model=dict(d_model=64), out="b", resume=False)) == []
    assert config_differences(a, dict(extra_data=[], model=dict(d_model=32), out="a")) == [
        "extra_data (saved ['x'], now [])", "model.d_model (saved 64, now 32)"]


def test_a_field_added_since_the_state_was_saved_counts_at_its_default():
    old_run = dict(model=dict(d_model=64), out="a")  # saved before "dropout" existed
    defaults = dict(model=dict(d_model=32, dropout=0.1))
    assert config_differences(old_run, dict(model=dict(d_model=64, dropout=0.1), out="a"), defaults) == []
    assert config_differences(old_run, dict(model=dict(d_model=64, dropout=0.2), out="a"), defaults) == [
        "model.dropout (saved 0.1, now 0.2)"]


def test_next_epoch(cfg):
    assert state_for(cfg).next_epoch(3) == 0
    assert state_for(cfg, epoch=1).next_epoch(3) == 2
    assert state_for(cfg, epoch=2).next_epoch(3) is None
    assert state_for(cfg, epoch=0, stopped=True).next_epoch(3) is None
