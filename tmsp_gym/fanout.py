"""Fan a list of independent tasks out to local processes or a Ray cluster, with retries.

    results = run_tasks(collect_one, jobs, backend="ray", address="auto", on_result=write_row)

``fn`` runs on the workers; ``on_result`` runs in the calling process (the driver) as each result
arrives, so the driver is the only writer of shared files (a manifest, a JSONL log). Ray is an
optional extra (``pip install 'tmsp-gym[ray]'``), imported only when ``backend="ray"`` is asked for.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

log = logging.getLogger(__name__)

BACKENDS = ("local", "ray")
RAY_MISSING = "backend='ray' needs Ray, an optional extra: pip install 'tmsp-gym[ray]' (or pip install ray)"

OnResult = Callable[[int, Any], None]


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], *, backend: str = "local", workers: int = 1,
              address: str | None = None, retries: int = 2, on_result: OnResult | None = None) -> list[Any]:
    """Run ``fn(task)`` for every task; returns the results in task order.

    ``fn`` is a picklable top-level callable of one task, and the tasks are picklable. A task whose
    ``fn`` raises is run again, up to ``retries`` more times, before its exception ends the run (then
    the tasks not yet started are cancelled). ``on_result(index, result)`` is called in this process
    in the order results arrive.

    backend "local": ``workers == 1`` runs the tasks here in order, ``workers > 1`` in a pool of that
    many spawned processes. backend "ray": joins the cluster at ``address`` ("auto": the one this
    machine belongs to), or with no address starts a local Ray with ``workers`` CPUs (an already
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


def _run_pool(fn, tasks: list[Any], workers: int, retries: int, arrived: OnResult) -> None:
    # spawn, not fork: a forked child would inherit the parent's simulator and renderer state.
    with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=mp.get_context("spawn")) as pool:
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
