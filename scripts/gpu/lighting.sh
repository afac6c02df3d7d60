#!/bin/bash
# The cost of lookdev lighting on the GPU (docs/PERFORMANCE.md, 2026-12-24): what scripts/bench_lighting.py measures
# on lavapipe, in one device call. Path-tracing time per sample (metrics.json timings_ms.path_tracing_per_spp, GPU
# timer) of the same prepared scenes under the hairpt before lookdev lighting ("head", reads scene.json version 2)
# and this one ("new", version 3), interleaved H N H N ..., medians of RUNS (5); then the CDF build of a 4096 x 2048
# map (hairpt probe-env, RUNS times).
#
#   OIIO_SRC=GITDIR bash scripts/gpu/lighting.sh prepare-oiio   # here, once: OpenImageIO 3.1 to build against
#   bash scripts/gpu/lighting.sh prepare   # here: the scenes into .gpu/scenes (and, with OIIO_PREFIX, OIIO builds)
#   bash scripts/gpu/lighting.sh           # on the GPU machine, carrying .gpu and .gl; writes into $OUT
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
  rm -rf $G/scenes && mkdir -p $G/scenes
  .venv/bin/python - <<'PY'
import json, subprocess, sys
from pathlib import Path
sys.path.insert(0, "tests")
from lighting.maps import sun_and_sky  # noqa: E402

root = Path.cwd()
scenes = Path(".gpu/scenes")

def v2(scene):  # scripts/bench_lighting.py _v2: directional lights only, no light_sampling
    s = json.loads(json.dumps(scene))
    s["version"] = 2
    s["lights"] = [{"direction": lt["direction"], "cos_angle": lt["cos_angle"], "irradiance": lt["irradiance"]}
                   for lt in s["lights"] if lt["type"] == "directional"]
    s["render"].pop("light_sampling", None)
    return s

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
PY
  if [ -n "${OIIO_PREFIX:-}" ]; then
    rev=${REV:-aea0293}; src=/tmp/gpu-src-head-oiio
    rm -rf $src && mkdir -p $src && git archive "$rev" renderer_cpp shaders | tar -x -C $src
    for pair in "head:$src" "new:$root"; do
      name=${pair%%:*}; dir=${pair#*:}; b=/tmp/gpu-build-$name-oiio
      PKG_CONFIG_LIBDIR=$OIIO_PREFIX/lib/pkgconfig cmake -S $dir/renderer_cpp -B $b -G Ninja \
        -DCMAKE_BUILD_TYPE=Release -DHAIRLOOK_WITH_OIIO=ON >/dev/null
      cmake --build $b >/dev/null
      rm -rf $G/build_${name}_oiio && mkdir -p $G/build_${name}_oiio
      cp -r $b/{hairpt,libhairlook_order.so,shaders} $G/build_${name}_oiio/
    done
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
timeout ${BENCH_TIMEOUT:-420} python3 - <<'PY' 2>&1 | tee $OUT/lighting.log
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
