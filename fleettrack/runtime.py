"""What every process shell shares: the event loop policy and the signing key file."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Coroutine, Iterator, Sequence
from pathlib import Path
from typing import Any


def run_async(main: Coroutine[Any, Any, Any]) -> Any:
    """asyncio.run on uvloop where available: a large win for UDP-heavy processes.

    With FLEETTRACK_PROFILE=DIR set, the process runs under cProfile and leaves its
    profile in DIR/<process>-<pid>.prof (for `python -m pstats` or snakeviz).
    """
    try:
        import uvloop
    except ImportError:  # pragma: no cover - uvloop is a dependency on Linux/macOS
        runner: Callable[[Any], Any] = asyncio.run
    else:
        runner = uvloop.run
    profile_dir = os.environ.get("FLEETTRACK_PROFILE")
    if not profile_dir:
        return runner(main)
    import cProfile
    import time

    prof = cProfile.Profile(time.process_time)  # CPU time: the idle waits are not counted
    try:
        return prof.runcall(runner, main)
    finally:
        name = Path(sys.argv[0]).parent.name if sys.argv[0].endswith("__main__.py") else "proc"
        Path(profile_dir).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(Path(profile_dir) / f"{name}-{os.getpid()}.prof"))


def context_switches() -> int:
    """This process's context switches so far (voluntary and not): its wake-ups, roughly."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return int(ru.ru_nvcsw + ru.ru_nivcsw)


def load_signing_key(path: str | None) -> bytes | None:
    """A MAVLink 2 signing key: a file of 32 raw bytes or 64 hex characters."""
    if path is None:
        return None
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ValueError(f"--signing-key {path}: cannot read: {exc.strerror}") from None
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (ValueError, UnicodeDecodeError):
            pass
    if len(data) == 32:
        return data
    raise ValueError(f"--signing-key {path}: need 32 raw bytes or 64 hex characters, "
                     f"got {len(data)} bytes")


log = logging.getLogger(__name__)

PARENT_PID_ENV = "FLEETTRACK_PARENT_PID"
"""Set by the launcher in each child's environment: the pid the child must not outlive."""

_PR_SET_PDEATHSIG = 1


def exit_process(code: int) -> None:
    """End a fleet process at once with `code`, after flushing logs and standard streams.

    A process shell calls this once its own cleanup (stats, tlog) is done. It skips the
    interpreter's teardown of numpy, scipy and the generated dialect: about 0.1-0.5 s of
    CPU on an idle 2-core machine, and seconds on a busy one, which made a fleet's
    companions outlive the launcher's SIGTERM grace."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # closed or gone: nothing to lose
            stream.flush()
    os._exit(code)


def end_processes(procs: Sequence[subprocess.Popen[Any]], grace_s: float) -> None:
    """SIGTERM every process of `procs` still running, then SIGKILL each one that has
    not exited within `grace_s` of that; returns once all of them are reaped."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:  # stuck: killed
            p.kill()
            p.wait()


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Ask for `sig` when the launcher that started this process dies (even by kill -9).

    Linux's PR_SET_PDEATHSIG (via ctypes prctl); where there is none, a daemon thread
    checks twice a second whether the launcher is still the parent. Then, closing the
    race where the launcher died before the request, the parent is checked once now.
    Nothing happens without `PARENT_PID_ENV` (a process started by hand)."""
    expected = os.environ.get(PARENT_PID_ENV)
    if not expected or not expected.isdigit():
        return
    launcher = int(expected)
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl")
    except (OSError, AttributeError):
        import threading

        def watch() -> None:
            import time

            while os.getppid() == launcher:
                time.sleep(0.5)
            os.kill(os.getpid(), sig)

        threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    if os.getppid() != launcher:
        os.kill(os.getpid(), sig)


REALTIME_PRIORITY = 10
"""SCHED_FIFO priority `fleettrack up --realtime auto` asks for: above every normal
process, below the kernel's interrupt threads (50)."""


def realtime_permitted(priority: int = REALTIME_PRIORITY) -> bool:
    """Whether this user may ask for SCHED_FIFO at `priority` (root, or RLIMIT_RTPRIO)."""
    if not hasattr(os, "SCHED_FIFO"):
        return False
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return os.geteuid() == 0 or soft == resource.RLIM_INFINITY or soft >= priority


def parse_priority(text: str) -> int:
    """A --realtime priority: 0 (off) or 1..99; ValueError saying what is wrong."""
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"need an integer 0..99, got {text!r}") from None
    if not 0 <= value <= 99:
        raise ValueError(f"need 0 (off) or a SCHED_FIFO priority 1..99, got {value}")
    return value


def argument_type(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """An argparse `type=` from a parser that raises ValueError saying what is wrong:
    argparse then shows that message (not its generic "invalid value")."""
    import argparse

    def convert(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    convert.__name__ = parse.__name__
    return convert


def add_realtime_argument(parser: Any) -> None:
    parser.add_argument("--realtime", type=argument_type(parse_priority), default=0,
                        metavar="PRIO",
                        help="run under SCHED_FIFO real-time scheduling at this priority "
                        "(1..99; needs root, CAP_SYS_NICE or `ulimit -r`; falls back to "
                        "normal scheduling with a warning). Default 0: normal scheduling")


def add_mqtt_arguments(parser: Any, what: str = "telemetry") -> None:
    """``--mqtt URL``, ``--mqtt-credentials FILE`` and ``--fleet NAME``, as every process
    shell takes them (`fleettrack.telemetry.credentials.resolve_credentials` reads them)."""
    parser.add_argument("--mqtt", default=None, metavar="URL",
                        help=f"MQTT broker for {what} ('none': no MQTT)")
    add_mqtt_access_arguments(parser)
    parser.add_argument("--fleet", default="default",
                        help="fleet name on MQTT (default 'default')")


def add_mqtt_access_arguments(parser: Any) -> None:
    """``--mqtt-credentials FILE`` and ``--mqtt-ca FILE``: how a client gets into the broker."""
    parser.add_argument("--mqtt-credentials", default=None, metavar="FILE",
                        help="MQTT user:password file, mode 0600 (default: the file in "
                        "$FLEETTRACK_MQTT_CREDENTIALS, else $FLEETTRACK_MQTT_USERNAME and "
                        "$FLEETTRACK_MQTT_PASSWORD, else anonymous); never a password in --mqtt")
    parser.add_argument("--mqtt-ca", default=None, metavar="PEM",
                        help="for an mqtts:// broker: the certificate (authority) to trust "
                        "(default: the system's)")


def mqtt_url_of(value: str | None) -> str | None:
    """The broker URL of ``--mqtt``: None when absent or 'none'."""
    return None if (value or "none").lower() == "none" else value


def startup_priority(priority: int) -> int:
    """The SCHED_FIFO priority of a process's start-up when its steps run at `priority`:
    one below (ahead of every normally scheduled process, behind the running fleet's
    steps); 0 (normal scheduling) stays 0."""
    return max(1, priority - 1) if priority > 0 else 0


def apply_realtime(priority: int) -> str | None:
    """Run this process under SCHED_FIFO at `priority` (1..99); 0 leaves it as it is.

    Why: nine processes share a few cores, and each of their steps is a short
    burst of work between two datagrams. Under the default time-sharing policy a
    process woken by a datagram preempts the one mid-step, so a step that needs
    0.5 ms of CPU can take several. First-in-first-out real-time scheduling runs
    each burst to completion (as real-time flight stacks run their tasks) and the
    kernel's real-time throttling (sched_rt_runtime_us, 95 % by default) keeps the
    machine responsive. Children do not inherit it (SCHED_RESET_ON_FORK).

    Returns None on success, else why not (logged as a warning): the process
    then runs with normal scheduling.
    """
    if priority == 0:
        return None
    if not hasattr(os, "sched_setscheduler"):
        why = "this platform has no SCHED_FIFO"
    else:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0),
                                  os.sched_param(priority))
            log.info("real-time scheduling: SCHED_FIFO priority %d", priority)
            return None
        except PermissionError:
            why = ("not permitted: run as root, grant CAP_SYS_NICE or raise the real-time "
                   f"limit (ulimit -r {priority}; compose: the rtprio ulimit)")
        except OSError as exc:
            why = f"refused: {exc.strerror}"
    log.warning("real-time scheduling off (%s); running with normal scheduling", why)
    return why


def scheduling() -> str:
    """This process's scheduling policy, for its stats: "SCHED_FIFO 10" or "normal"."""
    try:
        policy = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        if policy == getattr(os, "SCHED_FIFO", None):
            return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
    except (AttributeError, OSError):
        pass
    return "normal"


RECEIVE_BUFFER_BYTES = 8 << 20
"""Socket receive buffer: a burst of a few thousand datagrams must not overflow it."""


class BindError(OSError):
    """A port a process must bind is held by someone else (another fleet on the same
    --base-port, say): one line naming the port, what binds it and the way out. A process
    shell prints it as its error and exits 2, before anything runs."""


def enlarge_receive_buffer(sock: socket.socket, rcvbuf: int = RECEIVE_BUFFER_BYTES) -> int:
    """Ask for `rcvbuf` bytes of receive buffer (SO_RCVBUFFORCE as root, past
    net.core.rmem_max; else SO_RCVBUF, capped there); returns what the kernel granted."""
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, rcvbuf)
            break
        except OSError:
            continue
    return int(sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))


def udp_socket(host: str, port: int, rcvbuf: int = RECEIVE_BUFFER_BYTES, *,
               role: str | None = None) -> socket.socket:
    """A bound, non-blocking UDP socket with a large receive buffer; `BindError` when the
    port cannot be bound (`role`, e.g. "autopilot 3", names what it is for).

    The kernel caps SO_RCVBUF at net.core.rmem_max; as root SO_RCVBUFFORCE lifts
    the cap. Either way, what the kernel granted is logged at debug level.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_DGRAM)
    enlarge_receive_buffer(sock, rcvbuf)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        what = f" ({role})" if role else ""
        raise BindError(f"cannot bind UDP {host}:{port}{what}: {exc.strerror or exc}; another "
                        "fleet or program holds it: pass another --base-port") from None
    sock.setblocking(False)
    log.debug("udp %s:%d rcvbuf %d", host, port,
              sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF))
    return sock


async def run_until_stopped(
    stop: asyncio.Event, tasks: dict[str, Callable[[], Coroutine[Any, Any, Any]]]
) -> None:
    """A process's main loop: its named tasks in one TaskGroup until `stop` is set.

    SIGTERM and SIGINT set `stop`; the tasks are then cancelled, and the group
    waits for them, so the caller's cleanup runs after every task has ended.
    """
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    async with asyncio.TaskGroup() as tg:
        running = [tg.create_task(factory(), name=name) for name, factory in tasks.items()]
        await stop.wait()
        await _cancel_bounded(running)


CANCEL_ROUNDS = 20
CANCEL_ROUND_S = 0.25


async def _cancel_bounded(running: list[asyncio.Task[Any]]) -> None:
    """Cancel `running` and wait for them, cancelling again every `CANCEL_ROUND_S`.

    A task can swallow one cancellation (a library's timeout racing with it, on
    Python 3.11) and go on for ever, and then the TaskGroup would wait for ever:
    a process that never exits, even on SIGTERM. A repeated cancel ends such a task;
    one that outlives every round ends the process (logged), rather than hang it."""
    pending = set(running)
    for round_ in range(CANCEL_ROUNDS):
        for task in pending:
            task.cancel()
        _, pending = await asyncio.wait(pending, timeout=CANCEL_ROUND_S)
        if not pending:
            return
        log.warning("still ending after cancel: %s", ", ".join(t.get_name() for t in pending))
        if round_ == 0:  # once: where each one is stuck, for whoever reads the log
            for task in pending:
                log.warning("%s is at:\n%s", task.get_name(), _where(task))
    log.critical("tasks %s did not end within %.1f s of their cancel: exiting",
                 ", ".join(t.get_name() for t in pending), CANCEL_ROUNDS * CANCEL_ROUND_S)
    exit_process(70)


def _where(task: asyncio.Task[Any]) -> str:
    """The await chain of a suspended task, outermost first (`Task.get_stack` shows
    only the outermost frame of a suspended coroutine)."""
    lines = []
    awaited: Any = task.get_coro()
    while awaited is not None:
        frame = getattr(awaited, "cr_frame", None) or getattr(awaited, "ag_frame", None) \
            or getattr(awaited, "gi_frame", None)
        if frame is None:
            lines.append(f"  awaiting {awaited!r}")
            break
        lines.append(f"  {frame.f_code.co_filename}:{frame.f_lineno} in {frame.f_code.co_name}")
        awaited = getattr(awaited, "cr_await", None) or getattr(awaited, "ag_await", None) \
            or getattr(awaited, "gi_yieldfrom", None)
    return "\n".join(lines)


async def resolve_udp(host: str, port: int, attempts: int | None = None) -> tuple[str, int]:
    """Resolve a peer's UDP address, retrying with capped backoff (a container's name
    resolves only once it runs); `attempts=None` retries for ever. Raises OSError."""
    loop = asyncio.get_running_loop()
    delay = 0.1
    attempt = 0
    while True:
        try:
            info = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            addr = info[0][4]
            return str(addr[0]), int(addr[1])
        except OSError:
            attempt += 1
            if attempts is not None and attempt >= attempts:
                raise OSError(f"cannot resolve {host!r}") from None
            log.info("waiting for %s to resolve", host)
            await asyncio.sleep(delay)
            delay = min(delay * 2, 1.0)


@contextlib.contextmanager
def small_pages() -> Iterator[None]:
    """numpy's arrays on ordinary pages while a Monte Carlo study runs. numpy asks the
    kernel for huge pages (madvise) for every array of 4 MB or more; a chunk makes and
    frees thousands of
    such temporaries a step, and a kernel that compacts memory to find each huge page
    spends more in the system than the engine does in numpy (N = 64 x 200 relay runs:
    16.8 s, 7.8 of them system time, against 9.0 s on small pages; docs/performance.md).
    The setting is numpy's process-wide one (NUMPY_MADVISE_HUGEPAGE), put back after: a
    command's tuning, so the commands that run studies set it (`fleettrack montecarlo`,
    the sweep's workers, the benchmarks), never `evaluate` itself."""
    import numpy as np

    setter = getattr(np._core.multiarray,  # type: ignore[attr-defined]
                     "_set_madvise_hugepage", None)
    before = setter(False) if setter is not None else None
    try:
        yield
    finally:
        if setter is not None:
            setter(before)
