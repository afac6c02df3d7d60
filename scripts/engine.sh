#!/usr/bin/env bash
# The container engine with the flags this machine needs:   scripts/engine.sh <engine arguments...>
# (scripts/base_image.sh, scripts/images.sh, `make images` and tests/docker/test_images.py run it).
#
# HAIRLOOK_ENGINE picks the engine: podman (the default where it is installed) or docker. Docker gets the
# arguments unchanged. Podman gets, where needed:
#
# * --runtime runc (global), on hosts whose cgroups are v1 or hybrid (/sys/fs/cgroup is not cgroup2fs): crun,
#   podman's default OCI runtime, refuses to start containers there;
# * --ulimit nofile=1024:1024 --ulimit nproc=4096:4096 on `run`, `create` and `build`, where this process'
#   hard limits are below podman's defaults for root containers (nofile 1048576): the container's rlimits
#   cannot be raised above the host's and podman does not lower them by itself;
# * --format docker on `build`: podman writes OCI images by default, and the OCI image format has no HEALTHCHECK
#   (podman drops it with a warning); the Docker format keeps it.
#
# HAIRLOOK_ENGINE_FLAGS (global flags) and HAIRLOOK_ENGINE_ULIMITS (the --ulimit flags) replace the detected
# values when set (set them empty to pass none). `scripts/engine.sh --explain` prints what it would add.
set -Eeuo pipefail

engine="${HAIRLOOK_ENGINE:-}"
if [ -z "$engine" ]; then
  if command -v podman >/dev/null 2>&1; then engine=podman; else engine=docker; fi
fi

global=()
ulimits=()
if [ "$(basename "$engine")" = podman ]; then
  if [ -n "${HAIRLOOK_ENGINE_FLAGS+set}" ]; then
    read -r -a global <<<"$HAIRLOOK_ENGINE_FLAGS"
  elif [ "$(stat -fc %T /sys/fs/cgroup 2>/dev/null)" != cgroup2fs ] && command -v runc >/dev/null 2>&1; then
    global=(--runtime runc)
  fi
  if [ -n "${HAIRLOOK_ENGINE_ULIMITS+set}" ]; then
    read -r -a ulimits <<<"$HAIRLOOK_ENGINE_ULIMITS"
  else
    hard_nofile="$(ulimit -Hn)"
    if [ "$hard_nofile" != unlimited ] && [ "$hard_nofile" -lt 1048576 ]; then
      ulimits=(--ulimit nofile=1024:1024 --ulimit nproc=4096:4096)
    fi
  fi
fi

if [ "${1:-}" = --explain ]; then
  echo "engine: $engine"
  echo "global flags: ${global[*]:-(none)}"
  echo "run/create/build flags: ${ulimits[*]:-(none)}"
  [ "$(basename "$engine")" = podman ] && echo "build flags: --format docker"
  exit 0
fi

sub="${1:-}"
[ $# -gt 0 ] && shift
case "$sub" in
  run | create)
    exec "$engine" "${global[@]}" "$sub" "${ulimits[@]}" "$@" ;;
  build)
    extra=()
    [ "$(basename "$engine")" = podman ] && extra=(--format docker)
    exec "$engine" "${global[@]}" build "${extra[@]}" "${ulimits[@]}" "$@" ;;
  "")
    exec "$engine" "${global[@]}" ;;
  *)
    exec "$engine" "${global[@]}" "$sub" "$@" ;;
esac
