"""Schemathesis against the app's own OpenAPI schema: whatever it sends, no answer is a 5xx."""

import tempfile
from pathlib import Path

import schemathesis
from hypothesis import HealthCheck, settings

from printserver.api import Settings, create_app
from printserver.config import demo_printers

_DATA = tempfile.TemporaryDirectory(prefix="fuzz-spool-")
app = create_app(
    Settings(printers=demo_printers(), data_dir=Path(_DATA.name), start_workers=False, max_body_bytes=256 * 1024)
)
schema = schemathesis.openapi.from_asgi("/openapi.json", app)


@schema.parametrize()
@settings(max_examples=25, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_errors(case):
    response = case.call()
    assert response.status_code < 500, (case.method, case.formatted_path, response.status_code, response.text[:500])
