"""/docs in Chromium, offline: the API reference is served by the service itself (no CDN), runs under the pages'
Content-Security-Policy without a violation (the page fixture fails on console errors), and lists the API."""

from __future__ import annotations

import pytest

from servicekit import Server


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("docs") / "svc", workers=0)
    s.start()
    yield s
    s.stop()


def test_the_api_reference_works_offline_under_the_policy(svc, page, shot):
    base = f"http://127.0.0.1:{svc.port}"
    elsewhere: list[str] = []

    def only_here(route):
        if route.request.url.startswith(base):
            route.continue_()
        else:
            elsewhere.append(route.request.url)
            route.abort()

    page.route("**/*", only_here)
    r = page.goto(f"{base}/docs")
    assert r.status == 200
    csp = r.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp and "unsafe-inline" not in csp
    assert r.headers["x-content-type-options"] == "nosniff" and r.headers["x-frame-options"] == "DENY"
    page.wait_for_selector(".opblock", timeout=30_000)
    assert page.locator(".opblock").count() >= 30       # every route of api/openapi.json
    assert "hairlook render service" in page.locator(".info .title").inner_text()
    shot(page, "docs")
    assert elsewhere == []


def test_outputs_are_never_sniffed_and_pages_cannot_be_framed(svc):
    for path in ("/", "/dashboard", "/docs"):
        r = svc.client.get(path)
        assert r.headers["content-type"].startswith("text/html"), path
        assert "default-src 'self'" in r.headers["content-security-policy"] and r.headers["x-frame-options"] == "DENY"
    for path in ("/healthz", "/openapi.json", "/static/common.js", "/docs/ui/swagger-ui.css"):
        r = svc.client.get(path)
        assert r.status_code == 200 and r.headers["x-content-type-options"] == "nosniff", path
        assert "content-security-policy" not in r.headers, path
    assert svc.client.get("/redoc").status_code == 404   # its page would load a CDN script
    assert svc.client.get("/docs/ui/index.html").status_code == 404
