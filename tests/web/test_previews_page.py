"""The job page's progressive preview in a real browser (Chromium through Playwright) against a real `hairlook
serve` rendering on lavapipe: while the job runs, each ``preview`` event of its stream replaces the image in place
(a new URL per preview, more samples each time), at least twice before the job ends; then the result replaces it.
Everything the page loads comes from the service itself (no CDN). Screenshot: tests/artifacts/web/22_progressive.png.
"""

from __future__ import annotations

import re

import pytest

from support import build_job

TIMEOUT_MS = 180_000
# 192 x 192, 64 spp in two-sample batches: several seconds on lavapipe, a preview every >= 250 ms
SLOW = {"width": 192, "height": 192, "spp": 64, "spp_per_batch": 2, "reuse": False}

# Records every image the viewer shows: its URL, what the page said of it, the status shown, a pixel checksum.
RECORDER = """() => {
    window.__shown = [];
    const img = document.getElementById('preview');
    const record = () => {
        const src = img.getAttribute('src');
        if (!src) return;
        const entry = {src, spp: img.dataset.spp || null, progress: img.dataset.progress || null,
                       status: document.getElementById('job-status').textContent, sum: null};
        window.__shown.push(entry);
        img.decode().then(() => {
            const c = document.createElement('canvas');
            c.width = img.naturalWidth; c.height = img.naturalHeight;
            const ctx = c.getContext('2d'); ctx.drawImage(img, 0, 0);
            const d = ctx.getImageData(0, 0, c.width, c.height).data;
            let s = 0; for (let i = 0; i < d.length; i += 4) s += d[i] * 3 + d[i + 1] * 5 + d[i + 2] * 7;
            entry.sum = s; entry.w = c.width; entry.h = c.height;
        }).catch(() => {});
    };
    new MutationObserver(record).observe(img, {attributes: true, attributeFilter: ['src', 'data-spp']});
}"""


@pytest.fixture(scope="module")
def svc(web_service):
    """The session's page-test service (tests/web/conftest.py)."""
    return web_service


def test_the_job_page_replaces_the_image_with_each_preview_then_the_result(page, shot, svc):
    requests: list[str] = []
    page.on("request", lambda r: requests.append(r.url))
    job_id = svc.submit(build_job(render=SLOW))["id"]
    page.goto(f"{svc.url}/jobs/{job_id}")
    page.evaluate(RECORDER)
    # two previews on screen while the job still runs
    page.wait_for_function("""() => window.__shown.filter((e) => e.progress === 'true' && e.status === 'running')
                              .length >= 2""", timeout=TIMEOUT_MS)
    assert "samples per pixel so far" in page.locator("#viewer-note").inner_text()
    shot(page, "22_progressive")
    # then the result
    page.wait_for_function("""() => { const i = document.getElementById('preview');
        return document.getElementById('job-status').textContent === 'succeeded' && i.complete &&
               (i.getAttribute('src') || '').includes('/preview?aov=beauty'); }""", timeout=TIMEOUT_MS)
    page.wait_for_function("() => window.__shown.every((e) => e.sum !== null)", timeout=10_000)
    shown = page.evaluate("window.__shown")
    progress = [e for e in shown if e["progress"] == "true"]
    assert len(progress) >= 2, shown
    urls = [e["src"] for e in progress]
    spp = [int(re.search(r"spp=(\d+)", u).group(1)) for u in urls]
    assert urls == [f"/v1/jobs/{job_id}/progress.png?attempt=1&spp={n}" for n in spp]
    assert spp == sorted(set(spp)) and spp[-1] < SLOW["spp"], spp      # in place, more samples each time
    assert [int(e["spp"]) for e in progress] == spp
    assert all(e["status"] == "running" for e in progress)              # all before the job ended
    assert all((e["w"], e["h"]) == (SLOW["width"], SLOW["height"]) for e in progress)
    assert len({e["sum"] for e in progress}) >= 2, "the previews' pixels did not change"
    final = shown[-1]
    assert final["progress"] is None and final["src"].startswith(f"/v1/jobs/{job_id}/preview?aov=beauty")
    assert page.get_attribute("#preview", "data-progress") is None
    assert page.locator("#viewer-note").is_hidden()
    # nothing came from anywhere but the service
    assert requests and all(u.startswith(svc.url) or u.startswith("data:") for u in requests), requests
