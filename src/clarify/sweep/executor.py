"""Where an experiment's work runs: one small interface (:class:`Executor`: submit a function, get a
``concurrent.futures.Future``) and two implementations — local worker processes
(:class:`LocalExecutor`, a ``ProcessPoolExecutor``) and Ray (:class:`RayExecutor`, for clusters)."""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any, Protocol

from clarify.errors import ClarifyError, one_line


class Executor(Protocol):
    """Runs module-level functions of plain (picklable) arguments somewhere, each returning a Future."""

    workers: int
    """Jobs that run at the same time."""
    threads: int
    """Torch threads each job runs."""
    slots: int | None
    """Jobs to hand over at once: the local pool runs what it is given first come, first served, so it gets a
    job only when a worker is free (jobs start in the order given); None (Ray): every job whose dataset exists,
    so that an autoscaling cluster sees them."""
    where: str
    """Where the jobs run, for people ("2 local worker process(es)", "Ray at 10.0.0.1:6379")."""

    def submit(self, fn: Callable[..., Any], *args: Any, gpu: bool = False) -> cf.Future: ...

    def recover(self, error: BaseException) -> bool:
        """True when ``error`` took down every job in flight and the executor has been restarted: resubmit them."""
        ...

    def shutdown(self, interrupted: bool = False) -> None: ...


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# -- local worker processes ---------------------------------------------------------------------------


def _die_with_parent(parent: int) -> None:
    """End this worker when the sweep process ``parent`` dies, even by SIGKILL, so that no orphan (hundreds of
    MB, a cell's lock, the pool's resource tracker, which waits for every worker) outlives the sweep: on
    Linux the kernel sends SIGKILL (PR_SET_PDEATHSIG), elsewhere a thread polls the parent's pid."""
    armed = False
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            import ctypes

            PR_SET_PDEATHSIG = 1
            armed = ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL) == 0
    if os.getppid() != parent:  # it died before the line above (a worker starts in seconds): no one will tell us
        os._exit(1)
    if not armed:
        import threading

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, name="clarify-parent-watch", daemon=True).start()


def init_local_worker(threads: int, parent: int | None = None) -> None:
    """A local pool worker: it dies with the sweep, leaves Ctrl-C to it (the sweep stops its workers itself:
    a terminal sends SIGINT to the whole process group), and runs ``threads`` torch threads."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):  # blocked since the spawn (LocalExecutor.submit); now ignored instead
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if parent is not None:
        _die_with_parent(parent)
    import threading

    from tqdm import tqdm

    # tqdm's default lock holds a multiprocessing RLock, a semaphore registered with the pool's resource tracker
    # that a worker killed on Ctrl-C cannot unregister (the tracker then warns of a leak); bars here are off.
    tqdm.set_lock(threading.RLock())
    import torch

    os.environ.setdefault("MUJOCO_GL", "egl")
    torch.set_num_threads(max(1, threads))


@contextlib.contextmanager
def _interrupts_blocked() -> Iterator[None]:
    """SIGINT held back in this thread (a process it starts inherits the mask), delivered when the block ends:
    Ctrl-C pressed meanwhile is late by milliseconds, never lost. CPython starts its resource tracker so too."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class LocalExecutor:
    """A spawn-context process pool; each worker runs ``cores // workers`` torch threads and dies with us."""

    def __init__(self, workers: int | None = None):
        import multiprocessing as mp

        cores = available_cores()
        self.workers = workers or cores
        self.threads = max(1, cores // self.workers)
        self.slots: int | None = self.workers
        self.where = f"{self.workers} local worker process(es)"
        self._context = mp.get_context("spawn")
        self._pool = self._new_pool()

    def _new_pool(self) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(self.workers, mp_context=self._context, initializer=init_local_worker,
                                      initargs=(self.threads, os.getpid()))

    def submit(self, fn: Callable[..., Any], *args: Any, gpu: bool = False) -> cf.Future:
        with _interrupts_blocked():  # a worker spawned here starts with Ctrl-C blocked, until its initializer
            return self._pool.submit(fn, *args)  # ignores it: one interrupted in its imports would break the pool

    def recover(self, error: BaseException) -> bool:
        """A dead worker breaks the whole pool: start a new one for the work still to do."""
        from concurrent.futures.process import BrokenProcessPool

        if isinstance(error, BrokenProcessPool):
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return True
        return False

    def shutdown(self, interrupted: bool = False) -> None:
        """Stop the pool; ``interrupted``: kill its workers first and reap them, so that none is left behind and
        the pool's queues are closed before the interpreter exits (else its resource tracker reports leaked
        semaphores)."""
        if interrupted:
            processes = list((getattr(self._pool, "_processes", None) or {}).values())
            for process in processes:
                with contextlib.suppress(Exception):
                    process.kill()
            for process in processes:
                with contextlib.suppress(Exception):
                    process.join(timeout=10)
        self._pool.shutdown(wait=True, cancel_futures=True)


# -- Ray -------------------------------------------------------------------------------------------------


def call_with_threads(threads: int, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)`` on ``threads`` torch threads (a Ray task: its worker process is shared and long-lived)."""
    import torch

    torch.set_num_threads(max(1, threads))
    return fn(*args)


class RayExecutor:
    """Each job a Ray task asking for ``cpus_per_cell`` CPUs (and ``gpus_per_cell`` GPUs for a job on cuda).

    ``address`` joins an existing cluster (every node must see the sweep root at the same path and
    have this package installed); without one, a local Ray instance with ``workers`` CPUs starts.
    """

    def __init__(self, address: str | None = None, workers: int | None = None, cpus_per_cell: float = 1.0,
                 temp_dir: str | None = None, gpus_per_cell: float = 1.0):
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        try:
            import ray
        except ImportError:
            raise ClarifyError("the ray backend needs Ray: pip install ray (the project's 'ray' extra)") from None
        self._ray = ray
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            options["address"] = address
        else:
            options["num_cpus"] = workers or available_cores()
            if temp_dir:
                options["_temp_dir"] = os.path.abspath(temp_dir)  # not resolved: a short symlink stays short
        try:
            context = ray.init(**options)
        except Exception as error:  # noqa: BLE001 - a cluster that cannot be reached is a user error
            raise ClarifyError(f"ray: cannot start or join a cluster ({one_line(str(error), 200)})") from None
        self.workers = int(ray.cluster_resources().get("CPU", 1) // cpus_per_cell) or 1
        self.threads = max(1, int(cpus_per_cell))
        self.slots: int | None = None
        self.address = getattr(context, "address_info", {}).get("address", address)
        self.where = f"Ray at {self.address}"
        self._cpus, self._gpus = cpus_per_cell, gpus_per_cell
        self._task = ray.remote(call_with_threads)

    def submit(self, fn: Callable[..., Any], *args: Any, gpu: bool = False) -> cf.Future:
        gpus = self._gpus if gpu else 0  # a fraction lets several cells share one GPU
        return self._task.options(num_cpus=self._cpus, num_gpus=gpus).remote(self.threads, fn, *args).future()

    def recover(self, error: BaseException) -> bool:
        return False

    def shutdown(self, interrupted: bool = False) -> None:
        self._ray.shutdown()


def make_executor(backend: str, workers: int | None = None, ray_address: str | None = None,
                  ray_temp_dir: str | None = None, cpus_per_cell: float = 1.0,
                  gpus_per_cell: float = 1.0) -> Executor:
    if backend == "ray":
        return RayExecutor(ray_address, workers, cpus_per_cell, ray_temp_dir, gpus_per_cell)
    return LocalExecutor(workers)


@contextlib.contextmanager
def stopped_on_exit(executor: Executor) -> Iterator[Executor]:
    """``with stopped_on_exit(make_executor(...)) as executor:`` — shut down when the block ends; on Ctrl-C its
    workers are killed first (a second Ctrl-C cannot cut that short) and KeyboardInterrupt goes on up."""
    interrupted, sigint = False, None
    try:
        yield executor
    except KeyboardInterrupt:
        interrupted = True
        sigint = _ignore_interrupts()
        raise
    finally:
        # On Ctrl-C a failure to clean up must not turn the interrupt into a traceback and exit 1.
        with contextlib.suppress(Exception) if interrupted else contextlib.nullcontext():
            executor.shutdown(interrupted)
        if sigint is not None:
            signal.signal(signal.SIGINT, sigint)


def _ignore_interrupts() -> Any:
    """Ignore SIGINT; returns the handler to restore (None off the main thread, where nothing changes)."""
    try:
        return signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:
        return None
