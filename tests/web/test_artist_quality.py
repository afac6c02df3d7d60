"""The artist form's quality control in a real browser (Chromium through Playwright) against a real `hairlook
serve` rendering on lavapipe: one radio group picks how the quality is set, exactly one of

* the settings themselves (render.spp, the bounces, render.adaptive): the job renders what was typed, and neither
  ``time_budget_ms`` nor ``target_error`` is sent;
* a time budget (ms or s, sent as ``?time_budget_ms=``): without a trade table the service's 422 is shown next to
  the control in plain words; with one, a budget nothing meets names the closest prediction, whose "Use N ms"
  button gives a budget the service accepts (the job's ``budget`` records it);
* a quality target (presets or a number, sent as ``?target_error=``): the stored job carries
  render.target_error, render.spp the cap (1024 unless one is typed).

The fields of the other two ways are hidden and not submitted; switching back keeps what was typed. Screenshots
go to tests/artifacts/web/ (quality_*.png).

The session's page-test service (tests/web/conftest.py: 1 worker, a token for writes); the tests run in file
order: the trade table is posted by the last one only (before it the service has none; no other page test posts
one).
"""

from __future__ import annotations

import json
import math
import re
from urllib.parse import parse_qs, urlsplit

import pytest

from benchkit import TRADE, trade_doc
from hairlook.config import Settings
from hairlook.store import open_store
from hairlook.tools import bench_post
from servicekit import WEB_TOKEN

TOKEN = WEB_TOKEN
TIMEOUT_MS = 120_000


@pytest.fixture(scope="module")
def svc(web_service):
    """The session's page-test service (tests/web/conftest.py)."""
    return web_service


def open_form(page, svc) -> None:
    page.add_init_script(f"localStorage.setItem('hairlook.apiToken', {TOKEN!r})")
    page.goto(svc.url + "/")
    page.fill("#f-render-width", "32")
    page.fill("#f-render-height", "32")
    page.fill("#f-render-max_bounces", "2")
    page.fill("#f-groom-strands", "300")
    page.fill("#f-groom-segments", "8")


def expected_http_errors(page, *codes: int) -> None:
    """Chromium logs a console error for each 4xx the page received on purpose; drop exactly those."""
    pattern = re.compile(rf"status of ({'|'.join(str(c) for c in codes)})\b")
    page.console_errors[:] = [e for e in page.console_errors if not pattern.search(e)]


def submit(page, svc):
    with page.expect_response(lambda r: r.url.startswith(svc.url + "/v1/jobs")
                              and r.request.method == "POST") as resp:
        page.click("#submit-button")
    return resp.value


def query_of(resp) -> dict:
    return {k: v[0] for k, v in parse_qs(urlsplit(resp.url).query).items()}


def stored(svc, job_id: str) -> dict:
    return svc.client.get(f"/v1/jobs/{job_id}").json()


def visible(page, selector: str) -> bool:
    return page.locator(selector).is_visible()


def answer(page) -> str:
    box = page.locator("#quality-answer")
    box.wait_for(state="visible")
    return box.inner_text()


# ------------------------------------------------------------------------------------------------ tests
def test_one_of_three_ways_and_switching_back_keeps_what_was_typed(page, shot, svc):
    open_form(page, svc)
    assert page.is_checked("#quality-mode-settings")
    assert visible(page, "#f-render-spp") and visible(page, "#f-render-max_bounces")
    assert not visible(page, "#f-query-time_budget_ms") and not visible(page, "#target-error")
    assert page.locator("input[name=quality-mode]").count() == 3
    page.fill("#f-render-spp", "7")
    page.check("#f-render-adaptive")
    page.fill("#f-render-adaptive-min_spp", "4")

    page.check("#quality-mode-budget")
    assert not visible(page, "#f-render-spp") and not visible(page, "#f-render-adaptive")
    assert not visible(page, "#target-error")
    page.fill("#f-query-time_budget_ms", "1.5")
    page.select_option("#time-budget-unit", "s")

    page.check("#quality-mode-target")
    assert not visible(page, "#f-query-time_budget_ms") and not visible(page, "#f-render-spp")
    assert page.input_value("#target-error") == "0.01" and page.input_value("#target-preset") == "0.01"
    page.select_option("#target-preset", "0.002")
    assert page.input_value("#target-error") == "0.002"
    page.fill("#target-error", "0.03")
    assert page.input_value("#target-preset") == ""          # "other…": a number of the artist's own
    shot(page, "quality_01_target")

    page.check("#quality-mode-settings")
    assert page.input_value("#f-render-spp") == "7" and page.is_checked("#f-render-adaptive")
    assert page.input_value("#f-render-adaptive-min_spp") == "4"
    page.check("#quality-mode-budget")
    assert page.input_value("#f-query-time_budget_ms") == "1.5" and page.input_value("#time-budget-unit") == "s"
    page.check("#quality-mode-target")
    assert page.input_value("#target-error") == "0.03"

    # the job JSON shows what would be sent: the target as a query parameter, none of the settings
    page.click("#json-button")
    text = page.inner_text("#job-json")
    first, _, rest = text.partition("\n")
    assert first == "POST /v1/jobs?target_error=0.03"
    render = json.loads(rest).get("render", {})
    assert "spp" not in render and "adaptive" not in render and "max_bounces" not in render
    page.click("#json-button")                     # hidden again

    # a time budget is for single jobs: a wedge offers the other two, and the job goes back to the budget
    page.check("#quality-mode-budget")
    page.click("label:has(input[name=submit-kind][value=wedge])")
    assert page.is_disabled("#quality-mode-budget") and page.is_checked("#quality-mode-settings")
    page.check("#quality-mode-target")            # a batch carries the target in its job document
    page.click("#json-button")
    render = json.loads(page.inner_text("#job-json"))["render"]
    assert render["target_error"] == 0.03 and render["spp"] == 1024 and "adaptive" not in render
    page.click("label:has(input[name=submit-kind][value=job])")
    assert page.is_checked("#quality-mode-target")   # the artist's own choice since the switch stands
    page.check("#quality-mode-budget")
    page.click("label:has(input[name=submit-kind][value=wedge])")
    page.click("label:has(input[name=submit-kind][value=job])")
    assert page.is_checked("#quality-mode-budget") and page.input_value("#f-query-time_budget_ms") == "1.5"


def test_settings_are_submitted_as_typed_without_budget_or_target(page, shot, svc):
    open_form(page, svc)
    # what is typed in the other two ways stays there, unsent
    page.check("#quality-mode-budget")
    page.fill("#f-query-time_budget_ms", "300")
    page.check("#quality-mode-target")
    page.select_option("#target-preset", "0.05")
    page.check("#quality-mode-settings")
    page.fill("#f-render-spp", "3")
    page.check("#f-render-adaptive")
    page.fill("#f-render-adaptive-noise_threshold", "0.05")
    page.fill("#f-render-adaptive-min_spp", "2")
    resp = submit(page, svc)
    assert resp.status == 201, resp.text()
    q = query_of(resp)
    assert "time_budget_ms" not in q and "target_error" not in q
    job = stored(svc, resp.json()["id"])
    render = job["document"]["render"]
    assert render["spp"] == 3 and render["max_bounces"] == 2 and render.get("target_error") is None
    assert render["adaptive"] == {"noise_threshold": 0.05, "min_spp": 2}
    assert job["budget"] is None
    assert svc.wait(job["id"], timeout=120)["status"] == "succeeded", svc.log[-3000:]
    page.locator(f'tr.job-row[data-job-id="{job["id"]}"]').wait_for()   # the job list shows it, as before
    shot(page, "quality_02_settings")


def test_a_quality_target_is_sent_as_target_error(page, shot, svc):
    open_form(page, svc)
    page.fill("#f-render-spp", "2")                       # a setting: not sent with a target
    page.check("#quality-mode-target")
    page.select_option("#target-preset", "0.05")           # "preview"
    resp = submit(page, svc)
    assert resp.status == 201, resp.text()
    q = query_of(resp)
    assert q["target_error"] == "0.05" and "time_budget_ms" not in q
    job = stored(svc, resp.json()["id"])
    render = job["document"]["render"]
    assert render["target_error"] == 0.05 and render["spp"] == 1024        # the API's cap: no spp was sent
    assert "0.05" in answer(page) and "1024 samples" in answer(page)
    assert svc.wait(job["id"], timeout=120)["status"] == "succeeded", svc.log[-3000:]

    # a number of one's own and a sample cap
    page.fill("#target-error", "0.02")
    page.fill("#target-spp-cap", "64")
    resp = submit(page, svc)
    assert resp.status == 201, resp.text()
    assert query_of(resp)["target_error"] == "0.02"
    render = stored(svc, resp.json()["id"])["document"]["render"]
    assert render["target_error"] == 0.02 and render["spp"] == 64
    assert svc.wait(resp.json()["id"], timeout=120)["status"] == "succeeded", svc.log[-3000:]
    shot(page, "quality_03_target")

    # out of range: not sent, said at the field and next to the control
    page.fill("#target-error", "2")
    page.click("#submit-button")
    page.locator("#target-error-field.has-error").wait_for()
    assert "at most 1" in page.inner_text("#target-error-field .error-text")
    assert "Not sent" in answer(page) and "at most 1" in answer(page)


def test_a_time_budget_without_a_trade_table_shows_the_services_answer(page, shot, svc):
    store = open_store(Settings(data_dir=svc.data_dir).store_url())
    try:
        assert store.latest_bench_run(device_class="lavapipe", trade=True) is None, "run in file order"
    finally:
        store.close()
    open_form(page, svc)
    page.check("#quality-mode-budget")
    page.fill("#f-query-time_budget_ms", "1.1")
    page.select_option("#time-budget-unit", "s")
    resp = submit(page, svc)
    q = query_of(resp)
    assert q["time_budget_ms"] == "1100" and "target_error" not in q
    assert resp.status == 422, resp.text()
    detail = resp.json()["detail"]
    # what the API says without a trade table, the same when asked directly
    direct = svc.client.post("/v1/jobs", json=json.loads(resp.request.post_data), params={"time_budget_ms": 1100})
    assert direct.status_code == 422 and direct.json()["detail"] == detail
    m = re.match(r"time_budget_ms: no trade table has been posted for device class '([^']+)'", detail)
    assert m, detail
    field = page.locator('.field[data-path="query.time_budget_ms"]')
    page.wait_for_function("() => document.querySelector('#time-budget-field').classList.contains('has-error')")
    assert detail in field.locator(".error-text").inner_text()
    said = answer(page)
    assert f"no trade table has been measured for the '{m.group(1)}' devices" in said
    assert "Use a quality target or the settings meanwhile" in said
    expected_http_errors(page, 422)
    shot(page, "quality_04_budget_no_table")


def test_a_time_budget_with_a_trade_table(page, shot, svc):
    store = open_store(Settings(data_dir=svc.data_dir).store_url())
    try:
        p = bench_post.build_post(trade_doc(), commit="7ade", branch="main")
        run = store.add_bench_run(p["results"], commit="7ade", branch="main", device="llvmpipe (LLVM 15.0.6, 256 bits)",
                                  device_class="lavapipe", settings=p["settings"], meta=p["meta"])
    finally:
        store.close()
    open_form(page, svc)
    page.check("#quality-mode-budget")
    page.fill("#f-query-time_budget_ms", "0.001")
    resp = submit(page, svc)
    assert query_of(resp)["time_budget_ms"] == "0.001"
    assert resp.status == 422, resp.text()
    detail = resp.json()["detail"]
    m = re.search(r"no setting fits a time budget of 0.001 ms: the fastest (?:Pareto )?setting, '([^']+)', "
                  r"(?:is predicted at|was measured at) ([\d.e+]+) ms", detail)
    assert m and f"trade run {run.id}" in detail, detail
    fastest, closest = m.group(1), float(m.group(2))
    said = answer(page)
    assert "Nothing fits 0.001 ms" in said and f"({fastest})" in said
    need = math.ceil(closest * (1 + 5e-4))
    assert f"Allow at least {need} ms" in said
    shot(page, "quality_05_budget_nothing_fits")

    page.click("#budget-use-closest")
    assert page.input_value("#f-query-time_budget_ms") == str(need)
    resp = submit(page, svc)
    assert resp.status == 201, resp.text()
    assert query_of(resp)["time_budget_ms"] == str(need)
    job = stored(svc, resp.json()["id"])
    chosen = job["budget"]["chosen"]       # the fastest fits now; a more accurate setting may fit as well
    assert job["budget"]["budget_ms"] == need and chosen in {r[0] for r in TRADE}
    assert job["budget"]["trade_run"] == run.id and job["budget"]["predicted_ms"] <= need
    assert job["document"]["render"].get("target_error") is None
    page.locator("#budget-result").wait_for(state="visible")
    assert f"The service chose {chosen} for {need} ms" in answer(page)
    expected_http_errors(page, 422)
    shot(page, "quality_06_budget_chosen")
    svc.client.post(f"/v1/jobs/{job['id']}/cancel")

    # the job loaded back into the form: the budget it was sent with, the settings the service chose
    page.goto(f"{svc.url}/?from={job['id']}")
    page.wait_for_function("() => document.querySelector('#quality-mode-budget').checked")
    assert page.input_value("#f-query-time_budget_ms") == str(need)


def test_a_job_with_a_target_loads_back_into_the_target(page, svc):
    doc = {"scene": {"grooms": [{"source": "builtin:wavy?strands=300&segments=8"}]},
           "render": {"width": 32, "height": 32, "spp": 48, "reuse": False}}
    job = svc.submit(doc, target_error=0.04)
    svc.client.post(f"/v1/jobs/{job['id']}/cancel")
    page.add_init_script(f"localStorage.setItem('hairlook.apiToken', {TOKEN!r})")
    page.goto(f"{svc.url}/?from={job['id']}")
    page.wait_for_function("() => document.querySelector('#quality-mode-target').checked")
    assert page.input_value("#target-error") == "0.04" and page.input_value("#target-spp-cap") == "48"
    assert page.input_value("#target-preset") == ""
