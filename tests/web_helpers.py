"""Shared by the browser test and bench_web: the web server as a process, headless Chromium.

Chromium and its driver are Debian's `chromium` and `chromium-driver` (installed by
.ci/run), driven by selenium with an explicit driver path (nothing is downloaded).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from urllib.parse import urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]

CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--disable-default-apps", "--disable-extensions", "--window-size=1500,1000",
)
LOOPBACK = {"127.0.0.1", "localhost", "::1", "[::1]"}


def browser_paths() -> tuple[str, str] | None:
    """(chromium, chromedriver) if both are installed."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    return (browser, driver) if browser and driver else None


TOKEN = re.compile(r'<meta name="ft-token" content="([A-Za-z0-9_-]+)">')



def need_browser_and_broker() -> None:
    """Skip without mosquitto or Chromium and its driver, fail under CI (which installs them)."""
    from fleettrack.telemetry.broker import find_mosquitto

    missing = [name for name, ok in (("mosquitto", find_mosquitto() is not None),
                                     ("chromium and chromium-driver", browser_paths() is not None))
               if not ok]
    if missing:
        if os.environ.get("CI"):
            pytest.fail(f"{' and '.join(missing)} missing but CI is set (.ci/run installs them)")
        pytest.skip(f"{' and '.join(missing)} not installed")

def page_token(html: str) -> str:
    """The run's token that the served page carries (what /ws wants)."""
    found = TOKEN.search(html)
    if found is None:
        raise AssertionError("the page carries no token")
    return found.group(1)


@contextlib.contextmanager
def chromium(extra_flags: Sequence[str] = ()) -> Iterator[object]:
    """A headless Chromium under selenium, with a fresh profile and the network log on
    (`extra_flags`: more command-line switches, e.g. ``--host-resolver-rules``)."""
    os.environ.setdefault("SE_OFFLINE", "true")  # selenium's manager downloads nothing
    from selenium import webdriver

    paths = browser_paths()
    if paths is None:
        raise RuntimeError("chromium and chromedriver are not installed "
                           "(apt-get install chromium chromium-driver)")
    profile = tempfile.mkdtemp(prefix="ft-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = paths[0]
    for flag in (*CHROMIUM_FLAGS, *extra_flags):
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={profile}")
    opts.set_capability("goog:loggingPrefs", {"performance": "ALL", "browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=webdriver.ChromeService(paths[1]))
    try:
        yield driver
    finally:
        driver.quit()
        shutil.rmtree(profile, ignore_errors=True)


def requested_urls(driver: object) -> list[str]:
    """Every URL the page asked for so far (HTTP requests and WebSockets), from the
    browser's network log (each call returns the entries since the last one)."""
    urls = []
    for entry in driver.get_log("performance"):  # type: ignore[attr-defined]
        msg = json.loads(entry["message"])["message"]
        if msg.get("method") == "Network.requestWillBeSent":
            urls.append(msg["params"]["request"]["url"])
        elif msg.get("method") == "Network.webSocketCreated":
            urls.append(msg["params"]["url"])
    return urls


def off_loopback(urls: Sequence[str]) -> list[str]:
    """The URLs that would leave this machine (data: and about: stay in the browser)."""
    out = []
    for url in urls:
        parts = urlsplit(url)
        if parts.scheme in ("data", "about", "blob", "chrome", "devtools"):
            continue
        if parts.hostname not in LOOPBACK:
            out.append(url)
    return out


class WebProcess:
    """`fleettrack web ... --port 0` as a child process; `url` once it serves."""

    def __init__(self, args: Sequence[str], log_path: Path | None = None) -> None:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "fleettrack", "web", "--port", "0", *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env, text=True)
        self.lines: list[str] = []
        self.url: str | None = None
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.log_path = log_path

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            m = re.search(r"serving (http://\S+)", line)
            if m and self.url is None:
                self.url = m.group(1)
                self._ready.set()
        self._ready.set()

    def wait_ready(self, timeout_s: float = 20.0) -> str:
        if not self._ready.wait(timeout_s) or self.url is None:
            raise RuntimeError("fleettrack web did not start: " + "".join(self.lines[-20:]))
        return self.url

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=2)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self.log_path is not None:
            self.log_path.write_text("".join(self.lines))
        return int(self.proc.returncode)

    def __enter__(self) -> WebProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
