"""The chaos suite (slow): every attack of benchmarks/reliability.py (issue 17's probe and issue 35's) against one
real `imitator serve`, in order. Each must end as it should (its allowed outcomes), with no server error (a 503
with Retry-After is an answer, not an error), no hang, and the server's RSS within the attack's bound.
`python -m benchmarks reliability` runs the same and writes benchmarks/results/reliability.md."""

from __future__ import annotations

import sys

import pytest

from benchmarks.reliability import ATTACKS, run_suite

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")]


def test_the_chaos_suite_finds_no_5xx_no_hang_and_bounded_memory():
    res = run_suite()
    assert [r["attack"] for r in res["attacks"]] == [a[0] for a in ATTACKS]
    failing = {r["attack"]: (r["problems"], r["status"]) for r in res["attacks"] if r["problems"]}
    assert not failing, failing
    assert res["server_5xx"] == 0 and res["hangs"] == 0, res
    assert all(r["tried"] > 0 for r in res["attacks"]), res
    assert res["server_tracebacks"] == 0, res
    assert res["seconds"] < 180, res["seconds"]
