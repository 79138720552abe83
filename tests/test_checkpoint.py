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
    with pytest.raises(FileNotFoundError) as error:
        load_checkpoint(tmp_path)
    assert str(error.value) == (f"checkpoint file {tmp_path / WEIGHTS} is missing (expected {WEIGHTS} and {META} "
                                f"in {tmp_path})")
    save_checkpoint(tmp_path / "ck", TMSPModel(ModelConfig()), {})
    (tmp_path / "ck" / META).unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(f"checkpoint file {tmp_path / 'ck' / META} is missing")):
        load_checkpoint(tmp_path / "ck")


def test_truncated_weights(saved):
    folder, _ = saved
    data = (folder / WEIGHTS).read_bytes()
    (folder / WEIGHTS).write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=re.escape(f"{folder / WEIGHTS} is not a readable safetensors file (")):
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


@pytest.mark.parametrize("change", [dict(d_model=128), dict(decoder_layers=1), dict(decoder_layers=3)])
def test_config_that_does_not_match_weights(saved, change):
    folder, model = saved
    meta = json.loads((folder / META).read_text())
    meta["model"].update(change)
    (folder / META).write_text(json.dumps(meta))
    saved_state, other = model.state_dict(), TMSPModel(ModelConfig(**meta["model"])).state_dict()
    missing, unexpected = sorted(set(other) - set(saved_state)), sorted(set(saved_state) - set(other))
    wrong = sorted(k for k in set(other) & set(saved_state) if other[k].shape != saved_state[k].shape)
    assert missing or unexpected or wrong
    with pytest.raises(ValueError) as error:
        load_checkpoint(folder)
    assert str(error.value) == (f"{folder / WEIGHTS} does not match its config: missing {missing[:5]}, unexpected "
                                f"{unexpected[:5]}, wrong shapes {wrong[:5]}")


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


def test_weights_whose_header_does_not_match_are_refused_before_their_data_is_read(saved, monkeypatch):
    import tmsp.checkpoint as checkpoint

    folder, _ = saved
    meta = json.loads((folder / META).read_text())
    meta["model"]["ff_dim"] += 1
    (folder / META).write_text(json.dumps(meta))
    read = []
    monkeypatch.setattr(checkpoint, "load_file", lambda path: read.append(path))
    with pytest.raises(ValueError, match="does not match its config: missing \\[\\], unexpected \\[\\], wrong shapes \\["):
        load_checkpoint(folder)
    assert read == []  # the header alone was read


def test_a_weights_file_over_the_cap_is_refused_before_it_is_read(saved, monkeypatch):
    import tmsp.checkpoint as checkpoint

    folder, _ = saved
    size = (folder / WEIGHTS).stat().st_size
    monkeypatch.setattr(checkpoint, "MAX_WEIGHTS_BYTES", size - 1)
    monkeypatch.setattr(checkpoint, "safe_open", lambda *a, **k: pytest.fail("the file was opened"))
    with pytest.raises(ValueError) as error:
        load_checkpoint(folder)
    assert str(error.value) == (f"{folder / WEIGHTS} holds {size:,} bytes, more than the {size - 1:,} a checkpoint "
                                f"may hold")


def test_newer_format_and_unknown_keys(saved):
    folder, _ = saved
    meta = json.loads((folder / META).read_text())
    (folder / META).write_text(json.dumps({**meta, "format_version": 7}))
    with pytest.raises(ValueError) as error:
        load_checkpoint(folder)
    assert str(error.value) == f"{folder / META}: checkpoint format 7 is not supported (this code reads <= 1)"
    meta["model"].update(attention_sinks=4, rope=True)
    (folder / META).write_text(json.dumps(meta))
    with pytest.raises(ValueError) as error:
        load_checkpoint(folder)
    assert str(error.value) == "unknown model config keys ['attention_sinks', 'rope'] (a newer checkpoint?)"


@pytest.mark.parametrize(("key", "bad", "message"), [
    ("threshold", float("nan"), "checkpoint: 'threshold' must be a number in [0, 1], got nan"),
    ("threshold", 1.5, "checkpoint: 'threshold' must be a number in [0, 1], got 1.5"),
    ("threshold", True, "checkpoint: 'threshold' must be a number in [0, 1], got True"),
    ("threshold", "high", "checkpoint: 'threshold' must be a number in [0, 1], got 'high'"),
    ("raise_per_failure", float("nan"), "checkpoint 'raise_per_failure' must be a finite number >= 0 (logit units), got nan"),
    ("raise_per_failure", -1.0, "checkpoint 'raise_per_failure' must be a finite number >= 0 (logit units), got -1.0"),
    ("raise_per_failure", "high", "checkpoint 'raise_per_failure' must be a finite number >= 0 (logit units), got 'high'"),
])
def test_a_threshold_or_raise_that_is_out_of_range_is_refused_on_load(saved, key, bad, message):
    from tmsp.predictor import TMSPPredictor

    folder, _ = saved
    meta = json.loads((folder / META).read_text())
    (folder / META).write_text(json.dumps({**meta, key: bad}))  # NaN is written as JSON's NaN
    with pytest.raises(ValueError) as error:
        TMSPPredictor.from_pretrained(folder)  # refused before the encoders are built
    assert str(error.value) == message


def test_an_absent_threshold_or_raise_reads_as_its_default():
    from tmsp.predictor import TMSPPredictor

    predictor = TMSPPredictor(TMSPModel(ModelConfig()), {}, image_encoder=object(), text_encoder=object())
    assert (predictor.threshold, predictor.raise_per_failure) == (0.5, 0.0)


# ----- the pair: a kill leaves the old pair or the new one ---------------------------------------
class Killed(BaseException):
    """Raised in place of a save's step, as a SIGKILL just before it would stop the save."""


SAVE_STEPS = ("tmsp.checkpoint.save_file", "tmsp.checkpoint.fsync_path", "os.rename", "shutil.rmtree")


def kill_at(monkeypatch, k: int, steps: tuple[str, ...] = SAVE_STEPS) -> list[str]:
    """Make the ``k``-th call (from 0) of a save's ``steps`` raise ``Killed``; returns the steps called."""
    calls: list[str] = []
    for target in steps:
        module, name = target.rsplit(".", 1)
        real = getattr(__import__(module, fromlist=[name]), name)

        def step(*args, _real=real, _target=target, **kwargs):
            calls.append(_target)
            if len(calls) - 1 == k:
                raise Killed(_target)
            return _real(*args, **kwargs)

        monkeypatch.setattr(target, step)
    return calls


def marked(n: float) -> TMSPModel:
    """A model whose weights carry ``n`` (its traj_mean), saved with metadata ``n``: a pair is whole
    when the two agree."""
    model = TMSPModel(ModelConfig())
    model.traj_mean.fill_(n)
    return model


def loaded_mark(folder: Path) -> float:
    model, meta = load_checkpoint(folder)
    assert float(model.traj_mean[0]) == meta["n"], "weights of one save with metadata of another"
    return meta["n"]


EXTRAS = {"vocabulary.json": '["red"]', "locator/locator.json": "{}"}  # other files of a predictor folder


def write_extras(folder: Path) -> None:
    for name, text in EXTRAS.items():
        (folder / name).parent.mkdir(exist_ok=True)
        (folder / name).write_text(text)


def extras_of(folder: Path) -> dict[str, str]:
    return {name: (folder / name).read_text() for name in EXTRAS if (folder / name).is_file()}


def test_a_save_keeps_the_folders_other_files_and_leaves_nothing_beside_it(tmp_path):
    folder = tmp_path / "ck"
    save_checkpoint(folder, marked(1.0), dict(n=1.0))
    write_extras(folder)
    (folder / "locator" / "link").symlink_to("locator.json")
    save_checkpoint(folder, marked(2.0), dict(n=2.0))
    assert loaded_mark(folder) == 2.0 and extras_of(folder) == EXTRAS
    assert (folder / "locator" / "link").readlink() == Path("locator.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
    assert sorted(p.name for p in folder.iterdir()) == [META, "locator", WEIGHTS, "vocabulary.json"]
    link = tmp_path / "link"  # a symlinked folder is written where it points; the link stays
    link.symlink_to(folder)
    assert save_checkpoint(link, marked(3.0), dict(n=3.0)) == link
    assert link.is_symlink() and loaded_mark(folder) == 3.0 and sorted(p.name for p in tmp_path.iterdir()) == ["ck", "link"]
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match=re.escape(f"{tmp_path / 'file'} is a file, not a checkpoint folder")):
        save_checkpoint(tmp_path / "file", marked(4.0), dict(n=4.0))


def test_a_save_into_the_working_folder_is_refused(tmp_path, monkeypatch):
    save_checkpoint(tmp_path / "ck", marked(1.0), dict(n=1.0))
    monkeypatch.chdir(tmp_path / "ck")
    with pytest.raises(ValueError) as error:
        save_checkpoint(".", marked(2.0), dict(n=2.0))
    assert str(error.value) == (f"cannot write a checkpoint into {tmp_path / 'ck'}: it holds the working folder; "
                                f"name a folder inside it")
    assert loaded_mark(Path(".")) == 1.0 and sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


@pytest.mark.parametrize("existing", [True, False], ids=["over-a-saved-pair", "first-save"])
def test_a_save_killed_at_any_step_leaves_the_old_pair_or_the_new_one(tmp_path, monkeypatch, existing):
    def old_folder(where: Path) -> Path:
        folder = where / "ck"
        if existing:
            save_checkpoint(folder, marked(1.0), dict(n=1.0))
            write_extras(folder)
        return folder

    counted = old_folder(tmp_path / "count")
    with monkeypatch.context() as m:  # how many steps a save takes, and which
        steps = kill_at(m, -1)
        save_checkpoint(counted, marked(2.0), dict(n=2.0))
    first_rename = steps.index("os.rename")
    if existing:
        assert steps[first_rename + 1] == "os.rename"  # the swap: folder -> .ck.old, .ck.new -> folder
    outcomes = []
    for k in range(len(steps)):
        folder = old_folder(tmp_path / f"kill{k}")
        with monkeypatch.context() as m:
            kill_at(m, k)
            with pytest.raises(Killed):
                save_checkpoint(folder, marked(2.0), dict(n=2.0))
        if not existing and not folder.exists() and k <= first_rename:
            with pytest.raises(FileNotFoundError):  # killed before its only rename: never saved
                load_checkpoint(folder)
            outcomes.append(None)
        else:
            outcomes.append(loaded_mark(folder))
            if outcomes[-1] == 1.0 or folder.exists():
                assert extras_of(folder) == (EXTRAS if existing else {})
        save_checkpoint(folder, marked(3.0), dict(n=3.0))  # what the kill left does not break the next save
        assert loaded_mark(folder) == 3.0 and extras_of(folder) == (EXTRAS if existing else {})
        assert sorted(p.name for p in folder.parent.iterdir()) == ["ck"]
    done = first_rename + (2 if existing else 1)  # the step after the rename that puts the new pair in place
    before = [1.0 if existing else None] * (first_rename + 1)
    between = [2.0] if existing else []  # no folder: loads read the complete .ck.new
    assert outcomes == before + between + [2.0] * (len(steps) - done)


def test_loads_read_the_new_pair_between_the_two_renames_and_the_next_save_puts_it_in_place(tmp_path, monkeypatch):
    from tmsp.checkpoint import finish_interrupted_save, pair_folder

    folder = tmp_path / "ck"
    save_checkpoint(folder, marked(1.0), dict(n=1.0))
    write_extras(folder)
    save_checkpoint(tmp_path / "count", marked(0.0), {})
    write_extras(tmp_path / "count")  # as the folder: the same steps
    with monkeypatch.context() as m:
        steps = kill_at(m, -1)
        save_checkpoint(tmp_path / "count", marked(0.0), {})
    write_extras(tmp_path / "count")  # as the folder: the same steps
    with monkeypatch.context() as m:
        kill_at(m, steps.index("os.rename") + 1)  # after ck -> .ck.old, before .ck.new -> ck
        with pytest.raises(Killed):
            save_checkpoint(folder, marked(2.0), dict(n=2.0))
    assert not folder.exists() and pair_folder(folder) == tmp_path / ".ck.new"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".ck.new", ".ck.old", "count"]
    assert loaded_mark(folder) == 2.0 and extras_of(pair_folder(folder)) == EXTRAS
    finish_interrupted_save(folder)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck", "count"]
    assert loaded_mark(folder) == 2.0 and extras_of(folder) == EXTRAS


SAVE_LOOP = """
import sys
from tmsp.checkpoint import save_checkpoint
from tmsp.config import ModelConfig
from tmsp.model import TMSPModel

model, n = TMSPModel(ModelConfig()), 0
while True:
    model.traj_mean.fill_(n)
    save_checkpoint(sys.argv[1], model, dict(n=n))
    print(n, flush=True)
    n += 1
"""


def test_a_sigkilled_save_loop_leaves_a_whole_pair(tmp_path):
    import os
    import random
    import signal
    import subprocess
    import sys
    import time

    folder = tmp_path / "ck"
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-c", SAVE_LOOP, str(folder)], stdout=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONPATH": str(root)})
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "0"  # saving, imports done
        time.sleep(random.uniform(0.05, 0.5))  # a few saves, then a kill in one of them
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        proc.kill()
    printed = [int(line) for line in [0, *proc.stdout.read().split()]]
    assert loaded_mark(folder) in (printed[-1], printed[-1] + 1)  # the last finished save, or the one killed after its swap
    save_checkpoint(folder, marked(-1.0), dict(n=-1.0))
    assert loaded_mark(folder) == -1.0 and sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
