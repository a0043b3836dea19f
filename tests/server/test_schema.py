"""Schemathesis over the served OpenAPI schema, against a real server: no request
may produce a server error, and responses must match the schema (status codes,
content types, bodies)."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.generation.modes import GenerationMode

from .helpers import start_server
from .helpers import model_dir  # noqa: F401  (fixture)


@pytest.fixture(scope="module")
def live(model_dir, tmp_path_factory):
    srv = start_server(tmp_path_factory.mktemp("schema"), model_dir,
                       env={"HANDPRIOR_MAX_REQUEST_BYTES": "200000", "HANDPRIOR_MAX_CLIP_FRAMES": "50"})
    yield srv
    srv.stop()
    assert "Traceback" not in srv.log_text(), srv.log_text()


def test_openapi_no_server_errors(live):
    # schemathesis' own pytest integration (from_fixture) does not run on this pytest,
    # so drive each operation's hypothesis strategy directly.
    schema = schemathesis.openapi.from_url(live.http + "/openapi.json")
    operations = [r.ok() for r in schema.get_all_operations()]
    assert {op.path for op in operations} >= {"/v1/complete", "/healthz", "/readyz", "/metrics", "/v1/models"}
    ran = []
    for op in operations:
        media_types = sorted({b.media_type for b in op.body}) or [None]
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            for media_type in media_types:
                strategy = op.as_strategy(mode, media_type=media_type) if media_type else op.as_strategy(mode)

                @given(case=strategy)
                @settings(max_examples=20, deadline=None, database=None, suppress_health_check=list(HealthCheck))
                def check(case):
                    # Every check but "schema-valid data is accepted": a BVH clip's validity is
                    # beyond what JSON Schema can say (any string is a schema-valid text/plain
                    # body), so schema-valid bodies are rightly refused with 422.
                    case.call_and_validate(timeout=60,
                                           excluded_checks=[schemathesis.checks.positive_data_acceptance])

                try:
                    check()
                except Unsatisfiable:
                    # nothing to make invalid (an operation without parameters or body)
                    assert mode is GenerationMode.NEGATIVE, op.path
                    continue
                ran.append((op.path, mode.value, media_type))
    assert ("/v1/complete", "negative", "application/json") in ran
