"""Where many independent jobs run: a local thread pool, or a Ray cluster.

``map_jobs(fn, items, backend, address, jobs)`` applies ``fn`` to every item and yields the results as they finish
(completion order; put what identifies the item in the result). The experiment runner uses it for its runs; any
command with a batch of independent jobs can use it too.

- ``local``: up to ``jobs`` threads in this process. Suits jobs that wait on subprocesses or release the GIL.
- ``ray``: every item a Ray task (``fn`` and the items are pickled with cloudpickle, so ``fn`` must not hold
  locks, open files or threads), at most ``jobs`` in flight (default: all, Ray schedules them on free CPUs).
  ``address`` names the cluster (``auto``, ``ray://head:10001``); without one a local Ray instance is started for
  the call and stopped after it. Files the jobs read and write must be on a file system every node sees, at the
  same path.

Jobs start when the iteration does. A job that raises goes to ``on_error(item, exc)``, whose result is yielded in
its place; without ``on_error`` the exception propagates. On Ctrl-C (``KeyboardInterrupt``), or when the caller
stops iterating, ``on_stop()`` is called, queued jobs are dropped, running Ray tasks are cancelled, and the
exception propagates.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from typing import Any, TypeVar

from crop_verify.errors import InputError

T = TypeVar("T")
R = TypeVar("R")

BACKENDS = ("local", "ray")


class BackendError(InputError):
    """A backend cannot be used (unknown name, Ray missing or unreachable); one line says why."""


def map_jobs(fn: Callable[[T], R], items: Iterable[T], backend: str = "local", address: str | None = None,
             jobs: int | None = None, on_error: Callable[[T, BaseException], R] | None = None,
             on_stop: Callable[[], None] | None = None, num_cpus: float = 1.0) -> Iterator[R]:
    """``fn(item)`` for every item on ``backend``, at most ``jobs`` at once, yielded as each finishes.

    ``num_cpus`` is what each Ray task reserves; the local pool ignores it.
    """
    check_backend(backend, address)
    if jobs is not None and jobs < 1:
        raise BackendError(f"jobs must be positive, got {jobs}")
    items = list(items)
    if backend == "local":
        return _local(fn, items, jobs or 1, on_error, on_stop)
    return _ray(fn, items, address, jobs, on_error, on_stop, num_cpus)


def check_backend(backend: str, address: str | None = None) -> None:
    """Raise ``BackendError`` unless ``backend`` (with ``address``) can be used here: call it before starting work."""
    if backend not in BACKENDS:
        raise BackendError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise BackendError("--address is for the ray backend")
    if backend == "ray" and not ray_available():
        raise BackendError("the ray backend needs Ray: pip install 'crop-verify[ray]'")


def _finish(item: T, job: Callable[[], R], on_error: Callable[[T, BaseException], R] | None) -> R:
    try:
        return job()
    except Exception as exc:
        if on_error is None:
            raise
        return on_error(item, exc)


def _local(fn: Callable[[T], R], items: list[T], jobs: int, on_error: Callable[[T, BaseException], R] | None,
           on_stop: Callable[[], None] | None) -> Iterator[R]:
    pool = ThreadPoolExecutor(max_workers=jobs)
    pending: dict[Future, T] = {pool.submit(fn, item): item for item in items}
    stopped = True
    try:
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                item = pending.pop(future)
                yield _finish(item, future.result, on_error)
        stopped = False
    finally:
        if stopped and on_stop is not None:
            on_stop()
        pool.shutdown(wait=True, cancel_futures=True)


def ray_available() -> bool:
    """True when the optional ``ray`` package (``pip install 'crop-verify[ray]'``) is installed."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def _apply(fn: Callable[[T], R], item: T) -> R:
    """The Ray task: ``fn`` may be any picklable callable (a bound method too, which ``ray.remote`` refuses)."""
    return fn(item)


def _ray(fn: Callable[[T], R], items: list[T], address: str | None, jobs: int | None,
         on_error: Callable[[T, BaseException], R] | None, on_stop: Callable[[], None] | None,
         num_cpus: float) -> Iterator[R]:
    import ray

    started = not ray.is_initialized()
    if started:
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise BackendError(f"cannot reach Ray at {address or 'a new local instance'} ({exc})") from None
    task = ray.remote(num_cpus=num_cpus, max_retries=0)(_apply)
    fn_ref = ray.put(fn)  # shipped once, not with every task
    limit = jobs or len(items) or 1
    queue = list(items)
    running: dict[Any, T] = {}
    stopped = True
    try:
        while queue or running:
            while queue and len(running) < limit:
                item = queue.pop(0)
                running[task.remote(fn_ref, item)] = item
            done, _ = ray.wait(list(running), num_returns=1)
            item = running.pop(done[0])
            yield _finish(item, lambda ref=done[0]: ray.get(ref), on_error)
        stopped = False
    finally:
        if stopped:
            if on_stop is not None:
                on_stop()
            for ref in running:
                ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
