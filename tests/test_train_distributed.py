"""Data-parallel training under torchrun (gloo, 2 CPU processes) equals one process's, with dropout 0."""

from __future__ import annotations

import csv
import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

import tmsp.train
from tests.test_data import make_dataset
from tmsp.config import ModelConfig, TrainConfig
from tmsp.distributed import DistContext, context_from_env, rank_part, seed_rank
from tmsp.features import load_or_extract
from tmsp.train import train
from tmsp.train_state import STATE_FILE

ROOT = Path(__file__).resolve().parents[1]
EPOCHS = 3
# The summed gradients equal one process's to float summation order (~1e-7 relative), but AdamW
# divides each coordinate by its own gradient's size, so on near-zero coordinates (attention key
# biases, say) that noise moves weights by a fraction of lr=3e-4: measured here at 2e-5 for batch 6.
# Averaging the parts as DDP does (not weighting them by their share) differs by 5e-4.
ATOL = 1e-4


def tiny_dataset(root: Path) -> Path:
    """9 train samples (3 scenes x 3): no batch size that 2 processes share fills the last batch."""
    root.mkdir(exist_ok=True)
    make_dataset(root, frame_size=128, k=3)
    return root


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    root = tiny_dataset(tmp_path_factory.mktemp("ds"))
    for split in ("train", "val", "test"):
        load_or_extract(root, split)
    return root


def config(data: Path, out: Path, batch_size: int, **overrides) -> TrainConfig:
    """What scripts/train_tmsp.py builds from ``args(...)``: dropout 0, so one process can match two."""
    options = {**dict(epochs=EPOCHS, patience=EPOCHS, num_threads=1, progress=False), **overrides}
    return TrainConfig(data=str(data), out=str(out), batch_size=batch_size,
                       model=ModelConfig.for_variant("full", dropout=0.0), **options)


def torchrun(data: Path, out: Path, batch_size: int, nproc: int = 2) -> subprocess.CompletedProcess:
    with socket.socket() as s:  # a free port for the rendezvous
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", str(nproc), "--master_addr",
            "127.0.0.1", "--master_port", str(port), str(ROOT / "scripts" / "train_tmsp.py"), "--data", str(data),
            "--out", str(out), "--epochs", str(EPOCHS), "--patience", str(EPOCHS), "--batch-size", str(batch_size),
            "--threads", "1", "--set", "dropout=0", "--no-progress", "-v"]
    proc = subprocess.run(args, cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return proc


def log_rows(out: Path) -> list[dict[str, str]]:
    return list(csv.DictReader(open(out / "log.csv")))


def assert_same_weights(out: Path, reference_out: Path) -> float:
    """out/best and the model weights in out/last equal the reference's to ATOL; the largest difference."""
    worst = 0.0
    for file, prefix in (("best/model.safetensors", ""), (f"last/{STATE_FILE}", "model/")):
        got, want = load_file(str(out / file)), load_file(str(reference_out / file))
        keys = [k for k in want if k.startswith(prefix)]
        assert keys and set(keys) == {k for k in got if k.startswith(prefix)}
        for k in keys:
            torch.testing.assert_close(got[k], want[k], rtol=0, atol=ATOL, msg=f"{file}: {k}")
            worst = max(worst, float((got[k].double() - want[k].double()).abs().max()))
    return worst


def assert_same_log(out: Path, reference_out: Path) -> None:
    rows, reference = log_rows(out), log_rows(reference_out)
    assert [r["epoch"] for r in rows] == [r["epoch"] for r in reference]
    for row, ref in zip(rows, reference):
        for key in ("train_loss", "val_loss"):
            assert float(row[key]) == pytest.approx(float(ref[key]), abs=2e-5), (row["epoch"], key)


def test_two_processes_train_as_one_and_only_rank_0_writes(tmp_path):
    """Batch 6 of 9 samples: the last global batch (3) splits 2 + 1, so each part's loss must weigh by
    its share. The dataset has no cached features yet: rank 0 extracts them, rank 1 reads its cache."""
    data = tiny_dataset(tmp_path / "ds")
    proc = torchrun(data, tmp_path / "ddp", batch_size=6)
    reference = train(config(data, tmp_path / "one", batch_size=6))
    out = tmp_path / "ddp"
    assert_same_weights(out, tmp_path / "one")
    assert_same_log(out, tmp_path / "one")
    results = json.loads((out / "results.json").read_text())
    assert results["best_epoch"] == reference["best_epoch"]
    assert results["test"]["overall"]["confusion"] == reference["test"]["overall"]["confusion"]
    # Rank 0 alone wrote: one header, each epoch once, one summary line, no temporary file anywhere.
    assert (out / "log.csv").read_text().count("epoch,") == 1 and len(log_rows(out)) == EPOCHS
    assert [line for line in proc.stdout.splitlines() if "best epoch" in line] == [proc.stdout.strip()]
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    events = [f for f in files if f.startswith("events.out.tfevents.")]
    assert len(events) == 1  # TensorBoard's, beside log.csv, from rank 0 alone
    assert sorted(set(files) - set(events)) == ["best/config.json", "best/model.safetensors", f"last/{STATE_FILE}",
                                                "log.csv", "results.json"]
    features = sorted(p.name.split("-")[0] + p.suffix for p in (data / "features").iterdir())
    assert features == sorted(f"{s}{x}" for s in ("train", "val", "test") for x in (".json", ".safetensors"))


class Killed(Exception):
    """Stands for a kill after an epoch's state was saved."""


def test_torchrun_resumes_a_killed_run(cached, tmp_path, monkeypatch):
    """Batch 4 of 9 samples: the last global batch (1) leaves rank 1 nothing to back-propagate.
    A one-process run killed after epoch 0 continues under torchrun as it would have alone."""
    reference = train(config(cached, tmp_path / "one", batch_size=4))
    real_save = tmsp.train.save_train_state

    def save_then_die(folder, state, *args):
        path = real_save(folder, state, *args)
        if state.epoch == 0:
            raise Killed
        return path

    monkeypatch.setattr(tmsp.train, "save_train_state", save_then_die)
    out = tmp_path / "resumed"
    with pytest.raises(Killed):
        train(config(cached, out, batch_size=4))
    monkeypatch.undo()
    proc = torchrun(cached, out, batch_size=4)
    assert proc.stderr.count("resuming") == 1  # rank 0 logs it; both ranks restored the state
    assert_same_weights(out, tmp_path / "one")
    assert_same_log(out, tmp_path / "one")
    assert json.loads((out / "results.json").read_text())["best_epoch"] == reference["best_epoch"]


def test_batch_size_must_divide_by_the_world_size(cached, tmp_path, monkeypatch):
    for key, value in dict(WORLD_SIZE="2", RANK="0", LOCAL_RANK="0").items():
        monkeypatch.setenv(key, value)
    with pytest.raises(ValueError, match=r"batch_size \(5\) must be divisible by the number of processes "
                                         r"\(WORLD_SIZE=2\)"):
        train(config(cached, tmp_path / "odd", batch_size=5))
    assert not (tmp_path / "odd").exists()


def test_context_from_env():
    assert context_from_env({}) == DistContext() and context_from_env({"WORLD_SIZE": "1"}).world_size == 1
    ctx = context_from_env(dict(WORLD_SIZE="3", RANK="2", LOCAL_RANK="0"))
    assert (ctx.rank, ctx.world_size, ctx.is_main) == (2, 3, False)
    with pytest.raises(ValueError, match="RANK is not set"):
        context_from_env(dict(WORLD_SIZE="2", LOCAL_RANK="0"))
    with pytest.raises(ValueError, match=r"RANK must be in \[0, WORLD_SIZE=2\), got 2"):
        context_from_env(dict(WORLD_SIZE="2", RANK="2", LOCAL_RANK="0"))


@pytest.mark.parametrize(("n", "parts"), [(6, [[0, 1, 2], [3, 4, 5]]), (3, [[0, 1], [2]]), (1, [[0], []])])
def test_rank_parts_cover_the_global_batch_in_order(n, parts):
    idx = torch.arange(n)
    assert [rank_part(DistContext(rank=r, world_size=2), idx).tolist() for r in range(2)] == parts
    assert rank_part(DistContext(), idx).tolist() == list(range(n))


def test_each_rank_draws_its_own_dropout_stream_and_epochs_restart_it():
    def draws(ctx: DistContext, epoch: int) -> torch.Tensor:
        torch.manual_seed(123)  # whatever the RNG held before (out/last holds rank 0's only)
        seed_rank(ctx, seed=0, epoch=epoch)
        return torch.rand(4)

    rank0, rank1 = DistContext(rank=0, world_size=2), DistContext(rank=1, world_size=2)
    assert torch.equal(draws(rank1, 3), draws(rank1, 3))
    assert not torch.equal(draws(rank0, 3), draws(rank1, 3)) and not torch.equal(draws(rank1, 3), draws(rank1, 4))
    torch.manual_seed(123)
    expected = torch.rand(4)
    assert torch.equal(draws(DistContext(), 3), expected)  # one process keeps its stream
