"""tmsp_gym.known_warnings: exactly the known harmless ManiSkill messages are dropped, each explained once."""

from __future__ import annotations

import logging
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
FALLBACK = ('Requested to use render device "sapien_cuda", but CUDA device was not found. Falling back to "cpu" '
            "device. Rendering might be disabled.")


def record(message: str, level: int = logging.WARNING) -> logging.LogRecord:
    return logging.LogRecord("mani_skill ", level, __file__, 1, message, None, None)


@pytest.fixture()
def ms_logger(tmsp_gym_module):
    from mani_skill.utils.logging_utils import logger

    return logger


def test_installed_once_on_import(ms_logger):
    from tmsp_gym import known_warnings

    known_warnings.install()
    assert sum(isinstance(f, known_warnings._KnownManiSkillMessages) for f in ms_logger.filters) == 1


def test_cuda_fallback_dropped_with_a_vulkan_driver_and_explained_once(ms_logger, monkeypatch, caplog):
    from tmsp_gym import known_warnings

    monkeypatch.setenv("VK_ICD_FILENAMES", "/some/icd.json")
    monkeypatch.setattr(known_warnings._FILTER, "explained", set())
    with caplog.at_level(logging.INFO, logger="tmsp_gym.known_warnings"):
        assert not ms_logger.filter(record(FALLBACK))
        assert not ms_logger.filter(record(FALLBACK))
    assert len(caplog.records) == 1 and "/some/icd.json" in caplog.records[0].getMessage()
    assert caplog.records[0].levelno == logging.INFO  # explained at INFO: quiet unless -v


def test_cuda_fallback_kept_without_a_driver(ms_logger, monkeypatch):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    assert ms_logger.filter(record(FALLBACK))


@pytest.mark.parametrize("message", [
    "Env TMSPPick-v1 already registered",
    'Requested to use render device "sapien_cuda", but the device failed',
    "panda is not in the task's list of supported robots. Code may not run as intended",
])
def test_other_messages_pass(ms_logger, monkeypatch, message):
    monkeypatch.setenv("VK_ICD_FILENAMES", "/some/icd.json")
    assert ms_logger.filter(record(message))


@pytest.mark.sim
def test_plain_gym_make_is_quiet():
    """``gym.make`` without the project's CPU defaults asks for the CUDA renderer; on a machine without
    CUDA ManiSkill falls back to the CPU one and says so, which the filter drops."""
    code = "import gymnasium as gym, tmsp_gym; e = gym.make('TMSPPick-v1'); e.reset(seed=0); e.close()"
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "CUDA device was not found" not in r.stderr and "WARNING" not in r.stderr, r.stderr
