"""Damaged captures through every command that reads one: never a traceback or a hang,
always exit 0 or a one-line error, and every implausible timestamp injected is reported.

CI runs 200 captures of the seeded corpus (`tests/fuzz_corpus.py`), the commands in
this process, `report` on every 20th and the real `up --target-from` on two;
`benchmarks/bench_corpus.py` runs the whole corpus of 1,000.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests import fuzz_corpus as fc
from tests.fleet_helpers import fly_short_run

pytestmark = [pytest.mark.fleet,  # the corpus mutates a real fleet run's tlog too
              pytest.mark.skipif(not fc.ARDUSUB.is_file(),
                                 reason=f"real capture not found at {fc.ARDUSUB}")]


@pytest.fixture(scope="module")
def bases(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    return {"ardusub": fc.ardusub_base(), "run": fc.run_base(fly_short_run(tmp_path_factory))}


def test_corpus_is_seeded_and_has_every_kind(bases: dict[str, bytes]) -> None:
    a = fc.make_corpus(bases, 1000, seed=1)
    assert len(a) == 1000
    kinds = {c.kind for c in a}
    assert kinds == {"none", *fc.KINDS}
    assert all(sum(c.kind == k for c in a) >= 100 for k in fc.KINDS)
    b = fc.make_corpus(bases, 60, seed=1)
    assert [c.data for c in b] == [c.data for c in a[:60]]
    assert sum(len(c.implausible) for c in a) > 100


@pytest.mark.slow
@pytest.mark.timeout(1500, method="thread")  # the commands are bounded by SIGALRM themselves
def test_every_command_survives_the_corpus(bases: dict[str, bytes], tmp_path: Path) -> None:
    corpus = fc.make_corpus(bases, 200, seed=7)
    totals = fc.check_corpus(corpus, tmp_path, up_every=100, report_every=20, bound_s=120.0)
    assert totals.captures == 200
    assert totals.failures == [], "\n".join(totals.failures[:10])
    assert totals.tracebacks == totals.hangs == totals.bad_exits == 0
    assert totals.injected_implausible > 20
    assert totals.reported_implausible == totals.injected_implausible
    # up ran for real on two captures
    assert "up" in totals.seconds_by_command


def test_a_hang_and_a_traceback_are_caught(tmp_path: Path) -> None:
    """The checker itself can fail: a command that sleeps past its bound, one that raises."""
    import time

    from fleettrack import cli

    def sleeper(args: object) -> int:
        time.sleep(5)
        return 0

    def raiser(args: object) -> int:
        raise RuntimeError("boom")

    for name, fn, want in (("hang", sleeper, "hang"), ("raise", raiser, "traceback")):
        parser = cli.build_parser()
        original = cli.build_parser
        try:
            cli.build_parser = lambda *_, p=parser, f=fn: _with_run(p, f)  # type: ignore[misc]
            o = fc.run_in_process(name, ["score", "x"], bound_s=0.3)
        finally:
            cli.build_parser = original  # type: ignore[misc]
        assert not o.ok
        assert (o.hang if want == "hang" else o.traceback is not None)


def _with_run(parser, fn):
    import argparse

    class P:
        def parse_args(self, argv):
            return argparse.Namespace(handler=fn)

    return P()
