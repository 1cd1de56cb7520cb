"""map_jobs: the local pool and Ray behind one interface."""

import importlib.util
import math
import threading
import time

import pytest

from crop_verify.backend import BackendError, map_jobs


def _square(x):
    if x == 3:
        raise ValueError("three")
    time.sleep(0.01 * (5 - x))
    return x * x


def test_local_pool_yields_every_result_and_routes_errors():
    out = list(map_jobs(_square, range(5), jobs=3, on_error=lambda item, exc: f"{item}: {exc}"))
    assert sorted(map(str, out)) == ["0", "1", "16", "3: three", "4"]
    with pytest.raises(ValueError, match="three"):
        list(map_jobs(_square, range(5), jobs=2))


def test_local_pool_runs_jobs_at_once_and_stops_on_interrupt():
    running, peak, woken = [0], [0], []
    stop, three = threading.Event(), threading.Event()
    lock = threading.Lock()

    def job(x):
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
            if running[0] == 3:
                three.set()
        if x:
            woken.append(stop.wait(60))  # True: released by on_stop, not by the timeout
        with lock:
            running[0] -= 1
        return x

    results = map_jobs(job, range(8), jobs=3, on_stop=stop.set)
    assert next(results) == 0 and three.wait(60)
    results.close()  # what a KeyboardInterrupt in the consumer does: on_stop, queued jobs dropped
    assert stop.is_set() and peak[0] == 3 and running[0] == 0
    assert len(woken) >= 2 and all(woken)  # the waiting jobs were released by on_stop, none timed out


@pytest.mark.parametrize("kwargs, message", [({"backend": "slurm"}, "unknown backend 'slurm'"),
                                             ({"jobs": 0}, "jobs must be positive"),
                                             ({"address": "auto"}, "--address is for the ray backend")])
def test_bad_arguments_are_one_line(kwargs, message):
    with pytest.raises(BackendError, match=message):
        map_jobs(_square, [1], **kwargs)


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="Ray is installed")
def test_ray_missing_is_one_line():
    with pytest.raises(BackendError, match=r"pip install 'crop-verify\[ray\]'"):
        list(map_jobs(_square, [1], backend="ray"))


@pytest.mark.slow
def test_ray_runs_the_jobs_and_routes_errors():
    pytest.importorskip("ray")
    # the function must be importable on the workers: a library function, not one of this test module
    out = list(map_jobs(math.sqrt, [4.0, -1.0, 9.0], backend="ray", jobs=2, on_error=lambda item, exc: "error"))
    assert sorted(map(str, out)) == ["2.0", "3.0", "error"]
