"""Shared fixtures. Simulation tests are marked ``sim``; they need the project's Vulkan driver."""

from __future__ import annotations

import pytest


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


def pytest_collection_modifyitems(items):
    """Under pytest-xdist's ``--dist loadgroup`` (``make test``) the tests of a module that share a
    module-scoped fixture (a collection, a benchmark run, a built wheel, an env) run in one process,
    so the fixture is made once; every other test goes to whichever process is free."""
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        defs = info.name2fixturedefs.values() if info is not None else ()
        if any(d.scope == "module" for group in defs for d in group):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
