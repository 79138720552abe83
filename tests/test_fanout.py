from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import pytest

from tmsp_gym.fanout import RAY_MISSING, LockHeldError, driver_lock, run_tasks


def square(x: int) -> int:
    return x * x


def pid_of(_task) -> int:
    return os.getpid()


def sleep_then_return(task: tuple[float, int]) -> tuple[int, int]:
    """The task's value and the process that ran it, after sleeping the task's seconds."""
    seconds, value = task
    time.sleep(seconds)
    return value, os.getpid()


def fail_first_attempt(task: tuple[str, int]) -> int:
    """Raises the first time it sees its marker path (and creates the marker), returns after."""
    marker, value = Path(task[0]), task[1]
    if not marker.exists():
        marker.write_text("failed once")
        raise RuntimeError(f"first attempt of {value}")
    return value


def always_fail(task: int) -> int:
    raise ValueError(f"task {task} always fails")


def add(x: int, offset: int) -> int:
    return x + offset


def write_pid_then_sleep(task: tuple[str, int]) -> int:
    """Writes the worker's pid into the task's folder, then works for a minute."""
    folder, value = task
    Path(folder, f"{value}.pid").write_text(str(os.getpid()))
    time.sleep(60)
    return value


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}").exists() and "zombie" not in Path(f"/proc/{pid}/status").read_text().lower()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_driver_leaves_no_pool_worker_running(tmp_path):
    driver = subprocess.Popen(
        [sys.executable, "-c", "import sys; from tests.test_fanout import write_pid_then_sleep as f; "
         "from tmsp_gym.fanout import run_tasks; run_tasks(f, [(sys.argv[1], i) for i in range(2)], workers=2)",
         str(tmp_path)], cwd=Path(__file__).resolve().parents[1], stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("*.pid"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    workers = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
    assert len(workers) == 2 and all(alive(w) for w in workers)
    driver.kill()
    driver.wait()
    deadline = time.monotonic() + 20
    while any(alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(alive(w) for w in workers), "a pool worker outlived its killed driver"


def test_local_sequential_runs_in_this_process_in_order():
    seen: list[tuple[int, int]] = []
    out = run_tasks(square, [3, 1, 2], on_result=lambda i, r: seen.append((i, r)))
    assert out == [9, 1, 4]
    assert seen == [(0, 9), (1, 1), (2, 4)]
    assert run_tasks(pid_of, [0, 1]) == [os.getpid()] * 2


def test_local_pool_results_in_task_order_callback_in_arrival_order():
    seen: list[int] = []
    tasks = [(3.0, 0), (0.0, 1), (0.0, 2)]
    out = run_tasks(sleep_then_return, tasks, workers=2, on_result=lambda i, r: seen.append(i))
    assert [value for value, _ in out] == [0, 1, 2]
    assert seen[-1] == 0 and sorted(seen) == [0, 1, 2]  # the slow task arrives last, in the driver's callback
    assert os.getpid() not in {pid for _, pid in out}  # the tasks ran in the pool's processes


@pytest.mark.parametrize("workers", [1, 2])
def test_local_retries_a_task_that_fails_once(tmp_path, workers):
    tasks = [(str(tmp_path / f"marker-{i}"), i) for i in range(3)]
    assert run_tasks(fail_first_attempt, tasks, workers=workers, retries=1) == [0, 1, 2]
    assert all(Path(m).read_text() == "failed once" for m, _ in tasks)


@pytest.mark.parametrize("workers", [1, 2])
def test_local_without_retries_the_exception_ends_the_run(tmp_path, workers):
    with pytest.raises(RuntimeError, match="first attempt of [01]"):  # in a pool, whichever fails first
        run_tasks(fail_first_attempt, [(str(tmp_path / "m0"), 0), (str(tmp_path / "m1"), 1)], workers=workers, retries=0)
    with pytest.raises(ValueError, match="task 1 always fails"):
        run_tasks(always_fail, [1], retries=2)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="backend must be one of"):
        run_tasks(square, [1], backend="dask")
    with pytest.raises(ValueError, match="workers >= 1"):
        run_tasks(square, [1], workers=0)
    with pytest.raises(ValueError, match="retries >= 0"):
        run_tasks(square, [1], retries=-1)
    with pytest.raises(ValueError, match="address is for backend='ray'"):
        run_tasks(square, [1], address="auto")


def test_ray_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'tmsp-gym\[ray\]'") as info:
        run_tasks(square, [1], backend="ray")
    assert str(info.value) == RAY_MISSING


def test_importing_fanout_does_not_import_ray():
    code = "import sys, tmsp_gym.fanout; print('ray' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, stdin=subprocess.DEVNULL)
    assert out.stdout.strip() == "False"


# ----- the driver lock -----------------------------------------------------------------------
def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_a_second_driver_is_refused_while_the_first_holds_the_lock(tmp_path):
    lock = tmp_path / "collect.lock"
    with driver_lock(lock) as me:
        assert json.loads(lock.read_text()) == me and me["pid"] == os.getpid()
        assert me["host"] == socket.gethostname() and me["started"]
        with pytest.raises(LockHeldError, match=f"pid {os.getpid()} on {socket.gethostname()}") as info:
            with driver_lock(lock):
                pass
        assert f"rm {lock}" in str(info.value)
        assert json.loads(lock.read_text()) == me  # the refused driver left the holder's lock alone
    assert not lock.exists()


def test_the_lock_is_released_when_the_block_raises(tmp_path):
    lock = tmp_path / "collect.lock"
    with pytest.raises(RuntimeError, match="crash"):
        with driver_lock(lock):
            raise RuntimeError("crash")
    assert not lock.exists()


def test_a_stale_lock_on_this_host_is_taken_over_with_a_warning(tmp_path, caplog):
    lock = tmp_path / "collect.lock"
    pid = dead_pid()
    lock.write_text(json.dumps(dict(pid=pid, host=socket.gethostname(), started="2026-01-01T00:00:00+00:00")))
    with caplog.at_level(logging.WARNING, logger="tmsp_gym.fanout"):
        with driver_lock(lock) as me:
            assert json.loads(lock.read_text()) == me
    assert f"taking over the lock {lock} of pid {pid}" in caplog.text
    assert not lock.exists()


@pytest.mark.parametrize("content, message", [
    (json.dumps(dict(pid=1, host="another-machine", started="x")), "pid 1 on another-machine"),  # cannot be checked
    ("", "cannot be read as a lock"),  # a driver killed between creating and writing it
    (json.dumps(dict(pid="1", host="h")), "cannot be read as a lock"),
])
def test_a_lock_that_cannot_be_known_stale_is_refused(tmp_path, content, message):
    lock = tmp_path / "collect.lock"
    lock.write_text(content)
    with pytest.raises(LockHeldError, match=message):
        with driver_lock(lock):
            pass
    assert lock.read_text() == content


# ----- ray (local mode) -----------------------------------------------------------------------
def test_ray_started_by_run_tasks_is_shut_down_after():
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized()  # the shared session below starts after this test
    assert run_tasks(square, [2, 3], backend="ray", workers=1) == [4, 9]
    assert not ray.is_initialized()


@pytest.fixture(scope="module")
def ray_session():
    """One local Ray for the module's ray tests (its start takes seconds); run_tasks uses it as it is."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2)
    yield ray
    ray.shutdown()


def test_ray_results_in_task_order_and_callback_in_driver(ray_session):
    seen: list[tuple[int, int]] = []
    out = run_tasks(square, list(range(8)), backend="ray", on_result=lambda i, r: seen.append((i, r)))
    assert out == [i * i for i in range(8)]
    assert sorted(seen) == [(i, i * i) for i in range(8)]
    assert os.getpid() not in run_tasks(pid_of, [0, 1], backend="ray")  # the tasks ran in Ray's workers
    assert ray_session.is_initialized()  # a session run_tasks did not start is left running


def test_ray_calls_on_result_in_arrival_order(ray_session):
    seen: list[int] = []
    out = run_tasks(sleep_then_return, [(3.0, 0), (0.0, 1)], backend="ray", on_result=lambda i, r: seen.append(i))
    assert [value for value, _ in out] == [0, 1]
    assert seen == [1, 0]


def test_ray_retries_a_task_that_fails_once(ray_session, tmp_path):
    tasks = [(str(tmp_path / f"marker-{i}"), i) for i in range(3)]
    assert run_tasks(fail_first_attempt, tasks, backend="ray", retries=1) == [0, 1, 2]
    assert all(Path(m).read_text() == "failed once" for m, _ in tasks)


def test_ray_exception_after_retries_ends_the_run(ray_session):
    with pytest.raises(ValueError, match="task 4 always fails"):
        run_tasks(always_fail, [4], backend="ray", retries=1)


def test_ray_takes_any_picklable_callable(ray_session):
    assert run_tasks(partial(add, offset=10), [1, 2], backend="ray") == [11, 12]
