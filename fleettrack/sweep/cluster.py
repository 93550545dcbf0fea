"""The Dask shell: plan tasks, submit them, store each cell as it arrives.

The only module that imports Dask. A `LocalCluster` of worker processes by
default, or a running scheduler by address. Dask reruns the tasks of a worker
that dies; cells are stored by index once each (`SweepDir.write_cell`), so a
task that ran twice adds nothing twice.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fleettrack.runtime import end_processes
from fleettrack.sweep.plan import cell_cost, chunk
from fleettrack.sweep.spec import Cell, SweepError, SweepSpec
from fleettrack.sweep.store import SweepDir
from fleettrack.sweep.work import ready, run_cells

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SweepRun:
    total: int  # cells in the grid
    skipped: int  # already in DIR before this run
    computed: int  # finished and stored by this run
    duplicates: int  # results that arrived for a cell already stored (dropped)
    tasks: int
    workers: int  # worker threads that took tasks
    wall_s: float  # from the first task submitted to the last cell stored
    compute_s: float  # sum of evaluate() times of the cells stored
    table: tuple[Path, Path] | None  # (parquet, csv)


@dataclass(frozen=True)
class Hooks:
    """Callbacks for the shell's progress display; all optional."""

    connecting: Callable[[str], None] | None = None  # what is being started or joined
    started: Callable[[int, int, int, int], None] | None = None  # total, skipped, tasks, workers
    cells: Callable[[int], None] | None = None  # this many more cells stored


def default_workers() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def connect(scheduler: str | None, workers: int | None, timeout_s: float = 60.0,
            connect_timeout_s: float = 15.0) -> Iterator[Any]:
    """A Client on a fresh LocalCluster (processes, one thread each) or on `scheduler`."""
    from distributed import Client, LocalCluster

    # distributed sets its own loggers to INFO at import; follow the application's level
    logging.getLogger("distributed").setLevel(logging.getLogger().getEffectiveLevel())
    if scheduler is None:
        n = workers or default_workers()
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                          host="127.0.0.1", dashboard_address="127.0.0.1:0",
                          silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
            yield client
        return
    try:
        client = Client(scheduler, timeout=connect_timeout_s)
    except (OSError, TimeoutError) as exc:
        raise SweepError(f"--scheduler {scheduler}: no scheduler answered ({exc}); start one "
                         f"with `dask scheduler` or check the address") from None
    try:
        try:
            client.wait_for_workers(workers or 1, timeout=timeout_s)
        except TimeoutError:
            raise SweepError(f"--scheduler {scheduler}: fewer than {workers or 1} worker(s) "
                             f"joined in {timeout_s:.0f} s; start them with "
                             f"`dask worker {scheduler}`") from None
        yield client
    finally:
        client.close()


def worker_threads(client: Any) -> int:
    info = client.scheduler_info()
    return max(1, sum(int(w.get("nthreads", 1)) for w in info["workers"].values()))


def run_sweep(spec: SweepSpec, cells: Sequence[Cell], out: str | Path, *,
              scheduler: str | None = None, workers: int | None = None,
              tasks_per_worker: int = 8, hooks: Hooks = Hooks(),
              client: Any = None) -> SweepRun:
    """Run the cells of `spec` not yet in `out`, store each, write the table.

    `client`: use this Dask client instead of connecting (tests, benchmarks).
    """
    store = SweepDir.open(out, spec)
    done = store.done()
    todo = [c for c in cells if c.index not in done]
    computed = duplicates = tasks = threads = 0
    compute_s = wall_s = 0.0
    if todo:
        with contextlib.ExitStack() as stack:
            if client is None:
                if hooks.connecting:
                    hooks.connecting(f"joining {scheduler}" if scheduler else
                                     f"starting {workers or default_workers()} local worker "
                                     f"processes")
                client = stack.enter_context(connect(scheduler, workers))
            _warm(client)
            threads = worker_threads(client)
            plan = chunk([cell_cost(c.scenario, spec.runs) for c in todo], threads,
                         tasks_per_worker)
            tasks = len(plan)
            if hooks.started:
                hooks.started(len(cells), len(cells) - len(todo), tasks, threads)
            by_index = {c.index: c for c in todo}
            token = uuid.uuid4().hex[:8]
            t0 = time.perf_counter()
            futures = [
                client.submit(run_cells,
                              [(todo[i].index, todo[i].data, todo[i].scenario.name) for i in r],
                              spec.runs, spec.seed, key=f"fleettrack-sweep-{token}-{n}",
                              pure=False)
                for n, r in enumerate(plan)
            ]
            try:
                for result in _results(futures):
                    new = 0
                    for index, summary, pid in result:
                        if store.write_cell(by_index[index], summary, ran_on=pid):
                            new += 1
                            compute_s += float(summary["seconds"])
                        else:
                            duplicates += 1
                    computed += new
                    if hooks.cells and new:
                        hooks.cells(new)
            except BaseException:
                store.write_table(cells)  # what is done so far; rerunning resumes
                raise
            wall_s = time.perf_counter() - t0
    paths = store.write_table(cells)
    return SweepRun(len(cells), len(cells) - len(todo), computed, duplicates, tasks, threads,
                    wall_s, compute_s, paths)


def _warm(client: Any) -> None:
    try:
        client.run(ready)
    except ModuleNotFoundError as exc:
        _raise_task_error(exc)


def _results(futures: list[Any]) -> Iterator[Any]:
    from distributed import as_completed

    try:
        for future, result in as_completed(futures, with_results=True):
            future.release()
            yield result
    except Exception as exc:
        for f in futures:
            f.cancel()
        _raise_task_error(exc)


def _raise_task_error(exc: BaseException) -> None:
    from distributed.scheduler import KilledWorker

    if isinstance(exc, KilledWorker):
        raise SweepError(f"the workers running task {exc.args[0]} kept dying (out of memory, "
                         f"or killed); the cells stored so far are kept, rerun the same "
                         f"command to resume") from None
    if isinstance(exc, ModuleNotFoundError) and "fleettrack" in str(exc):
        raise SweepError("the workers cannot import fleettrack: install it (same version) "
                         "where `dask worker` runs") from None
    raise exc


CLOSE_GRACE_S = 5.0
"""How long a cluster process may take to exit on SIGTERM before it is killed."""


class LoopbackCluster:
    """A real `dask scheduler` and `dask worker` processes on 127.0.0.1 (tests, benchmarks).

    Ports are the system's choice (port 0); the scheduler's address comes from its
    scheduler file. Workers run without a nanny, one thread each, so that killing
    one's process kills that worker and nothing restarts it.
    """

    def __init__(self, workers: int, work_dir: Path, timeout_s: float = 90.0):
        self.n = workers
        self.dir = Path(work_dir)
        self.timeout_s = timeout_s
        self.address = ""
        self.scheduler: Any = None
        self.workers: dict[str, Any] = {}
        self.client: Any = None
        self._logs: list[Any] = []

    def _spawn(self, name: str, args: list[str]) -> Any:
        import sys

        logf = open(self.dir / f"{name}.log", "ab")  # noqa: SIM115 - closed in close()
        self._logs.append(logf)
        return subprocess.Popen([sys.executable, "-m", "dask", *args], stdout=logf,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)

    def start(self) -> LoopbackCluster:
        import json

        from distributed import Client

        self.dir.mkdir(parents=True, exist_ok=True)
        sfile = self.dir / "scheduler.json"
        sfile.unlink(missing_ok=True)
        self.scheduler = self._spawn("scheduler", [
            "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
            "--scheduler-file", str(sfile)])
        deadline = time.monotonic() + self.timeout_s
        while not sfile.is_file():
            if self.scheduler.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"dask scheduler did not start; see {self.dir}/scheduler.log")
            time.sleep(0.05)
        self.address = json.loads(sfile.read_text())["address"]
        for i in range(self.n):
            self.add_worker(f"w{i}")
        self.client = Client(self.address, timeout=self.timeout_s)
        self.client.wait_for_workers(self.n, timeout=self.timeout_s)
        return self

    def add_worker(self, name: str) -> None:
        self.workers[name] = self._spawn(name, [
            "worker", self.address, "--name", name, "--nthreads", "1", "--no-nanny",
            "--host", "127.0.0.1", "--no-dashboard"])

    def address_of(self, name: str) -> str:
        for addr, info in self.client.scheduler_info()["workers"].items():
            if info.get("name") == name:
                return str(addr)
        raise KeyError(name)

    def kill(self, name: str) -> None:
        """SIGKILL one worker process: no goodbye to the scheduler."""
        proc = self.workers.pop(name)
        proc.kill()
        proc.wait(timeout=self.timeout_s)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        # Workers first, the scheduler once they are gone: a worker stopped after its
        # scheduler spends its connect timeout (about 20 s) trying to say goodbye.
        for group in (list(self.workers.values()), [self.scheduler] if self.scheduler else []):
            end_processes(group, grace_s=CLOSE_GRACE_S)  # stuck ones: killed, nothing to report
        self.workers.clear()
        self.scheduler = None
        for f in self._logs:
            f.close()
        self._logs.clear()

    def __enter__(self) -> LoopbackCluster:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
