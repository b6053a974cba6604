"""Schemathesis pass over /openapi.json against a real server: no generated request (valid or
invalid per the schema) may produce a 5xx, and every 4xx is problem+json. (503 'model not loaded'
is the documented answer with the fake model dir and is allowed.)"""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402

from support.service import (  # noqa: E402
    KEY_A,
    auth,
    make_fake_model_dir,
    running_server,
    runtime_available,
    settings_for,
    tiny_model,
)

EXAMPLES = 25


def _check(case, response, failures):
    code = response.status_code
    ctype = response.headers.get("content-type", [""])
    ctype = ctype[0] if isinstance(ctype, list) else ctype
    if case.formatted_path == "/readyz":
        if code not in (200, 503):
            failures.append(f"/readyz -> {code}")
    elif code >= 500 and not (code == 503 and b"model-not-loaded" in response.content):
        failures.append(f"{case.method} {case.formatted_path} -> {code}: {response.text[:300]}")
    elif code >= 400 and not ctype.startswith("application/problem+json"):
        failures.append(f"{case.method} {case.formatted_path} -> {code} without problem+json")


@pytest.mark.slow
def test_api_never_5xx(tmp_path):
    # the real (tiny) exported model when the runtime is installed, so animations really run
    if runtime_available():
        run_dir, model_dir = tiny_model()
        s = settings_for(tmp_path, model_dir, run_dir=run_dir, workers=0, max_audio_mb=1, max_clip_mb=1)
    else:
        s = settings_for(tmp_path, make_fake_model_dir(tmp_path), workers=0, max_audio_mb=1, max_clip_mb=1)
    failures: list[str] = []
    calls = {"n": 0}
    with running_server(s) as url:
        schema = schemathesis.openapi.from_url(url + "/openapi.json")
        ops = [r.ok() for r in schema.get_all_operations()]
        assert len(ops) >= 12
        for op in ops:
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):

                @given(case=op.as_strategy(generation_mode=mode))
                @settings(max_examples=EXAMPLES, deadline=None, database=None, suppress_health_check=list(HealthCheck))
                def run(case):
                    headers = dict(case.headers or {})
                    # run() is called in this same iteration (below), so `mode` is this iteration's
                    if mode == GenerationMode.POSITIVE or "Authorization" not in headers:  # noqa: B023
                        headers["Authorization"] = auth(KEY_A)["Authorization"]
                    response = case.call(base_url=url, headers=headers, timeout=30)
                    calls["n"] += 1
                    calls[response.status_code] = calls.get(response.status_code, 0) + 1
                    _check(case, response, failures)

                try:
                    run()
                except Exception as e:  # unsatisfiable negative strategies etc. are not server failures
                    if "Unsatisfiable" not in type(e).__name__ and "Unsatisfiable" not in str(e):
                        raise
    print("schemathesis calls by status:", calls)
    assert calls["n"] > 100
    assert not failures, "\n".join(failures[:20])
