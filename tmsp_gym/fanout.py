"""Fan a list of independent tasks out to local processes or a Ray cluster, with retries.

    with driver_lock(out / "collect.lock"):   # one driver per output folder
        results = run_tasks(collect_one, jobs, backend="ray", address="auto", on_result=write_row)

``fn`` runs on the workers; ``on_result`` runs in the calling process (the driver) as each result
arrives, so the driver is the only writer of shared files (a manifest, a JSONL log), and
``driver_lock`` keeps a second driver out of the folder. Ray is an optional extra
(``pip install 'tmsp-gym[ray]'``), imported only when ``backend="ray"`` is asked for.
"""

from __future__ import annotations

import ctypes
import json
import logging
import multiprocessing as mp
import os
import signal
import socket
import sys
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")
RAY_MISSING = "backend='ray' needs Ray, an optional extra: pip install 'tmsp-gym[ray]' (or pip install ray)"

OnResult = Callable[[int, Any], None]
PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h): the signal a process gets when its parent dies


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], *, backend: str = "local", workers: int = 1,
              address: str | None = None, retries: int = 2, on_result: OnResult | None = None) -> list[Any]:
    """Run ``fn(task)`` for every task; returns the results in task order.

    ``fn`` is a picklable top-level callable of one task, and the tasks are picklable. A task whose
    ``fn`` raises is run again, up to ``retries`` more times, before its exception ends the run (then
    the tasks not yet started are cancelled). ``on_result(index, result)`` is called in this process
    in the order results arrive.

    backend "local": ``workers == 1`` runs the tasks here in order, ``workers > 1`` in a pool of that
    many spawned processes. backend "ray": joins the cluster at ``address`` ("auto": the one this
    machine belongs to; its CPUs decide how many tasks run at once, one CPU each), or with no
    address starts a local Ray with ``workers`` CPUs (an already
    initialised Ray is used as it is); one Ray task per item, which Ray also retries when its worker
    process dies. A Ray this call started is shut down before it returns.
    """
    if backend not in BACKENDS or workers < 1 or retries < 0:
        raise ValueError(f"backend must be one of {BACKENDS}, workers >= 1 and retries >= 0, "
                         f"got {backend!r}, {workers}, {retries}")
    if address is not None and backend != "ray":
        raise ValueError(f"address is for backend='ray' (a Ray cluster), got address={address!r} with {backend!r}")
    tasks = list(tasks)
    results: list[Any] = [None] * len(tasks)

    def arrived(index: int, result: Any) -> None:
        results[index] = result
        if on_result is not None:
            on_result(index, result)

    if backend == "ray":
        _run_ray(fn, tasks, workers, address, retries, arrived)
    elif workers == 1 or len(tasks) <= 1:
        for index, task in enumerate(tasks):
            arrived(index, run_with_retries(fn, task, retries))
    else:
        _run_pool(fn, tasks, workers, retries, arrived)
    return results


def run_with_retries(fn: Callable[[Any], Any], task: Any, retries: int) -> Any:
    """``fn(task)``, run again up to ``retries`` times while it raises; the last attempt's exception
    propagates."""
    for attempt in range(retries + 1):
        try:
            return fn(task)
        except Exception as e:
            if attempt == retries:
                raise
            log.warning("task %r failed (%s: %s); retry %d of %d", task, type(e).__name__, e, attempt + 1, retries)
    raise AssertionError("unreachable: the loop returns or raises")


def _die_with_driver(driver: int) -> None:
    """A pool worker's initializer: on Linux the kernel sends it SIGTERM when the driver dies, so a
    killed driver leaves no worker running on (it would go on simulating for nobody)."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != driver:  # the driver died before the signal was armed
        os._exit(1)


def _run_pool(fn, tasks: list[Any], workers: int, retries: int, arrived: OnResult) -> None:
    # spawn, not fork: a forked child would inherit the parent's simulator and renderer state.
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=mp.get_context("spawn"),
                             initializer=_die_with_driver, initargs=(os.getpid(),)) as pool:
        futures: dict[Future, int] = {pool.submit(run_with_retries, fn, t, retries): i for i, t in enumerate(tasks)}
        try:
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for future in done:
                    arrived(futures[future], future.result())
        except BaseException:
            pool.shutdown(cancel_futures=True)
            raise


def import_ray():
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as e:
        raise ImportError(RAY_MISSING) from e
    return ray


def _call(fn: Callable[[Any], Any], task: Any) -> Any:
    """The Ray task: ``fn`` travels as an argument, so any picklable callable works (a function,
    a partial, a callable object), not only what ``ray.remote`` can decorate."""
    return fn(task)


def _run_ray(fn, tasks: list[Any], workers: int, address: str | None, retries: int, arrived: OnResult) -> None:
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        if address is not None:
            ray.init(address=address)
        else:
            ray.init(num_cpus=workers)
    try:
        remote = ray.remote(max_retries=retries, retry_exceptions=True)(_call)
        fn_ref = ray.put(fn)  # stored once, not once per task
        refs = [remote.remote(fn_ref, task) for task in tasks]
        index = {ref: i for i, ref in enumerate(refs)}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    arrived(index[ref], ray.get(ref))
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise
    finally:
        if started:
            ray.shutdown()


# ----- one driver per output folder -----------------------------------------------------------
class LockHeldError(FileExistsError):
    """Another driver holds the lock file (or one that cannot be read is there)."""


@contextmanager
def driver_lock(path: str | Path) -> Iterator[dict[str, Any]]:
    """Hold the lock file ``path`` for the with-block; yields what it records (pid, host, started).

    Taken with O_CREAT | O_EXCL, so of two drivers exactly one creates it. A lock whose process is
    gone (its host is this machine and its pid is dead) is taken over with a warning; any other is
    refused with a ``LockHeldError`` that names its holder and how to remove it. Removed at the end
    of the block, however it ends (a SIGKILL leaves it: the next driver on this host takes it over).
    """
    path = Path(path)
    me = dict(pid=os.getpid(), host=socket.gethostname(),
              started=datetime.now(timezone.utc).isoformat(timespec="seconds"))
    if not _create_lock(path, me):
        holder = _read_lock(path)
        if holder is None or not _is_stale(holder):
            raise LockHeldError(_held_message(path, holder))
        log.warning("taking over the lock %s of pid %s on %s (started %s): that process is gone",
                    path, holder["pid"], holder["host"], holder.get("started"))
        # Re-read just before removing, so a lock another driver took over meanwhile is not removed
        # (two drivers taking over the same stale lock within microseconds could still both succeed).
        if _read_lock(path) == holder:
            path.unlink(missing_ok=True)
        if not _create_lock(path, me):
            raise LockHeldError(_held_message(path, _read_lock(path)))
    try:
        yield me
    finally:
        if _read_lock(path) == me:  # ours still: a lock another driver holds is left alone
            path.unlink(missing_ok=True)


def _create_lock(path: Path, record: dict[str, Any]) -> bool:
    """Create ``path`` holding ``record`` as JSON; False if it exists."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        json.dump(record, f)
    return True


def _read_lock(path: Path) -> dict[str, Any] | None:
    """The lock's record; None when it is gone, unreadable or not a pid + host record."""
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict) or not isinstance(record.get("pid"), int) or not isinstance(record.get("host"), str):
        return None
    return record


def _is_stale(holder: dict[str, Any]) -> bool:
    """Whether the holder's process is known to be gone: on this host, and its pid not running."""
    if holder["host"] != socket.gethostname():
        return False  # another machine's process cannot be checked from here
    try:
        os.kill(holder["pid"], 0)  # signal 0: checks the process exists, sends nothing
    except ProcessLookupError:
        return True
    except PermissionError:
        return False  # exists, another user's
    return False


def _held_message(path: Path, holder: dict[str, Any] | None) -> str:
    if holder is None:
        return (f"{path} is there but cannot be read as a lock (pid and host): if no driver is writing "
                f"{path.parent}, delete it (rm {path}) and run again")
    return (f"{path.parent} is being written by another driver: pid {holder['pid']} on {holder['host']}, "
            f"started {holder.get('started')} ({path}); wait for it, or if that process is gone, delete "
            f"the lock (rm {path}) and run again")
