"""Browser tests: Playwright for Python driving Debian's Chromium (headless) against a real `hairlook serve`.

``browser`` is one Chromium per session; ``page`` a fresh page per test whose console errors fail the test;
``shot(page, name)`` saves a screenshot under tests/artifacts/web/. ``web_service`` is one service for the
session's page tests (tests/servicekit.py: 1 worker, lease 3 s, writes need servicekit.WEB_TOKEN); the dashboard
starts its own (no workers, its benchmark runs). A missing Chromium is a failure with the
install hint (scripts/setup_system.sh installs it), not a skip.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from servicekit import WEB_TOKEN, Server
from support import REPO_ROOT

ARTIFACTS = REPO_ROOT / "tests" / "artifacts" / "web"


def chromium_path() -> str | None:
    for name in (os.environ.get("HAIRLOOK_CHROMIUM"), "chromium", "chromium-browser"):
        if name and (found := shutil.which(name)):
            return found
    return None


@pytest.fixture(scope="session")
def browser():
    exe = chromium_path()
    if exe is None:
        pytest.fail("Chromium is not installed: run scripts/setup_system.sh (Debian's chromium package)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, headless=True, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture(scope="session")
def web_service(tmp_path_factory):
    """The service of the artist page, quality and progressive-preview tests; each follows its own jobs (the
    quality tests add the trade table last, see test_artist_quality.py). ``url``: its address."""
    s = Server(tmp_path_factory.mktemp("web") / "svc", workers=1, HAIRLOOK_LEASE_S="3", HAIRLOOK_API_TOKEN=WEB_TOKEN)
    s.start()
    s.client.headers["Authorization"] = f"Bearer {WEB_TOKEN}"
    s.url = f"http://127.0.0.1:{s.port}"
    yield s
    s.stop()


@pytest.fixture
def page(browser):
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    pg = context.new_page()
    errors: list[str] = []
    pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.console_errors = errors
    yield pg
    context.close()
    assert not [e for e in errors if "favicon" not in e], f"console errors: {errors}"


@pytest.fixture
def shot():
    ARTIFACTS.mkdir(parents=True, exist_ok=True)

    def _shot(pg, name: str) -> Path:
        path = ARTIFACTS / f"{name}.png"
        pg.screenshot(path=str(path), full_page=True)
        return path

    return _shot
