"""A bounded property-based fuzz of the dashboard's OpenAPI:
schemathesis (hypothesis underneath) generates requests from /openapi.json, valid ones
and invalid ones, and sends them to a real uvicorn on 127.0.0.1 (loopback, no token).
Every answer must be no 5xx, a status code the schema documents, of the documented
content type, and a body its schema accepts. About 300 cases in the default suite;
``RIPDASH_FUZZ_EXAMPLES=N`` sends N for a longer run."""

from __future__ import annotations

import os
import time
from collections import Counter

import pytest

schemathesis = pytest.importorskip("schemathesis")
hypothesis = pytest.importorskip("hypothesis")
httpx = pytest.importorskip("httpx")

from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402
from schemathesis import GenerationMode  # noqa: E402
from schemathesis.checks import (  # noqa: E402
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

CHECKS = [not_a_server_error, status_code_conformance, content_type_conformance, response_headers_conformance, response_schema_conformance]
#: requests in all, over every operation, valid and invalid inputs
EXAMPLES = int(os.environ.get("RIPDASH_FUZZ_EXAMPLES", 300))


@pytest.fixture(scope="module")
def live(tmp_path_factory, start_server):
    from test_bad_input import _record

    rec = tmp_path_factory.mktemp("fuzz-rec")
    _record(rec, "good", 12)
    srv = start_server(rec, max_sessions=4).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            # a real session (the autopilot: cheap steps) so that {sid} sometimes names one
            sid = c.post("/api/sessions", json={"agent": "autopilot", "query": "off", "record": False}).json()["id"]
            yield srv, c, sid
    finally:
        srv.__exit__(None, None, None)


def test_openapi_fuzz_no_5xx_and_every_answer_fits_its_schema(live):
    srv, c, sid = live
    schema = schemathesis.openapi.from_url(f"{srv.url}/openapi.json")
    ops = [r.ok() for r in schema.get_all_operations()]
    assert len(ops) >= 15, [o.label for o in ops]
    sent: Counter = Counter()
    t_start = time.perf_counter()
    statuses: Counter = Counter()
    spent: Counter = Counter()

    strategies = []
    for op in ops:
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            strategies.append(op.as_strategy(generation_mode=mode))
        fixed = {"sid": sid} if "{sid}" in op.path else {"name": "good"} if "{name}" in op.path else None
        if fixed:  # as many again that name a real session / recording
            strategies.append(op.as_strategy(generation_mode=GenerationMode.POSITIVE, path_parameters=fixed))

    # one property over the union of every operation's strategies: the space is large, so
    # hypothesis spends its examples on requests, not on finding a new one for a small route
    @settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None, suppress_health_check=list(HealthCheck), phases=[hypothesis.Phase.generate])
    @given(case=st.one_of(*strategies))
    def run(case):
        op = case.operation
        if op.path == "/api/sessions/{sid}/step" and isinstance(case.body, dict) and isinstance(case.body.get("n"), int):
            case.body["n"] = min(case.body["n"], 20)  # keep a case short (500 decisions take seconds)
        t0 = time.perf_counter()
        r = case.call_and_validate(base_url=srv.url, checks=CHECKS, timeout=60)
        spent[op.label] += time.perf_counter() - t0
        sent[op.label] += 1
        statuses[r.status_code] += 1
        # never leave the server full: the session cap is 4
        if op.method.upper() == "POST" and r.status_code == 201 and op.path in ("/api/sessions", "/api/demo", "/api/recordings/{name}/replay"):
            c.delete(f"/api/sessions/{r.json()['id']}")

    run()
    total = sum(sent.values())
    print(f"fuzz: {total} requests over {len(sent)} operations; statuses {dict(sorted(statuses.items()))}")
    print(f"fuzz took {time.perf_counter() - t_start:.1f} s (requests {sum(spent.values()):.1f} s)")
    print("slowest:", ", ".join(f"{k} {v:.1f} s / {sent[k]}" for k, v in spent.most_common(5)))
    assert total >= min(EXAMPLES, 200) and len(sent) >= 15 and not any(s >= 500 for s in statuses)
    assert statuses[200] + statuses[201] > 20  # the fuzz reached the routes, not only their refusals
    assert c.get(f"/api/sessions/{sid}").status_code in (200, 404)  # the server still answers
