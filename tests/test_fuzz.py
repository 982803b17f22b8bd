"""Schema fuzzing with schemathesis against the OpenAPI the live server publishes, every check on.

Two bounded runs (the long one is ``python -m benchmarks.fuzz``):

* ``test_schema_fuzz``: every operation, positive and negative data as schemathesis generates it.
  Every check (no 5xx, status codes / content types / headers / bodies as documented, schema-invalid
  data refused with 4xx, schema-valid data accepted: 200, or 422 for what a schema cannot say, such
  as image bytes that do not decode or a joint count that is not Baxter's).
* ``test_deep_fuzz``: ``POST /v1/plan`` with positive data only, each body through
  ``benchmarks._fuzz_deep.deepen`` (a real frame of the installed camera's size, 0.1 s budget, and
  for half of them a start and goal inside the limits), so the generated joints, names, camera,
  planner and scaling factors reach the pipeline and the planner.
"""

from __future__ import annotations

import copy

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, settings
from schemathesis.checks import CHECKS, load_all_checks

from benchmarks._fuzz_deep import deepen

load_all_checks()
ALL_CHECKS = list(CHECKS.get_all())

#: 422 is how this API refuses data a schema cannot describe (undecodable images, 3 joints without names).
PLAN_ACCEPTS = [200, 401, 422, 503]


def fuzz_config(extra: dict | None = None) -> schemathesis.Config:
    data = {
        "operations": [{"include-path": "/v1/plan",
                        "checks": {"positive_data_acceptance": {"expected-statuses": PLAN_ACCEPTS}}}],
        **(extra or {}),
    }
    return schemathesis.Config.from_dict(data)


def test_every_check_is_on():
    names = {getattr(c, "__name__", str(c)) for c in ALL_CHECKS}
    assert {"not_a_server_error", "status_code_conformance", "content_type_conformance",
            "response_schema_conformance", "response_headers_conformance", "negative_data_rejection",
            "positive_data_acceptance", "unsupported_method"} <= names, names


@pytest.fixture(scope="module")
def api_schema(live_server):
    return schemathesis.openapi.from_url(f"{live_server}/openapi.json", config=fuzz_config())


@pytest.fixture(scope="module")
def plan_schema(live_server):
    config = fuzz_config({"generation": {"mode": "positive"}})
    return schemathesis.openapi.from_url(f"{live_server}/openapi.json", config=config).include(
        path="/v1/plan", method="POST")


schema = schemathesis.pytest.from_fixture("api_schema")
deep_schema = schemathesis.pytest.from_fixture("plan_schema")
_BOUNDED = dict(deadline=None, derandomize=True, suppress_health_check=list(HealthCheck), database=None,
                phases=[Phase.explicit, Phase.generate])


@schema.parametrize()
@settings(max_examples=40, **_BOUNDED)
def test_schema_fuzz(case):
    response = case.call_and_validate(checks=ALL_CHECKS, timeout=30)
    assert response.status_code < 500, response.text[:500]


@deep_schema.parametrize()
@settings(max_examples=40, **_BOUNDED)
def test_deep_fuzz(case):
    if case.media_type == "application/json":
        case.body = deepen(copy.deepcopy(case.body))
    response = case.call_and_validate(checks=ALL_CHECKS, timeout=30)
    assert response.status_code < 500, response.text[:500]
