"""The /v1 endpoints behind the artist page, over HTTP against a real service rendering on lavapipe: the job schema,
a job's AOV list, previews of every view at an exposure, the A/B difference (image and numbers) and their 4xx
answers; the pages themselves (served without anything from elsewhere, not in the OpenAPI document)."""

from __future__ import annotations

import re

import numpy as np
import pytest

from hairlook.schema.job import job_json_schema


@pytest.fixture(scope="module")
def jobs(server, kit):
    """a: 24x24 with every AOV and denoised; b: 24x24, another melanin, beauty only; c: 32x32; gone: canceled."""
    a = kit.tiny_job(denoise=True)
    b = kit.tiny_job(aovs=[])
    b["scene"]["grooms"][0]["material"]["melanin"] = 0.9
    c = kit.tiny_job(width=32, height=32)
    ids = {name: server.submit(doc)["id"] for name, doc in (("a", a), ("b", b), ("c", c))}
    gone = server.submit(kit.tiny_job(spp=100000, width=128, height=128), priority=-1)["id"]
    assert server.client.post(f"/v1/jobs/{gone}/cancel").status_code == 200
    for name, job_id in ids.items():
        assert server.wait(job_id, timeout=120)["status"] == "succeeded", (name, server.log[-3000:])
    server.wait(gone, timeout=60)
    ids["gone"] = gone
    return ids


def png(response, tmp_path) -> np.ndarray:
    import OpenImageIO as oiio

    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    path = tmp_path / f"r{abs(hash(response.url))}.png"
    path.write_bytes(response.content)
    inp = oiio.ImageInput.open(str(path))
    assert inp is not None, oiio.geterror()
    spec = inp.spec()
    px = np.asarray(inp.read_image(0, 0, 0, spec.nchannels, "uint8")).reshape(spec.height, spec.width, spec.nchannels)
    inp.close()
    return px


def detail(r) -> str:
    return r.json()["detail"]


def test_job_schema_is_served(server):
    r = server.client.get("/v1/schema/job")
    assert r.status_code == 200
    assert r.json() == job_json_schema()   # the document `hairlook job schema` prints


def test_aovs_list_the_views_the_exr_has(server, jobs):
    a = server.client.get(f"/v1/jobs/{jobs['a']}/aovs").json()
    assert (a["width"], a["height"]) == (24, 24)
    names = [v["name"] for v in a["aovs"]]
    assert names == ["beauty", "denoised", "albedo", "specular_albedo", "normal", "depth", "roughness", "ids",
                     "model_ids", "alpha"]
    assert {"R", "G", "B", "A", "Z", "N.X", "denoised.R", "hair.primitive_id"} <= set(a["channels"])
    beauty = a["aovs"][0]
    assert beauty["exposure"] is True and beauty["url"] == f"/v1/jobs/{jobs['a']}/preview?aov=beauty"
    b = server.client.get(f"/v1/jobs/{jobs['b']}/aovs").json()
    assert [v["name"] for v in b["aovs"]] == ["beauty", "alpha"]


def test_preview_follows_the_exposure(server, jobs, tmp_path):
    url = f"/v1/jobs/{jobs['a']}/preview"
    base = png(server.client.get(url), tmp_path)
    assert base.shape == (24, 24, 3) and base.max() > 20
    # the default view at exposure 0 is the preview the worker wrote (render.png)
    assert np.array_equal(base, png(server.client.get(f"/v1/jobs/{jobs['a']}/outputs/render.png"), tmp_path))
    up = png(server.client.get(url, params={"exposure": 2}), tmp_path).astype(float)
    down = png(server.client.get(url, params={"exposure": -2.5}), tmp_path).astype(float)
    assert up.mean() > base.mean() + 5 > down.mean() + 10
    assert (up >= base - 1).all()   # monotone per pixel (up to rounding)


@pytest.mark.parametrize("aov", ["denoised", "albedo", "specular_albedo", "normal", "depth", "roughness", "ids",
                                 "model_ids", "alpha"])
def test_every_view_decodes_at_the_render_size(server, jobs, tmp_path, aov):
    img = png(server.client.get(f"/v1/jobs/{jobs['a']}/preview", params={"aov": aov}), tmp_path)
    assert img.shape == (24, 24, 3)
    assert img.max() > 0, aov
    if aov in ("normal", "depth", "ids"):
        assert len(np.unique(img.reshape(-1, 3), axis=0)) > 4, aov   # structure, not a flat image


def test_exposure_only_scales_colour_views(server, jobs):
    url = f"/v1/jobs/{jobs['a']}/preview"
    for aov, scaled in (("albedo", True), ("normal", False), ("depth", False)):
        same = server.client.get(url, params={"aov": aov}).content == \
            server.client.get(url, params={"aov": aov, "exposure": 3}).content
        assert same is not scaled, aov


def test_preview_4xx(server, jobs):
    a = jobs["a"]
    r = server.client.get(f"/v1/jobs/{a}/preview", params={"aov": "glossy"})
    assert r.status_code == 422 and "aov" in detail(r)
    for bad in ("nan", "inf", "21", "-100", "bright"):
        r = server.client.get(f"/v1/jobs/{a}/preview", params={"exposure": bad})
        assert r.status_code == 422 and "exposure" in detail(r), bad
    r = server.client.get(f"/v1/jobs/{jobs['b']}/preview", params={"aov": "albedo"})
    assert r.status_code == 404 and "'albedo'" in detail(r) and "beauty, alpha" in detail(r)
    r = server.client.get(f"/v1/jobs/{jobs['b']}/preview", params={"aov": "denoised"})
    assert r.status_code == 404 and "render.denoise" in detail(r)
    r = server.client.get("/v1/jobs/nosuchjob/preview")
    assert r.status_code == 404
    r = server.client.get(f"/v1/jobs/{jobs['gone']}/preview")
    assert r.status_code == 409 and "canceled" in detail(r)
    assert server.client.get(f"/v1/jobs/{jobs['gone']}/aovs").status_code == 409


def test_compare_a_job_with_itself_is_black(server, jobs, tmp_path):
    a = jobs["a"]
    r = server.client.get("/v1/compare.png", params={"a": a, "b": a})
    assert png(r, tmp_path).max() == 0
    assert float(r.headers["x-compare-rmse"]) == 0.0
    stats = server.client.get("/v1/compare", params={"a": a, "b": a}).json()
    assert stats["rmse"] == 0.0 and stats["max_abs"] == 0.0 and stats["psnr_db"] is None
    assert (stats["width"], stats["height"]) == (24, 24)


def test_compare_two_jobs(server, jobs, tmp_path):
    params = {"a": jobs["a"], "b": jobs["b"]}
    diff = png(server.client.get("/v1/compare.png", params=params), tmp_path)
    assert diff.shape == (24, 24, 3) and diff.max() > 10
    gained = png(server.client.get("/v1/compare.png", params={**params, "gain": 8}), tmp_path)
    assert gained.astype(float).mean() > diff.astype(float).mean()
    heat = png(server.client.get("/v1/compare.png", params={**params, "mode": "heat"}), tmp_path)
    assert heat.shape == (24, 24, 3) and heat.max() > 10
    stats = server.client.get("/v1/compare", params=params).json()
    assert stats["rmse"] > 0 and stats["max_abs"] >= stats["mean_abs"] > 0
    assert 0 < stats["differing_pixels"] <= 1 and stats["psnr_db"] > 0
    # the background matches: only the hair differs
    assert stats["differing_pixels"] < 0.9


def test_compare_4xx(server, jobs):
    a, b, c, gone = jobs["a"], jobs["b"], jobs["c"], jobs["gone"]
    for path in ("/v1/compare.png", "/v1/compare"):
        r = server.client.get(path, params={"a": a, "b": c})
        assert r.status_code == 422, r.text
        assert "24x24" in detail(r) and "32x32" in detail(r) and "same size" in detail(r)
        r = server.client.get(path, params={"a": a, "b": gone})
        assert r.status_code == 409 and f"job B {gone} is canceled" in detail(r)
        r = server.client.get(path, params={"a": "nosuchjob", "b": a})
        assert r.status_code == 404
        r = server.client.get(path, params={"a": a, "b": b, "aov": "albedo"})
        assert r.status_code == 404 and f"job B {b}" in detail(r)
        r = server.client.get(path, params={"a": a})
        assert r.status_code == 422 and "query.b" in detail(r)
    r = server.client.get("/v1/compare.png", params={"a": a, "b": b, "mode": "flip"})
    assert r.status_code == 422 and "mode" in detail(r)
    r = server.client.get("/v1/compare.png", params={"a": a, "b": b, "gain": 0})
    assert r.status_code == 422 and "gain" in detail(r)


def test_pages_are_served_from_the_package(server, jobs):
    r = server.client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert 'id="job-schema"' in html and 'data-auth-required="false"' in html
    # nothing from elsewhere: every script, stylesheet and image is the service's own
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs and all(u.startswith("/") for u in refs), refs
    for u in refs:
        if u.startswith("/static/"):
            s = server.client.get(u)
            assert s.status_code == 200, u
    assert server.client.get("/static/artist.js").headers["content-type"].startswith("text/javascript")
    assert server.client.get("/static/artist.css").headers["content-type"].startswith("text/css")
    assert server.client.get("/static/nothing.js").status_code == 404
    assert server.client.get("/static/..%2Fpages.py").status_code == 404
    page = server.client.get(f"/jobs/{jobs['a']}")
    assert page.status_code == 200 and f'data-job-id="{jobs["a"]}"' in page.text
    missing = server.client.get("/jobs/nosuchjob")
    assert missing.status_code == 404 and "nosuchjob" in missing.text


def test_openapi_lists_the_endpoints_but_not_the_pages(server):
    paths = server.client.get("/openapi.json").json()["paths"]
    for p in ("/v1/schema/job", "/v1/jobs/{job_id}/aovs", "/v1/jobs/{job_id}/preview", "/v1/compare.png",
              "/v1/compare"):
        assert p in paths, p
    assert "image/png" in paths["/v1/jobs/{job_id}/preview"]["get"]["responses"]["200"]["content"]
    assert {"404", "409", "422"} <= set(paths["/v1/compare.png"]["get"]["responses"])
    assert not {"/", "/jobs/{job_id}", "/static/{name}"} & set(paths)
