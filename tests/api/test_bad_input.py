"""Hostile requests against a real `hairlook serve`, the cases test_jobs_api.py and test_assets_api.py do not
cover: bodies over the limits sent without a Content-Length (chunked), malformed batch bodies, unknown job
fields whose names look like pydantic's union tags, file: sources that leave the asset roots (a relative
traversal, an absolute path, symbolic links out of a root) and malformed multipart uploads. Each is a 4xx whose
reason names what is wrong, or, for file: sources, a job that fails as bad input without its file being read."""

from __future__ import annotations

import shutil
import socket

import pytest

from hairlook.assets.grooms import builtin_groom
from hairlook.assets.hairfile import write_groom

JOB_LIMIT = 20_000
UPLOAD_LIMIT = 50_000


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    """An asset root with ways out: escape.hair (a link to a groom outside it), out/ and etc/ (links to folders)."""
    base = tmp_path_factory.mktemp("roots")
    root, outside = base / "root", base / "outside"
    root.mkdir()
    outside.mkdir()
    write_groom(outside / "real.hair", builtin_groom("straight", strands=10, segments=2, seed=1))
    (root / "escape.hair").symlink_to(outside / "real.hair")
    (root / "etc").symlink_to("/etc")
    (root / "out").symlink_to(outside)
    return root, outside


@pytest.fixture(scope="module")
def svc(tmp_path_factory, kit, roots):
    s = kit.Server(tmp_path_factory.mktemp("bad") / "svc", workers=1, HAIRLOOK_LEASE_S="3",
                   HAIRLOOK_MAX_JOB_BYTES=str(JOB_LIMIT), HAIRLOOK_MAX_UPLOAD_BYTES=str(UPLOAD_LIMIT),
                   HAIRLOOK_ASSET_ROOTS=str(roots[0]))
    s.start()
    yield s
    assert s.stop() == 0, s.log[-3000:]


def _chunks(data: bytes, size: int = 4096):
    for i in range(0, len(data), size):
        yield data[i:i + size]


def _detail(r) -> str:
    return r.json()["detail"]


# ------------------------------------------------------------------------------------------------ sizes
def test_bodies_over_the_limit_without_a_content_length_are_413(svc, kit):
    c = svc.client
    big = ('{"padding": "' + "x" * (JOB_LIMIT * 2) + '"}').encode()
    r = c.post("/v1/jobs", content=_chunks(big), headers={"content-type": "application/json"})
    assert "content-length" not in {k.lower() for k in r.request.headers}
    assert r.status_code == 413 and str(JOB_LIMIT) in _detail(r) and "job document" in _detail(r), r.text
    r = c.post("/v1/batches", content=_chunks(big), headers={"content-type": "application/json"})
    assert r.status_code == 413 and str(JOB_LIMIT) in _detail(r), r.text
    boundary = "b0undary"
    upload = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"big.hair\"\r\n\r\n"
              .encode() + b"\0" * (UPLOAD_LIMIT * 2) + f"\r\n--{boundary}--\r\n".encode())
    r = c.post("/v1/assets", content=_chunks(upload),
               headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    assert r.status_code == 413 and str(UPLOAD_LIMIT) in _detail(r), r.text
    assert not [p for p in (svc.data_dir / "assets").iterdir() if p.is_file()]


def test_a_declared_content_length_over_the_limit_is_413_before_the_body_is_read(svc):
    """The client says the upload is huge and sends a few bytes: the answer comes without waiting for the rest."""
    with socket.create_connection(("127.0.0.1", svc.port), timeout=10) as sock:
        sock.sendall(f"POST /v1/assets HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n"
                     f"Content-Type: multipart/form-data; boundary=x\r\nContent-Length: {UPLOAD_LIMIT * 100}\r\n"
                     f"\r\n--x\r\n".encode())
        reply = b""
        while b"\r\n\r\n" not in reply or not reply.rstrip().endswith(b"}"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 413"), reply[:500]
    assert b"max_upload_bytes" in body, body


# ------------------------------------------------------------------------------------------------ JSON
def test_malformed_batch_bodies_are_4xx_with_the_reason(svc, kit):
    c = svc.client
    json_headers = {"content-type": "application/json"}
    r = c.post("/v1/batches", content=b'{"job": {', headers=json_headers)
    assert r.status_code == 400 and _detail(r).startswith("malformed JSON"), r.text
    r = c.post("/v1/batches", content=b'{"job": {}, "wedge": [{"path": "render.spp", "values": [Infinity]}]}',
               headers=json_headers)
    assert r.status_code == 400 and "finite" in _detail(r), r.text
    r = c.post("/v1/batches", content=b"", headers=json_headers)
    assert r.status_code == 400 and "empty" in _detail(r), r.text
    r = c.post("/v1/batches", json={"job": kit.tiny_job()}, headers={"content-type": "text/plain"})
    assert r.status_code == 415, r.text


def test_deeply_nested_json_is_4xx_not_a_crash(svc):
    deep = b"[" * 100_000 + b"]" * 100_000   # over the job limit: refused by size
    r = svc.client.post("/v1/jobs", content=deep[:JOB_LIMIT - 2] + b"]]", headers={"content-type": "application/json"})
    assert 400 <= r.status_code < 500, r.text
    assert "nested" in _detail(r) or "malformed JSON" in _detail(r), r.text


@pytest.mark.parametrize("name", ["my-field", "tuple[float]", "(x)", "int"])
def test_unknown_fields_named_like_union_tags_are_422_naming_them(svc, kit, name):
    job = kit.tiny_job()
    job[name] = 1
    r = svc.client.post("/v1/jobs", json=job)
    assert r.status_code == 422, r.text
    assert any(name in e for e in r.json()["errors"]), r.text
    job = kit.tiny_job()
    job["render"][name] = 1
    r = svc.client.post("/v1/jobs", json=job)
    assert r.status_code == 422 and any(f"render.{name}" in e for e in r.json()["errors"]), r.text


# ------------------------------------------------------------------------------------------------ file: sources
def _job_with_source(kit, source: str) -> dict:
    job = kit.tiny_job()
    job["scene"]["grooms"][0]["source"] = source
    return job


def test_sources_naming_system_files_are_422_at_submit_naming_the_field(svc, kit, roots):
    root, _ = roots
    for source in ("file:" + "../" * 16 + "etc/passwd", "file:/etc/passwd", f"file:{root}/etc/passwd"):
        r = svc.client.post("/v1/jobs", json=_job_with_source(kit, source))
        assert r.status_code == 422, (source, r.text)
        assert any(e.startswith("scene.grooms.0.source:") for e in r.json()["errors"]), r.text


def _escapes(roots) -> list[str]:
    """.hair sources (so they pass the schema) that lie outside the asset root."""
    root, outside = roots
    real = outside / "real.hair"
    return ["file:" + "../" * 16 + str(real).lstrip("/"),   # relative to the service's job folder
            f"file:{real}",                                  # absolute
            f"file:{root}/escape.hair",                      # a link in the root to a file outside it
            f"file:{root}/out/real.hair",                    # a path through a linked folder
            f"file:{root}/../outside/real.hair"]             # '..' out of the root


def test_file_sources_outside_the_asset_roots_are_refused_at_submit(svc, kit, roots):
    for source in _escapes(roots):
        r = svc.client.post("/v1/jobs", json=_job_with_source(kit, source))
        if r.status_code == 201:
            svc.client.post(f"/v1/jobs/{r.json()['id']}/cancel")
        assert r.status_code == 422, (source, r.status_code, r.text)
        (line,) = r.json()["errors"]
        assert line.startswith("scene.grooms.0.source = ") and "allowed" in line, (source, line)
    base = {"job": _job_with_source(kit, _escapes(roots)[1])}
    for batch in ({**base, "wedge": [{"path": "render.spp", "values": [1, 2]}]},
                  {**base, "turntable": {"frames": 2}},
                  {"job": kit.tiny_job(), "wedge": [{"path": "scene.grooms.0.source", "values": _escapes(roots)}]}):
        r = svc.client.post("/v1/batches", json=batch)
        assert r.status_code == 422 and "allowed" in r.text and "scene.grooms.0.source" in r.text, r.text


def test_a_file_swapped_for_a_link_out_of_the_root_after_submit_fails_as_bad_input(svc, kit, roots):
    """The submit check is not the only one: the worker resolves the file again when it loads it."""
    root, outside = roots
    inside = root / "swapped.hair"
    shutil.copy(outside / "real.hair", inside)
    busy = svc.submit(kit.tiny_job(width=32, height=32, spp=100000))          # holds the one worker
    svc.wait(busy["id"], until=lambda j: j["status"] == "running")
    job = svc.submit(_job_with_source(kit, f"file:{inside}"))                 # inside the root: accepted
    inside.unlink()
    inside.symlink_to(outside / "real.hair")
    assert svc.client.post(f"/v1/jobs/{busy['id']}/cancel").status_code == 200
    done = svc.wait(job["id"])
    assert done["status"] == "failed" and done["error_kind"] == "bad_input", done
    assert "symbolic link" in done["error"] and "allowed" in done["error"], done["error"]
    assert done["attempts"] == 1 and done["outputs"] == {}


# ------------------------------------------------------------------------------------------------ multipart
def _raw_upload(svc, body: bytes, ctype: str = "multipart/form-data; boundary=XyZ"):
    return svc.client.post("/v1/assets", content=body, headers={"content-type": ctype})


def test_malformed_multipart_uploads_are_400_naming_the_part(svc):
    part = b'--XyZ\r\nContent-Disposition: form-data; name="file"; filename="a.hair"\r\n\r\nHAIR\r\n'
    cases = {
        "no boundary": (b"--XyZ--\r\n", "multipart/form-data", "boundary"),
        "not multipart at all": (b"just some bytes", None, "multipart"),
        "other boundary": (part.replace(b"XyZ", b"Other") + b"--Other--\r\n", None, "multipart"),
        "no filename": (b'--XyZ\r\nContent-Disposition: form-data; name="file"\r\n\r\nHAIR\r\n--XyZ--\r\n', None,
                        "'file'"),
        "two files": (part + part + b"--XyZ--\r\n", None, "'file'"),
        "garbage part headers": (b"--XyZ\r\n\x00\x01\x02 not a header\r\n\r\nHAIR\r\n--XyZ--\r\n", None,
                                 "multipart"),
    }
    for label, (body, ctype, named) in cases.items():
        r = _raw_upload(svc, body, ctype) if ctype else _raw_upload(svc, body)
        assert r.status_code == 400, (label, r.status_code, r.text)
        assert named in _detail(r), (label, r.text)
    assert not [p for p in (svc.data_dir / "assets").iterdir() if p.is_file()]


def test_a_truncated_multipart_upload_keeps_nothing(svc):
    body = (b'--XyZ\r\nContent-Disposition: form-data; name="file"; filename="cut.hair"\r\n\r\n'
            + b"HAIR" + b"\0" * 200)   # no closing boundary
    r = _raw_upload(svc, body)
    assert 400 <= r.status_code < 500, r.text
    assert "cut.hair" in _detail(r) or "multipart" in _detail(r) or "'file'" in _detail(r), r.text
    assert not [p for p in (svc.data_dir / "assets").iterdir() if p.is_file()]
