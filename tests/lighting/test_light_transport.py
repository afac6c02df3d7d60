"""Light transport with area lights and an importance-sampled environment, rendered by the real hairpt: analytic
irradiances, one bright texel against the sphere light of the same energy, furnaces under a white map, and the
three strategies of render.light_sampling (MIS, BSDF only, light only) converging to one image."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from support import build_job, read_exr, render_job

from .maps import sun_and_sky, texel_dirs, write_map

pytestmark = pytest.mark.usefixtures("hairpt_path")

ALBEDO = 0.5


def _plane(path: Path, half: float = 3.0) -> str:
    path.write_text(f"v {-half} {-half} 0\nv {half} {-half} 0\nv {half} {half} 0\nv {-half} {half} 0\n"
                    "vn 0 0 1\nf 1//1 2//1 3//1\nf 1//1 3//1 4//1\n")
    return f"file:{path}"


def _plane_job(tmp_path: Path, lights: list, environment: dict | None = None, spp: int = 64, size: int = 24,
               light_sampling: str = "mis", albedo: float = ALBEDO) -> dict:
    job = build_job(render={"width": size, "height": size, "spp": spp, "max_bounces": 1, "max_opaque_bounces": 1,
                            "light_sampling": light_sampling, "seed": 5})
    job["scene"] = {"grooms": [], "meshes": [{"source": _plane(tmp_path / "plane.obj"), "albedo": [albedo] * 3}],
                    "camera": {"position": [0.0, 0.0, 5.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0],
                               "focal_length_mm": 400.0},
                    "lights": lights,
                    "environment": environment or {"type": "uniform", "radiance": [0.0, 0.0, 0.0]}}
    return job


def _render(tmp_path: Path, name: str, job: dict) -> dict:
    d = tmp_path / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "job.json").write_text(json.dumps(job))
    res = render_job(d / "job.json", d / "out")
    ch, _ = read_exr(res["exr"])
    assert res["metrics"]["counts"]["nonfinite_samples"] == 0, name
    rgb = np.stack([ch[c] for c in "RGB"], -1).astype(np.float64)
    assert np.isfinite(rgb).all() and (rgb >= 0).all(), name
    return {"rgb": rgb, "lum": rgb.mean(-1), "metrics": res["metrics"], "ch": ch}


def _mean_and_error(lum: np.ndarray) -> tuple[float, float]:
    return float(lum.mean()), float(lum.std() / np.sqrt(lum.size))


@pytest.mark.parametrize("strategy", ["mis", "light", "bsdf"])
def test_sphere_light_on_a_plane_matches_its_analytic_irradiance(tmp_path, strategy):
    """A sphere of radiance L seen from the plane at distance D on its normal: E = pi L (r / D)^2 exactly, so a
    Lambertian plane of albedo rho shows rho L (r / D)^2."""
    L, r, D = 10.0, 2.0, 10.0
    job = _plane_job(tmp_path, [{"type": "sphere", "position": [0.0, 0.0, D], "radius": r, "radiance": L}],
                     light_sampling=strategy, spp=64 if strategy != "bsdf" else 256)
    img = _render(tmp_path, strategy, job)
    expected = ALBEDO * L * (r / D) ** 2
    mean, err = _mean_and_error(img["lum"])
    tol = 0.01 * expected if strategy != "bsdf" else max(4 * err, 0.01 * expected)
    assert abs(mean - expected) < tol, (strategy, mean, expected, err)


def test_rect_light_on_a_plane_matches_its_analytic_irradiance(tmp_path):
    """A square of side a and radiance L facing the plane at height D over the point seen: the irradiance of a
    rectangle parallel to the receiver and centred over it (the form factor of Howell's catalogue C-11):
    E = 4 L [x / sqrt(1 + x^2) atan(y / sqrt(1 + x^2)) + y / sqrt(1 + y^2) atan(x / sqrt(1 + y^2))] / 2,
    x = y = a / (2 D)."""
    L, a, D = 5.0, 2.0, 3.0
    job = _plane_job(tmp_path, [{"type": "rect", "position": [0.0, 0.0, D], "direction": [0.0, 0.0, -1.0],
                                 "up": [0.0, 1.0, 0.0], "size": [a, a], "radiance": L}])
    img = _render(tmp_path, "rect", job)
    x = y = a / (2 * D)
    ff = 2 / np.pi * (x / np.sqrt(1 + x * x) * np.arctan(y / np.sqrt(1 + x * x))
                      + y / np.sqrt(1 + y * y) * np.arctan(x / np.sqrt(1 + y * y)))
    expected = ALBEDO * L * ff  # radiance rho E / pi with E = pi L ff
    mean, _ = _mean_and_error(img["lum"])
    assert mean == pytest.approx(expected, rel=0.01)
    # its back does not emit: the same light turned away leaves the plane black
    job["scene"]["lights"][0]["direction"] = [0.0, 0.0, 1.0]
    assert _render(tmp_path, "rect_back", job)["lum"].max() == 0.0


def _bilinear_irradiance(img: np.ndarray, n: int = 1024) -> float:
    """E = integral of L(w) cos(theta) over the upper hemisphere of the map as the renderer looks it up
    (bilinear, wrapped in u, clamped in v), by a dense midpoint rule in (u, v)."""
    h, w = img.shape[:2]
    lum = img.mean(-1)
    v = (np.arange(n) + 0.5) / n
    u = (np.arange(2 * n) + 0.5) / (2 * n)
    V, U = np.meshgrid(v, u, indexing="ij")
    sx, sy = U * w - 0.5, V * h - 0.5
    x0, y0 = np.floor(sx).astype(int), np.floor(sy).astype(int)
    fx, fy = sx - x0, sy - y0
    val = np.zeros_like(U)
    for dy in (0, 1):
        for dx in (0, 1):
            wt = (fx if dx else 1 - fx) * (fy if dy else 1 - fy)
            val += wt * lum[np.clip(y0 + dy, 0, h - 1), (x0 + dx) % w]
    theta = V * np.pi
    cos_t = np.cos(theta)
    dw = np.sin(theta) * (np.pi / n) * (2 * np.pi / (2 * n))
    return float(np.sum(val * np.maximum(cos_t, 0) * dw))


def test_one_bright_texel_equals_the_sphere_light_of_its_energy(tmp_path):
    """A black map with one bright texel lights the plane with the irradiance of its bilinear footprint
    (computed here independently); a small sphere light in that direction, sized and bright enough to give the
    same irradiance analytically, renders the same plane."""
    w, h, tx, ty, Lt = 64, 32, 10, 6, 400.0
    img = np.zeros((h, w, 3))
    img[ty, tx] = Lt
    env = {"type": "latlong", "file": str(write_map(tmp_path / "texel.exr", img)), "radiance": [1.0, 1.0, 1.0]}
    E = _bilinear_irradiance(img)
    a = _render(tmp_path, "texel", _plane_job(tmp_path, [], env))
    assert a["lum"].mean() == pytest.approx(ALBEDO * E / np.pi, rel=0.01)
    # the sphere: in the texel's direction, 100 m away, its solid angle that of the texel
    d = texel_dirs(w, h)[ty, tx]
    Dist = 100.0
    omega = (2 * np.pi / w) * (np.cos(np.pi * ty / h) - np.cos(np.pi * (ty + 1) / h))
    r = Dist * np.sqrt(omega / np.pi)
    sin2 = (r / Dist) ** 2
    Ls = E / (np.pi * sin2 * d[2])
    b = _render(tmp_path, "sphere", _plane_job(tmp_path, [{"type": "sphere", "position": (Dist * d).tolist(),
                                                           "radius": r, "radiance": Ls}]))
    assert b["lum"].mean() == pytest.approx(a["lum"].mean(), rel=0.01)


def test_white_map_furnace(tmp_path):
    """A white Lambertian sphere (albedo 1) under a white map, importance-sampled: every pixel it covers is the
    map's radiance (one bounce is exact for a convex body), within 1 %; and the same under the uniform
    environment."""
    LE = 0.7
    white = write_map(tmp_path / "white.exr", np.full((32, 64, 3), 1.0))
    for env in ({"type": "latlong", "file": str(white), "radiance": [LE] * 3},
                {"type": "uniform", "radiance": [LE] * 3}):
        job = build_job(render={"width": 24, "height": 24, "spp": 64, "max_bounces": 1, "max_opaque_bounces": 1})
        job["scene"].update(grooms=[], lights=[], environment=env,
                            meshes=[{"source": "builtin:sphere", "radius": 1.0, "albedo": [1.0, 1.0, 1.0]}])
        job["scene"]["camera"] = {"position": [0.0, -4.0, 0.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 0.0, 1.0],
                                  "focal_length_mm": 120.0}
        r = _render(tmp_path, env["type"], job)
        inside = r["ch"]["A"] > 0.999
        assert inside.sum() > 100
        assert r["lum"][inside].mean() == pytest.approx(LE, rel=0.01), env["type"]
        assert np.abs(r["lum"][inside] - LE).max() < 0.2 * LE


def _lookdev_scene(tmp_path: Path, spp: int, strategy: str, seed: int = 1, size: int = 24) -> dict:
    sky = sun_and_sky(tmp_path / "soft_sky.exr", w=128, h=64, sun_radiance=300.0, sun_radius_deg=6.0)
    job = build_job(render={"width": size, "height": size, "spp": spp, "max_bounces": 3, "max_opaque_bounces": 1,
                            "light_sampling": strategy, "seed": seed})
    job["scene"]["lights"] = [
        {"type": "sphere", "position": [1.5, -2.0, 1.5], "radius": 0.6, "power": 400.0},
        {"type": "rect", "position": [-2.0, -1.0, 1.0], "look_at": [0.0, 0.0, 0.2], "size": [1.5, 1.0],
         "power": 300.0}]
    job["scene"]["environment"] = {"type": "latlong", "file": str(sky), "radiance": [0.5, 0.5, 0.5]}
    return job


def test_mis_bsdf_and_light_sampling_converge_to_one_image(tmp_path):
    """MIS weights sum to one: hair, a mesh, a sphere, a rect and a sun-and-sky map rendered by BSDF sampling only,
    by next-event estimation only and by both under MIS converge to the same image, and MIS is the least noisy."""
    out = {s: _render(tmp_path, s, _lookdev_scene(tmp_path, 256, s)) for s in ("mis", "light", "bsdf")}
    means = {s: r["lum"].mean() for s, r in out.items()}
    assert means["light"] == pytest.approx(means["mis"], rel=0.02), means
    # BSDF sampling finds the 6-degree sun rarely: its image mean spreads +-2.5 % over seeds at 256 spp, so its mean
    # is taken at 1024
    bsdf_1024 = _render(tmp_path, "bsdf_1024", _lookdev_scene(tmp_path, 1024, "bsdf", seed=3))["lum"]
    assert bsdf_1024.mean() == pytest.approx(means["mis"], rel=0.025), (means, bsdf_1024.mean())
    # per pixel: the three differ by noise only (block means of 4 x 4 pixels within 15 %)
    def blocks(a):
        return a.reshape(6, 4, 6, 4).mean(axis=(1, 3))
    for s, img in (("light", out["light"]["lum"]), ("bsdf", bsdf_1024)):
        rel = np.abs(blocks(img) - blocks(out["mis"]["lum"])) / (blocks(out["mis"]["lum"]) + 0.02)
        assert rel.max() < 0.15, (s, rel.max())
    # and MIS is the least noisy of the three, against a second MIS render as reference
    ref = _render(tmp_path, "mis_ref", _lookdev_scene(tmp_path, 1024, "mis", seed=9))["lum"]
    err = {s: np.mean((r["lum"] - ref) ** 2) for s, r in out.items()}
    assert err["mis"] <= min(err["light"], err["bsdf"]) * 1.05, err


def test_uniform_map_equals_the_uniform_environment(tmp_path):
    """A constant lat-long map, importance-sampled with MIS, renders the image of the uniform environment of the
    same radiance (which is reached by BSDF sampling alone), within noise."""
    const = write_map(tmp_path / "const.exr", np.full((16, 32, 3), 0.8))
    base = build_job(render={"width": 24, "height": 24, "spp": 128, "max_bounces": 3, "max_opaque_bounces": 1})
    base["scene"]["lights"] = []
    a = copy.deepcopy(base)
    a["scene"]["environment"] = {"type": "latlong", "file": str(const), "radiance": [0.5, 0.5, 0.5]}
    b = copy.deepcopy(base)
    b["scene"]["environment"] = {"type": "uniform", "radiance": [0.4, 0.4, 0.4]}
    ra, rb = _render(tmp_path, "map", a), _render(tmp_path, "uniform", b)
    assert ra["lum"].mean() == pytest.approx(rb["lum"].mean(), rel=0.01)
    assert "environment importance sampling (no lat-long map)" in rb["metrics"]["skipped"]
    assert not any("environment importance sampling" in s for s in ra["metrics"]["skipped"])


def test_sun_and_sky_noise_at_16_spp(tmp_path, demo_job_data):
    """The issue's scene: the demo groom at 64 x 64 under a 512 x 256 sky with a 1-degree sun of radiance 2e4 (0.008 %
    of the texels), no other light. At 16 spp BSDF sampling alone gave a rel-MSE of 2.5 to 1 610 (by seed) against
    a converged render; with the map importance-sampled under MIS it is 0.057-0.079 over seeds 1-4 (against 1 536
    spp), and no pixel exceeds ten times the converged maximum."""
    from hairlook.quality.metrics import rel_mse

    sky = sun_and_sky(tmp_path / "sky.exr")

    def job(spp: int, strategy: str, seed: int) -> dict:
        j = copy.deepcopy(demo_job_data)
        j["scene"]["lights"] = []
        j["scene"]["environment"] = {"type": "latlong", "file": str(sky), "radiance": [1.0, 1.0, 1.0]}
        j["render"].update(width=64, height=64, spp=spp, seed=seed, light_sampling=strategy)
        return j

    ref = _render(tmp_path, "ref", job(512, "mis", 77))["rgb"]
    mis = _render(tmp_path, "mis", job(16, "mis", 1))["rgb"]
    bsdf = _render(tmp_path, "bsdf", job(16, "bsdf", 1))["rgb"]
    e_mis, e_bsdf = rel_mse(mis, ref), rel_mse(bsdf, ref)
    assert e_mis < 0.1, e_mis
    assert mis.max() <= 10 * ref.max()
    assert mis.mean() == pytest.approx(ref.mean(), rel=0.03)
    # BSDF sampling alone at 16 spp either misses the sun (most of the light: the image far too dark) or finds it
    # in a few samples (fireflies of 2e4): either way far worse than MIS
    dark = bsdf.mean() < 0.8 * ref.mean()
    fireflies = bsdf.max() > 10 * ref.max()
    assert (dark or fireflies) and e_bsdf > e_mis, (e_mis, e_bsdf, bsdf.mean(), ref.mean())


@pytest.mark.parametrize("loop", ["megakernel", "wavefront"])
def test_lights_and_map_with_roulette_in_tiles(tmp_path, loop):
    """The lookdev scene with Russian roulette from the first bounce, traced in tiles of rows (lowered binding
    limit) and in one piece: the same image bit for bit, in both path loops."""
    import os

    from support import prepare_scene, run_hairpt

    job = _lookdev_scene(tmp_path, 4, "mis", size=96)
    job["render"].update(max_bounces=6, roulette_start=1, path_loop=loop, aovs=["albedo"])
    outs = {}
    for name, env in (("one", None), ("tiled", {**os.environ, "HAIRPT_TEST_LIMIT_STORAGE_BUFFER_RANGE": "140000"})):
        d = tmp_path / f"{loop}_{name}"
        d.mkdir()
        (d / "job.json").write_text(json.dumps(job))
        scene = prepare_scene(d / "job.json", d / "out")
        run_hairpt("render", scene, "--out", d / "out", check=True, env=env)
        outs[name] = (read_exr(d / "out" / "render.exr")[0], json.loads((d / "out" / "metrics.json").read_text()))
    assert outs["tiled"][1]["frame"]["tiles"] > 1 and outs["one"][1]["frame"]["tiles"] == 1
    for c in outs["one"][0]:
        assert np.array_equal(outs["one"][0][c], outs["tiled"][0][c]), c
