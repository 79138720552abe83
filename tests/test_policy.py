"""tmsp_gym.policy: the chunk, and loading a user's policy factory from "package.module:factory"."""

from __future__ import annotations

import numpy as np
import pytest

from tests import user_policy
from tmsp_gym.policy import Chunk, ChunkPolicy, load_policy_factory


def test_a_spec_loads_the_factory_it_names():
    assert load_policy_factory("tests.user_policy:make_policy") is user_policy.make_policy


@pytest.mark.parametrize("spec, message", [
    ("tests.user_policy", "is named 'package.module:factory', got 'tests.user_policy'"),
    (":make_policy", "is named 'package.module:factory'"),
    ("tests.user_policy:", "is named 'package.module:factory'"),
    ("tests.no_such_module:make_policy", "module 'tests.no_such_module' not found"),
    ("tests.user_policy:make_polcy", "has no attribute 'make_polcy'; expected a callable"),
    ("tests.user_policy:NOT_CALLABLE", "'NOT_CALLABLE' is a int, not callable; expected a callable"),
])
def test_a_bad_spec_says_what_was_expected_and_what_came(spec, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_policy_factory(spec)


def test_the_user_policy_is_a_chunk_policy():
    policy = user_policy.make_policy(None, np.random.default_rng(0))
    assert isinstance(policy, ChunkPolicy) and policy.control_mode == "pd_ee_pose"


def test_a_chunk_checks_its_shapes():
    with pytest.raises(ValueError, match=r"expected actions \(T, A\) and ee_trajectory \(T, 8\)"):
        Chunk(np.zeros((3, 7), np.float32), np.zeros((2, 8), np.float32), "pd_ee_pose")
    assert len(Chunk(np.zeros((3, 7), np.float32), np.zeros((3, 8), np.float32), "pd_ee_pose")) == 3
