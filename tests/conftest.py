"""Shared test set-up.

* `harness/` (repository root) holds what tests and benchmarks share (fake corpora, random runs, video
  fixtures, fleet processes, test audio), imported as `harness.*`; `tests/support/` the test-only helpers (a
  real server in a thread, test pipelines); tests
  import them as `support.*`. Subprocesses the tests start (enrolment workers, the CLI, tiny-model
  builds) get the same import path through PYTHONPATH, so a test pipeline such as
  `support.service:fail_pipeline` resolves in a worker too.
* Markers: `slow` (a long model run), `browser` (headless Chromium), `tts` (a speech synthesiser or
  the aligner). `make test-fast` runs the unmarked tests; `make test` (CI) runs all of them.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).resolve().parent
REPO_ROOT = TESTS_DIR.parent


def pytest_configure(config):
    extra = [str(REPO_ROOT), str(TESTS_DIR)]
    old = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and p not in extra]
    os.environ["PYTHONPATH"] = os.pathsep.join(extra + old)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT
