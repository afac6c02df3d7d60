#!/usr/bin/env bash
# Optional trixie runtime for hairpt: Mesa 26.1.x lavapipe (LLVM 19, PLOC/LBVH BVH builder) on a Debian 12 host.
#
#   scripts/trixie_runtime.sh            # create the root (once), build hairpt in it, write build-trixie/hairpt
#   scripts/trixie_runtime.sh build      # rebuild hairpt only (root must exist)
#   scripts/trixie_runtime.sh check      # build-trixie/hairpt devices
#
# The root: $HAIRLOOK_TRIXIE_ROOT (default /work/.cache/trixie-root), a Debian trixie made by mmdebstrap (or
# debootstrap when mmdebstrap is missing) with trixie + trixie-updates + trixie-backports sources, Mesa's Vulkan
# drivers from trixie-backports and what builds hairpt (CMake, Ninja, g++, glslang, Vulkan and OpenImageIO headers).
# hairpt is built inside it (chroot with /proc and /dev in a private mount namespace, so nothing stays mounted)
# from a copy of renderer_cpp/ and shaders/ in ROOT/opt/hairlook/src: the working tree's, or with
# HAIRLOOK_TRIXIE_REV=<commit> that commit's (git archive), into ROOT/opt/hairlook/build.
#
# The wrapper build-trixie/hairpt runs that binary on the HOST kernel and filesystem through the root's own
# dynamic loader (ROOT/lib64/ld-linux-x86-64.so.2 --library-path ROOT/... --inhibit-cache), with the Vulkan loader
# pointed at the root's lavapipe ICD only (build-trixie/lvp_icd.json, absolute library path) and implicit layers
# off. No chroot, no mounts, so it works as root and as any user who can read the root; paths (jobs, --out) mean
# the same as for build/hairpt (which renders prepared scenes only and starts no child process).
# Use it wherever build/hairpt goes:  HAIRLOOK_HAIRPT=$PWD/build-trixie/hairpt .venv/bin/hairlook render ...
#
# Creating the root needs root (mmdebstrap/debootstrap, chroot). Idempotent: an existing, complete root (stamp
# file) is reused; a partial one is removed and made again. Remove the root directory to start over.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
ROOT="${HAIRLOOK_TRIXIE_ROOT:-/work/.cache/trixie-root}"
OUTDIR="${HAIRLOOK_TRIXIE_OUT:-$REPO/build-trixie}"
MIRROR="${HAIRLOOK_TRIXIE_MIRROR:-http://deb.debian.org/debian}"
STAMP="$ROOT/.hairlook-trixie-root"
BUILD_IN_ROOT=/opt/hairlook/build
PACKAGES="ca-certificates cmake ninja-build g++ pkg-config glslang-tools libvulkan-dev libvulkan1
nlohmann-json3-dev libopenimageio-dev"
BACKPORTS="mesa-vulkan-drivers"
ARCH_LIB=x86_64-linux-gnu

log() { printf 'trixie_runtime: %s\n' "$*" >&2; }
die() { log "error: $*"; exit 1; }

case "$ROOT" in
  "$REPO"|"$REPO"/*) die "HAIRLOOK_TRIXIE_ROOT ($ROOT) must not be inside the repository" ;;
esac

# Run a command in the root with /proc and /dev; a private mount namespace drops the mounts when the command
# ends, even if it fails.
in_root() {
  [ "$(id -u)" = 0 ] || die "building in the root needs root (chroot)"
  unshare --mount --propagation private -- /bin/sh -ec '
    root=$1; shift
    mkdir -p "$root/proc" "$root/dev"
    mount -t proc proc "$root/proc"
    mount --rbind /dev "$root/dev"
    exec chroot "$root" /usr/bin/env -i PATH=/usr/local/bin:/usr/bin:/bin HOME=/root LANG=C.UTF-8 "$@"
  ' sh "$ROOT" "$@"
}

make_root() {
  if [ -f "$STAMP" ]; then
    log "root $ROOT exists ($(cat "$STAMP"))"
    return
  fi
  [ "$(id -u)" = 0 ] || die "creating the root needs root (mmdebstrap/debootstrap); run as root once"
  if [ -e "$ROOT" ]; then
    log "removing the incomplete root $ROOT"
    rm -rf --one-file-system "$ROOT"
  fi
  mkdir -p "$(dirname "$ROOT")"
  local t0; t0=$(date +%s)
  local sources="deb $MIRROR trixie main
deb $MIRROR trixie-updates main
deb $MIRROR trixie-backports main"
  if command -v mmdebstrap >/dev/null; then
    log "mmdebstrap trixie into $ROOT"
    mmdebstrap --mode=root --variant=apt --skip=cleanup/apt/lists \
      --include="$(echo $PACKAGES | tr ' ' ',')" \
      --customize-hook='chroot "$1" apt-get -y -q -t trixie-backports install --no-install-recommends '"$BACKPORTS" \
      --customize-hook='chroot "$1" apt-get clean' \
      trixie "$ROOT" - <<<"$sources"
  else
    command -v debootstrap >/dev/null || apt-get install -y -q debootstrap
    log "debootstrap trixie into $ROOT"
    debootstrap --variant=minbase trixie "$ROOT" "$MIRROR"
    printf '%s\n' "$sources" >"$ROOT/etc/apt/sources.list"
    in_root apt-get update -q
    in_root apt-get -y -q install --no-install-recommends $PACKAGES
    in_root apt-get -y -q -t trixie-backports install --no-install-recommends $BACKPORTS
    in_root apt-get clean
  fi
  local mesa; mesa=$(chroot "$ROOT" dpkg-query -W -f='${Version}' mesa-vulkan-drivers)
  echo "trixie, mesa-vulkan-drivers $mesa, made $(date -u +%FT%TZ) in $(( $(date +%s) - t0 )) s" >"$STAMP"
  log "root made: $(cat "$STAMP"); $(du -sh --one-file-system "$ROOT" | cut -f1) on disk"
}

build_hairpt() {
  [ -f "$STAMP" ] || die "no root at $ROOT (run scripts/trixie_runtime.sh first)"
  local src="$ROOT/opt/hairlook/src"
  rm -rf "$src"; mkdir -p "$src"
  if [ -n "${HAIRLOOK_TRIXIE_REV:-}" ]; then
    git -C "$REPO" archive "$HAIRLOOK_TRIXIE_REV" renderer_cpp shaders | tar -x -C "$src"
    echo "$(git -C "$REPO" rev-parse "$HAIRLOOK_TRIXIE_REV")" >"$src/REVISION"
  else
    tar -C "$REPO" -c renderer_cpp shaders | tar -x -C "$src"
    echo "working tree of $(git -C "$REPO" rev-parse HEAD 2>/dev/null || echo unknown)" >"$src/REVISION"
  fi
  log "building hairpt in the root ($BUILD_IN_ROOT) from $(cat "$src/REVISION")"
  in_root /bin/sh -ec "
    cmake -S /opt/hairlook/src/renderer_cpp -B $BUILD_IN_ROOT -G Ninja -DCMAKE_BUILD_TYPE=Release >/dev/null
    cmake --build $BUILD_IN_ROOT"
}

write_wrapper() {
  mkdir -p "$OUTDIR"
  local lvp="$ROOT/usr/lib/$ARCH_LIB/libvulkan_lvp.so"
  [ -f "$lvp" ] || die "$lvp missing (mesa-vulkan-drivers not installed in the root?)"
  # Library path: the multiarch and plain lib directories, preceded by the directories that the root's
  # absolute library symlinks (alternatives: libblas.so.3, liblapack.so.3) lead to, resolved INSIDE the root;
  # followed from the host they would reach the host's (bookworm) libraries.
  local libpath="" d alt="/usr/lib/$ARCH_LIB/blas /usr/lib/$ARCH_LIB/lapack"   # without root: the known ones
  if [ "$(id -u)" = 0 ]; then
    alt=$(chroot "$ROOT" /bin/sh -c 'for l in /usr/lib/'$ARCH_LIB'/*.so* /usr/lib/*.so*; do
            [ -L "$l" ] && case $(readlink "$l") in /*) dirname "$(readlink -f "$l")";; esac; done; true' | sort -u)
  fi
  for d in $alt /usr/lib/$ARCH_LIB /usr/lib; do
    libpath="$libpath${libpath:+:}\$R$d"
  done
  # The root's ICD manifest with its library as an absolute path into the root.
  sed "s|\"library_path\": *\"[^\"]*\"|\"library_path\": \"$lvp\"|" \
    "$(ls "$ROOT"/usr/share/vulkan/icd.d/lvp_icd*.json | head -n1)" >"$OUTDIR/lvp_icd.json"
  cat >"$OUTDIR/hairpt" <<EOF
#!/bin/sh
# hairpt built in the trixie root $ROOT, run with its Mesa (lavapipe) through its dynamic loader.
# Written by scripts/trixie_runtime.sh; same arguments as hairpt.
R='$ROOT'
D='$OUTDIR'
L="$libpath"
export VK_DRIVER_FILES="\$D/lvp_icd.json" VK_ICD_FILENAMES="\$D/lvp_icd.json" VK_LOADER_LAYERS_DISABLE='~implicit~'
export HAIRLOOK_SHADER_DIR="\${HAIRLOOK_SHADER_DIR:-\$R$BUILD_IN_ROOT/shaders}"
exec "\$R/lib64/ld-linux-x86-64.so.2" --inhibit-cache --library-path "\$L" "\$R$BUILD_IN_ROOT/hairpt" "\$@"
EOF
  chmod +x "$OUTDIR/hairpt"
  log "wrapper: $OUTDIR/hairpt"
}

case "${1:-all}" in
  all) make_root; build_hairpt; write_wrapper; "$OUTDIR/hairpt" devices ;;
  root) make_root ;;
  build) build_hairpt; write_wrapper ;;
  wrapper) write_wrapper ;;
  check) "$OUTDIR/hairpt" devices ;;
  *) die "usage: $0 [all|root|build|wrapper|check]" ;;
esac
