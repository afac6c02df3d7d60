#!/usr/bin/env bash
# Build the hairlook images (`make images`): each one's build time and size, one line each.
#
#   scripts/images.sh                      # api, worker, worker-nvidia
#   scripts/images.sh worker redis         # some of them; redis and postgres are the stand-ins below
#
# Images: api (docker/Dockerfile.api), worker (Dockerfile.worker, lavapipe), worker-nvidia
# (Dockerfile.worker-nvidia), and the stand-ins for compose.yaml's registry images where no registry can be
# reached: redis (Dockerfile.redis: Debian 12's redis-server) and postgres (Dockerfile.postgres: Debian 12's
# PostgreSQL 15); docker/compose.local.yaml points the stack at them. Tags: hairlook-<name>:<version of
# pyproject.toml>.
#
# The base (the Dockerfiles' BASE_IMAGE): HAIRLOOK_BASE_IMAGE when set (`registry` keeps the Dockerfiles'
# default, debian:12.11@sha256:..., for an engine that can pull it); else the local base of
# docker/base-image.lock, built with scripts/base_image.sh first when the engine lacks it.
#
# The engine: scripts/engine.sh (HAIRLOOK_ENGINE=podman|docker; the flags podman needs here, documented there).
# HAIRLOOK_BUILD_CA: a CA bundle handed to pip as the build secret `ca-certificates` (for a TLS-inspecting
# proxy; default /etc/ssl/certs/ca-certificates.crt when it exists, `none` for none). HAIRLOOK_BUILD_ARGS: more
# build arguments (e.g. --no-cache). HAIRLOOK_IMAGES_REPORT: also write the lines as JSON to this file.
# HAIRLOOK_IMAGES_CONTEXT: another build context (a copy of the tree; the Dockerfiles are read from it too),
# HAIRLOOK_IMAGES_TAG: another tag than the version (tests/docker/test_images.py builds an edited copy so).
set -Eeuo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$HERE")"
ENGINE="$HERE/engine.sh"
cd "$ROOT"

version="$(sed -n 's/^version *= *"\(.*\)"/\1/p' pyproject.toml | head -n1)"
[ -n "$version" ] || { echo "no version in pyproject.toml" >&2; exit 1; }
version="${HAIRLOOK_IMAGES_TAG:-$version}"
context="${HAIRLOOK_IMAGES_CONTEXT:-$ROOT}"

names=("$@")
[ ${#names[@]} -gt 0 ] || names=(api worker worker-nvidia)
for n in "${names[@]}"; do
  [ -f "$context/docker/Dockerfile.$n" ] || { echo "no $context/docker/Dockerfile.$n" >&2; exit 2; }
done

# ---- the base
base_args=()
base="${HAIRLOOK_BASE_IMAGE:-}"
if [ "$base" = registry ]; then
  echo "base: the Dockerfiles' default (a registry)" >&2
else
  if [ -z "$base" ]; then
    base="$("$HERE/base_image.sh" --print)"
    if ! "$ENGINE" image exists "$base" 2>/dev/null && ! "$ENGINE" image inspect "$base" >/dev/null 2>&1; then
      echo "base: $base is not in the engine; building it (scripts/base_image.sh)" >&2
      base="$("$HERE/base_image.sh" | tail -n1)"
    fi
  fi
  echo "base: $base" >&2
  base_args=(--build-arg "BASE_IMAGE=$base")
fi

secret_args=()
ca="${HAIRLOOK_BUILD_CA:-/etc/ssl/certs/ca-certificates.crt}"
if [ "$ca" != none ] && [ -s "$ca" ]; then
  secret_args=(--secret "id=ca-certificates,src=$ca")
fi
extra=()
[ -z "${HAIRLOOK_BUILD_ARGS:-}" ] || read -r -a extra <<<"$HAIRLOOK_BUILD_ARGS"

logdir="${HAIRLOOK_IMAGES_LOG:-/var/tmp/hairlook-images}"
mkdir -p "$logdir"
report=()
for n in "${names[@]}"; do
  tag="hairlook-$n:$version"
  log="$logdir/$n.log"
  t0=$(date +%s.%N)
  if ! "$ENGINE" build "${base_args[@]}" "${secret_args[@]}" "${extra[@]}" -f "$context/docker/Dockerfile.$n" -t "$tag" "$context" \
      >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "$tag: build failed (log: $log)" >&2
    exit 1
  fi
  t1=$(date +%s.%N)
  size="$("$ENGINE" image inspect --format '{{.Size}}' "$tag")"
  id="$("$ENGINE" image inspect --format '{{.Id}}' "$tag")"
  secs="$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }')"
  mb="$(awk -v s="$size" 'BEGIN { printf "%.0f", s / 1e6 }')"
  printf '%-34s %6s MB  built in %6s s  (id %.12s, log %s)\n' "$tag" "$mb" "$secs" "${id#sha256:}" "$log"
  report+=("{\"image\": \"$tag\", \"size_bytes\": $size, \"build_s\": $secs, \"id\": \"$id\"}")
done
if [ -n "${HAIRLOOK_IMAGES_REPORT:-}" ]; then
  (IFS=,; echo "[${report[*]}]") >"$HAIRLOOK_IMAGES_REPORT"
fi
