"""The artist page in a real browser (Chromium through Playwright) against a real `hairlook serve` rendering on
lavapipe: the form (built from the job schema) submits a job and its progress reaches 100 %; the job page shows
the preview, follows the exposure control, switches AOVs and lists the metrics; a bad value shows the API's own
422 message at its field; a 2x2 wedge shows its contact sheet; a turntable plays its frames and offers the GIF;
the A/B slider and the difference view work between two jobs; a long job is canceled from the list; a groom is
uploaded from the page; the time-budget field is sent as ``time_budget_ms``. A 401 without the token is shown.
Screenshots of each step go to tests/artifacts/web/.

The session's page-test service (tests/web/conftest.py: 1 worker, a token for writes); every render is tiny
(32x32, 2 spp, a few hundred strands).
"""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from hairlook.schema.job import validate_job
from servicekit import WEB_TOKEN
from support import build_job

TOKEN = WEB_TOKEN
TIMEOUT_MS = 120_000


def tiny_doc(**material) -> dict:
    job = build_job(render={"width": 32, "height": 32, "spp": 2, "max_bounces": 2, "max_opaque_bounces": 1})
    job["scene"]["grooms"][0]["source"] = "builtin:wavy?strands=300&segments=8&seed=3"
    job["scene"]["grooms"][0]["material"].update(material)
    return job


@pytest.fixture(scope="module")
def svc(web_service):
    """The session's page-test service (tests/web/conftest.py)."""
    return web_service


@pytest.fixture(scope="module")
def two_jobs(svc):
    """Two succeeded 32x32 jobs that differ in melanin (for the job page and the A/B compare)."""
    a = svc.submit(tiny_doc(melanin=0.3), tag="light")["id"]
    b = svc.submit(tiny_doc(melanin=0.85), tag="dark")["id"]
    for j in (a, b):
        assert svc.wait(j, timeout=120)["status"] == "succeeded", svc.log[-3000:]
    return a, b


def with_token(page) -> None:
    page.add_init_script(f"localStorage.setItem('hairlook.apiToken', {TOKEN!r})")


def expected_http_errors(page, *codes: int) -> None:
    """Chromium logs a console error for each 4xx the page received on purpose; drop exactly those."""
    alternatives = "|".join(str(c) for c in codes)
    pattern = re.compile(rf"status of ({alternatives})\b")
    page.console_errors[:] = [e for e in page.console_errors if not pattern.search(e)]


def fill_tiny(page) -> None:
    page.fill("#f-render-width", "32")
    page.fill("#f-render-height", "32")
    page.fill("#f-render-spp", "2")
    page.fill("#f-render-max_bounces", "2")
    page.fill("#f-groom-strands", "300")
    page.fill("#f-groom-segments", "8")


def image_stats(page, selector: str) -> dict:
    """naturalWidth/Height of an <img> and its pixels through a canvas: mean, max, and distinct values."""
    return page.evaluate("""(sel) => {
        const img = document.querySelector(sel);
        const w = img.naturalWidth, h = img.naturalHeight;
        if (!w) return {w: 0, h: 0};
        const c = document.createElement('canvas'); c.width = w; c.height = h;
        const ctx = c.getContext('2d'); ctx.drawImage(img, 0, 0);
        const d = ctx.getImageData(0, 0, w, h).data;
        let sum = 0, max = 0; const seen = new Set();
        for (let i = 0; i < d.length; i += 4) {
            const v = d[i] + d[i + 1] + d[i + 2]; sum += v; if (v > max) max = v;
            if (seen.size < 64) seen.add(d[i] * 65536 + d[i + 1] * 256 + d[i + 2]);
        }
        return {w, h, mean: sum / (3 * w * h), max: max / 3, distinct: seen.size, src: img.currentSrc};
    }""", selector)


def wait_loaded(page, selector: str, contains: str, timeout: float = TIMEOUT_MS) -> None:
    page.wait_for_function("""([sel, part]) => { const i = document.querySelector(sel);
        return i && i.complete && i.naturalWidth > 0 && (i.currentSrc || '').includes(part); }""",
                           arg=[selector, contains], timeout=timeout)


def row(page, job_id: str):
    return page.locator(f'tr.job-row[data-job-id="{job_id}"]')


# ------------------------------------------------------------------------------------------------ tests
def test_form_submits_a_job_and_its_progress_reaches_100(page, shot, svc):
    page.goto(svc.url + "/")
    fill_tiny(page)
    page.fill("#f-scene-grooms-0-material-melanin", "0.6")
    shot(page, "01_form")
    # no token yet: the 401 is shown clearly
    page.click("#submit-button")
    banner = page.locator("#auth-banner")
    banner.wait_for(state="visible")
    assert "401" in banner.inner_text() and "token" in banner.inner_text()
    shot(page, "02_unauthorized")
    expected_http_errors(page, 401)

    page.fill("#api-token", TOKEN)
    page.click("#token-save")
    with page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/jobs")
                              and r.request.method == "POST") as resp:
        page.click("#submit-button")
    assert resp.value.status == 201, resp.value.text()
    job_id = resp.value.json()["id"]
    assert banner.is_hidden()
    r = row(page, job_id)
    r.wait_for()
    bar = r.locator(".progress")
    seen = set()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        seen.add(int(bar.get_attribute("aria-valuenow") or 0))
        status = r.get_attribute("data-status")
        if status == "running" and len(seen) == 1:
            shot(page, "03_running")
        if status in ("succeeded", "failed", "canceled"):
            break
        time.sleep(0.1)
    assert r.get_attribute("data-status") == "succeeded", svc.log[-3000:]
    page.wait_for_function("""(id) => { const b = document.querySelector(`tr[data-job-id="${id}"] .progress`);
        return b.getAttribute('aria-valuenow') === '100' && b.textContent.includes('100 %'); }""", arg=job_id)
    wait_loaded(page, f'tr[data-job-id="{job_id}"] .thumb img', "preview.png")
    shot(page, "04_succeeded")
    doc = svc.client.get(f"/v1/jobs/{job_id}").json()["document"]
    assert doc["render"]["width"] == 32 and doc["render"]["spp"] == 2
    assert doc["scene"]["grooms"][0]["material"]["melanin"] == 0.6
    assert doc["scene"]["grooms"][0]["source"] == "builtin:straight?strands=300&segments=8"
    assert "geometry" not in doc   # only what differs from the schema's defaults is sent


def test_job_page_preview_exposure_aovs_metrics(page, shot, svc, two_jobs):
    a, _ = two_jobs
    page.goto(f"{svc.url}/jobs/{a}")
    wait_loaded(page, "#preview", "aov=beauty")
    base = image_stats(page, "#preview")
    assert (base["w"], base["h"]) == (32, 32)
    assert base["max"] > 20 and base["distinct"] > 8, base   # not blank
    shot(page, "05_job_page")

    page.locator("#exposure").fill("2")   # the slider
    wait_loaded(page, "#preview", "exposure=2")
    bright = image_stats(page, "#preview")
    assert bright["mean"] > base["mean"] + 5, (base, bright)
    assert page.input_value("#exposure-value") == "+2.0"
    shot(page, "06_exposure_plus_2")
    page.fill("#exposure-value", "-1.5")
    page.press("#exposure-value", "Enter")
    wait_loaded(page, "#preview", "exposure=-1.5")
    assert image_stats(page, "#preview")["mean"] < base["mean"]

    tabs = page.locator("#aov-tabs .tab")
    names = [tabs.nth(i).get_attribute("data-aov") for i in range(tabs.count())]
    assert {"beauty", "albedo", "normal", "depth", "ids", "alpha"} <= set(names), names
    for aov in ("normal", "depth", "ids"):
        page.click(f'#aov-tabs .tab[data-aov="{aov}"]')
        wait_loaded(page, "#preview", f"aov={aov}")
        st = image_stats(page, "#preview")
        assert st["max"] > 20 and st["distinct"] > 4, (aov, st)
        shot(page, f"07_aov_{aov}")

    metrics = page.locator("#metrics-blas").inner_text()
    assert "BLAS build" in metrics and "hair BLAS per segment" in metrics and " MB" in metrics
    assert "path tracing" in page.locator("#metrics-timings").inner_text()
    assert "segments" in page.locator("#metrics-counts").inner_text()
    assert "llvmpipe" in page.locator("#metrics-render").inner_text()
    exr = page.locator("#download-render-exr")
    assert exr.get_attribute("href") == f"/v1/jobs/{a}/outputs/render.exr"
    body = page.request.get(svc.url + exr.get_attribute("href")).body()
    assert body[:4] == b"\x76\x2f\x31\x01"   # the OpenEXR magic number
    shot(page, "08_metrics")


def test_bad_values_show_the_api_message_at_their_fields(page, shot, svc):
    with_token(page)
    page.goto(svc.url + "/")
    fill_tiny(page)
    page.fill("#f-render-spp", "-1")
    page.fill("#f-render-width", "20000")
    with page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/jobs")
                              and r.request.method == "POST") as resp:
        page.click("#submit-button")
    assert resp.value.status == 422
    api_errors = resp.value.json()["errors"]
    spp = page.locator('[data-error-for="render.spp"]')
    width = page.locator('[data-error-for="render.width"]')
    spp.wait_for(state="visible")
    spp_line = next(e for e in api_errors if e.startswith("render.spp:"))
    width_line = next(e for e in api_errors if e.startswith("render.width:"))
    assert spp.inner_text() == spp_line and "greater than or equal to 1" in spp_line and "(got -1)" in spp_line
    assert width.inner_text() == width_line and "16384" in width_line
    assert page.locator('.field[data-path="render.spp"]').get_attribute("class").count("has-error") == 1
    assert "2 shown at their fields" in page.locator("#form-errors").inner_text()
    shot(page, "09_field_errors")
    expected_http_errors(page, 422)

    page.fill("#f-render-spp", "abc")   # not a number: refused in the page, nothing sent
    page.fill("#f-render-width", "32")
    page.click("#submit-button")
    page.wait_for_function("""() => document.querySelector('[data-error-for="render.spp"]').textContent
        .includes('is not a number')""")


def test_wedge_2x2_contact_sheet(page, shot, svc):
    with_token(page)
    page.goto(svc.url + "/")
    page.click("label:has(input[value=wedge])")
    fill_tiny(page)
    page.select_option("#wedge-0-path", "material.melanin")
    page.fill("#wedge-0-values", "0.2, 0.8")
    page.select_option("#wedge-1-path", "material.model")
    page.fill("#wedge-1-values", "far_field, chiang")
    assert page.inner_text("#wedge-count").startswith("4 combination")
    with page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/batches")
                              and r.request.method == "POST") as resp:
        page.click("#submit-button")
    assert resp.value.status == 201, resp.value.text()
    batch = resp.value.json()
    assert batch["count"] == 4
    page.locator("#batch-card").wait_for(state="visible")
    shot(page, "10_wedge_running")
    wait_loaded(page, "#contact-sheet", "contact-sheet.png", timeout=180_000)
    sheet = image_stats(page, "#contact-sheet")
    assert sheet["w"] >= 2 * 32 and sheet["h"] >= 2 * 32 and sheet["distinct"] > 16, sheet
    assert "4 / 4 ended" in page.inner_text("#batch-state")
    shot(page, "11_wedge_contact_sheet")


def test_turntable_plays_frames_and_offers_the_gif(page, shot, svc):
    with_token(page)
    page.goto(svc.url + "/")
    page.click("label:has(input[value=turntable])")
    fill_tiny(page)
    page.fill("#f-turntable-frames", "4")
    page.fill("#f-turntable-fps", "8")
    with page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/batches")
                              and r.request.method == "POST") as resp:
        page.click("#submit-button")
    assert resp.value.status == 201, resp.value.text()
    assert resp.value.json()["kind"] == "turntable"
    wait_loaded(page, "#turntable-frame", "preview.png", timeout=180_000)
    frames = set()
    deadline = time.monotonic() + 10
    while len(frames) < 3 and time.monotonic() < deadline:
        frames.add(page.get_attribute("#turntable-frame", "data-frame"))
        time.sleep(0.05)
    assert len(frames) >= 3, frames   # it plays
    shot(page, "12_turntable")
    gif = page.get_attribute("#turntable-gif", "href")
    assert gif.endswith("/animation.gif")
    assert page.request.get(svc.url + gif).body()[:6] == b"GIF89a"
    page.click("#turntable-play")   # pause, then scrub
    page.locator("#turntable-scrub").fill("2")
    assert page.get_attribute("#turntable-frame", "data-frame") == "2"


def test_ab_slider_and_difference(page, shot, svc, two_jobs):
    a, b = two_jobs
    page.goto(f"{svc.url}/jobs/{a}?compare={b}")
    wait_loaded(page, "#preview", f"/v1/jobs/{a}/preview")
    wait_loaded(page, "#preview-b", f"/v1/jobs/{b}/preview")
    assert page.locator("#wipe").is_visible()
    assert "50%" in page.eval_on_selector("#wipe", "e => e.style.clipPath")
    page.locator("#wipe-pos").fill("20")
    assert "20%" in page.eval_on_selector("#wipe", "e => e.style.clipPath")
    assert page.eval_on_selector("#wipe-line", "e => e.style.left") == "20%"
    shot(page, "13_ab_slider_20")
    page.locator("#wipe-pos").fill("80")
    assert "80%" in page.eval_on_selector("#wipe", "e => e.style.clipPath")
    shot(page, "14_ab_slider_80")

    page.click("label:has(input[name=compare-mode][value=diff])")
    wait_loaded(page, "#diff", "mode=diff")
    diff = image_stats(page, "#diff")
    assert (diff["w"], diff["h"]) == (32, 32) and diff["max"] > 10, diff
    page.wait_for_function("() => document.querySelector('#compare-stats').textContent.includes('RMSE')")
    assert "PSNR" in page.inner_text("#compare-stats")
    shot(page, "15_ab_difference")
    page.click("label:has(input[name=compare-mode][value=heat])")
    wait_loaded(page, "#diff", "mode=heat")
    shot(page, "16_ab_heat")


def test_cancel_a_long_job_from_the_list(page, shot, svc):
    long = build_job(render={"width": 128, "height": 128, "spp": 100000, "spp_per_batch": 1})
    job_id = svc.submit(long, tag="long")["id"]
    with_token(page)
    page.goto(svc.url + "/")
    r = row(page, job_id)
    r.wait_for()
    svc.wait(job_id, until=lambda j: j["status"] == "running" or j["status"] in ("failed", "succeeded"), timeout=120)
    page.wait_for_function("""(id) => document.querySelector(`tr[data-job-id="${id}"]`).dataset.status
        === 'running'""", arg=job_id)
    shot(page, "17_long_job_running")
    r.locator("button.cancel").click()
    page.wait_for_function("""(id) => document.querySelector(`tr[data-job-id="${id}"]`).dataset.status
        === 'canceled'""", arg=job_id, timeout=60_000)
    assert svc.client.get(f"/v1/jobs/{job_id}").json()["status"] == "canceled"
    assert r.locator("button.retry").is_visible() and r.locator("button.cancel").count() == 0
    shot(page, "18_long_job_canceled")


def test_upload_a_groom_from_the_page_and_render_it(page, shot, svc, tmp_path):
    from hairlook.assets.hairfile import write_hair

    rng = np.random.default_rng(5)
    n, seg = 200, 6
    d = rng.normal(size=(n, 3))
    d[:, 2] = np.abs(d[:, 2])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.linspace(0.0, 0.6, seg + 1)
    pts = (d[:, None, :] * (1.0 + t[None, :, None])).astype(np.float32).reshape(-1, 3)
    path = tmp_path / "ring.hair"
    write_hair(path, pts, strand_count=n, default_segments=seg, default_thickness=0.01)

    with_token(page)
    page.goto(svc.url + "/")
    fill_tiny(page)
    page.select_option("#groom-kind", "asset")
    page.set_input_files("#groom-upload", str(path))
    page.wait_for_function("() => document.querySelector('#groom-upload-state').textContent.includes('asset:')")
    asset_id = page.input_value("#groom-asset-select")
    assert re.fullmatch(r"[0-9a-f]{64}", asset_id)
    shot(page, "19_groom_uploaded")
    with page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/jobs")
                              and r.request.method == "POST") as resp:
        page.click("#submit-button")
    assert resp.value.status == 201, resp.value.text()
    job = svc.wait(resp.value.json()["id"], timeout=120)
    assert job["status"] == "succeeded", job
    source = svc.client.get(f"/v1/jobs/{job['id']}").json()["document"]["scene"]["grooms"][0]["source"]
    assert source == f"asset:{asset_id}"   # as the page named it (the service's folder is never shown)


def test_time_budget_field_is_sent_as_the_query_parameter(page, shot, svc):
    with_token(page)
    page.goto(svc.url + "/")
    fill_tiny(page)
    page.check("#quality-mode-budget")  # the budget is one of the three ways to set quality
    page.fill("#f-query-time_budget_ms", "500")
    with page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/jobs")
                              and r.request.method == "POST") as resp:
        page.click("#submit-button")
    assert "time_budget_ms=500" in resp.value.url
    if resp.value.status == 201:   # the budget: the service's choice, or a note that it reported none
        page.locator("#budget-result").wait_for(state="visible")
        svc.client.post(f"/v1/jobs/{resp.value.json()['id']}/cancel")
    else:   # the service refused the budget (e.g. no trade table measured yet): its message is at the field
        field = page.locator('.field[data-path="query.time_budget_ms"]')
        page.wait_for_function("""() => document.querySelector('.field[data-path="query.time_budget_ms"]')
            .classList.contains('has-error')""")
        assert "time_budget_ms" in field.locator(".error-text").inner_text()
        expected_http_errors(page, resp.value.status)
    shot(page, "20_time_budget")


def test_edit_a_job_in_the_form(page, svc, two_jobs):
    a, _ = two_jobs
    with_token(page)
    page.goto(f"{svc.url}/?from={a}")
    page.wait_for_function("() => document.querySelector('#f-scene-grooms-0-material-melanin').value === '0.3'")
    assert page.input_value("#f-render-width") == "32"
    assert page.input_value("#groom-kind") == "builtin:wavy"
    assert page.input_value("#f-groom-strands") == "300"


def test_studio_rig_expands_into_the_submitted_lights(page, shot, svc):
    """The lighting section: the default light's card, the studio rig picked with a rotation, the lights rendered
    listed from the schema's expansion, a sphere light added; the submitted job names its own light and the rig's
    key, fill and rim, as validation makes them; loading it back shows the rig and only the job's own light."""
    with_token(page)
    page.goto(svc.url + "/")
    fill_tiny(page)
    assert page.input_value("#light-0-type") == "directional"
    page.wait_for_function("() => document.querySelector('#lights-summary').dataset.count === '1'")
    page.select_option("#rig-preset", "studio")
    page.fill("#f-scene-rig-rotation_deg", "30")
    # the rig replaces the default light; its three lights are listed
    page.wait_for_function("""() => { const rows = [...document.querySelectorAll('#lights-table tbody tr')];
        return rows.map((r) => r.dataset.rig).join(',') === 'key,fill,rim'; }""")
    assert page.locator(".light-card").count() == 0
    page.select_option("#add-light-type", "sphere")
    page.click("#add-light")
    assert page.input_value("#light-0-type") == "sphere"
    page.fill("#f-scene-lights-0-power", "40")
    page.fill("#f-scene-lights-0-name", "practical")
    page.wait_for_function("""() => { const rows = [...document.querySelectorAll('#lights-table tbody tr')];
        return rows.map((r) => r.dataset.rig).join(',') === ',key,fill,rim'
            && rows[0].textContent.includes('practical') && rows[0].textContent.includes('40 W'); }""")
    summary = page.inner_text("#lights-summary")
    assert "rig key" in summary and "rig fill" in summary and "rig rim" in summary and " W" in summary
    shot(page, "21_studio_rig")
    with page.expect_request(lambda r: r.url.startswith(svc.url + "/v1/jobs") and r.method == "POST") as req, \
            page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/jobs")
                                 and r.request.method == "POST") as resp:
        page.click("#submit-button")
    assert resp.value.status == 201, resp.value.text()
    sent = req.value.post_data_json
    job_id = resp.value.json()["id"]
    doc = svc.client.get(f"/v1/jobs/{job_id}").json()["document"]
    svc.client.post(f"/v1/jobs/{job_id}/cancel")
    assert sent["scene"]["rig"] == {"preset": "studio", "rotation_deg": 30}
    lights = doc["scene"]["lights"]
    assert [(lt["type"], lt.get("rig"), lt.get("name")) for lt in lights] == [
        ("sphere", None, "practical"), ("rect", "key", "rig key"), ("rect", "fill", "rig fill"),
        ("rect", "rim", "rig rim")]
    assert lights[0]["power"] == 40
    # the document lists exactly the lights its validation renders
    validated = validate_job(doc)
    assert [lt.model_dump(mode="json") for lt in validated.scene.lights][1:] == lights[1:]
    # the key: +45 deg (camera right) + 30 deg of rig rotation about the camera's up, at the camera's distance
    cam = validated.scene.camera
    key = np.array(lights[1]["position"]) - np.array(cam.look_at)
    assert np.linalg.norm(key) == pytest.approx(np.linalg.norm(np.array(cam.position) - np.array(cam.look_at)))

    page.goto(f"{svc.url}/?from={job_id}")
    page.wait_for_function("() => document.querySelector('#rig-preset').value === 'studio'")
    assert page.input_value("#f-scene-rig-rotation_deg") == "30"
    assert page.locator(".light-card").count() == 1 and page.input_value("#light-0-type") == "sphere"
    page.wait_for_function("() => document.querySelector('#lights-summary').dataset.count === '4'")


def test_rig_errors_show_at_the_rig(page, svc):
    with_token(page)
    page.goto(svc.url + "/")
    fill_tiny(page)
    page.select_option("#rig-preset", "hdri")    # the default environment is uniform: refused
    page.wait_for_function("() => document.querySelector('#lights-summary').textContent.includes('latlong')")
    page.click("#submit-button")
    err = page.locator('[data-error-for="scene.rig"]')
    err.wait_for(state="visible")
    assert "scene.rig:" in err.inner_text() and "latlong" in err.inner_text()


def test_the_lights_endpoint_answers_the_schemas_expansion(svc):
    """POST /ui/lights (the page's check): the lights a document renders, or the job's own error lines; only the
    lighting is read (an asset:ID groom the endpoint never resolves does not matter)."""
    doc = {"scene": {"grooms": [{"source": "asset:" + "0" * 64}], "rig": {"rim": False},
                     "lights": [{"type": "sphere", "radius": 0, "power": 5}]}}
    r = svc.client.post("/ui/lights", json=doc)
    assert r.status_code == 200, r.text
    lights = r.json()["lights"]
    assert [(lt["type"], lt["rig"]) for lt in lights] == [("sphere", None), ("rect", "key"), ("rect", "fill")]
    assert lights == [lt.model_dump(mode="json") for lt in validate_job({"scene": {k: doc["scene"][k] for k in (
        "rig", "lights")}}).scene.lights]
    r = svc.client.post("/ui/lights", json={"scene": {"lights": [{"type": "rect", "size": [0, 1]}]}})
    assert r.status_code == 200 and r.json()["errors"][0].startswith("scene.lights.0.size.0:")
    assert svc.client.post("/ui/lights", content=b"{ nope", headers={"Content-Type": "application/json"}
                           ).status_code == 400
