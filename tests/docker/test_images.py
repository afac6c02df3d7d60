"""The images built and the compose stack run in containers (slow: `make test-all`; the first build of the images
takes minutes, a cached one about half a minute).

A container engine is needed: podman (Debian 12: `apt-get install podman runc`) or docker (HAIRLOOK_ENGINE),
through scripts/engine.sh, which adds what podman needs on these machines. Without a registry the images build
on the local Debian base (scripts/base_image.sh: also `debootstrap debuerreotype`) and compose.yaml's Redis and
PostgreSQL are the stand-ins of docker/compose.local.yaml; the engine missing fails the module with that hint.

* the build (scripts/images.sh, as `make images`): each image's size and build time; no compiler in a runtime
  image; the users and HEALTHCHECKs in the image configuration; the build context as the engine receives it
  (.dockerignore: no build/, .venv, out/); a code-only edit rebuilds only the last layers;
* the stack: compose.yaml + compose.local.yaml, interpolated, each service started with the engine as compose
  would (its image, command, environment, named volumes, published port, init, restart policy, health check),
  on a network of the test's own (service names resolve there; the API is published on 127.0.0.1 only), in the
  order of its depends_on conditions. Every health check reports healthy, no process runs as root, a job
  submitted over HTTP renders in the worker container and its outputs download; the worker's first job pays no
  shader compile because the image ships a warm Mesa cache (compared with the same image on an empty cache);
* faults: the worker container killed mid-render (its job is queued again and succeeds once on the restarted
  container, by hand after `kill`, by the restart policy after a crash) and stopped mid-render (the render
  finishes first: Celery's warm shutdown within stop_grace_period); the API container replaced while jobs
  are queued (none lost; the data volume keeps the earlier outputs); PostgreSQL stopped for 10 s (the API
  answers 503 with a reason, never 500, and recovers);
* the NVIDIA image without a GPU: `devices --json` and `worker` refuse cleanly (status 4, one line, no trace).

podman 4.3 runs HEALTHCHECKs from systemd timers; without systemd (these machines) `healthcheck run` runs them on
demand, which is what this module does and what `inspect` then reports. Figures (sizes, times) are written to
out/docker-images/report.json and docker/README.md quotes them.
"""

from __future__ import annotations

import copy
import hashlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path

import httpx
import pytest
import yaml

from servicekit import FINAL, tiny_job
from support import REPO_ROOT, free_port

pytestmark = pytest.mark.slow

DOCKER = REPO_ROOT / "docker"
ENGINE = REPO_ROOT / "scripts" / "engine.sh"
IMAGES_SH = REPO_ROOT / "scripts" / "images.sh"
REPORT = REPO_ROOT / "out" / "docker-images" / "report.json"
NAMES = ("api", "worker", "worker-nvidia", "redis", "postgres")
EXIT_NO_DEVICE = 4
LEASE_S = "5"       # the stack's lease (compose's default 60 s) so that a killed render is requeued in seconds
INSTALL_HINT = ("no container engine: install podman (Debian 12: apt-get install podman runc; the local base "
                "also needs debootstrap debuerreotype) or set HAIRLOOK_ENGINE=docker")


def _load_test_docker():
    """test_docker.py's compose helpers (interpolate, read_env_file), loaded from its file."""
    path = Path(__file__).with_name("test_docker.py")
    spec = importlib.util.spec_from_file_location("hairlook_tests_docker_helpers", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module          # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


td = _load_test_docker()
report: dict = {}


def _save_report() -> None:
    REPORT.parent.mkdir(parents=True, exist_ok=True)
    REPORT.write_text(json.dumps(report, indent=1, sort_keys=True))


def engine(*args: str, check: bool = True, timeout: float = 180, input: str | None = None) \
        -> subprocess.CompletedProcess:
    proc = subprocess.run([str(ENGINE), *args], capture_output=True, text=True, timeout=timeout, input=input)
    if check and proc.returncode != 0:
        raise AssertionError(f"engine {' '.join(args)} -> {proc.returncode}\n{proc.stdout[-3000:]}"
                             f"\n{_quiet(proc.stderr)[-3000:]}")
    return proc


def _quiet(stderr: str) -> str:
    """stderr without podman's complaint that it cannot reach systemd for health-check timers (no systemd)."""
    return "\n".join(line for line in stderr.splitlines() if "systemd" not in line)


def version() -> str:
    return re.search(r'^version\s*=\s*"([^"]+)"', (REPO_ROOT / "pyproject.toml").read_text(), re.M).group(1)


def tag(name: str) -> str:
    return f"hairlook-{name}:{version()}"


def inspect_image(ref: str) -> dict:
    return json.loads(engine("image", "inspect", ref).stdout)[0]


def layers_with_sizes(ref: str) -> list[tuple[str, int, str]]:
    """(layer digest, bytes, instruction) of an image, oldest first."""
    info = inspect_image(ref)
    history = info.get("History") or []
    sizes = [e["size"] for e in reversed(json.loads(engine("history", "--format", "json", ref).stdout))]
    assert len(sizes) == len(history), (len(sizes), len(history))
    entries = [(sizes[i], h.get("created_by", "")) for i, h in enumerate(history) if not h.get("empty_layer")]
    digests = info["RootFS"]["Layers"]
    assert len(entries) == len(digests), (len(entries), len(digests))
    return [(d, s, c) for d, (s, c) in zip(digests, entries, strict=True)]


# ------------------------------------------------------------------------------------------------ the build
@pytest.fixture(scope="module")
def built() -> dict[str, dict]:
    if not (os.environ.get("HAIRLOOK_ENGINE") or shutil.which("podman") or shutil.which("docker")):
        pytest.fail(INSTALL_HINT)
    out = REPORT.parent / "build.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    proc = subprocess.run([str(IMAGES_SH), *NAMES], capture_output=True, text=True, timeout=3600,
                          env={**os.environ, "HAIRLOOK_IMAGES_REPORT": str(out)})
    assert proc.returncode == 0, f"scripts/images.sh failed:\n{proc.stdout}\n{proc.stderr[-5000:]}"
    rows = {r["image"].split(":")[0].removeprefix("hairlook-"): r for r in json.loads(out.read_text())}
    report["build"] = {"wall_s": round(time.monotonic() - t0, 1), "images": rows, "lines": proc.stdout}
    _save_report()
    return rows


def test_images_build_non_root_with_health_checks_and_no_compilers(built):
    users = {"api": "10001:10001", "worker": "10001:10001", "worker-nvidia": "10001:10001",
             "redis": "999:999", "postgres": "999:999"}
    compilers = ("for c in gcc cc c++ g++ cpp clang cmake make ninja ld as glslangValidator; do "
                 "command -v $c || true; done; dpkg-query -W -f '${Package}\\n' | grep -E "
                 "'^((gcc|g\\+\\+|cpp|clang)(-[0-9]+)?|binutils.*|cmake|make|ninja-build|libc6-dev|"
                 "libstdc\\+\\+-[0-9]+-dev|glslang-tools)$' || true")
    for name in NAMES:
        info = inspect_image(tag(name))
        cfg = info["Config"]
        assert cfg.get("User") == users[name], f"{name}: runs as {cfg.get('User')!r}"
        hc = cfg.get("Healthcheck") or info.get("Healthcheck") or {}       # docker: in Config; podman: beside it
        assert hc.get("Test"), f"{name}: the image has no HEALTHCHECK (built in the OCI format?)"
        proc = engine("run", "--rm", "--entrypoint", "bash", tag(name), "-c", compilers)
        assert proc.stdout.strip() == "", f"{name}: build tools in the runtime image:\n{proc.stdout}"
        assert built[name]["size_bytes"] > 0
    sizes = {n: round(built[n]["size_bytes"] / 1e6) for n in NAMES}
    report["sizes_mb"] = sizes
    _save_report()
    # the renderer image carries Mesa and OpenImageIO's dependencies; none is a rebuild of another's layers
    assert sizes["api"] < sizes["worker"] < 2500, sizes


def test_the_build_context_leaves_build_trees_venvs_and_outputs_out(tmp_path):
    """The context as the engine receives it after .dockerignore: COPY . of a probe image, measured inside."""
    base = subprocess.run([str(REPO_ROOT / "scripts" / "base_image.sh"), "--print"], capture_output=True,
                          text=True, check=True).stdout.strip()
    probe = tmp_path / "Dockerfile.context"
    probe.write_text(f"FROM {base}\nCOPY . /ctx\n")
    ref = f"localhost/hairlook-context-probe:{uuid.uuid4().hex[:8]}"
    t0 = time.monotonic()
    engine("build", "-f", str(probe), "-t", ref, str(REPO_ROOT), timeout=600)
    try:
        proc = engine("run", "--rm", "--entrypoint", "bash", ref, "-c",
                      "du -sb /ctx | cut -f1; find /ctx -type f | wc -l; ls -A /ctx; "
                      "for p in build .venv out .git tests/artifacts docker/.env; do [ -e /ctx/$p ] && echo HAS $p; done; "
                      "du -sb /ctx/* /ctx/.[!.]* 2>/dev/null | sort -n | tail -4")
    finally:
        engine("rmi", "-f", ref, check=False)
    lines = proc.stdout.splitlines()
    ctx_bytes, files = int(lines[0]), int(lines[1])
    assert not [x for x in lines if x.startswith("HAS ")], proc.stdout
    tree = subprocess.run(["du", "-sb", "--exclude=./.git", "."], cwd=REPO_ROOT, capture_output=True, text=True)
    report["context"] = {"bytes": ctx_bytes, "files": files, "probe_build_s": round(time.monotonic() - t0, 1),
                         "tree_bytes_without_git": int(tree.stdout.split()[0]), "largest": lines[-4:]}
    _save_report()
    assert ctx_bytes < 200e6, report["context"]


def test_a_code_only_edit_rebuilds_only_the_last_layers(built, tmp_path):
    """A copy of what the images COPY, one comment added to a Python file: the api and worker images built from it
    share every layer with the built ones up to the package's; the rebuild is timed."""
    ctx = tmp_path / "ctx"
    ctx.mkdir()
    shutil.copy2(REPO_ROOT / "pyproject.toml", ctx)
    shutil.copy2(REPO_ROOT / ".dockerignore", ctx)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", ".env")
    for d in ("service", "renderer_cpp", "shaders", "docker"):
        shutil.copytree(REPO_ROOT / d, ctx / d, ignore=ignore, symlinks=True)
    init = ctx / "service" / "hairlook" / "__init__.py"
    init.write_text(init.read_text() + "\n# a code-only edit (tests/docker/test_images.py)\n")
    t0 = time.monotonic()
    proc = subprocess.run([str(IMAGES_SH), "api", "worker"], capture_output=True, text=True, timeout=1800,
                          env={**os.environ, "HAIRLOOK_IMAGES_CONTEXT": str(ctx), "HAIRLOOK_IMAGES_TAG": "edit-probe",
                               "HAIRLOOK_IMAGES_REPORT": str(tmp_path / "edit.json")})
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr[-4000:]
    rows = {r["image"]: r for r in json.loads((tmp_path / "edit.json").read_text())}
    result = {"wall_s": round(wall, 1)}
    try:
        for name in ("api", "worker"):
            before, after = layers_with_sizes(tag(name)), layers_with_sizes(f"hairlook-{name}:edit-probe")
            old = {d for d, _, _ in before}
            changed = [(s, c) for d, s, c in after if d not in old]
            shared = sum(s for d, s, _ in after if d in old)
            result[name] = {"build_s": rows[f"hairlook-{name}:edit-probe"]["build_s"],
                            "layers": len(after), "changed_layers": len(changed),
                            "changed_bytes": sum(s for s, _ in changed), "shared_bytes": shared,
                            "changed": [c[:80] for _, c in changed]}
            # only the package (its wheel, its install) and what follows it change
            assert 1 <= len(changed) <= 4, result[name]
            assert sum(s for s, _ in changed) < 10e6, result[name]
            assert all("--from=python" not in c and "apt-get" not in c for _, c in changed), result[name]
    finally:
        for name in ("api", "worker"):
            engine("rmi", f"hairlook-{name}:edit-probe", check=False)
        report["code_edit"] = result
        _save_report()


# ------------------------------------------------------------------------------------------------ the stack
def _merge(base, over):
    """Compose's merge of an override file: mappings merged key by key, anything else replaced."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = _merge(base[k], v) if k in base else copy.deepcopy(v)
        return out
    return copy.deepcopy(over)


class Stack:
    """compose.yaml + compose.local.yaml started with the engine, one container per service."""

    def __init__(self, root: Path):
        self.project = f"hlt{uuid.uuid4().hex[:8]}"
        self.port = free_port()
        self.api_token, self.worker_token = uuid.uuid4().hex, uuid.uuid4().hex
        self.base = subprocess.run([str(REPO_ROOT / "scripts" / "base_image.sh"), "--print"], capture_output=True,
                                   text=True, check=True).stdout.strip()
        env = {**td.read_env_file(DOCKER / ".env.example"), "HAIRLOOK_API_TOKEN": self.api_token,
               "HAIRLOOK_WORKER_TOKEN": self.worker_token, "POSTGRES_PASSWORD": uuid.uuid4().hex,
               "HAIRLOOK_BIND": "127.0.0.1", "HAIRLOOK_PORT": str(self.port), "HAIRLOOK_BASE_IMAGE": self.base}
        merged = _merge(yaml.safe_load((DOCKER / "compose.yaml").read_text()),
                        yaml.safe_load((DOCKER / "compose.local.yaml").read_text()))
        self.services = td.interpolate(merged, env)["services"]
        self.root = root
        self.started: list[str] = []
        self.client = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=30.0,
                                   headers={"Authorization": f"Bearer {self.api_token}"})
        # the test's own: a short lease so that a killed render goes back to the queue in seconds
        self.extra_env = {"api": {"HAIRLOOK_LEASE_S": LEASE_S}, "worker": {"HAIRLOOK_LEASE_S": LEASE_S}}

    def name(self, svc: str) -> str:
        return f"{self.project}-{svc}"

    def volume(self, vol: str) -> str:
        return f"{self.project}_{vol}"

    def run_args(self, svc: str) -> list[str]:
        s = self.services[svc]
        args = ["run", "-d", "--name", self.name(svc), "--network", self.project, "--network-alias", svc]
        if s.get("init"):
            args.append("--init")
        if s.get("restart"):
            args += ["--restart", s["restart"]]
        if s.get("stop_grace_period"):
            args += ["--stop-timeout", str(int(s["stop_grace_period"].rstrip("s")))]
        for k, v in {**(s.get("environment") or {}), **self.extra_env.get(svc, {})}.items():
            args += ["-e", f"{k}={v}"]
        for v in s.get("volumes") or []:
            src, _, dst = v.partition(":")
            args += ["-v", f"{self.volume(src)}:{dst}"]
        for p in s.get("ports") or []:
            args += ["-p", p]
        hc = s.get("healthcheck")
        if hc:
            test = hc["test"]
            args += ["--health-cmd", json.dumps(test[1:]) if test[0] == "CMD" else test[1]]
            for key, flag in (("interval", "--health-interval"), ("timeout", "--health-timeout"),
                              ("retries", "--health-retries"), ("start_period", "--health-start-period")):
                if key in hc:
                    args += [flag, str(hc[key])]
        args.append(s["image"])
        args += list(s.get("command") or [])
        return args

    def order(self) -> list[str]:
        default = [n for n, s in self.services.items() if not s.get("profiles")]
        done: list[str] = []
        while len(done) < len(default):
            for n in default:
                deps = (self.services[n].get("depends_on") or {})
                if n not in done and all(d in done for d in deps):
                    done.append(n)
        return done

    def up(self, svc: str) -> None:
        for dep, cond in (self.services[svc].get("depends_on") or {}).items():
            if cond.get("condition") == "service_healthy":
                self.wait_healthy(dep)
        engine(*self.run_args(svc))
        if svc not in self.started:
            self.started.append(svc)

    def start(self) -> Stack:
        engine("network", "create", self.project)
        for svc in self.order():
            self.up(svc)
        for svc in self.order():
            self.wait_healthy(svc)
        return self

    def health(self, svc: str) -> tuple[bool, str]:
        proc = engine("healthcheck", "run", self.name(svc), check=False, timeout=120)
        return proc.returncode == 0, (proc.stdout + _quiet(proc.stderr)).strip()

    def wait_healthy(self, svc: str, timeout: float = 180.0) -> float:
        t0 = time.monotonic()
        while True:
            ok, why = self.health(svc)
            if ok:
                return time.monotonic() - t0
            if time.monotonic() - t0 > timeout:
                raise AssertionError(f"{svc} not healthy after {timeout} s ({why}):\n{self.logs(svc)[-4000:]}")
            time.sleep(1.0)

    def status(self, svc: str) -> dict:
        return json.loads(engine("inspect", self.name(svc)).stdout)[0]["State"]

    def logs(self, svc: str) -> str:
        proc = engine("logs", self.name(svc), check=False)
        return proc.stdout + proc.stderr

    def hostname(self, svc: str) -> str:
        return json.loads(engine("inspect", self.name(svc)).stdout)[0]["Config"]["Hostname"]

    def processes(self, svc: str) -> list[tuple[str, str, str]]:
        """(user, pid, command) of every process of a container."""
        out = engine("top", self.name(svc), "user", "pid", "args").stdout.splitlines()[1:]
        return [tuple(line.split(None, 2)) for line in out if line.strip()]

    def volume_path(self, vol: str) -> Path:
        return Path(engine("volume", "inspect", "--format", "{{.Mountpoint}}", self.volume(vol)).stdout.strip())

    def submit(self, job: dict, **params) -> dict:
        r = self.client.post("/v1/jobs", json=job, params=params)
        assert r.status_code == 201, r.text
        return r.json()

    def job(self, job_id: str) -> dict:
        return self.client.get(f"/v1/jobs/{job_id}").json()

    def wait(self, job_id: str, until=lambda j: j["status"] in FINAL, timeout: float = 180.0) -> dict:
        deadline = time.monotonic() + timeout
        while True:
            try:
                j = self.job(job_id)
            except httpx.TransportError:
                j = {"status": "unreachable"}
            if until(j):
                return j
            if time.monotonic() > deadline:
                raise AssertionError(f"job {job_id} still {j.get('status')} after {timeout} s: {j}\n"
                                     f"{self.logs('worker')[-3000:]}\n{self.logs('api')[-2000:]}")
            time.sleep(0.2)

    def down(self) -> None:
        self.client.close()
        for svc in reversed(self.started):
            engine("rm", "-f", "-v", "-t", "5", self.name(svc), check=False)
        for vol in ("data", "postgres", "redis"):
            engine("volume", "rm", "-f", self.volume(vol), check=False)
        engine("network", "rm", "-f", self.project, check=False)


@pytest.fixture(scope="module")
def stack(built, tmp_path_factory):
    s = Stack(tmp_path_factory.mktemp("stack"))
    t0 = time.monotonic()
    try:
        s.start()
        report["stack_start_s"] = round(time.monotonic() - t0, 1)
        yield s
    finally:
        logs = REPORT.parent / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        for svc in s.started:
            (logs / f"{svc}.log").write_text(s.logs(svc))
        s.down()
        _save_report()


def _warm_up_ms(log: str) -> list[float]:
    return [float(m) for m in re.findall(r"warm-up (\d+(?:\.\d+)?) ms", log)]


def _download(stack: Stack, job_id: str, name: str) -> bytes:
    r = stack.client.get(f"/v1/jobs/{job_id}/outputs/{name}")
    assert r.status_code == 200, (name, r.status_code, r.text[:300])
    return r.content


def test_the_stack_is_healthy_runs_nothing_as_root_and_renders_a_job_in_the_worker(stack):
    t0 = time.monotonic()
    for svc in stack.order():
        ok, why = stack.health(svc)
        assert ok, f"{svc}: {why}"
        assert stack.status(svc)["Health"]["Status"] == "healthy", (svc, stack.status(svc)["Health"])
        procs = stack.processes(svc)
        assert procs and all(user != "root" for user, _, _ in procs), f"{svc} runs as root: {procs}"
    health = stack.client.get("/healthz").json()
    assert health["status"] == "ok" and health["store"] == "postgresql", health
    hostname = stack.hostname("worker")
    (reg,) = [w for w in stack.client.get("/v1/workers").json()["workers"] if w["id"].startswith(hostname)]
    assert {"hairlook.any", "hairlook.lavapipe"} <= set(reg["queues"]), reg

    job = stack.submit(tiny_job())
    done = stack.wait(job["id"])
    assert done["status"] == "succeeded" and done["attempts"] == 1, done
    assert done["worker"] == reg["id"], (done["worker"], reg["id"])          # rendered in the worker container
    exr = _download(stack, job["id"], "render.exr")
    assert exr[:4] == b"\x76\x2f\x31\x01"                                    # OpenEXR
    assert _download(stack, job["id"], "render.png")[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads(_download(stack, job["id"], "metrics.json"))
    t = metrics["timings_ms"]
    # the first job of a new container: the warm renderer compiled nothing for it, and its own warm-up (before
    # the worker registered) found the shader cache the image shipped
    assert t["compute_pipeline_create"] == 0.0 and t["pipeline_warmup"] < 50, t
    assert any("ray-tracing pipeline creation" in x for x in metrics["skipped"]), metrics["skipped"]
    warm = _warm_up_ms(stack.logs("worker"))
    assert warm, stack.logs("worker")[-3000:]
    (stack.root / "first_job.json").write_text(json.dumps({"id": job["id"], "exr_sha256":
                                                           hashlib.sha256(exr).hexdigest()}))
    report["first_job"] = {"job_s": round(time.monotonic() - t0, 1), "timings_ms": {
        k: round(t[k], 3) for k in ("pipeline_create", "compute_pipeline_create", "pipeline_warmup", "total")},
        "worker_warm_up_ms": warm[0]}
    _save_report()


def _hairpt_warm_up_ms(image: str, *env: str) -> float:
    requests = '{"op": "warm_up", "id": "w"}\n{"op": "shutdown", "id": "e"}\n'
    args = ["run", "--rm", "-i", *[a for e in env for a in ("-e", e)], "--entrypoint", "/opt/hairlook/bin/hairpt",
            image, "serve", "--scene-cache-bytes", "0"]
    out = engine(*args, input=requests, timeout=300).stdout
    (ev,) = [json.loads(line) for line in out.splitlines() if '"warmed_up"' in line]
    return ev["ms"]


def test_the_worker_image_ships_a_warm_mesa_cache(built, tmp_path):
    """The same image with its shipped cache and with an empty one: hairpt's warm-up (what a worker runs before it
    registers) and a one-shot render's pipeline warm-up (metrics.json)."""
    work = tmp_path / "w"
    work.mkdir()
    (work / "job.json").write_text(json.dumps(tiny_job()))
    os.chmod(work, 0o777)
    cold_env = "MESA_SHADER_CACHE_DIR=/tmp/empty-mesa-cache"
    result = {}
    for label, env in (("shipped", ()), ("empty", (cold_env,))):
        warm_up = _hairpt_warm_up_ms(tag("worker"), *env)
        engine("run", "--rm", *[a for e in env for a in ("-e", e)], "-v", f"{work}:/w", tag("worker"),
               "render", "/w/job.json", "--out", f"/w/{label}", timeout=300)
        t = json.loads((work / label / "metrics.json").read_text())["timings_ms"]
        result[label] = {"hairpt_warm_up_ms": round(warm_up, 1), "render_pipeline_warmup_ms": round(t["pipeline_warmup"], 1),
                         "render_pipeline_create_ms": round(t["pipeline_create"], 1), "render_total_ms": round(t["total"], 1)}
    report["mesa_cache"] = result
    _save_report()
    shipped, empty = result["shipped"], result["empty"]
    assert empty["hairpt_warm_up_ms"] > 4 * shipped["hairpt_warm_up_ms"] + 1000, result
    assert empty["render_pipeline_warmup_ms"] > 1000 and shipped["render_pipeline_warmup_ms"] < 200, result


def _worker_main_pid(stack: Stack) -> str:
    """The `hairlook worker` main process (the init's child; its prefork child and hairpt come after it)."""
    procs = [(int(pid), args) for _user, pid, args in stack.processes("worker")
             if pid != "1" and "hairlook" in args and "hairpt" not in args]
    return str(min(procs)[0])


def _assert_one_result(stack: Stack, job_id: str) -> dict:
    j = stack.job(job_id)
    folders = sorted(p.name for p in (stack.volume_path("data") / "outputs" / job_id).iterdir())
    assert folders == [str(j["attempts"])], (job_id, folders, j["attempts"])       # one result: the last attempt's
    return j


def test_a_worker_container_killed_mid_render_has_its_job_requeued_and_done_once(stack):
    t0 = time.monotonic()
    job = stack.submit(tiny_job(width=64, height=64, spp=400), max_attempts=5)
    running = stack.wait(job["id"], until=lambda j: j["status"] == "running" and (j.get("progress") or 0) > 0,
                         timeout=120)
    first_worker = running["worker"]
    engine("kill", stack.name("worker"))
    t_kill = time.monotonic()
    requeued = stack.wait(job["id"], until=lambda j: j["status"] == "queued", timeout=60)
    requeue_s = time.monotonic() - t_kill
    assert requeued["attempts"] == 1, requeued
    state = stack.status("worker")
    assert state["Status"] == "exited" and state["ExitCode"] == 137, state     # `kill` is a stop: no restart
    engine("start", stack.name("worker"))
    stack.wait_healthy("worker")
    done = stack.wait(job["id"], timeout=240)
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    assert done["worker"] != first_worker, done
    _assert_one_result(stack, job["id"])
    killed = {"requeued_after_s": round(requeue_s, 1), "total_s": round(time.monotonic() - t0, 1)}

    # a crash (the worker's main process killed inside the container): the restart policy brings it back
    t1 = time.monotonic()
    job = stack.submit(tiny_job(width=64, height=64, spp=400, seed=7), max_attempts=5)
    stack.wait(job["id"], until=lambda j: j["status"] == "running" and (j.get("progress") or 0) > 0, timeout=120)
    restarts = json.loads(engine("inspect", stack.name("worker")).stdout)[0].get("RestartCount", 0)
    engine("exec", stack.name("worker"), "bash", "-c", f"kill -9 {_worker_main_pid(stack)}")
    deadline = time.monotonic() + 60
    while json.loads(engine("inspect", stack.name("worker")).stdout)[0].get("RestartCount", 0) == restarts:
        assert time.monotonic() < deadline, f"the restart policy did not restart the worker: {stack.status('worker')}"
        time.sleep(0.5)
    done = stack.wait(job["id"], timeout=240)
    assert done["status"] == "succeeded" and done["attempts"] == 2, done
    _assert_one_result(stack, job["id"])
    report["worker_kill"] = {"kill_then_start": killed, "crash_restart_policy_s": round(time.monotonic() - t1, 1),
                             "lease_s": float(LEASE_S)}
    _save_report()


def test_a_worker_container_stopped_mid_render_finishes_its_job_first(stack):
    """`stop` (SIGTERM, compose's stop_grace_period as the timeout): Celery's warm shutdown lets the render in
    progress finish and report before the container exits."""
    t0 = time.monotonic()
    grace = int(stack.services["worker"]["stop_grace_period"].rstrip("s"))
    job = stack.submit(tiny_job(width=64, height=64, spp=300, seed=11))
    stack.wait(job["id"], until=lambda j: j["status"] == "running" and (j.get("progress") or 0) > 0, timeout=120)
    engine("stop", "-t", str(grace), stack.name("worker"), timeout=grace + 60)
    stopped_s = time.monotonic() - t0
    state = stack.status("worker")
    done = stack.job(job["id"])
    assert done["status"] == "succeeded" and done["attempts"] == 1, (done, state)
    assert state["ExitCode"] == 0, state                                 # it left on its own, not SIGKILLed
    engine("start", stack.name("worker"))
    stack.wait_healthy("worker")
    report["worker_stop"] = {"stop_returned_s": round(stopped_s, 1), "grace_s": grace}
    _save_report()


def test_the_api_container_replaced_with_queued_jobs_loses_nothing(stack):
    t0 = time.monotonic()
    first = json.loads((stack.root / "first_job.json").read_text())
    engine("stop", "-t", "60", stack.name("worker"), timeout=120)       # no worker: the jobs stay queued
    jobs = [stack.submit(tiny_job(seed=100 + i)) for i in range(3)]
    assert all(stack.job(j["id"])["status"] == "queued" for j in jobs)
    engine("rm", "-f", stack.name("api"))                               # the container goes, its volume stays
    t_up = time.monotonic()
    stack.up("api")
    stack.wait_healthy("api")
    api_back_s = time.monotonic() - t_up
    for j in jobs:
        assert stack.job(j["id"])["status"] == "queued", stack.job(j["id"])
    exr = _download(stack, first["id"], "render.exr")                   # the earlier outputs, from the volume
    assert hashlib.sha256(exr).hexdigest() == first["exr_sha256"]
    engine("start", stack.name("worker"))
    stack.wait_healthy("worker")
    for j in jobs:
        done = stack.wait(j["id"])
        assert done["status"] == "succeeded" and done["attempts"] == 1, done
        _assert_one_result(stack, j["id"])
    report["api_replaced"] = {"api_healthy_again_s": round(api_back_s, 1), "total_s": round(time.monotonic() - t0, 1)}
    _save_report()


def test_a_postgres_outage_answers_503_with_a_reason_and_recovers(stack):
    t0 = time.monotonic()
    engine("stop", "-t", "10", stack.name("postgres"), timeout=60)
    seen: dict[str, set[int]] = {"healthz": set(), "jobs": set(), "submit": set(), "job": set()}
    bodies: dict[str, str] = {}
    first = json.loads((stack.root / "first_job.json").read_text())
    while time.monotonic() - t0 < 10:
        for key, call in (("healthz", lambda: stack.client.get("/healthz")),
                          ("jobs", lambda: stack.client.get("/v1/jobs")),
                          ("job", lambda: stack.client.get(f"/v1/jobs/{first['id']}")),
                          ("submit", lambda: stack.client.post("/v1/jobs", json=tiny_job()))):
            r = call()
            seen[key].add(r.status_code)
            if r.status_code != 200:
                bodies[key] = r.text[:300]
        time.sleep(0.5)
    down = {k: sorted(v) for k, v in seen.items()}
    engine("start", stack.name("postgres"))
    stack.wait_healthy("postgres")
    t_up = time.monotonic()
    deadline = t_up + 60
    while stack.client.get("/healthz").status_code != 200:
        assert time.monotonic() < deadline, stack.logs("api")[-3000:]
        time.sleep(0.2)
    recovered_s = time.monotonic() - t_up
    report["postgres_outage"] = {"codes_while_down": down, "bodies": bodies, "recovered_s": round(recovered_s, 1)}
    _save_report()
    for key, codes in down.items():
        assert codes == [503], f"{key} answered {codes} while PostgreSQL was down: {bodies.get(key)}"
        assert json.loads(bodies[key]).get("detail"), bodies[key]
    assert stack.client.get("/v1/jobs").status_code == 200
    job = stack.submit(tiny_job(seed=200))
    assert stack.wait(job["id"])["status"] == "succeeded"
    stack.wait_healthy("api")
    stack.wait_healthy("worker")


def test_the_nvidia_image_without_a_gpu_refuses_cleanly(built):
    image = tag("worker-nvidia")
    proc = engine("run", "--rm", image, "devices", "--json", check=False)
    err = _quiet(proc.stderr)
    report["nvidia_no_gpu"] = {"devices_rc": proc.returncode, "devices_stdout": proc.stdout[:500],
                               "devices_stderr": err[:500]}
    _save_report()
    assert proc.returncode == EXIT_NO_DEVICE, (proc.returncode, proc.stdout, err)
    assert "no Vulkan instance could be created" in err and "Traceback" not in err, err
    if proc.stdout.strip():
        listing = json.loads(proc.stdout)
        assert not [d for d in listing["devices"] if d.get("can_trace")], listing
    # the gpu profile's command (compose.yaml: worker --device <UUID>) refuses to start on a device it lacks
    compose = td.interpolate(yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]["worker-gpu0"],
                             td.read_env_file(DOCKER / ".env.example"))
    proc = engine("run", "--rm", "-e", "HAIRLOOK_SERVER=http://127.0.0.1:9", "-e",
                  "HAIRLOOK_BROKER_URL=redis://127.0.0.1:9/0", image, *compose["command"], check=False, timeout=120)
    err = _quiet(proc.stderr)
    report["nvidia_no_gpu"].update(worker_device_rc=proc.returncode, worker_device_stderr=err[-500:])
    _save_report()
    assert proc.returncode == 2 and "no usable device" in err and "Traceback" not in err, (proc.returncode, err)
    # what the NVIDIA Container Toolkit mounts into is there, and no Mesa driver to fall back on
    proc = engine("run", "--rm", "--entrypoint", "bash", image, "-c",
                  "ldconfig -p | grep -c 'libGLdispatch.so.0\\|libvulkan.so.1'; ls /usr/share/vulkan/icd.d "
                  "/etc/vulkan/icd.d 2>/dev/null | grep -c json || true")
    counts = proc.stdout.split()
    assert int(counts[0]) >= 2 and int(counts[1]) == 0, proc.stdout


def test_the_nvidia_images_default_command_exits_without_a_gpu(built):
    name = f"hairlook-nvidia-probe-{uuid.uuid4().hex[:8]}"
    engine("run", "-d", "--name", name, "-e", "HAIRLOOK_SERVER=http://127.0.0.1:9", "-e",
           "HAIRLOOK_BROKER_URL=redis://127.0.0.1:9/0", tag("worker-nvidia"))
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            state = json.loads(engine("inspect", name).stdout)[0]["State"]
            if state["Status"] == "exited":
                break
            time.sleep(1)
        logs = engine("logs", name, check=False)
        report.setdefault("nvidia_no_gpu", {})["default_cmd"] = {
            "status": state["Status"], "exit_code": state.get("ExitCode"),
            "log": [x for x in (logs.stdout + logs.stderr).splitlines() if "hairlook.worker" in x][:3]}
        _save_report()
        assert state["Status"] == "exited" and state["ExitCode"] == EXIT_NO_DEVICE, state
    finally:
        engine("rm", "-f", "-t", "2", name, check=False)
