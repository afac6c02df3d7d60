"""The CI performance dashboard in Chromium against a real `hairlook serve`: results posted over HTTP as CI does,
then /dashboard shows the seed table with its numbers and ratios, the history plots (server-side SVG), the
regression flag of a planted regression, and the Pareto plot of the latest trade table. Screenshots in
tests/artifacts/web/dashboard*.png."""

from __future__ import annotations

import pytest

from benchkit import table_bmf, trade_doc
from hairlook.tools.bench_post import build_post
from servicekit import Server

TOKEN = "dash-secret"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
LAVAPIPE = "llvmpipe (LLVM 15.0.6, 256 bits)"
NVIDIA = "NVIDIA H100 80GB HBM3"


@pytest.fixture(scope="module")
def dash(tmp_path_factory):
    s = Server(tmp_path_factory.mktemp("dash") / "svc", workers=0, HAIRLOOK_API_TOKEN=TOKEN)
    s.start()
    yield s
    s.stop()


def test_empty_dashboard(dash, page, shot):
    """Before anything is posted (the first test of the module: ``posted`` has not run yet)."""
    assert dash.client.get("/v1/benchmarks").json()["runs"] == [], "run before the posts (file order)"
    page.goto(f"http://127.0.0.1:{dash.port}/dashboard")
    assert "No benchmark results yet" in page.locator("#empty").inner_text()
    none = dash.client.get("/dashboard/pareto.svg", params={"device_class": "lavapipe"})
    assert none.status_code == 200 and "<svg" in none.text
    shot(page, "dashboard_empty")


def _post(svc, body):
    r = svc.client.post("/v1/benchmarks", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="module")
def posted(dash):
    """lavapipe: five normal runs on main, then one whose lss_emulated path tracing is 1.6x (a regression);
    the H100: one run; a trade table for lavapipe."""
    for i in range(5):
        _post(dash, {"commit": f"{i:02d}aaaaaaaaaa", "branch": "main", "device": LAVAPIPE,
                     "time": f"2026-12-0{i + 1}T10:00:00Z", "results": table_bmf(1.0 + 0.01 * i)})
    slow = table_bmf(1.0)
    slow["table/lss_emulated"]["path_tracing_ms"] = {"value": 274.0, "lower_value": 270.0, "upper_value": 280.0}
    bad = _post(dash, {"commit": "badbadbad123", "branch": "main", "device": LAVAPIPE,
                       "time": "2026-12-06T10:00:00Z", "results": slow})
    _post(dash, {"commit": "feedfacecafe", "branch": "main", "device": NVIDIA, "time": "2026-12-06T09:00:00Z",
                 "results": table_bmf(0.1)})
    trade = _post(dash, build_post(trade_doc(), commit="7ade7ade", branch="main",
                                   time="2026-12-06T12:00:00+00:00"))
    return {"bad": bad, "trade": trade}


def _cells(page, device: str) -> dict[str, list[str]]:
    section = page.locator(f"section.seed-table[data-device='{device}']")
    out = {}
    for row in section.locator("tr[data-measure]").all():
        out[row.get_attribute("data-measure")] = [c.inner_text().strip() for c in row.locator("td").all()]
    return out


def test_dashboard_seed_table_history_regression_and_pareto(dash, posted, page, shot):
    page.goto(f"http://127.0.0.1:{dash.port}/dashboard")
    assert page.title() == "hairlook performance dashboard"

    # the seed table of each device's latest run: numbers, bounds and ratios
    lava = page.locator(f"section.seed-table[data-device='{LAVAPIPE}']")
    heads = [h.strip() for h in lava.locator("tr").first.locator("th").all_inner_texts()]
    assert heads == ["", "hair off", "DOTS", "LSS emulated", "emulated / DOTS", "native / DOTS"]
    cells = _cells(page, LAVAPIPE)
    assert cells["hair_primary_ms"][0] == "hair primary ray [ms]"
    assert cells["hair_primary_ms"][2].startswith("24") and "[22.8, 25.2]" in cells["hair_primary_ms"][2]
    assert cells["hair_primary_ms"][3].startswith("10")
    assert cells["hair_primary_ms"][4] == "0.42" and cells["hair_primary_ms"][5] == "—"
    assert cells["hair_blas_mb"][2].startswith("133.1") and cells["hair_blas_mb"][4] == "0.28"
    assert lava.locator(".h-primary").inner_text() == "2.40× faster"
    assert lava.locator(".h-blas").inner_text() == "39\u00a0% faster"
    assert lava.locator(".h-mem").inner_text() == "3.6× smaller"
    assert "2.4× faster" in lava.locator(".headline").inner_text()          # the seed's own, for comparison
    nv = _cells(page, NVIDIA)
    assert nv["hair_primary_ms"][2].startswith("2.4") and nv["hair_primary_ms"][4] == "0.42"

    # the planted regression: badge in the table cell, in the section header and in the regression list
    pt = lava.locator("tr[data-measure='path_tracing_ms'] td.regression")
    assert pt.count() == 1 and pt.inner_text().startswith("274")
    assert "1 regression" in lava.locator("h3").inner_text()
    assert page.locator(f"section.seed-table[data-device='{NVIDIA}'] td.regression").count() == 0
    regs = page.locator("#regressions table.regressions tr")
    assert regs.count() == 2
    row = [c.strip() for c in regs.nth(1).locator("td").all_inner_texts()]
    assert row[:3] == ["table/lss_emulated", "path_tracing_ms", "274"]
    assert "median(upper_value of the previous 5 runs" in page.locator("#rule").inner_text()

    # history plots: server-side SVG, loaded and non-empty
    imgs = page.locator("img.history")
    assert imgs.count() == 5
    page.wait_for_function("() => [...document.querySelectorAll('img.history, #pareto')]"
                           ".every(i => i.complete && i.naturalWidth > 0)")
    src = imgs.first.get_attribute("src")
    svg = dash.client.get(src)
    assert svg.status_code == 200 and svg.headers["content-type"] == "image/svg+xml"
    assert svg.text.lstrip().startswith("<?xml") and "<svg" in svg.text and svg.text.count("<path") > 20
    pt_src = page.locator("img.history[data-measure='path_tracing_ms']").get_attribute("src")
    assert "regression" in dash.client.get(pt_src).text                    # the legend entry of the flag

    # the Pareto plot of the latest trade table, and its front
    assert page.locator("#pareto").evaluate("i => i.naturalWidth") > 300
    front = [c.strip() for c in page.locator("table.front td.label").all_inner_texts()]
    assert front == ["preview", "interactive", "baseline", "spp=64"]
    pareto = dash.client.get(page.locator("#pareto").get_attribute("src"))
    assert pareto.status_code == 200 and "<svg" in pareto.text
    shot(page, "dashboard")

    # another device's history: no regression there
    page.goto(f"http://127.0.0.1:{dash.port}/dashboard?device={NVIDIA.replace(' ', '+')}&branch=main")
    assert "no regression" in page.locator("#regressions").inner_text()
    page.wait_for_function("() => [...document.querySelectorAll('img.history')]"
                           ".every(i => i.complete && i.naturalWidth > 0)")
    shot(page, "dashboard_nvidia")
