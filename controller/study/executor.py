"""One executor behind every study command (campaign, tune, sweep).

A study is a list of independent cases; :meth:`Executor.map` runs a picklable function over
them and returns every result in case order, whichever of three back ends ran them:

* ``dask`` (the default where Dask distributed is installed, ``pip install .[dask]``):
  a :class:`distributed.LocalCluster` of worker *processes* listening on 127.0.0.1 only, or,
  with ``scheduler="tcp://HOST:8786"``, an existing cluster (deploy/README.md says how to
  start one).  A worker that dies mid-study has its cases re-run elsewhere by the scheduler.
* ``pool``: a process pool on this machine (the fallback without Dask).  A pool worker that
  dies takes the pool's pending cases with it; those are reported as failed.
* ``jobs=1`` without a scheduler runs the cases in this process, one after another.

Every case carries its own seed and the case functions are pure, so a result does not depend
on the back end, the worker or the order of completion: the results are equal bit for bit.

A case that raises is reported as a :class:`Failure` naming the case and the cause
(``ExcType: message``); the other cases' results are kept.  Progress is reported as the cases
finish, through the ``progress`` callback.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any, Callable, Iterable, Sequence

KINDS = ("auto", "dask", "pool")


class ExecutorError(ValueError):
    """Bad executor options or an unreachable cluster (one line, naming the option)."""


@dataclass(frozen=True)
class Failure:
    """One case that raised: its index in the study, its label and the cause."""
    index: int
    label: str
    error: str

    def __str__(self) -> str:
        return f"case {self.index} ({self.label}) failed: {self.error}"


@dataclass
class StudyRun:
    """What :meth:`Executor.map` returns: ``results[i]`` is case i's result or None if it failed."""
    results: list[Any]
    failures: list[Failure] = field(default_factory=list)
    wall_s: float = 0.0
    backend: str = ""

    @property
    def succeeded(self) -> list[Any]:
        return [r for r in self.results if r is not None]


Progress = Callable[[int, int, int, Any], None]  # (done, total, index, result or Failure)


def dask_available() -> bool:
    try:
        import distributed  # noqa: F401
    except ImportError:
        return False
    return True


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def check_scheduler_address(address: str) -> str:
    """``tcp://HOST:PORT`` (or ``tls://``); anything else is refused naming --scheduler."""
    scheme, sep, rest = address.partition("://")
    host, colon, port = rest.rpartition(":")
    if not sep or scheme not in ("tcp", "tls") or not colon or not host or not port.isdigit() \
            or not 0 < int(port) < 65536:
        raise ExecutorError(f"--scheduler: expected tcp://HOST:PORT, got {address!r}")
    return address


class Executor:
    """Runs study cases on Dask, a process pool or in this process (module docstring).

    Use as a context manager when mapping several times (the tuner maps once per
    generation), so the cluster or pool is started once; :meth:`map` outside a ``with``
    starts and stops one for that call.
    """

    def __init__(self, kind: str = "auto", jobs: int | None = None, scheduler: str | None = None,
                 log: Callable[[str], None] | None = None):
        if kind not in KINDS:
            raise ExecutorError(f"--executor: choose one of {', '.join(KINDS)}, got {kind!r}")
        if jobs is not None and (isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1):
            raise ExecutorError(f"--jobs must be a whole number >= 1, got {jobs!r}")
        if scheduler is not None:
            check_scheduler_address(scheduler)
            if kind == "pool":
                raise ExecutorError("--scheduler needs the dask executor, not --executor pool")
        if kind == "auto":
            kind = "dask" if (scheduler or dask_available()) else "pool"
        if kind == "dask" and not dask_available():
            raise ExecutorError("the dask executor needs Dask distributed: pip install '.[dask]' "
                                "(or use --executor pool)")
        self.jobs = jobs or os.cpu_count() or 1
        self.scheduler = scheduler
        self.kind = "serial" if (self.jobs == 1 and scheduler is None) else kind
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._cluster = None
        self._client = None
        self._pool: ProcessPoolExecutor | None = None
        self._depth = 0

    # -- lifecycle ----------------------------------------------------------------------
    def describe(self) -> str:
        if self.kind == "dask":
            return (f"Dask cluster at {self.scheduler}" if self.scheduler
                    else f"local Dask cluster, {self.jobs} worker processes")
        if self.kind == "pool":
            return f"process pool, {self.jobs} workers"
        return "this process (serial)"

    def __enter__(self) -> "Executor":
        if self._depth == 0:
            self._start()
        self._depth += 1
        return self

    def __exit__(self, *exc) -> None:
        self._depth -= 1
        if self._depth == 0:
            self._stop()

    def _start(self) -> None:
        if self.kind == "pool":
            # fork shares the imported modules and the compiled kernels' cache state.
            self._pool = ProcessPoolExecutor(self.jobs, mp_context=get_context("fork"))
        elif self.kind == "dask":
            import logging
            from distributed import Client, LocalCluster
            if self.scheduler:
                try:
                    self._client = Client(self.scheduler, timeout="10s")
                except (OSError, TimeoutError) as exc:
                    raise ExecutorError(f"--scheduler {self.scheduler}: cannot connect ({_describe(exc)})") from None
            else:
                # Loopback only (the dashboard too, on a free port): a study opens no port to the network;
                # failures are reported by map(), so the workers' own error logs are silenced.
                self._cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1, processes=True,
                                             host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                             silence_logs=logging.CRITICAL)
                self._client = Client(self._cluster)

    def _stop(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    # -- running ------------------------------------------------------------------------
    def map(self, fn: Callable[[Any], Any], items: Sequence[Any], labels: Iterable[str] | None = None,
            progress: Progress | None = None) -> StudyRun:
        """``fn(item)`` for every item; results in item order, failures reported, none lost."""
        items = list(items)
        labels = list(labels) if labels is not None else [str(i) for i in range(len(items))]
        if len(labels) != len(items):
            raise ValueError("labels and items differ in length")
        run = StudyRun([None] * len(items), backend=self.describe())
        t0 = time.perf_counter()
        with self:
            if self.kind == "serial":
                self._map_serial(fn, items, labels, run, progress)
            elif self.kind == "pool":
                futures = {self._pool.submit(fn, item): i for i, item in enumerate(items)}
                self._collect(as_completed(futures), futures, labels, run, progress,
                              lambda f: f.exception(), lambda f: f.result())
            else:
                from distributed import as_completed as dask_completed
                futures = self._client.map(fn, items, pure=False)
                index = {f.key: i for i, f in enumerate(futures)}
                self._collect(dask_completed(futures), {f: index[f.key] for f in futures}, labels, run,
                              progress, lambda f: f.exception() if f.status == "error" else None,
                              lambda f: f.result())
                del futures  # release the results on the cluster
        run.wall_s = time.perf_counter() - t0
        return run

    def _map_serial(self, fn, items, labels, run: StudyRun, progress) -> None:
        for i, item in enumerate(items):
            try:
                outcome = run.results[i] = fn(item)
            except Exception as exc:  # a failed case is reported, the study goes on
                outcome = self._fail(run, i, labels[i], exc)
            if progress:
                progress(i + 1, len(items), i, outcome)

    def _collect(self, completed, index_of, labels, run: StudyRun, progress, exception_of, result_of) -> None:
        for done, fut in enumerate(completed, 1):
            i = index_of[fut]
            try:
                exc = exception_of(fut)
                outcome = run.results[i] = result_of(fut) if exc is None else None
            except Exception as err:  # e.g. a worker lost too often, or a broken pool
                exc = err
            if exc is not None:
                outcome = self._fail(run, i, labels[i], exc)
            if progress:
                progress(done, len(labels), i, outcome)

    def _fail(self, run: StudyRun, i: int, label: str, exc: BaseException) -> Failure:
        failure = Failure(i, label, _describe(exc))
        run.failures.append(failure)
        self.log(f"  {failure}")
        return failure


# -- command-line options, shared by campaign, tune, sweep and bench -------------------------
def add_executor_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--jobs", type=int, default=None,
                   help="workers on this machine (default: every core; 1 runs in this process)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run the cases on an existing Dask cluster (see deploy/README.md)")
    p.add_argument("--executor", choices=KINDS, default="auto",
                   help="dask (local cluster), pool (process pool) or auto: dask where installed "
                        "(default auto)")


def executor_from_args(args: argparse.Namespace, log: Callable[[str], None] | None = None) -> Executor:
    """The executor the options name; bad values raise ExecutorError naming the option."""
    return Executor(getattr(args, "executor", "auto"), getattr(args, "jobs", None),
                    getattr(args, "scheduler", None), log=log)
