"""The package as a user installs it: a built wheel (not the editable checkout) in a fresh venv, used
from a folder outside the repository.

The venv reuses this environment's dependencies through a ``.pth`` line naming its site-packages,
so nothing is downloaded. That line adds the folder to ``sys.path`` without running the ``.pth``
files inside it, so the checkout's editable install stays out; each run asserts that ``tmsp`` and
the others were imported from the venv.
"""

from __future__ import annotations

import json
import os
import site
import subprocess
import sys
import zipfile
from functools import cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
PACKAGES = {"tmsp": "tmsp", "tmsp_gym": "tmsp_gym", "agents": "agents", "scripts": "tmsp_scripts"}  # repo -> wheel
TIMEOUT_S = 300  # per step; far above what any takes, so only a hang fails on it

# Runs inside the venv. Every package must come from the venv, never from the checkout.
IMPORTED_FROM_THE_VENV = """
import sys
from pathlib import Path
import agents, tmsp, tmsp_gym, tmsp_scripts
for module in (agents, tmsp, tmsp_gym, tmsp_scripts):
    assert Path(module.__file__).is_relative_to(sys.prefix), (module.__name__, module.__file__, sys.prefix)
"""
PREDICTOR = IMPORTED_FROM_THE_VENV + """
import numpy as np
from tmsp import TMSPPredictor
from tmsp.predictor import DEFAULT_CHECKPOINT
assert DEFAULT_CHECKPOINT.is_relative_to(sys.prefix), DEFAULT_CHECKPOINT
predictor = TMSPPredictor.from_pretrained()
rng = np.random.default_rng(0)
images = np.stack([rng.integers(0, 256, size=(128, 128, 3), dtype=np.uint8)] * 3)
trajectories = [rng.normal(size=(30 + 5 * i, 8)).astype(np.float32) for i in range(3)]
p = predictor.predict_proba(images, ["pick up the red cube"] * 3, trajectories)
assert p.shape == (3,) and np.all((p >= 0) & (p <= 1)), p
assert predictor.read_instructions(["pick up the shrek cube"]) == ["pick up the green cube"]  # the shipped data files
print("scored", len(p), "threshold", predictor.threshold)
"""
FILTER = IMPORTED_FROM_THE_VENV + """
import tmsp_gym
from agents.bc import DEFAULT_BC, load_bc
from agents.expert import ScriptedExpert
from tmsp import TMSPPredictor
assert DEFAULT_BC.is_relative_to(sys.prefix) and load_bc() is not None, DEFAULT_BC
env = tmsp_gym.make_env("TMSPPick-v1", cpu_gym_wrapper=True)
f = tmsp_gym.TMSPSafetyFilter(env, TMSPPredictor.from_pretrained())
f.reset(seed=5)
_, _, _, _, info = f.step(ScriptedExpert(env).propose())
assert 0.0 <= info["tmsp"]["p_success"] <= 1.0, info["tmsp"]
env.close()
print("stepped", info["tmsp"]["executed"])
"""


@cache
def tracked_files() -> tuple[str, ...]:
    """The files a fresh clone of this working tree would have (tracked, and new ones not ignored)."""
    out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=REPO,
                         capture_output=True, text=True, check=True, timeout=60)
    return tuple(f for f in out.stdout.split("\0") if f and (REPO / f).is_file())


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=cwd, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=TIMEOUT_S)
    assert done.returncode == 0, f"{cmd} exited {done.returncode}:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    return done


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """The wheel built from a copy of the working tree (a build in place would leave build/ behind)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    for name in tracked_files():
        (src / name).parent.mkdir(parents=True, exist_ok=True)
        (src / name).write_bytes((REPO / name).read_bytes())
    run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "--no-build-isolation", "-q",
         "-w", str(tmp / "dist")], cwd=tmp)
    (built,) = (tmp / "dist").glob("tmsp_gym-*.whl")
    return built


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A venv with the wheel installed, seeing this environment's dependencies (after the install, so
    pip never sees the editable tmsp-gym)."""
    root = tmp_path_factory.mktemp("venv")
    run([sys.executable, "-m", "venv", "--without-pip", str(root)], cwd=root)
    python = root / "bin" / "python"
    run([sys.executable, "-m", "pip", "--isolated", "--python", str(python), "install", "--no-deps", "--no-index",
         "-q", str(wheel)], cwd=root)
    venv_site = run([str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"], cwd=root)
    (Path(venv_site.stdout.strip()) / "host_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    return root


@pytest.fixture(scope="module")
def outside(tmp_path_factory) -> tuple[Path, dict[str, str]]:
    """A working folder outside the repository and an environment without PYTHONPATH; the driver is
    the checkout's (an installed package would find the per-user one)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    icd = REPO / ".vulkan" / "lvp_icd.json"
    if icd.is_file():
        env["VK_ICD_FILENAMES"] = str(icd.resolve())
    return tmp_path_factory.mktemp("elsewhere"), env


def test_the_wheel_holds_every_module_and_the_shipped_checkpoints(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for repo_package, installed in PACKAGES.items():
        modules = [f for f in tracked_files() if f.startswith(f"{repo_package}/") and f.endswith(".py")]
        assert modules and {installed + f[len(repo_package):] for f in modules} <= names
    assert not any(n.startswith(("scripts/", "tests/", "checkpoints/")) for n in names)
    for folder in ("tmsp/checkpoints/tmsp-default", "agents/checkpoints/bc-default", "tmsp_gym/fetch_vulkan.sh",
                   "tmsp/thing_colours.json"):
        shipped = [f for f in tracked_files() if f.startswith(folder)]
        assert shipped and set(shipped) <= names, folder


def test_every_command_runs_a_script_with_a_main():
    import scripts._entry_points as entry_points

    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

    commands = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert {"tmsp-collect", "tmsp-train", "tmsp-evaluate", "tmsp-eval-filter", "tmsp-setup-vulkan"} <= set(commands)
    for name, target in commands.items():
        module, attr = target.split(":")
        assert module == "tmsp_scripts._entry_points", name
        assert (REPO / "scripts" / f"{attr}.py").is_file() and callable(getattr(entry_points, attr)), name
        assert "def main(argv" in (REPO / "scripts" / f"{attr}.py").read_text(), name
    with pytest.raises(AttributeError, match="no script nope.py"):
        entry_points.nope  # noqa: B018


def test_the_installed_predictor_loads_the_shipped_checkpoint(venv, outside):
    cwd, env = outside
    out = run([str(venv / "bin" / "python"), "-c", PREDICTOR], cwd=cwd, env=env)
    assert out.stdout.startswith("scored 3 threshold")


@pytest.mark.sim
def test_the_installed_filter_steps_a_real_env(venv, outside):
    cwd, env = outside
    out = run([str(venv / "bin" / "python"), "-c", FILTER], cwd=cwd, env=env)
    assert out.stdout.strip().splitlines()[-1] in ("stepped True", "stepped False")


def test_the_installed_commands_run_and_keep_their_exit_status(venv, outside):
    cwd, env = outside
    for command in ("tmsp-eval-filter", "tmsp-collect"):
        out = run([str(venv / "bin" / command), "--help"], cwd=cwd, env=env)
        assert out.stdout.startswith("usage:") and "default" in out.stdout, command
    missing = subprocess.run([str(venv / "bin" / "tmsp-evaluate"), "--data", str(cwd / "nope"), "--json",
                              str(cwd / "e.json")], cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                             capture_output=True, text=True, timeout=TIMEOUT_S)
    assert missing.returncode == 2 and missing.stderr.startswith("error: ") and "manifest.json not found" in missing.stderr


def test_the_installed_vulkan_setup_runs_the_shipped_fetch_script(venv, outside):
    cwd, env = outside
    dest = cwd / "vulkan"
    dest.mkdir()
    (dest / "lvp_icd.json").write_text(json.dumps({"ICD": {"library_path": sys.executable}}))  # "already there"
    out = run([str(venv / "bin" / "tmsp-setup-vulkan"), "--dest", str(dest)], cwd=cwd, env=env)
    assert out.stdout.strip() == f"vulkan: {dest / 'lvp_icd.json'} already present"
