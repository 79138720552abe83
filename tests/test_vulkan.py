from __future__ import annotations

import os

from tmsp_gym.vulkan import (
    CHECKOUT_DRIVER_DIR,
    HOW_TO_GET_ONE,
    configure_vulkan,
    driver_candidates,
    explain_vulkan_error,
    fetch_driver,
    user_driver_dir,
)


def test_user_setting_wins(monkeypatch, tmp_path):
    monkeypatch.setenv("VK_ICD_FILENAMES", "/opt/my_icd.json")
    other = tmp_path / "other.json"
    other.write_text("{}")
    assert configure_vulkan([other]) == "/opt/my_icd.json"


def test_project_driver_is_used_when_unset(monkeypatch, tmp_path):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    icd = tmp_path / "lvp_icd.json"
    icd.write_text("{}")
    assert configure_vulkan([icd]) == str(icd)
    assert os.environ["VK_ICD_FILENAMES"] == str(icd)


def test_the_first_existing_candidate_is_used(monkeypatch, tmp_path):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    second = tmp_path / "user" / "lvp_icd.json"
    second.parent.mkdir()
    second.write_text("{}")
    assert configure_vulkan([tmp_path / "checkout" / "lvp_icd.json", second]) == str(second)


def test_no_driver_leaves_it_unset(monkeypatch, tmp_path):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    assert configure_vulkan([tmp_path / "missing.json"]) is None
    assert "VK_ICD_FILENAMES" not in os.environ


def test_a_checkout_then_the_per_user_folder(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert user_driver_dir() == tmp_path / "tmsp-gym" / "vulkan"
    assert driver_candidates() == [CHECKOUT_DRIVER_DIR / "lvp_icd.json", tmp_path / "tmsp-gym" / "vulkan" / "lvp_icd.json"]
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert user_driver_dir() == tmp_path / ".cache" / "tmsp-gym" / "vulkan"


def test_fetch_runs_the_shipped_script_into_the_folder(monkeypatch, tmp_path):
    calls = []

    class Done:
        returncode = 0

    monkeypatch.setattr("tmsp_gym.vulkan.subprocess.run", lambda cmd, **kw: calls.append(cmd) or Done())
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert fetch_driver() == 0 and fetch_driver(tmp_path / "elsewhere") == 0
    script = calls[0][1]
    assert calls[0][0] == "bash" and script.endswith("tmsp_gym/fetch_vulkan.sh") and os.path.isfile(script)
    assert [c[2] for c in calls] == [str(tmp_path / "tmsp-gym" / "vulkan"), str(tmp_path / "elsewhere")]


def test_error_says_how_to_get_a_driver():
    error = explain_vulkan_error(RuntimeError("vk::createInstanceUnique: ErrorIncompatibleDriver"))
    assert "ErrorIncompatibleDriver" in str(error) and "make setup" in str(error) and HOW_TO_GET_ONE in str(error)
    assert "tmsp-setup-vulkan" in str(error)
