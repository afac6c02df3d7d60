"""Nothing rendered twice, on the real service (embedded pool, lavapipe): a resubmitted job is answered from the
first one's result (no render: its record and metrics say so), a changed material value or render.reuse false
render, a 4-cell wedge resubmitted with one cell changed renders that one cell."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest

from servicekit import Server, tiny_job


@pytest.fixture(scope="module")
def svc(server):
    """The session's shared service (tests/api/conftest.py); the jobs here are their own (seeds 101...)."""
    return server


def job(seed: int, melanin: float = 0.4, **render) -> dict:
    doc = tiny_job(**{"width": 16, "height": 16, "spp": 1, "seed": seed, "reuse": True, **render})
    doc["scene"]["grooms"][0]["material"]["melanin"] = melanin
    return doc


def done(svc: Server, doc: dict) -> dict:
    j = svc.wait(svc.submit(doc)["id"])
    assert j["status"] == "succeeded", (j, svc.log[-3000:])
    return j


def rendered(j: dict) -> bool:
    return j["reused_from"] is None and "reused_from" not in j["timings"]


def test_a_resubmitted_job_is_answered_from_the_first_result(svc):
    first = done(svc, job(101))
    assert rendered(first) and len(first["timings"]["reuse_key"]) == 64
    again = done(svc, job(101))
    assert again["reused_from"] == first["id"] and again["timings"]["reused_from"] == first["id"]
    assert again["reuse_key"] == first["reuse_key"] == first["timings"]["reuse_key"]
    # the original's metrics, marked as reused; nothing rendered (no render seconds of its own)
    m1 = svc.client.get(f"/v1/jobs/{first['id']}/outputs/metrics.json").json()
    m2 = svc.client.get(f"/v1/jobs/{again['id']}/outputs/metrics.json").json()
    assert m2.pop("reused") == {"from": first["id"]} and "reused" not in m1 and m2 == m1
    assert {k: v for k, v in again["timings"].items() if k not in ("reused_from",)} == first["timings"]
    assert again["device"] == first["device"]
    exr1 = svc.client.get(f"/v1/jobs/{first['id']}/outputs/render.exr").content
    assert svc.client.get(f"/v1/jobs/{again['id']}/outputs/render.exr").content == exr1
    assert set(again["outputs"]) == set(first["outputs"])
    # hard links, not copies; and the original's folder going away leaves the copy whole
    out1 = svc.data_dir / "outputs" / first["id"] / "1"
    out2 = svc.data_dir / "outputs" / again["id"] / "1"
    assert (out1 / "render.exr").stat().st_ino == (out2 / "render.exr").stat().st_ino
    assert (out1 / "metrics.json").stat().st_ino != (out2 / "metrics.json").stat().st_ino
    shutil.rmtree(out1)
    assert svc.client.get(f"/v1/jobs/{again['id']}/outputs/render.exr").content == exr1
    # with the original's result gone, the next one renders again (a reused job is never a source)
    third = done(svc, job(101))
    assert rendered(third) and third["reuse_key"] == first["reuse_key"]
    assert done(svc, job(101))["reused_from"] == third["id"]


def test_a_changed_material_value_or_reuse_false_renders(svc):
    first = done(svc, job(202))
    other = done(svc, job(202, melanin=0.45))
    assert rendered(other) and other["reuse_key"] != first["reuse_key"]
    forced = done(svc, job(202, reuse=False))
    assert rendered(forced) and forced["reuse_key"] is None and "reuse_key" not in forced["timings"]
    m = svc.client.get(f"/v1/jobs/{forced['id']}/outputs/metrics.json").json()
    assert "reused" not in m


def _batch(svc: Server, values: list[float]) -> list[dict]:
    r = svc.client.post("/v1/batches", json={"job": job(303), "wedge": [{"path": "material.melanin",
                                                                        "values": values}]})
    assert r.status_code == 201, r.text
    ids = r.json()["job_ids"]
    deadline = time.monotonic() + 120
    while True:
        jobs = [svc.client.get(f"/v1/jobs/{i}").json() for i in ids]
        if all(j["status"] in ("succeeded", "failed", "canceled") for j in jobs):
            break
        assert time.monotonic() < deadline, jobs
        time.sleep(0.1)
    assert all(j["status"] == "succeeded" for j in jobs), jobs
    return jobs


def test_a_wedge_resubmitted_with_one_cell_changed_renders_one_job(svc):
    first = _batch(svc, [0.2, 0.3, 0.5, 0.6])
    assert all(rendered(j) for j in first)
    second = _batch(svc, [0.2, 0.3, 0.5, 0.65])
    assert [j["reused_from"] for j in second[:3]] == [j["id"] for j in first[:3]]
    assert rendered(second[3])
    assert sum(rendered(j) for j in second) == 1
    sheet = svc.client.get(f"/v1/batches/{second[0]['batch_id']}").json()
    assert sheet["counts"]["succeeded"] == 4


def test_the_outputs_folder_of_a_reused_job_holds_no_partial_result(svc):
    first = done(svc, job(404))
    again = done(svc, job(404))
    assert again["reused_from"] == first["id"]
    folder = svc.data_dir / "outputs" / again["id"]
    assert [p.name for p in folder.iterdir()] == ["1"]
    names = sorted(p.relative_to(folder / "1").as_posix() for p in (folder / "1").rglob("*"))
    assert names == sorted(p.relative_to(Path(svc.data_dir / "outputs" / first["id"] / "1")).as_posix()
                           for p in (svc.data_dir / "outputs" / first["id"] / "1").rglob("*"))
    assert not list((svc.data_dir / "tmp").iterdir())
