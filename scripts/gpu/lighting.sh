#!/bin/bash
# The cost of lookdev lighting on the GPU (docs/PERFORMANCE.md, 2026-12-24): what scripts/bench_lighting.py measures
# on lavapipe, in one device call. Path-tracing time per sample (metrics.json timings_ms.path_tracing_per_spp, GPU
# timer) of the same prepared scenes under the hairpt before lookdev lighting ("head", reads scene.json version 2)
# and this one ("new", version 3), interleaved H N H N ..., medians of RUNS (5); then the CDF build of a 4096 x 2048
# map (hairpt probe-env, RUNS times).
#
#   OIIO_SRC=GITDIR bash scripts/gpu/lighting.sh prepare-oiio   # here, once: OpenImageIO 3.1 to build against
#   bash scripts/gpu/lighting.sh prepare [SRC]  # here: the scenes into .gpu/scenes, portable builds (and, with
#                                           # OIIO_PREFIX, OIIO builds) of REV and of SRC (default: the working tree)
#   bash scripts/gpu/lighting.sh           # on the GPU machine, carrying .gpu and .gl; writes into $OUT
#
# SRC is a directory holding renderer_cpp/ and shaders/, e.g. the committed HEAD alone:
#   rm -rf /tmp/gpu-src-new && mkdir -p /tmp/gpu-src-new && git archive HEAD renderer_cpp shaders | tar -x -C /tmp/gpu-src-new
#
# Then adaptive sampling and the quality target, new build only (.gpu/scenes/adapt_*, the demo job at 256²): uniform
# 64 spp, render.adaptive {noise_threshold 0.01, min_spp 16} with spp 256 as the cap, render.target_error 0.005 with
# 1024 as the cap, ADAPT_RUNS (3) each, interleaved; total path-tracing GPU ms, counts.samples_traced,
# adaptive_mean_spp, error_estimate(_spp), and the rel-MSE measured against a uniform 1024-spp render of seed 2
# (adaptive.json; needs numpy and the wheel's OpenImageIO module there).
#
# Lat-long maps need OpenImageIO, which the GPU machine lacks and prepare.sh's portable builds leave out. With
# OIIO_PREFIX=DIR (DIR/include: OpenImageIO 3.1 headers, DIR/lib: the libOpenImageIO*.so.3.1.* of the PyPI wheel
# openimageio==3.1.16.0, which bundles its image libraries; DIR/lib/pkgconfig/OpenImageIO.pc) and OIIO_WHEEL=the
# unpacked wheel, `prepare` also builds head (REV, default aea0293) and new against it into .gpu/build_*_oiio and
# copies the wheel to .gpu/oiio_py (its libraries for hairpt, its Python module for the 4k map there).
set -uo pipefail
root=$(git rev-parse --show-toplevel 2>/dev/null || pwd)
cd "$root"
G=.gpu
RUNS=${RUNS:-5}

if [ "${1:-}" = prepare-oiio ]; then
  # OIIO_PREFIX and OIIO_WHEEL for `prepare`, under /tmp/oiio31: the PyPI wheel openimageio==3.1.16.0 (its libraries
  # bundle the image formats' own: 14 MB, against 350 MB for the distribution's libopenimageio and what it needs),
  # the headers of OpenImageIO's 3.1 release from OIIO_SRC (a git directory of its repository, ref OIIO_REF), fmt's
  # headers (libfmt-dev) where OIIO's install puts them, oiioversion.h filled in for 3.1.16 (namespace v3_1)
  set -e
  P=/tmp/oiio31/prefix W=/tmp/oiio31/wheel
  rm -rf /tmp/oiio31 && mkdir -p $P/include $P/lib/pkgconfig $W /tmp/oiio31/src
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 -d /tmp/oiio31 openimageio==3.1.16.0
  (cd $W && unzip -q /tmp/oiio31/openimageio-3.1.16.0-*.whl)
  git --git-dir "${OIIO_SRC:?a git directory of OpenImageIO}" archive "${OIIO_REF:-release}" src/include/OpenImageIO \
    | tar -x -C /tmp/oiio31/src
  cp -r /tmp/oiio31/src/src/include/OpenImageIO $P/include/
  h=$P/include/OpenImageIO; mkdir -p $h/detail/fmt; cp /usr/include/fmt/*.h $h/detail/fmt/
  sed -e 's/@PROJECT_VERSION_MAJOR@/3/;s/@PROJECT_VERSION_MINOR@/1/;s/@PROJECT_VERSION_PATCH@/16/' \
      -e 's/@PROJECT_VERSION_TWEAK@/0/;s/@PROJECT_VERSION_RELEASE_TYPE@//;s/@PROJ_NAMESPACE@/OpenImageIO/g' \
      -e 's/@PROJ_VERSION_NAMESPACE@/v3_1/g;s/@Imath_VERSION_MAJOR@/3/;s/@Imath_VERSION_MINOR@/1/' \
      -e 's/@CMAKE_CXX_STANDARD@/17/g;s/#cmakedefine01 OIIO_TBB/#define OIIO_TBB 0/' $h/oiioversion.h.in > $h/oiioversion.h
  rm $h/oiioversion.h.in
  cp $W/OpenImageIO/lib/*.so.* $P/lib/
  ln -s libOpenImageIO.so.3.1.16 $P/lib/libOpenImageIO.so; ln -s libOpenImageIO_Util.so.3.1.16 $P/lib/libOpenImageIO_Util.so
  printf 'prefix=%s\nName: OpenImageIO\nDescription: the 3.1.16 wheel\nVersion: 3.1.16\nCflags: -I${prefix}/include\nLibs: -L${prefix}/lib -lOpenImageIO -lOpenImageIO_Util\n' $P > $P/lib/pkgconfig/OpenImageIO.pc
  echo "OIIO_PREFIX=$P OIIO_WHEEL=$W"
  exit 0
fi

if [ "${1:-}" = prepare ]; then
  set -e
  SRC=$(cd "${2:-$root}" && pwd)
  rm -rf $G/scenes && mkdir -p $G/scenes
  .venv/bin/python - <<'PY'
import json, subprocess, sys
from pathlib import Path
sys.path.insert(0, "tests")
from lighting.maps import sun_and_sky  # noqa: E402

root = Path.cwd()
scenes = Path(".gpu/scenes")

sys.path.insert(0, "scripts")
from bench_lighting import _v2 as v2  # noqa: E402  (the same scene as version 2, for the head build)

demo = json.loads(Path("examples/demo_job.json").read_text())
sky = sun_and_sky(scenes / "sky.exr")  # 512 x 256, the sun at theta 40, phi 30 degrees
for res, spp in ((256, 16), (1024, 4)):
    for kind in ("demo", "sky"):
        job = json.loads(json.dumps(demo))
        job["render"].update(width=res, height=res, spp=spp)
        if kind == "sky":
            job["scene"]["lights"] = []
            job["scene"]["environment"] = {"type": "latlong", "file": str(root / sky), "radiance": [1, 1, 1]}
        d = scenes / f"{kind}_{res}"
        d.mkdir(parents=True)
        (d / "job.json").write_text(json.dumps(job))
        subprocess.run([sys.executable, "-m", "hairlook", "prepare", str(d / "job.json"), "--out", str(d),
                        "--quiet"], check=True)
        s = json.loads((d / "scene.json").read_text())
        # hairpt reads the map's path as given: relative to the repository root, where every call runs
        for blk in (s["environment"], s.get("job", {}).get("scene", {}).get("environment", {})):
            if blk.get("file"):
                blk["file"] = str(sky)
        (d / "scene.json").write_text(json.dumps(s))
        (d / "scene_v2.json").write_text(json.dumps(v2(s)))
        print(d, s["render"]["width"], s["render"]["spp"], s["environment"]["type"], len(s["lights"]))

# adaptive sampling and the quality target (new only): the demo job at 256², as examples/demo_job.json gives it
adapt = {"uniform": {"spp": 64}, "adaptive": {"spp": 256, "adaptive": {"noise_threshold": 0.01, "min_spp": 16}},
         "target": {"spp": 1024, "target_error": 0.005}, "ref": {"spp": 1024, "seed": 2}}
for kind, render in adapt.items():
    job = json.loads(json.dumps(demo))
    job["render"].update(width=256, height=256, **render)
    d = scenes / f"adapt_{kind}"
    d.mkdir(parents=True)
    (d / "job.json").write_text(json.dumps(job))
    subprocess.run([sys.executable, "-m", "hairlook", "prepare", str(d / "job.json"), "--out", str(d),
                    "--quiet"], check=True)
    s = json.loads((d / "scene.json").read_text())
    assert s["version"] == 3, s["version"]
    for blk in (s["environment"], s.get("job", {}).get("scene", {}).get("environment", {})):
        if blk.get("file"):
            blk["file"] = str(Path(blk["file"]).resolve().relative_to(root))
    (d / "scene.json").write_text(json.dumps(s))
    r = s["render"]
    print(d, r["width"], r["spp"], r.get("spp_per_batch"), r.get("adaptive"), r.get("target_error"))
PY
  rev=${REV:-aea0293}; src=/tmp/gpu-src-head-oiio
  rm -rf $src && mkdir -p $src && git archive "$rev" renderer_cpp shaders | tar -x -C $src
  # build folders per source: one configured from the working tree is not reused for another SRC
  tag=; [ "$SRC" = "$root" ] || tag=-$(echo "$SRC" | md5sum | cut -c1-8)
  builds="head:$src:OFF:/tmp/gpu-build-head-$rev new:$SRC:OFF:/tmp/gpu-build-new-portable$tag"
  if [ -n "${OIIO_PREFIX:-}" ]; then
    builds="$builds head_oiio:$src:ON:/tmp/gpu-build-head-oiio new_oiio:$SRC:ON:/tmp/gpu-build-new-oiio$tag"
  fi
  for spec in $builds; do
    IFS=: read -r name dir oiio b <<<"$spec"
    ( [ $oiio = ON ] && export PKG_CONFIG_LIBDIR=$OIIO_PREFIX/lib/pkgconfig
      cmake -S $dir/renderer_cpp -B $b -G Ninja -DCMAKE_BUILD_TYPE=Release -DHAIRLOOK_WITH_OIIO=$oiio >/dev/null
      cmake --build $b >/dev/null )
    rm -rf $G/build_${name} && mkdir -p $G/build_${name}
    cp -r $b/{hairpt,libhairlook_order.so,shaders} $G/build_${name}/
    echo "$G/build_$name: $dir (HAIRLOOK_WITH_OIIO=$oiio)" | tee $G/build_$name/SOURCE
  done
  if [ -n "${OIIO_PREFIX:-}" ]; then
    rm -rf $G/oiio_py && mkdir -p $G/oiio_py && cp -r "$OIIO_WHEEL"/OpenImageIO $G/oiio_py/
  fi
  du -sh $G/*
  exit 0
fi

# ---- on the GPU machine ----
OUT=${OUT:-/tmp/lighting-out}; mkdir -p $OUT
if [ -f /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json ]; then
  export VK_DRIVER_FILES=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
  for f in .gl/*.deb; do dpkg -x $f /; done; ldconfig
fi
export PYTHONUNBUFFERED=1
[ -d $G/oiio_py/OpenImageIO/lib ] && export LD_LIBRARY_PATH=$PWD/$G/oiio_py/OpenImageIO/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv > $OUT/nvsmi.txt 2>&1; cat $OUT/nvsmi.txt
# the builds with OpenImageIO (maps) where they start here, else the portable ones (then no map scene)
HEAD=$G/build_head_oiio/hairpt NEW=$G/build_new_oiio/hairpt MAPS=1
if ! { $HEAD devices --json >/dev/null 2>&1 && $NEW devices --json > $OUT/devices.json 2>&1; }; then
  echo "the OpenImageIO builds do not start here: $($NEW devices --json 2>&1 | tail -2); portable builds, no map"
  HEAD=$G/build_head/hairpt NEW=$G/build_new/hairpt MAPS=0
  $NEW devices --json > $OUT/devices.json 2>&1
fi
cat $OUT/devices.json
export HEAD NEW MAPS RUNS OUT
timeout ${BENCH_TIMEOUT:-380} python3 - <<'PY' 2>&1 | tee $OUT/lighting.log
import json, os, statistics, subprocess, time
from pathlib import Path

head, new, runs, out = os.environ["HEAD"], os.environ["NEW"], int(os.environ["RUNS"]), Path(os.environ["OUT"])
maps = os.environ["MAPS"] == "1"
work = Path("/tmp/lighting-work"); work.mkdir(exist_ok=True)
bmf, raw = {}, {"head": head, "new": new, "runs": runs, "scenes": {}}

def render(exe, scene, o):
    t0 = time.perf_counter()
    r = subprocess.run([exe, "render", str(scene), "--out", str(o)], capture_output=True, text=True)
    wall = (time.perf_counter() - t0) * 1e3
    if r.returncode != 0:
        raise RuntimeError(f"{exe} {scene}: rc {r.returncode}: {r.stderr.strip()[-600:]}")
    m = json.loads((o / "metrics.json").read_text())
    t = m["timings_ms"]
    return {"per_spp": t["path_tracing_per_spp"], "path_tracing": t["path_tracing"], "total": t["total"],
            "wall": wall, "env_cdf_build": t.get("env_cdf_build"), "device": m["device"]["name"],
            "driver": m["device"].get("driver"), "path_loop": m.get("path_loop"),
            "env_map": m["memory_bytes"].get("env_map")}

med = lambda xs: statistics.median(xs)
for name in os.environ.get("SCENES", "demo_256,sky_256,demo_1024,sky_1024").split(","):
    d = Path(".gpu/scenes") / name
    if name.startswith("sky") and not maps:
        print(f"{name}: skipped (no hairpt with OpenImageIO starts here)")
        continue
    try:
        render(head, d / "scene_v2.json", work / f"{name}_warm_h"); render(new, d / "scene.json", work / f"{name}_warm_n")
        h, n = [], []
        for i in range(runs):  # interleaved: H N H N ...
            h.append(render(head, d / "scene_v2.json", work / f"{name}_h{i}"))
            n.append(render(new, d / "scene.json", work / f"{name}_n{i}"))
    except Exception as e:  # noqa: BLE001
        print(f"{name}: FAILED {e}")
        raw["scenes"][name] = {"error": str(e)}
        continue
    hb, nb = med([x["per_spp"] for x in h]), med([x["per_spp"] for x in n])
    ht, nt = med([x["total"] for x in h]), med([x["total"] for x in n])
    print(f"{name}: path tracing per spp head {hb:.3f} ms, new {nb:.3f} ms, new/head {nb / hb:.3f}; "
          f"total head {ht:.1f} ms, new {nt:.1f} ms ({runs} runs each, interleaved; device {n[0]['device']}, "
          f"path loop head {h[0]['path_loop']} new {n[0]['path_loop']})")
    print(f"  head per spp {[round(x['per_spp'], 3) for x in h]}")
    print(f"  new  per spp {[round(x['per_spp'], 3) for x in n]}")
    if n[0]["env_cdf_build"] is not None:
        print(f"  new env_cdf_build {[round(x['env_cdf_build'], 3) for x in n]} ms, env_map {n[0]['env_map']} B")
    bmf[f"lighting_gpu/{name}"] = {"before_ms_per_spp": {"value": hb}, "after_ms_per_spp": {"value": nb},
                                   "ratio": {"value": nb / hb}, "before_total_ms": {"value": ht},
                                   "after_total_ms": {"value": nt}}
    raw["scenes"][name] = {"head": h, "new": n}

if maps:  # the CDF build of a 4k map, as bench_lighting.py (random texels in [0, 4), seed 1), written here
    import sys
    sys.path.insert(0, ".gpu/oiio_py")
    w, hh = 4096, 2048
    try:
        try:
            import numpy as np
            import OpenImageIO as oiio
            img = np.random.default_rng(1).random((hh, w, 3), np.float32) * 4.0
            o = oiio.ImageOutput.create("/tmp/4k.exr"); o.open("/tmp/4k.exr", oiio.ImageSpec(w, hh, 3, "float"))
            o.write_image(img); o.close()
            raw["map_4k"] = "numpy default_rng(1) uniform [0, 4), the wheel's Python module"
        except Exception as e:  # noqa: BLE001  (the wheel's oiiotool: uniform noise in [0, 4), other values)
            print(f"4k map through Python failed ({e}); oiiotool's uniform noise instead")
            subprocess.run([".gpu/oiio_py/OpenImageIO/bin/oiiotool", "--pattern", "noise:type=uniform:min=0:max=4",
                            f"{w}x{hh}", "3", "-d", "float", "-o", "/tmp/4k.exr"], check=True)
            raw["map_4k"] = "oiiotool --pattern noise:type=uniform:min=0:max=4"
        (work / "q.bin").write_bytes(bytes(32))
        builds = []
        for _ in range(runs):
            r = subprocess.run([new, "probe-env", "/tmp/4k.exr", str(work / "q.bin"), str(work / "r.bin")],
                               check=True, capture_output=True, text=True)
            builds.append(json.loads(r.stdout.strip().splitlines()[-1])["build_ms"])
        print(f"CDF build of a {w} x {hh} map: {med(builds):.1f} ms (median of {runs}: {[round(b, 1) for b in builds]})")
        bmf["lighting_gpu/env_cdf_build_4k"] = {"build_ms": {"value": med(builds)}}
        raw["cdf_build_4k_ms"] = builds
    except Exception as e:  # noqa: BLE001
        print(f"CDF build: FAILED {e}")
(out / "lighting.json").write_text(json.dumps(bmf, indent=1) + "\n")
(out / "lighting_raw.json").write_text(json.dumps(raw, indent=1) + "\n")
print("wrote lighting.json, lighting_raw.json")
PY

# adaptive sampling and the quality target, new build only: uniform 64 spp, adaptive (cap 256), target 0.005 (cap
# 1024), interleaved U A T U A T ..., after one warm render of each; the error measured against a uniform 1024-spp
# render of seed 2 (the wheel's OpenImageIO module reads the EXRs)
export ADAPT_RUNS=${ADAPT_RUNS:-3}
timeout ${ADAPT_TIMEOUT:-90} python3 - <<'PY' 2>&1 | tee -a $OUT/lighting.log
import json, os, statistics, subprocess, sys, time
from pathlib import Path

new, runs, out = os.environ["NEW"], int(os.environ["ADAPT_RUNS"]), Path(os.environ["OUT"])
work = Path("/tmp/lighting-work/adapt"); work.mkdir(parents=True, exist_ok=True)
scenes = Path(".gpu/scenes")
res = {"new": new, "runs": runs, "modes": {}, "rel_mse_eps": 1e-2}
sys.path.insert(0, ".gpu/oiio_py")
try:
    import numpy as np
    import OpenImageIO as oiio
except Exception as e:  # noqa: BLE001
    np = oiio = None
    print(f"no numpy/OpenImageIO module here ({e}): no measured error")

def read_rgb(path):
    buf = oiio.ImageBuf(str(path))
    px = np.asarray(buf.get_pixels(oiio.FLOAT), np.float64)
    return px[..., :3]

def render(name, o):
    t0 = time.perf_counter()
    r = subprocess.run([new, "render", str(scenes / name / "scene.json"), "--out", str(o)], capture_output=True, text=True)
    wall = (time.perf_counter() - t0) * 1e3
    if r.returncode != 0:
        raise RuntimeError(f"{name}: rc {r.returncode}: {r.stderr.strip()[-600:]}")
    m = json.loads((o / "metrics.json").read_text())
    c, t = m["counts"], m["timings_ms"]
    return {"path_tracing_ms": t["path_tracing"], "path_tracing_wall_ms": t.get("path_tracing_wall"),
            "total_ms": t["total"], "wall_ms": wall, "batches": len(m.get("batch_ms", []) or []),
            **{k: c.get(k) for k in ("samples_traced", "adaptive_mean_spp", "adaptive_converged_pixels",
                                      "error_estimate", "error_estimate_spp", "target_error_reached")},
            "skipped": [s for s in m.get("skipped", []) if "batches" in s], "device": m["device"]["name"],
            "driver": m["device"].get("driver")}

modes = ("uniform", "adaptive", "target")
try:
    ref = None
    r0 = render("adapt_ref", work / "ref")
    res["ref"] = r0
    if np is not None:
        ref = read_rgb(work / "ref" / "render.exr")
    print(f"reference: uniform 1024 spp, seed 2: path tracing {r0['path_tracing_ms']:.1f} ms ({r0['device']})")
    for k in modes:  # warm
        render(f"adapt_{k}", work / f"{k}_warm")
    for k in modes:
        res["modes"][k] = []
    for i in range(runs):
        for k in modes:
            o = work / f"{k}_{i}"
            x = render(f"adapt_{k}", o)
            if ref is not None:
                img = read_rgb(o / "render.exr")
                x["rel_mse_vs_ref"] = float(np.mean((img - ref) ** 2 / (ref * ref + 1e-2)))
            res["modes"][k].append(x)
            (out / "adaptive.json").write_text(json.dumps(res, indent=1) + "\n")  # so far, should the time run out
except Exception as e:  # noqa: BLE001
    print(f"adaptive: FAILED {e}")
    res["error"] = str(e)
r = json.loads((scenes / "adapt_uniform" / "scene.json").read_text())["render"]
npix = r["width"] * r["height"]
for k, xs in res["modes"].items():
    if not xs:
        continue
    med = lambda key: statistics.median([x[key] for x in xs]) if all(x.get(key) is not None for x in xs) else None
    pt, st = med("path_tracing_ms"), med("samples_traced")
    line = (f"{k}: path tracing {pt:.2f} ms (median of {len(xs)}: {[round(x['path_tracing_ms'], 2) for x in xs]}), "
            f"samples_traced {st:.0f} ({st / npix:.1f} per pixel)")
    for key in ("adaptive_mean_spp", "error_estimate", "error_estimate_spp", "rel_mse_vs_ref"):
        v = med(key)
        if v is not None:
            line += f", {key} {v:.5g}"
    print(line)
    print(f"  per run: {[{kk: x.get(kk) for kk in ('samples_traced', 'error_estimate', 'error_estimate_spp', 'rel_mse_vs_ref')} for x in xs]}")
(out / "adaptive.json").write_text(json.dumps(res, indent=1) + "\n")
print("wrote adaptive.json")
PY
