#!/bin/bash
# Prepares a GPU run on this machine (the GPU machine has no registries): portable hairpt builds of REV (default
# the commit before the performance round, "head") and of the working tree ("new") under .gpu/, the Vulkan loader
# under .gl/, and the wheels the job schema needs (Python 3.12) under .whl/. All three are git-ignored.
set -euo pipefail
rev=${1:-ccab6ad}
root=$(git rev-parse --show-toplevel)
cd "$root"
src=/tmp/gpu-src-head  # a fixed path, so that the head build's CMake cache stays valid between runs
rm -rf "$src" && mkdir -p "$src"
git archive "$rev" renderer_cpp shaders | tar -x -C "$src"
for pair in "head:$src" "new:$root"; do
  name=${pair%%:*}; dir=${pair#*:}
  cmake -S "$dir/renderer_cpp" -B "/tmp/gpu-build-$name" -G Ninja -DCMAKE_BUILD_TYPE=Release -DHAIRLOOK_WITH_OIIO=OFF >/dev/null
  cmake --build "/tmp/gpu-build-$name" >/dev/null
  rm -rf ".gpu/build_$name" && mkdir -p ".gpu/build_$name"
  cp -r "/tmp/gpu-build-$name"/{hairpt,libhairlook_order.so,shaders} ".gpu/build_$name/"
done
mkdir -p .gl .whl
# the Vulkan loader, and the GL libraries the NVIDIA ICD links against (libglvnd and its dispatchers)
gl_pkgs="libvulkan1 libglvnd0 libglx0 libegl1 libgl1 libopengl0 libgles2"
missing=""
for p in $gl_pkgs; do ls .gl/${p}_*.deb >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
  mkdir -p /tmp/amd64/partial && apt-get $o update >/dev/null && (cd .gl && apt-get $o download $missing)
fi
pkgs=$(.venv/bin/python -m pip list --format=freeze 2>/dev/null | grep -iE '^(pydantic|pydantic.core|pydantic.settings|python.dotenv|annotated.types|typing.extensions|typing.inspection)==')
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl $pkgs
echo "prepared: .gpu/build_head ($rev), .gpu/build_new (working tree), .gl, .whl"
