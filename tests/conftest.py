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
