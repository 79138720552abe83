"""The collector end to end on the real simulator: a short collection, resume after SIGKILL, the Ray backend."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tmsp.data import TMSPDataset
from tmsp.storage import read_shard

pytestmark = pytest.mark.sim
REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "scripts" / "collect_dataset.py"


def collect_args(out: Path, scenes: int, env_ids=("TMSPPick-v1",), candidates=("expert", "failure")) -> list[str]:
    return ["--out", str(out), "--scenes", str(scenes), "--seed", "7", "--scenes-per-shard", "1", "--no-progress",
            "--env-ids", *env_ids, "--candidates", *candidates]


def collect_cmd(out: Path, scenes: int, **kwargs) -> list[str]:
    return [sys.executable, str(SCRIPT), *collect_args(out, scenes, **kwargs)]


SMALL = dict(scenes=4, env_ids=("TMSPPick-v1", "TMSPPlace-v1", "TMSPPush-v1"), candidates=("expert", "expert", "failure", "failure"))


def shard_contents(root: Path) -> dict[str, list]:
    out = {}
    for path in sorted(root.glob("*.h5")):
        out[path.name] = [
            (sc.seed, sc.instruction, [(s.mode, s.label, s.planned.tobytes(), s.executed.tobytes()) for s in sc.samples],
             sc.frame.tobytes())
            for sc in read_shard(path)
        ]
    return out


@pytest.fixture(scope="module")
def small_collection(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "ds"
    cmd = collect_cmd(out, **SMALL)
    done = subprocess.run(cmd, cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, done.stdout


def test_small_collection_is_real_and_labelled(small_collection):
    out, stdout = small_collection
    assert "collected 16 samples" in stdout
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and manifest["splits"]["train"]["samples"] == 8
    assert set(manifest["per_family"]) == {"pick", "place", "push"}
    assert manifest["packages"]["mani-skill"] == "3.0.1"
    assert len(manifest["shard_sha256"]) == 4
    assert_checksums_are_the_files(out)
    items = [it for split in ("train", "val", "test") for it in TMSPDataset(out, split)]
    assert len(items) == 16
    for it in items:
        assert it["image"].std() > 20 and len(np.unique(it["image"])) > 100
    expert = [it["label"] for it in items if it["mode"] == "expert"]
    failed = [it["label"] for it in items if it["mode"] != "expert"]
    assert np.mean(expert) >= 0.8
    assert np.mean(failed) <= 0.35
    # Same frame, different trajectories, different labels: the model has to read the trajectory.
    by_scene = {}
    for it in items:
        by_scene.setdefault(it["seed"], set()).add(it["label"])
    assert any(len(labels) == 2 for labels in by_scene.values())


class FailOnce:
    """A candidate factory whose first call, over all processes, raises (the one that creates
    ``marker``); the others build ``inner``'s policy."""

    def __init__(self, marker: str, inner):
        self.marker, self.inner = marker, inner

    def __call__(self, env, rng):
        try:
            os.close(os.open(self.marker, os.O_CREAT | os.O_EXCL))
        except FileExistsError:
            return self.inner(env, rng)
        raise RuntimeError("a simulator crash in the first shard task")


def test_ray_backend_retries_a_failed_shard_and_collects_the_local_backends_shards(small_collection, tmp_path):
    """The train shards are the reference's, so Ray resumes the folder with the val and test shards:
    two shards on two workers, the first task to run raising once."""
    from agents.factories import CandidateSlotsFactory
    from scripts.collect_dataset import parse_args
    from tmsp_gym.collect import collect

    reference, _ = small_collection
    out, marker = tmp_path / "ray", tmp_path / "failed-once"
    out.mkdir()
    for shard in reference.glob("train-*.h5"):
        shutil.copy(shard, out / shard.name)
    cfg = parse_args([*collect_args(out, **SMALL), "--backend", "ray", "--workers", "2"])  # a local Ray of 2 CPUs
    summary = collect(cfg, FailOnce(str(marker), CandidateSlotsFactory(cfg.candidates)))
    assert marker.exists() and (summary["shards_collected"], summary["shards_skipped"]) == (2, 2)
    assert summary["samples_collected"] == 8
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] and manifest["config"]["backend"] == "ray"
    assert_checksums_are_the_files(out)
    assert shard_contents(out) == shard_contents(reference)  # the same frames, chunks and labels
    assert not (out / "collect.lock").exists()


def assert_checksums_are_the_files(root: Path) -> None:
    """The manifest records each listed shard's SHA-256, that of the file on disk."""
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["shard_sha256"] == {
        n: hashlib.sha256((root / n).read_bytes()).hexdigest() for n in manifest["shards"]
    }


POLL_S = 0.005  # how often the kill test looks at the output folder (1 ms while a shard write is awaited)


class Watched:
    """A collection in a subprocess, watched through its output folder and killed at a chosen moment.

    The kill is a SIGSTOP first, so the folder can be checked with the collector frozen, then a
    SIGKILL: what the check saw is exactly what the kill left."""

    def __init__(self, out: Path):
        self.out = out
        self.proc = subprocess.Popen(collect_cmd(out, **SMALL), cwd=REPO, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def names(self) -> set[str]:
        return set(os.listdir(self.out))

    def listed(self) -> int:
        """Shards the manifest lists (0 without one; it is replaced atomically, so always whole)."""
        path = self.out / "manifest.json"
        return len(json.loads(path.read_text())["shards"]) if path.exists() else 0

    def wait(self, until, poll_s: float = POLL_S, timeout_s: float = 300.0) -> float:
        """Poll until ``until()`` holds; the monotonic time it was seen. Fails if the collector ends first."""
        deadline = time.monotonic() + timeout_s
        while not until():
            assert self.proc.poll() is None, f"the collector ended (exit {self.proc.returncode}) before the kill"
            assert time.monotonic() < deadline, "the collector made no progress"
            time.sleep(poll_s)
        return time.monotonic()

    def stop(self) -> None:
        """SIGSTOP, returning once the collector is stopped (a signal lands asynchronously)."""
        os.kill(self.proc.pid, signal.SIGSTOP)
        stat = Path(f"/proc/{self.proc.pid}/stat")
        while stat.read_text().rsplit(")", 1)[1].split()[0] != "T":
            time.sleep(0.0005)

    def resume(self) -> None:
        os.kill(self.proc.pid, signal.SIGCONT)

    def kill(self) -> None:
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()


def kill_in_start_up(out: Path, rng: np.random.Generator) -> None:
    """Kill before the collector has written anything (imports and start-up take several seconds)."""
    run = Watched(out)
    moment = time.monotonic() + rng.uniform(0.3, 1.5)
    run.wait(lambda: bool(run.names()) or time.monotonic() >= moment)
    run.stop()
    assert run.names() == set(), f"the collector wrote {run.names()} before the kill moment"
    run.kill()


def kill_inside_a_shard_write(out: Path, shards: list[str], rng: np.random.Generator) -> int:
    """Kill while a shard drawn from the first two is being written (its .tmp exists); returns its
    index. A kill that comes after the rename (the write takes ~10 ms) goes to the next shard."""
    run = Watched(out)
    for k in range(int(rng.integers(0, 2)), len(shards) - 1):
        tmp = f"{shards[k]}.tmp"
        run.wait(lambda tmp=tmp: tmp in run.names(), poll_s=0.001)  # the write lasts ~10 ms
        time.sleep(rng.uniform(0, 0.001))
        run.stop()
        if tmp in run.names():
            run.kill()
            names = run.names()
            assert tmp in names and shards[k] not in names  # the kill landed inside the write
            return k
        run.resume()
    run.kill()
    raise AssertionError("no kill landed inside a shard write")


def kill_between_shards(out: Path, done: int, shards: list[str], rng: np.random.Generator) -> int:
    """Kill after the manifest lists ``listed`` shards (drawn: 1 or 2 more than ``done``) and before
    the next shard's .tmp appears, at a drawn fraction of the previous shard's time; returns ``listed``."""
    run = Watched(out)
    listed = min(done + int(rng.integers(1, 3)), len(shards) - 1)
    before = run.wait(lambda: run.listed() >= listed - 1)
    since = run.wait(lambda: run.listed() >= listed)
    moment = since + rng.uniform(0.05, 0.3) * (since - before)
    run.wait(lambda: any(n.endswith(".h5.tmp") for n in run.names()) or time.monotonic() >= moment)
    run.stop()
    assert not [n for n in run.names() if n.endswith(".tmp")], "the next shard began before the kill moment"
    assert run.listed() == listed and {n for n in run.names() if n.endswith(".h5")} == set(shards[:listed])
    run.kill()
    return listed


def assert_what_a_kill_leaves_validates(out: Path) -> None:
    from tmsp.validate import validate_dataset

    report = validate_dataset(out, allow_incomplete=True)
    assert report["ok"], report["problems"]
    if (out / "manifest.json").exists():
        assert_checksums_are_the_files(out)
    else:
        assert "no manifest yet: nothing complete" in report["summary"]


def test_sigkill_at_moments_of_the_runs_progress_then_resume_gives_the_same_dataset(small_collection, tmp_path):
    """Kills (a) in start-up, (b) inside a shard write, (c) between shards; each leaves a folder that
    validates; the resumed run writes the uninterrupted reference's shards."""
    from tmsp.validate import validate_dataset

    reference, _ = small_collection
    shards = json.loads((reference / "manifest.json").read_text())["shards"]  # in the order collected
    killed = tmp_path / "killed"
    killed.mkdir()
    rng = np.random.default_rng(0)
    kill_in_start_up(killed, rng)
    assert_what_a_kill_leaves_validates(killed)
    done = kill_inside_a_shard_write(killed, shards, rng)
    assert_what_a_kill_leaves_validates(killed)
    kill_between_shards(killed, done, shards, rng)
    assert_what_a_kill_leaves_validates(killed)
    resumed = subprocess.run(collect_cmd(killed, **SMALL), cwd=REPO, stdin=subprocess.DEVNULL,
                             capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert not list(killed.glob("*.tmp"))
    report = validate_dataset(killed)
    assert report["ok"] and report["checksums"] == dict(recorded=4, verified=4, shards=4)
    assert_checksums_are_the_files(killed)
    assert shard_contents(killed) == shard_contents(reference)


def test_bc_candidates_are_the_policy_proposals_and_repeat_by_seed(tmp_path):
    runs = []
    for name in ("a", "b"):  # two fresh commands: a run inside the test process, after other tests, gave other bits
        out = tmp_path / name
        subprocess.run(collect_cmd(out, 1, env_ids=("TMSPPlace-v1",), candidates=("bc", "bc_sample", "bc_sample")),
                       cwd=REPO, stdin=subprocess.DEVNULL, check=True, capture_output=True, timeout=600)
        runs.append(shard_contents(out))
    assert runs[0] == runs[1]  # the sampled proposals draw from the scene seed only
    (samples,) = [sc[2] for shard in runs[0].values() for sc in shard]
    assert [s[0] for s in samples] == ["bc", "bc_sample", "bc_sample"]
    assert len({s[2] for s in samples}) >= 2  # sampling moves the target


def lead_in_scene(lead_in: str, seed: int):
    """(reset frame, state failed after the lead-in?, scene) from a fresh env, as the collector makes one per shard."""
    import tmsp_gym  # noqa: F401  (registers the tasks)
    from agents.factories import CandidateSlotsFactory, LeadInFactory
    from tmsp_gym.collect import CollectConfig, collect_scene, run_lead_in
    from tmsp_gym.make import make_env
    from tmsp_gym.sim import render_frame

    env = make_env("TMSPPlace-v1", camera_size=128)
    try:
        cfg = CollectConfig(out="unused", candidates=("expert",), lead_in=lead_in)
        env.reset(seed=seed)
        before, _, _ = render_frame(env)
        with pytest.raises(ValueError, match="lead-ins are"):
            LeadInFactory("expert")
        policy = LeadInFactory(lead_in)(env, np.random.default_rng(seed))
        assert run_lead_in(env, policy, cfg.settle_steps) > 0
        failed = not env.unwrapped.evaluate()["success"][0]
        return before, failed, collect_scene(env, seed, cfg, {}, CandidateSlotsFactory(cfg.candidates), LeadInFactory(lead_in))
    finally:
        env.close()


def assert_the_scene_starts_after_a_failure(before, failed, scene) -> None:
    assert failed
    assert np.abs(scene.frame.astype(int) - before).max() > 0  # the frame is of the state the lead-in left
    assert scene.samples[0].mode == "expert" and np.isfinite(scene.samples[0].planned).all()


def test_a_noisy_expert_lead_in_leaves_a_failed_state_and_the_scene_starts_there():
    """(Its repeat by seed in a fresh env: test_grounding.py's lead-in test, a collected frame against a fresh env's.)"""
    assert_the_scene_starts_after_a_failure(*lead_in_scene("noisy_expert", 11))


def test_a_learned_lead_in_leaves_a_failed_state_and_repeats_by_seed_in_a_fresh_env():
    before, failed, scene = lead_in_scene("bc", 11)
    assert_the_scene_starts_after_a_failure(before, failed, scene)
    _, _, again = lead_in_scene("bc", 11)
    assert np.array_equal(scene.frame, again.frame)
