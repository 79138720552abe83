from __future__ import annotations

from tmsp_gym.vulkan import HOW_TO_GET_ONE, configure_vulkan, explain_vulkan_error


def test_user_setting_wins(monkeypatch, tmp_path):
    monkeypatch.setenv("VK_ICD_FILENAMES", "/opt/my_icd.json")
    assert configure_vulkan(tmp_path / "other.json") == "/opt/my_icd.json"


def test_project_driver_is_used_when_unset(monkeypatch, tmp_path):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    icd = tmp_path / "lvp_icd.json"
    icd.write_text("{}")
    assert configure_vulkan(icd) == str(icd)
    import os

    assert os.environ["VK_ICD_FILENAMES"] == str(icd)


def test_no_driver_leaves_it_unset(monkeypatch, tmp_path):
    monkeypatch.delenv("VK_ICD_FILENAMES", raising=False)
    assert configure_vulkan(tmp_path / "missing.json") is None


def test_error_says_how_to_get_a_driver():
    error = explain_vulkan_error(RuntimeError("vk::createInstanceUnique: ErrorIncompatibleDriver"))
    assert "ErrorIncompatibleDriver" in str(error) and "make setup" in str(error) and HOW_TO_GET_ONE in str(error)
