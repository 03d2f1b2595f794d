"""Where the benchmark's jobs run: in this process, in a local process pool, or on Ray.

An executor takes a picklable function and a list of jobs and yields each job's result
as soon as it finishes (in completion order; the runner stores results by their job
key, so order does not matter). A job must give the same result wherever it runs, so
every worker runs torch on one thread (``rip_core.bench.runner.run_job`` also sets it).

* ``serial``: one job after another in this process (tests, debugging).
* ``process``: ``concurrent.futures.ProcessPoolExecutor`` with the ``spawn`` start method
  (fresh interpreters: no inherited torch thread pools or simulator state), the default.
* ``ray``: Ray tasks (``pip install 'ripdash[ray]'``), one CPU each. With ``address``
  (``--address``) or the ``RAY_ADDRESS`` environment variable it joins that cluster (every
  node needs ripdash installed); otherwise it starts a local Ray with ``workers`` CPUs
  and shuts it down at the end. No scheduler of our own: Ray schedules.

A job that raises inside the executor machinery (a worker process killed, a Ray task
lost) is reported through ``on_error(job, exc) -> result``, so the run goes on and the
next resume retries it.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Iterator, Sequence

from ..errors import RipError

EXECUTORS = ("serial", "process", "ray")


class ExecutorError(RipError):
    """Bad executor settings (unknown name, ray missing, cluster unreachable)."""


def init_worker() -> None:
    """Worker start-up: one thread for torch and OpenMP (before torch is imported)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass


class Executor:
    name = "base"

    def __init__(self, workers: int = 1):
        self.workers = int(workers)

    def describe(self) -> str:
        return f"{self.name}, {self.workers} worker{'s' if self.workers != 1 else ''}"

    def run(self, fn: Callable[[Any], Any], jobs: Sequence[Any], on_error: Callable[[Any, BaseException], Any] | None = None) -> Iterator[Any]:
        raise NotImplementedError


class SerialExecutor(Executor):
    name = "serial"

    def __init__(self, workers: int = 1):
        super().__init__(1)

    def run(self, fn, jobs, on_error=None):
        for job in jobs:
            try:
                result = fn(job)
            except Exception as e:  # noqa: BLE001
                if on_error is None:
                    raise
                result = on_error(job, e)
            yield result


class ProcessExecutor(Executor):
    name = "process"

    def __init__(self, workers: int = 2, start_method: str = "spawn"):
        super().__init__(workers)
        self.start_method = start_method

    def run(self, fn, jobs, on_error=None):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        if not jobs:
            return
        pool = ProcessPoolExecutor(max_workers=min(self.workers, len(jobs)), mp_context=mp.get_context(self.start_method), initializer=init_worker)
        try:
            futures = {pool.submit(fn, job): job for job in jobs}
            for fut in as_completed(futures):
                try:
                    result = fut.result()
                except Exception as e:  # noqa: BLE001 - e.g. BrokenProcessPool: a worker died
                    if on_error is None:
                        raise
                    result = on_error(futures[fut], e)
                yield result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


class RayExecutor(Executor):
    name = "ray"

    def __init__(self, workers: int = 2, address: str | None = None):
        super().__init__(workers)
        self.address = address or os.environ.get("RAY_ADDRESS") or None

    def describe(self) -> str:
        return f"ray at {self.address}" if self.address else f"ray (local), {self.workers} CPUs"

    def run(self, fn, jobs, on_error=None):
        import ray

        started = False
        if not ray.is_initialized():
            try:
                if self.address:
                    ray.init(address=self.address, log_to_driver=False)
                else:
                    # Ray renices its workers to 15 by default: on a busy machine they then get a
                    # small fraction of the CPU the process pool's workers get. Episodes are the workload.
                    os.environ.setdefault("RAY_worker_niceness", "0")
                    ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
            except Exception as e:  # noqa: BLE001
                raise ExecutorError(f"could not start Ray{' at ' + self.address if self.address else ''}: {type(e).__name__}: {e}".splitlines()[0]) from None
            started = True
        try:
            if not jobs:
                return
            remote = ray.remote(num_cpus=1, max_retries=0)(fn)
            pending = {remote.remote(job): job for job in jobs}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as e:  # noqa: BLE001 - a lost worker / task
                        if on_error is None:
                            raise
                        result = on_error(job, e)
                    yield result
        finally:
            if started:
                ray.shutdown()


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def make_executor(name: str, workers: int = 1, address: str | None = None) -> Executor:
    """``serial`` | ``process`` | ``ray`` -> an executor; raises ``ExecutorError`` (one line)."""
    key = str(name).strip().lower()
    if key not in EXECUTORS:
        raise ExecutorError(f"unknown executor {name!r}; valid executors: {', '.join(EXECUTORS)}")
    if int(workers) < 1:
        raise ExecutorError(f"--workers must be at least 1, got {workers}")
    if address and key != "ray":
        raise ExecutorError("--address is for --executor ray")
    if key == "serial":
        return SerialExecutor()
    if key == "process":
        return ProcessExecutor(workers)
    if not ray_available():
        raise ExecutorError("--executor ray needs Ray: pip install 'ripdash[ray]' (or 'ray>=2.9')")
    return RayExecutor(workers, address)
