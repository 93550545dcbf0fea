"""The scripts in examples/: each runs as a newcomer would run it and says what it should.

Each is also held to the shape the README promises: at most 60 lines, a docstring that
says how to run it, a `main()` behind `if __name__ == "__main__":`, and no private name
of the library (nothing imported or reached that starts with an underscore).
"""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from fleettrack.core.rules import FUSION_RULES

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
SCRIPTS = ("fly_in_process.py", "new_fusion_rule.py", "drive_with_mavsdk.py")
NUMBER = r"([0-9.]+)"


def left_behind(mark: str) -> list[int]:
    """The processes still running with `mark` in their environment (inherited from the
    script: its simulator, its mavsdk_server)."""
    pids = []
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            if mark.encode() in environ.read_bytes():
                pids.append(int(environ.parent.name))
        except OSError:  # gone meanwhile, or not ours to read
            continue
    return pids


def run(script: str, *args: str, cwd: Path, timeout_s: float) -> str:
    """The script's standard output; it must end by itself, with status 0, and leave no
    process behind. Run from another directory than the repository's: its paths are its
    own, not the caller's."""
    mark = f"FLEETTRACK_EXAMPLE_RUN={uuid.uuid4().hex}"
    name, _, value = mark.partition("=")
    done = subprocess.run([sys.executable, str(EXAMPLES / script), *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout_s,
                          env={**os.environ, name: value})
    assert done.returncode == 0, done.stderr[-3000:]
    if Path("/proc/self/environ").exists():  # a child killed at exit may take a moment
        deadline = time.monotonic() + 5.0
        while left_behind(mark) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert left_behind(mark) == []
    return done.stdout


def test_the_examples_are_the_ones_listed() -> None:
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_an_example_is_short_says_how_to_run_it_and_uses_public_names(script: str) -> None:
    text = (EXAMPLES / script).read_text()
    assert len(text.splitlines()) <= 60
    tree = ast.parse(text)
    doc = ast.get_docstring(tree)
    assert doc is not None and f".venv/bin/python examples/{script}" in doc
    assert any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body)
    assert text.rstrip().endswith('if __name__ == "__main__":\n    main()')

    def hidden(name: str) -> bool:
        return any(p.startswith("_") and not p.startswith("__") for p in name.split("."))

    private = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            private |= {n for n in [node.module or "", *(a.name for a in node.names)]
                        if hidden(n)}
        elif isinstance(node, ast.Import):
            private |= {a.name for a in node.names if hidden(a.name)}
        elif isinstance(node, ast.Attribute) and hidden(node.attr):
            private.add(node.attr)
    assert not private, f"{script} reaches private names: {sorted(private)}"


@pytest.mark.io
def test_fly_in_process_prints_each_followers_score_and_the_fault_delays(tmp_path: Path) -> None:
    out = run("fly_in_process.py", "--duration", "30", "--runs", "10", cwd=tmp_path,
              timeout_s=60)
    print(out)
    scores = re.findall(rf"^UAV-(\d): RMSE {NUMBER} m, NEES {NUMBER}$", out, re.M)
    assert [int(u) for u, _, _ in scores] == list(range(1, 9))
    for _, rmse, nees in scores:  # fused: well under the sensor's 3 m, and consistent
        assert 0.0 < float(rmse) < 1.5 and 0.3 < float(nees) < 3.0
    delays = re.findall(rf"^fault (cn|loc) on UAV ([\d-]+) from 20 s: detected in 100% of "
                        rf"runs, median delay {NUMBER} s$", out, re.M)
    assert [(kind, uav) for kind, uav, _ in delays] == [("cn", "3-4"), ("loc", "5")]
    assert all(float(d) <= 1.0 for _, _, d in delays)  # within the paper's second
    assert re.search(r"^fleet: RMSE [0-9.]+ m, NEES [0-9.]+, centralized filter", out, re.M)


@pytest.mark.io
def test_new_fusion_rule_runs_beside_icf_and_leaves_the_registry_as_it_was(
        tmp_path: Path) -> None:
    out = run("new_fusion_rule.py", cwd=tmp_path, timeout_s=120)
    print(out)
    rows = re.findall(rf"^rule ([\w-]+): RMSE {NUMBER} m, NEES {NUMBER}$", out, re.M)
    scores = {rule: float(rmse) for rule, rmse, nees in rows if 0.3 < float(nees) < 3.0}
    assert set(scores) == {"icf", "best-of"}
    # keeping one follower's estimate throws the others' information away: icf does better
    assert 0.0 < scores["icf"] < scores["best-of"] < 3.0
    assert "best-of" not in FUSION_RULES  # registered in the script's process only


@pytest.mark.slow
@pytest.mark.io
@pytest.mark.timeout(180)
def test_drive_with_mavsdk_takes_off_goes_and_lands(tmp_path: Path) -> None:
    pytest.importorskip("mavsdk_grpc", reason="mavsdk-grpc is a dev dependency")
    out = run("drive_with_mavsdk.py", cwd=tmp_path, timeout_s=170)
    print(out)
    steps = [line.split()[0] for line in out.splitlines()]
    assert steps == ["connected", "armed", "went", "landed"], out
    assert "healthy" in out and "took off to 5 m" in out and "10 m north" in out
