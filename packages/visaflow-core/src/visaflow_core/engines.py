"""Helpers for the execution engines shared by every package that starts one: a local process pool
(one machine, no Ray import) and Ray (a cluster given by its address)."""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from typing import Any

#: Seconds a Ray actor may take to start (imports, env construction) before the run fails with a reason.
RAY_WORKER_START_TIMEOUT_S = 120.0


def prepare_local_ray() -> None:
    """Call before `ray.init` of a LOCAL cluster (not `address=`): Ray >= 2.45 would re-run every worker
    through `uv run`, uploading the working tree, whenever the driver runs under uv; local workers share
    this interpreter and environment, so that is switched off (RAY_ENABLE_UV_RUN_RUNTIME_ENV=0 unless the
    user set it). Ray reads the flag once, on its first import, so when Ray is already imported (by the
    caller, pytest.importorskip("ray"), ...) the value is applied to its constants module too."""
    os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    constants = sys.modules.get("ray._private.ray_constants")
    if hasattr(constants, "RAY_ENABLE_UV_RUN_RUNTIME_ENV"):
        constants.RAY_ENABLE_UV_RUN_RUNTIME_ENV = os.environ["RAY_ENABLE_UV_RUN_RUNTIME_ENV"].lower() in ("1", "true")


def _start_pool_worker(payload: bytes) -> None:
    """In each pool process: 1 torch / OpenMP / OpenCV thread (the workers are the parallelism), then the
    cloudpickled `initializer(*initargs)`."""
    for name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"
    import cloudpickle

    initializer, initargs = cloudpickle.loads(payload)  # imports what the initializer needs (torch, envs, ...)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    cv2 = sys.modules.get("cv2")
    if cv2 is not None:
        cv2.setNumThreads(1)
    if initializer is not None:
        initializer(*initargs)


def _by_value_where_unimportable(obj: Any, cloudpickle: Any, depth: int = 3) -> None:
    """Let cloudpickle ship by value the modules of `obj`'s functions and classes that a fresh process could
    not import by name (a test module pytest loaded from its path, a script's __main__)."""
    import functools
    import importlib.machinery

    if depth < 0:
        return
    if isinstance(obj, tuple | list):
        for item in obj:
            _by_value_where_unimportable(item, cloudpickle, depth - 1)
        return
    if isinstance(obj, functools.partial):
        _by_value_where_unimportable((obj.func, *obj.args, *obj.keywords.values()), cloudpickle, depth - 1)
        return
    name = getattr(obj, "__module__", None) if callable(obj) else type(obj).__module__
    module = sys.modules.get(name or "")
    if module is None or name in ("__main__", "builtins") or name.startswith("_"):
        return
    top = name.partition(".")[0]  # looked up on sys.path itself: find_spec would answer from sys.modules
    if top not in sys.builtin_module_names and importlib.machinery.PathFinder.find_spec(top) is None:
        cloudpickle.register_pickle_by_value(module)


def local_process_pool(workers: int, initializer: Callable[..., Any] | None = None,
                       initargs: tuple = ()) -> ProcessPoolExecutor:
    """A `concurrent.futures` pool of `workers` processes on this machine (no Ray).

    The processes are never forked from this one: its threads (torch's, OpenCV's, pybullet's, a progress
    bar's) may hold locks that a forked child would wait on forever, which hung the test suite. They start
    from a fresh forkserver (Linux) or are spawned, and `initializer` / `initargs` travel through cloudpickle,
    so closures and lambdas work. Each process runs with 1 torch / OpenCV thread.
    """
    import cloudpickle

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    _by_value_where_unimportable((initializer, initargs), cloudpickle)
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context(method),
                               initializer=_start_pool_worker, initargs=(cloudpickle.dumps((initializer, initargs)),))


def wait_for_ray_actors(ray: Any, actors: list, timeout_s: float = RAY_WORKER_START_TIMEOUT_S) -> None:
    """Block until every actor (with a `ready()` method) has started, or raise RuntimeError after `timeout_s`.

    Without this, a worker process that dies at start (e.g. Ray's uv integration re-running it as
    `uv run` inside a copy of the working tree where no environment exists) makes the raylet retry forever.
    """
    refs = [a.ready.remote() for a in actors]
    done, pending = ray.wait(refs, num_returns=len(refs), timeout=timeout_s)
    for ref in done:
        ray.get(ref)  # an actor whose constructor raised re-raises here, with its traceback
    if pending:
        for actor in actors:
            ray.kill(actor)
        uv = os.environ.get("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "unset")
        raise RuntimeError(
            f"{len(pending)} of {len(actors)} Ray workers did not start within {timeout_s:.0f} s. Usual causes: the "
            "cluster's worker processes die at start (see the raylet.out / worker logs under the session's logs folder, "
            "e.g. /tmp/ray/session_latest/logs: 'Some workers of the worker process have not registered'); under "
            f"`uv run`, Ray >= 2.45 starts workers with `uv run` in a copy of the working tree (RAY_ENABLE_UV_RUN_RUNTIME_ENV="
            f"{uv}; set it to 0 when the cluster's nodes share this environment); or the cluster has no free CPUs.")
