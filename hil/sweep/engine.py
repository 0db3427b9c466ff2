"""Run a sweep's batches on an engine and stream the rows into the results table.

Engines
-------
``local`` (default)
    A process pool over the machine's cores (``workers``, default: all); each worker runs
    whole batches through :func:`hil.batch.simulate.simulate_batch`. ``workers = 1`` runs the
    batches
    in this process.
``dask``
    The same batches as tasks on a Dask cluster: ``scheduler = "tcp://host:port"`` connects
    to a running one (``dask scheduler`` / ``dask worker``, see docs/sweeps.md); without it a
    :class:`distributed.LocalCluster` of ``workers`` single-threaded workers is started, bound
    to 127.0.0.1 with no dashboard and no HTTP server (distributed always starts one: its
    routes are emptied and it is stopped once the cluster is up) unless ``dashboard`` is set
    (``--dashboard``: the dashboard on 127.0.0.1:8787, or the next free port). Needs
    ``pip install -e '.[dask]'`` from a clone.

Both engines keep at most two batches per worker in flight and write each batch's rows as
soon as it finishes, so memory does not grow with the number of cases; both give the same
table for the same sweep (each case's result depends on the sweep file alone).

Workers die with their parent: a pool worker asks the kernel for SIGKILL when the process that
forked it dies (Linux ``prctl(PR_SET_PDEATHSIG)``; elsewhere a thread polls the parent's pid),
so a ``hil sweep`` killed by SIGKILL leaves no worker computing for nobody. Dask's worker
processes do the same by themselves (distributed watches its parent's pipe).
"""

from __future__ import annotations

import ctypes
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.sweep.spec import SweepError, SweepSpec, check_size
from hil.sweep.table import BadPart, ResultsTable, make_row

__all__ = ["BatchOutput", "SweepSummary", "run_batch", "run_sweep"]


@dataclass
class BatchOutput:
    """What one batch sends back: its rows and the periods it simulated."""

    rows: list[dict[str, Any]]
    case_periods: int
    cpu_s: float


@dataclass
class SweepSummary:
    """The ``--json`` summary of a run (plus where things went)."""

    cases: int
    skipped: int
    ran: int
    failures: int
    diverged: int
    scalar_fallback: int
    wall_s: float
    case_periods: int
    table: str
    plot: str
    engine: str
    workers: int
    #: Parts found bad on resume, moved aside, their cases run again.
    bad_parts: tuple[BadPart, ...] = ()
    #: The dashboard's URL (``--dashboard``), else "".
    dashboard: str = ""

    @property
    def case_periods_per_s(self) -> float:
        """Periods simulated by this run per wall-clock second."""
        return self.case_periods / self.wall_s if self.wall_s > 0 else math.nan

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict with the keys of the issue (``cases``, ``failures``, ...)."""
        return {
            "cases": self.cases,
            "failures": self.failures,
            "wall_s": self.wall_s,
            "case_periods_per_s": self.case_periods_per_s,
            "ran": self.ran,
            "skipped": self.skipped,
            "diverged": self.diverged,
            "scalar_fallback": self.scalar_fallback,
            "case_periods": self.case_periods,
            "engine": self.engine,
            "workers": self.workers,
            "table": self.table,
            "plot": self.plot,
            "bad_parts": [b.as_dict() for b in self.bad_parts],
            "dashboard": self.dashboard or None,
        }


_BLAS_PINNED = False


def _pin_blas() -> None:
    """One BLAS thread per worker process (the workers are the parallelism; a threaded BLAS
    on the small matrices of a design only contends for the cores)."""
    global _BLAS_PINNED
    if _BLAS_PINNED:
        return
    _BLAS_PINNED = True
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return
    threadpool_limits(limits=1, user_api="blas")


_PR_SET_PDEATHSIG = 1  # linux/prctl.h
_PARENT_POLL_S = 0.5


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(_PARENT_POLL_S)
    os._exit(1)


def die_with_parent(parent: int) -> None:
    """Make this process end when ``parent`` (the pid that started it) dies.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (the kernel kills it at once); elsewhere a
    daemon thread polls the parent's pid every 0.5 s. Already orphaned: exit now.
    """
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)
    if not armed:
        threading.Thread(target=_watch_parent, args=(parent,), name="hil-sweep-parent",
                         daemon=True).start()


def run_batch(spec: SweepSpec, case_ids: list[int], min_group: int | None = None) -> BatchOutput:
    """Simulate the cases ``case_ids`` of ``spec``; a case that raises becomes its error row.

    This is the task every engine runs (in a worker process or on a Dask worker).
    ``min_group``: see :func:`hil.batch.simulate.simulate_batch` (default
    :data:`hil.batch.simulate.MIN_GROUP`).
    """
    from hil.batch.simulate import MIN_GROUP, simulate_batch

    _pin_blas()
    t0 = time.process_time()
    rows: dict[int, dict[str, Any]] = {}
    todo: list[tuple[int, dict[str, Any], Any]] = []
    for case in case_ids:
        params = spec.params(case)
        try:
            _, cfg = spec.config(case, build=False)
        except Exception as err:  # a bad draw is the case's error, not the sweep's
            rows[case] = make_row(case, params, spec.axes, None, "", f"{type(err).__name__}: "
                                  f"{err}")
            continue
        todo.append((case, params, cfg))
    periods = 0
    mg = MIN_GROUP if min_group is None else min_group
    results = simulate_batch([cfg for _, _, cfg in todo], min_group=mg) if todo else []
    for (case, params, _), res in zip(todo, results, strict=True):
        rows[case] = make_row(case, params, spec.axes, res.summary, res.kernel, res.error)
        if res.summary is not None:
            periods += int(res.summary["periods"])
    return BatchOutput([rows[c] for c in case_ids], periods, time.process_time() - t0)


def _run_local(spec: SweepSpec, batches: Iterator[list[int]], workers: int,
               sink: Callable[[BatchOutput], None], min_group: int | None) -> None:
    if workers <= 1:
        for ids in batches:
            sink(run_batch(spec, ids, min_group))
        return
    import multiprocessing as mp

    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=die_with_parent,
                             initargs=(os.getpid(),)) as pool:
        pending: set[Future[BatchOutput]] = set()
        for ids in batches:
            pending.add(pool.submit(run_batch, spec, ids, min_group))
            while len(pending) >= 2 * workers:
                finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    sink(fut.result())
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                sink(fut.result())


def _stop_http(dask_worker: Any = None) -> None:
    """Stop a distributed server's HTTP listener (run on its event loop)."""
    server = getattr(dask_worker, "http_server", None)
    if server is not None:
        server.stop()


#: Where ``--dashboard`` serves (loopback only); distributed takes the next port if it is busy.
DASHBOARD_ADDRESS = "127.0.0.1:8787"


def _local_cluster(workers: int, processes: bool, dashboard: bool) -> Any:
    """A LocalCluster on 127.0.0.1; without ``dashboard``, no HTTP listener once it is up."""
    import dask
    from distributed import LocalCluster

    # worker processes talk TCP on 127.0.0.1 only; in-process workers (processes=False,
    # used by the tests) talk over distributed's in-process transport
    net = {"host": "127.0.0.1"} if processes else {}
    if dashboard:
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=processes,
                            dashboard_address=DASHBOARD_ADDRESS, **net)
    # distributed's scheduler always starts an HTTP server (8787 when dashboard_address is
    # None): give it no routes, a random loopback port, and stop it once it is up
    with dask.config.set({"distributed.scheduler.http.routes": [],
                          "distributed.worker.http.routes": []}):
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=processes,
            dashboard_address=None,
            scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"}, **net,
        )

    async def stop() -> None:
        _stop_http(cluster.scheduler)

    cluster.sync(stop)
    return cluster


def _run_dask(spec: SweepSpec, batches: Iterator[list[int]], workers: int,
              scheduler: str | None, sink: Callable[[BatchOutput], None],
              processes: bool, min_group: int | None, dashboard: bool = False) -> str:
    """Run the batches on Dask; returns the dashboard's URL ("" without one)."""
    try:
        from distributed import Client, as_completed
    except ImportError as err:
        raise SweepError(
            "--engine dask needs dask and distributed: pip install -e '.[dask]' (from a clone)"
        ) from err
    cluster = None
    link = ""
    if scheduler is None:
        cluster = _local_cluster(workers, processes, dashboard)
        client = Client(cluster)
        if dashboard:
            link = str(cluster.dashboard_link)
            print(f"hil sweep: Dask dashboard at {link}", file=sys.stderr, flush=True)
        else:
            client.run(_stop_http)  # the workers' HTTP listeners (no routes) too
    else:
        try:
            client = Client(scheduler, timeout=30)
        except OSError as err:
            raise SweepError(f"--scheduler {scheduler}: cannot connect ({err})") from err
    try:
        nworkers = max(1, len(client.scheduler_info().get("workers", {})) or workers)
        spec_f = client.scatter(spec, broadcast=True)
        ac = as_completed()
        inflight = 0
        it = iter(batches)
        for ids in it:
            ac.add(client.submit(run_batch, spec_f, ids, min_group, pure=False))
            inflight += 1
            if inflight >= 2 * nworkers:
                break
        for fut in ac:
            sink(fut.result())
            fut.release()
            nxt = next(it, None)
            if nxt is not None:
                ac.add(client.submit(run_batch, spec_f, nxt, min_group, pure=False))
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return link


class _Progress:
    def __init__(self, total: int, initial: int, enabled: bool) -> None:
        self.bar: Any = None
        if enabled:
            try:
                from tqdm import tqdm
            except ImportError:
                return
            self.bar = tqdm(total=total, initial=initial, unit="case", dynamic_ncols=True,
                            smoothing=0.1, desc="hil sweep")

    def update(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_sweep(
    spec: SweepSpec,
    out_dir: str | Path,
    *,
    engine: str = "local",
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    dask_processes: bool = True,
    fmt: str | None = None,
    plot: bool = True,
    min_group: int | None = None,
    dashboard: bool = False,
    max_case_periods: float | None = None,
    max_memory_mb: float | None = None,
    on_bad_part: Callable[[BadPart], None] | None = None,
) -> SweepSummary:
    """Run (or resume) ``spec``, writing the table under ``out_dir``; returns the summary.

    Nothing starts (no directory, no worker) if the sweep is above its size bounds
    (:func:`hil.sweep.spec.check_size`; ``max_case_periods``/``max_memory_mb`` override the
    sweep file's). On resume every part is verified; ``on_bad_part`` is told of each one
    moved aside (its cases run again).
    """
    if engine not in ("local", "dask"):
        raise SweepError(f"--engine: 'local' or 'dask', got {engine!r}")
    if dashboard and (engine != "dask" or scheduler is not None):
        raise SweepError("--dashboard: only with --engine dask and its own LocalCluster (a "
                         "cluster given by --scheduler has its own)")
    nworkers = workers if workers is not None else (os.cpu_count() or 1)
    if nworkers < 1:
        raise SweepError(f"--workers: must be >= 1 (got {nworkers})")
    check_size(spec, max_case_periods=max_case_periods, max_memory_mb=max_memory_mb)
    table = ResultsTable(out_dir, spec, fmt=fmt)
    done = table.done_cases()
    if on_bad_part is not None:
        for bad in table.bad_parts:
            on_bad_part(bad)
    total = spec.num_cases
    stats = {"ran": 0, "periods": 0}
    bar = _Progress(total, len(done), progress)

    def sink(out: BatchOutput) -> None:
        table.write_part(out.rows)
        stats["ran"] += len(out.rows)
        stats["periods"] += out.case_periods
        bar.update(len(out.rows))

    t0 = time.perf_counter()
    link = ""
    try:
        batches = spec.batches(done)
        if engine == "local":
            _run_local(spec, batches, nworkers, sink, min_group)
        else:
            link = _run_dask(spec, batches, nworkers, scheduler, sink, dask_processes,
                             min_group, dashboard)
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    failures = diverged = scalar = 0
    for row in table.iter_rows():
        failures += bool(row["error"])
        diverged += bool(row["diverged"])
        scalar += row["kernel"] == "scalar"
    target = table.merge()
    plot_path = ""
    if plot:
        from hil.sweep.plot import plot_sweep

        plot_path = plot_sweep(spec, target, table.out / "plot.png")
    return SweepSummary(
        cases=total, skipped=len(done), ran=stats["ran"], failures=failures, diverged=diverged,
        scalar_fallback=scalar, wall_s=wall, case_periods=stats["periods"], table=str(target),
        plot=plot_path, engine=engine, workers=nworkers, bad_parts=tuple(table.bad_parts),
        dashboard=link,
    )
