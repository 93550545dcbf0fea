"""docker-test's images: base, broker and project (steps 3 and 4 of ci.py)."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import socket
import subprocess
import time
import tomllib
from pathlib import Path

from ci_base import (
    BASE_PACKAGES,
    BROKER_DOCKERFILE,
    BUILD_TOOLS,
    DOCKERFILE,
    IMAGE,
    MAX_IMAGE_MB,
    ROOT,
    Failure,
    Report,
    debian_mirror,
    log,
    os_release,
    tail_of,
)
from ci_engine import (
    Tools,
    apt_install,
)

# --- 3/4. images ----------------------------------------------------------------------

def image_exists(tools: Tools, ref: str) -> bool:
    return tools.d("image", "inspect", ref, timeout=30, check=False).returncode == 0


def upstream_or_local(tools: Tools, upstream: str, local: str, work: Path) -> str | None:
    """`upstream` when it is here or can be pulled, `local` when that was built earlier,
    else None (build it)."""
    if image_exists(tools, upstream):
        log.info("%s is here", upstream)
        return upstream
    with open(work / f"pull-{re.sub(r'[^A-Za-z0-9.-]+', '_', upstream)}.log", "a") as out:
        pulled = tools.d("pull", upstream, timeout=300, check=False, out=out).returncode == 0
    if pulled:
        log.info("pulled %s", upstream)
        return upstream
    if image_exists(tools, local):
        log.info("%s cannot be pulled; using %s, built by an earlier run", upstream, local)
        return local
    log.info("%s cannot be pulled (no registry); building %s", upstream, local)
    return None


def mmdebstrap_cmd(out: str) -> list[str]:
    """mmdebstrap of the local base (Debian with Python and venv, from apt's mirror) into
    `out` (a tarball's path, or - for stdout)."""
    suite = os_release().get("VERSION_CODENAME") or "bookworm"
    return ["mmdebstrap", "--quiet", "--variant=apt", f"--include={BASE_PACKAGES}",
            '--aptopt=Acquire::Check-Valid-Until "false"',
            # a throwaway tree that becomes an image: no fsync per unpacked file
            "--dpkgopt=force-unsafe-io",
            *(f"--dpkgopt=path-exclude=/usr/share/{d}/*" for d in ("man", "doc", "locale", "info")),
            "--dpkgopt=path-include=/usr/share/doc/*/copyright",
            suite, out, debian_mirror()]


IMPORT_CHANGES = ("--change", "ENV LANG=C.UTF-8", "--change", 'CMD ["python3"]')


class EarlyBase:
    """On a machine that never ran the engine and reaches no registry, the local base is
    certainly needed: mmdebstrap makes it into a tarball while apt installs the engine
    (the two are the longest steps of a cold run), and the tarball is imported once the
    daemon is up."""

    def __init__(self, work: Path) -> None:
        self.tarball = work / "base.tar"
        self.logpath = work / "base.log"
        self.proc: subprocess.Popen[bytes] | None = None
        self.t0 = 0.0

    @staticmethod
    def wanted() -> bool:
        if os.geteuid() != 0 or shutil.which("dockerd") or os.access("/usr/sbin/dockerd", os.X_OK):
            return False
        if Path("/var/lib/docker/image").is_dir() or Path("/etc/docker/daemon.json").exists():
            return False  # images may be here, or a registry mirror configured
        try:
            socket.getaddrinfo("registry-1.docker.io", 443)
        except OSError:
            return True
        return False

    def start(self) -> None:
        if shutil.which("mmdebstrap") is None:
            with open(self.tarball.parent / "apt.log", "a") as out:
                log.info("installing mmdebstrap (no registry here: the base is made locally)")
                apt_install(["mmdebstrap"], out)
        cmd = mmdebstrap_cmd(str(self.tarball))
        log.info("mmdebstrap %s into %s, beside the engine's install", cmd[-3], self.tarball)
        self.t0 = time.monotonic()
        with open(self.logpath, "w") as errf:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=errf,
                                         stderr=subprocess.STDOUT)

    def import_(self, tools: Tools, tag: str) -> None:
        assert self.proc is not None
        try:
            code = self.proc.wait(timeout=900)
        except subprocess.TimeoutExpired as exc:
            self.proc.kill()
            raise Failure("mmdebstrap did not finish in 900 s") from exc
        log.info("mmdebstrap done after %.1f s", time.monotonic() - self.t0)
        if code != 0:
            raise Failure(f"building the base image failed (mmdebstrap {code}):"
                          f"{tail_of(self.logpath)}")
        with open(self.tarball, "rb") as tar, open(self.logpath, "a") as errf:
            imp = subprocess.run([tools.docker, "import", *IMPORT_CHANGES, "-", tag], stdin=tar,
                                 stdout=errf, stderr=subprocess.STDOUT, env=tools.env,
                                 timeout=600)
        self.discard()
        if imp.returncode != 0:
            raise Failure(f"importing the base image failed:{tail_of(self.logpath)}")

    def discard(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.tarball.unlink(missing_ok=True)


def build_base(tools: Tools, tag: str, work: Path, early: EarlyBase | None = None) -> None:
    """A Debian base with Python and venv: mmdebstrap from apt's mirror, then docker import
    (of the tarball made beside the engine's install, where there is one)."""
    if early is not None and early.proc is not None:
        early.import_(tools, tag)
        return
    if shutil.which("mmdebstrap") is None:
        with open(work / "apt.log", "a") as out:
            log.info("installing mmdebstrap")
            apt_install(["mmdebstrap"], out)
    cmd = mmdebstrap_cmd("-")
    log.info("mmdebstrap %s from %s: %s", cmd[-3], cmd[-1], BASE_PACKAGES)
    with open(work / "base.log", "w") as errf:
        strap = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                 stderr=errf)
        assert strap.stdout is not None
        try:
            imp = subprocess.run([tools.docker, "import", *IMPORT_CHANGES, "-", tag],
                                 stdin=strap.stdout, stdout=errf, stderr=subprocess.STDOUT,
                                 env=tools.env, timeout=600)
        finally:
            strap.stdout.close()
            code = strap.wait(timeout=600)
    if code != 0 or imp.returncode != 0:
        raise Failure(f"building the base image failed (mmdebstrap {code}, import "
                      f"{imp.returncode}):{tail_of(work / 'base.log')}")


def start_broker_build(tools: Tools, tag: str, base: str, work: Path) -> subprocess.Popen[str]:
    logf = open(work / "broker-build.log", "w")  # noqa: SIM115 - closed by the caller's wait
    dockerfile = open(BROKER_DOCKERFILE, "rb")  # noqa: SIM115
    proc = subprocess.Popen([tools.docker, "build", "-t", tag, "--build-arg",
                             f"BASE_IMAGE={base}", "-"], stdin=dockerfile, stdout=logf,
                            stderr=subprocess.STDOUT, env=tools.env, text=True)
    dockerfile.close()
    logf.close()
    return proc


# The build context of docker/Dockerfile as docker/.dockerignore allows it: these paths
# less the patterns below. The digest of what is in them (and of the Dockerfile, the
# .dockerignore and the base image's id) is the project image's label: when the image
# carries the label of the current tree, nothing needs building.
CONTEXT_EXCLUDED_DIRS = ("__pycache__",)
CONTEXT_EXCLUDED_SUFFIXES = (".pyc", ".pyo")
CONTEXT_EXCLUDED_DIR_SUFFIXES = (".egg-info",)
KNOWN_EXCLUSIONS = {"**/__pycache__", "**/*.py[co]", "**/*.egg-info"}
INPUTS_LABEL = "org.fleettrack.ci.inputs"


def context_digest(base_id: str) -> str | None:
    """sha256 of the project image's inputs, or None when .dockerignore says something
    this reading does not follow (then the image is always built)."""
    ignore = ROOT / ".dockerignore"
    try:
        lines = [ln.strip() for ln in ignore.read_text().splitlines()]
    except OSError:
        return None
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines or lines[0] != "*":
        return None
    allowed = [ln[1:].rstrip("/") for ln in lines[1:] if ln.startswith("!")]
    if any(ln not in KNOWN_EXCLUSIONS for ln in lines[1:] if not ln.startswith("!")) or any(
            "*" in a or "?" in a or "[" in a for a in allowed):
        return None
    h = hashlib.sha256()
    for fixed in (DOCKERFILE, ignore):
        h.update(fixed.read_bytes())
    h.update(base_id.encode())
    for top in sorted(allowed):
        path = ROOT / top
        files = [path] if path.is_file() else sorted(
            f for f in path.rglob("*")
            if f.is_file() and not f.name.endswith(CONTEXT_EXCLUDED_SUFFIXES)
            and not any(part in CONTEXT_EXCLUDED_DIRS or part.endswith(
                CONTEXT_EXCLUDED_DIR_SUFFIXES) for part in f.relative_to(path).parts[:-1]))
        for f in files:
            rel = f.relative_to(ROOT).as_posix()
            h.update(f"{rel}\0{f.stat().st_mode & 0o111:o}\0{f.stat().st_size}\0".encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def image_label(tools: Tools, ref: str, label: str) -> str | None:
    done = tools.d("image", "inspect", "-f", f'{{{{index .Config.Labels "{label}"}}}}', ref,
                   timeout=30, check=False)
    return done.stdout.strip() if done.returncode == 0 else None


def build_project(tools: Tools, base: str, work: Path, report: Report) -> None:
    base_id = tools.d("image", "inspect", "-f", "{{.Id}}", base, timeout=30).stdout.strip()
    digest = context_digest(base_id)
    if digest is not None and image_label(tools, IMAGE, INPUTS_LABEL) == digest:
        log.info("%s is up to date (inputs %s, base %s): not built", IMAGE, digest[:12],
                 base_id[7:19])
        report.figures["project_image_built"] = False
        return
    cmd = ["build", "--progress=plain", "-f", str(DOCKERFILE), "-t", IMAGE,
           "--build-arg", f"PYTHON_IMAGE={base}"]
    if digest is not None:
        cmd += ["--label", f"{INPUTS_LABEL}={digest}"]
    cert = os.environ.get("PIP_CERT")
    if cert and Path(cert).is_file():
        cmd += ["--secret", f"id=pip-cert,src={cert}"]
    with open(work / "build.log", "w") as out:
        done = tools.d(*cmd, str(ROOT), timeout=900, check=False, out=out)
    if done.returncode != 0:
        raise Failure(f"docker build failed ({work / 'build.log'}):{tail_of(work / 'build.log')}")
    text = (work / "build.log").read_text(errors="replace")
    steps = re.findall(r"^#\d+ \[(?!internal)([^\]]+)\] .*?$", text, re.M)
    cached = text.count(" CACHED")
    slow = sorted(((float(s), n) for n, s in re.findall(
        r"^#(\d+) DONE (\d+\.\d+)s$", text, re.M)), reverse=True)[:3]
    report.figures["project_image_built"] = True
    log.info("built %s (%d steps, %d cached; longest: %s)", IMAGE, len(set(steps)), cached,
             ", ".join(f"#{n} {t:.1f} s" for t, n in slow))


def check_image_size(tools: Tools, report: Report) -> None:
    size_mb = int(tools.d("image", "inspect", "-f", "{{.Size}}", IMAGE).stdout.strip()) / 1e6
    report.figures["image_mb"] = round(size_mb, 1)
    report.check("image size", size_mb <= MAX_IMAGE_MB, f"{size_mb:.0f} MB (<= {MAX_IMAGE_MB:.0f})")


IMAGE_LOCK = ROOT / "requirements" / "image.txt"
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s\\;]+)", re.M)
_LIST_DISTRIBUTIONS = ("import importlib.metadata as m\n"
                       "for d in m.distributions(): print(f\"{d.metadata['Name']}=={d.version}\")")


def _canonical(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def check_image_versions(tools: Tools, report: Report) -> None:
    """The image holds exactly the lock's runtime pins (requirements/image.txt, the
    venv's versions) and the project: no more, no less, no other version."""
    locked = {_canonical(n): v for n, v in _PIN.findall(IMAGE_LOCK.read_text())}
    backend = {_canonical(re.split(r"[<>=!~;\[ ]", r)[0]) for r in tomllib.loads(
        (ROOT / "pyproject.toml").read_text())["build-system"]["requires"]}
    out = tools.d("run", "--rm", "--network", "none", "--entrypoint", "python", IMAGE, "-c",
                  _LIST_DISTRIBUTIONS).stdout
    installed = {_canonical(n): v for n, v in _PIN.findall(out)}
    installed.pop("fleettrack", None)
    wanted = {n: v for n, v in locked.items() if n not in backend}
    wrong = sorted(f"{n} {installed.get(n)} (lock {v})" for n, v in wanted.items()
                   if installed.get(n) != v)
    extra = sorted(f"{n} {v}" for n, v in installed.items() if n not in wanted)
    report.figures["image_packages"] = len(installed)
    report.check("the image holds the lock's versions", not wrong and not extra,
                 f"{len(installed)} packages as in {IMAGE_LOCK.name}" if not wrong and not extra
                 else "; ".join(wrong + [f"not in the lock: {e}" for e in extra]))


def check_image_tools(tools: Tools, report: Report) -> None:
    """No compiler, linker or assembler and no secret in the final stage (a container of
    the image, run beside the first flight)."""
    probe = "; ".join(f"command -v {t}" for t in BUILD_TOOLS)
    found = tools.d("run", "--rm", "--network", "none", "--entrypoint", "sh", IMAGE, "-c",
                    f"{probe}; ls /run/secrets 2>/dev/null; true").stdout.split()
    report.check("no build tools or secrets in the image", not found,
                 "none of " + ", ".join(BUILD_TOOLS) if not found else " ".join(found))


