"""Shared fixtures. Simulation tests are marked ``sim``; they need the project's Vulkan driver."""

from __future__ import annotations

from pathlib import Path

import pytest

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
    script's main in this process. Read-only: a test that writes into a dataset copies it first."""
    from scripts.collect_dataset import main
    from tmsp.cli import run_main

    out = tmp_path_factory.mktemp("place") / "ds"
    argv = ["--out", str(out), "--scenes", "2", "--seed", "7", "--scenes-per-shard", "1", "--no-progress",
            "--env-ids", "TMSPPlace-v1", "--candidates", "expert", "expert", "failure"]
    assert run_main(main, argv) == 0
    return out


def pytest_collection_modifyitems(items):
    """Under pytest-xdist's ``--dist loadgroup`` (``make test``) the tests of a module that share a
    module-scoped fixture (a collection, a benchmark run, a built wheel, an env) run in one process,
    so the fixture is made once, and so do the tests sharing one of ``SHARED_FIXTURES``; every other
    test goes to whichever process is free.

    The costly work goes first: these groups, then the other simulation tests, then the rest (kept in
    file order within each). A process that is free takes the next test, so the quick ones at the
    end even out the two processes' finish instead of one waiting on the other's last simulation."""
    for item in items:
        group = shared_group(item)
        if group is not None:
            item.add_marker(pytest.mark.xdist_group(group))
    items.sort(key=lambda item: 0 if item.get_closest_marker("xdist_group") else 1 if item.get_closest_marker("sim") else 2)


def shared_group(item) -> str | None:
    """The xdist group of a test that shares a costly fixture with others; None for one that does not."""
    info = getattr(item, "_fixtureinfo", None)
    defs = info.name2fixturedefs if info is not None else {}
    shared = [name for name in SHARED_FIXTURES if name in defs]
    if shared:
        return shared[0]
    if any(d.scope == "module" for group in defs.values() for d in group):
        return item.module.__name__
    return None
