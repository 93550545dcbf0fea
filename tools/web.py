"""`fleettrack web`: the fleet's live view in a browser (map, estimates, links, faults).

    fleettrack web [--mqtt URL] [--fleet NAME] [--port 8080]   live, from the fleet's MQTT
    fleettrack web --tlog RUN.tlog [--speed 2]                 a recorded run, replayed
    fleettrack web --allow-host localhost:9000                 behind an SSH tunnel

Serves one page on http://127.0.0.1:PORT/ (every asset from the project: no CDN,
no map tiles) that updates over a WebSocket. Bad arguments and an unreadable
tlog are reported before anything starts (exit 2).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import sys
import time

from fleettrack.runtime import add_mqtt_access_arguments

DEFAULT_URL = "mqtt://127.0.0.1:1883"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--mqtt", default=DEFAULT_URL, metavar="URL",
                        help=f"broker URL, mqtt://host:port (default {DEFAULT_URL})")
    add_mqtt_access_arguments(parser)
    parser.add_argument("--fleet", default="default", help="fleet name (default 'default')")
    parser.add_argument("--port", type=int, default=8080,
                        help="HTTP port (default 8080; 0: any free port, printed)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to serve on (default 127.0.0.1: this machine only)")
    parser.add_argument("--allow-host", action="append", default=[], metavar="HOST[:PORT]",
                        help="also answer requests for this Host (repeatable), e.g. an SSH "
                        "tunnel's localhost:9000; any other Host than the bound address's "
                        "gets 421 (no DNS rebinding)")
    parser.add_argument("--tlog", default=None, metavar="RUN.tlog",
                        help="replay a recorded run instead of the live fleet")
    parser.add_argument("--speed", type=float, default=1.0,
                        help="--tlog: replay speed at start (default 1)")
    parser.add_argument("--paused", action="store_true", help="--tlog: start paused")


def config_from_args(args: argparse.Namespace):  # -> WebConfig
    """Check everything and build the server's configuration (ValueError says what to fix)."""
    from fleettrack.telemetry.topics import Topics
    from fleettrack.web.server import WebConfig

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port must be 0..65535, got {args.port}")
    from fleettrack.web.origin import OriginPolicy

    allowed = tuple(getattr(args, "allow_host", ()) or ())
    OriginPolicy(args.host, args.port, allowed=allowed)  # --allow-host checked
    Topics(args.fleet)
    timeline = None
    credentials = tls = None
    if args.tlog is not None:
        from pathlib import Path

        from fleettrack.evaluation.runlog import RunLogError, load_run
        from fleettrack.web.replay import Timeline

        if not 0 < args.speed <= 1000:
            raise ValueError(f"--speed must be in (0, 1000], got {args.speed:g}")
        path = Path(args.tlog)
        if not path.is_file():
            raise ValueError(f"--tlog: no such file: {path}")
        try:
            timeline = Timeline(load_run(path))
        except RunLogError as exc:
            raise ValueError(f"--tlog: {exc}") from None
    else:
        from fleettrack.telemetry.credentials import mqtt_credentials_of
        from fleettrack.telemetry.mqtt import tls_options_of

        credentials = mqtt_credentials_of(args.mqtt, getattr(args, "mqtt_credentials", None))
        tls = tls_options_of(args.mqtt, getattr(args, "mqtt_ca", None))
    return WebConfig(host=args.host, port=args.port, mqtt_url=None if timeline else args.mqtt,
                     mqtt_credentials=credentials, mqtt_tls=tls,
                     fleet=args.fleet, timeline=timeline, replay_speed=args.speed,
                     replay_autoplay=not args.paused, allowed_hosts=allowed)


def run(args: argparse.Namespace) -> int:
    from . import console

    try:
        config = config_from_args(args)
    except ValueError as exc:
        console.error(f"fleettrack web: {exc}")
        return 2
    from fleettrack.runtime import die_with_parent, run_until_stopped
    from fleettrack.web.server import WebServer

    die_with_parent()  # started by `fleettrack up --web`: not to outlive it, even its kill -9
    server = WebServer(config)
    what = (f"replay of {args.tlog}" if config.timeline else
            f"live fleet '{config.fleet}' from {config.mqtt_url}")

    def ready(port: int) -> None:
        # one line on stdout, flushed: `fleettrack up --web` and the tests read it
        print(f"fleettrack web: serving http://{config.host}:{port}/ ({what})", flush=True)

    async def serve() -> None:
        # SIGTERM and SIGINT stop it cleanly and quickly; each task's cancel is repeated,
        # bounded, as in every fleet process (a cancel lost in the MQTT client's reconnect
        # once left a view running after `up` was killed)
        async with server.serving(ready):
            await run_until_stopped(asyncio.Event(), server.tasks())

    try:
        asyncio.run(serve())
    except OSError as exc:  # the port is taken, or the address is not ours
        console.error(f"fleettrack web: cannot serve on {config.host}:{config.port}: {exc}")
        return 1
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    from fleettrack.cli import main

    sys.exit(main(["web", *sys.argv[1:]]))


SERVING = re.compile(r"fleettrack web: serving (http://\S+)")


def spawn(mqtt_url: str, fleet: str, port: int, log_path: str | os.PathLike[str],
          credentials_file: str | os.PathLike[str] | None = None,
          ca_file: str | os.PathLike[str] | None = None):
    """`fleettrack web` beside a fleet (for `fleettrack up --web`): a child process logging
    to `log_path`; stop it with ``terminate()``.

    The child dies with the launcher, even when the launcher is killed with -9: `up` puts
    its pid in the environment (`PARENT_PID_ENV`) and `run` asks the kernel for SIGTERM on
    its death (`die_with_parent`: PR_SET_PDEATHSIG through ctypes, as every other process
    of the fleet does; a watcher thread where there is no prctl). A pipe watched for EOF
    would be portable too, but would be a second mechanism beside the fleet's one."""
    import subprocess
    from pathlib import Path

    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    with open(log_path, "wb") as log:
        return subprocess.Popen(
            [sys.executable, "-m", "fleettrack", "web", "--mqtt", mqtt_url, "--fleet", fleet,
             "--port", str(port),
             *(["--mqtt-credentials", str(credentials_file)] if credentials_file else []),
             *(["--mqtt-ca", str(ca_file)] if ca_file else [])],
            stdout=log, stderr=subprocess.STDOUT, env=env,
            start_new_session=True)


def wait_serving(proc, log_path: str | os.PathLike[str], timeout_s: float = 30.0,
                 should_stop=lambda: False) -> str | None:
    """The URL a `spawn`ed web process serves once it says so in its log; ValueError (one
    line: the log's last line) if it exits first or says nothing within `timeout_s`;
    None at once when `should_stop()` (a stop signal meanwhile)."""
    from pathlib import Path

    path = Path(log_path)
    deadline = time.monotonic() + timeout_s
    while not should_stop():
        text = path.read_text(errors="replace") if path.exists() else ""
        found = SERVING.search(text)
        if found:
            return found.group(1)
        lines = [line for line in text.splitlines() if line.strip()]
        if proc.poll() is not None:
            raise ValueError(lines[-1].removeprefix("error: ") if lines else
                             f"fleettrack web exited with {proc.returncode} (log {path})")
        if time.monotonic() > deadline:
            raise ValueError(f"fleettrack web did not serve within {timeout_s:g} s (log {path})")
        time.sleep(0.05)
    return None
