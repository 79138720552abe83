"""Shared fixtures. Simulation tests are marked ``sim``; they need the project's Vulkan driver."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
# Session fixtures that cost a simulation: the tests using one run in one process (see below).
SHARED_FIXTURES = ("place_collection",)


@pytest.fixture(scope="session")
def tmsp_gym_module():
    import tmsp_gym

    return tmsp_gym


@pytest.fixture(scope="module")
def sim_env_factory(tmsp_gym_module):
    """Make envs once per test module and close them at the end."""
    envs = []

    def make(env_id: str, **kwargs):
        env = tmsp_gym_module.make_env(env_id, **kwargs)
        envs.append(env)
        return env

    yield make
    for env in envs:
        env.close()


@pytest.fixture(scope="session")
def place_collection(tmp_path_factory) -> Path:
    """A real 2-scene TMSPPlace collection (seed 7; candidates expert, expert, failure), made by the
    script. Read-only: a test that writes into a dataset copies it first."""
    out = tmp_path_factory.mktemp("place") / "ds"
    cmd = [sys.executable, str(REPO / "scripts" / "collect_dataset.py"), "--out", str(out), "--scenes", "2", "--seed", "7",
           "--scenes-per-shard", "1", "--no-progress", "--env-ids", "TMSPPlace-v1", "--candidates", "expert", "expert", "failure"]
    done = subprocess.run(cmd, cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return out


def pytest_collection_modifyitems(items):
    """Under pytest-xdist's ``--dist loadgroup`` (``make test``) the tests of a module that share a
    module-scoped fixture (a collection, a benchmark run, a built wheel, an env) run in one process,
    so the fixture is made once, and so do the tests sharing one of ``SHARED_FIXTURES``; every other
    test goes to whichever process is free."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs if info is not None else {}
        shared = [name for name in SHARED_FIXTURES if name in defs]
        if shared:
            item.add_marker(pytest.mark.xdist_group(shared[0]))
        elif any(d.scope == "module" for group in defs.values() for d in group):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
