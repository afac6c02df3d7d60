#!/usr/bin/env bash
# Build the images' base, a Debian 12 (bookworm) minbase root file system, from a Debian mirror, for machines
# that cannot pull debian:12.11@sha256:... from a registry. The Dockerfiles take it as `--build-arg
# BASE_IMAGE=...` (their default stays the registry's pinned digest, so a real deployment is unchanged).
#
#   scripts/base_image.sh                 # build; check the result against docker/base-image.lock
#   scripts/base_image.sh --update-lock   # build from what the mirror has now and rewrite the lock
#   scripts/base_image.sh --print         # the BASE_IMAGE reference of the lock (nothing built)
#
# It is the official image's recipe: debuerreotype (the tool debian:* images are made with; Debian package
# `debuerreotype`) runs debootstrap --variant=minbase, applies the same minimizing configuration (apt's
# docker-clean and friends, policy-rc.d) and writes a reproducible tar (sorted, numeric owners, every time stamp
# clamped to the suite's Release date). The tar becomes one uncompressed layer with a fixed configuration
# (created = that date), loaded into the engine, so the same mirror state gives the same image digest on every
# machine and every run.
#
# Pinning. snapshot.debian.org is tried first (a pinned snapshot time is reproducible for ever); when it cannot
# be reached (the development machines: offline but for the package mirror), the pin is the mirror's
# dists/<suite>/InRelease: its Date and SHA-256 are recorded in the lock, and a build whose mirror serves another
# InRelease stops (a mirror keeps only the current point release, so the old state cannot be fetched again:
# --update-lock pins the new one). The lock also records the package list, the layer's SHA-256, the image ID
# and its manifest digest, and the reference the Dockerfiles are built from.
#
# Environment: HAIRLOOK_ENGINE (default: podman when installed, else docker), through scripts/engine.sh (which
# adds the flags this machine needs; it says which), HAIRLOOK_DEBIAN_MIRROR, HAIRLOOK_DEBIAN_SECURITY_MIRROR
# (default: those of this machine's apt sources, else deb.debian.org), HAIRLOOK_SNAPSHOT_TIME (a snapshot
# time, e.g. 20260711T101637Z, instead of the mirror; default: the Release date of the lock),
# HAIRLOOK_BASE_WORK (scratch, default /var/tmp/hairlook-base). Needs root (debootstrap), debuerreotype, curl.
set -Eeuo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$HERE")"
LOCK="$ROOT/docker/base-image.lock"
PACKAGES_FILE="$ROOT/docker/base-image.packages"
SUITE=bookworm
REPO=localhost/hairlook-base
ENGINE="$HERE/engine.sh"
WORK="${HAIRLOOK_BASE_WORK:-/var/tmp/hairlook-base}"

update_lock=
case "${1:-}" in
  "") ;;
  --update-lock) update_lock=1 ;;
  --print)
    # shellcheck disable=SC1090
    . "$LOCK"; echo "$BASE_IMAGE"; exit 0 ;;
  -h|--help) sed -n '2,/^set -E/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0 ;;
  *) echo "usage: $0 [--update-lock | --print]" >&2; exit 2 ;;
esac

log() { printf '[base_image] %s\n' "$*" >&2; }
die() { log "error: $*"; exit 1; }

[ "$(id -u)" = 0 ] || die "debootstrap needs root"
command -v debuerreotype-init >/dev/null || die "debuerreotype is not installed (apt-get install debuerreotype)"

# ---- the mirror: this machine's apt sources (deb822 or one-line), else deb.debian.org
apt_mirror() {   # $1: the path's last component (debian | debian-security)
  local uri
  uri="$(cat /etc/apt/sources.list.d/*.sources /etc/apt/sources.list 2>/dev/null \
    | grep -v '^\s*#' | grep -oE "https?://[^ ]+/$1/?( |$)" | head -n1 | tr -d ' ')" || true
  echo "${uri%/}"
}
MIRROR="${HAIRLOOK_DEBIAN_MIRROR:-$(apt_mirror debian)}"
MIRROR="${MIRROR:-http://deb.debian.org/debian}"
SECURITY_MIRROR="${HAIRLOOK_DEBIAN_SECURITY_MIRROR:-$(apt_mirror debian-security)}"
SECURITY_MIRROR="${SECURITY_MIRROR:-http://deb.debian.org/debian-security}"

locked() {   # the lock's value of $1 (empty when there is no lock)
  [ -f "$LOCK" ] || return 0
  sed -n "s/^$1=//p" "$LOCK" | head -n1 | sed "s/^'\(.*\)'$/\1/"
}

# ---- snapshot.debian.org, or the mirror's Release
snapshot_time="${HAIRLOOK_SNAPSHOT_TIME:-}"
if [ -z "$snapshot_time" ] && [ -n "$(locked SOURCE_DATE_EPOCH)" ]; then
  snapshot_time="$(date -u -d "@$(locked SOURCE_DATE_EPOCH)" +%Y%m%dT%H%M%SZ)"
fi
source_kind=mirror
if [ -n "$snapshot_time" ] && curl -fsS --max-time 15 -o /dev/null \
    "http://snapshot.debian.org/archive/debian/$snapshot_time/dists/$SUITE/Release" 2>/dev/null; then
  source_kind=snapshot
  log "snapshot.debian.org answers: building from snapshot $snapshot_time"
else
  log "snapshot.debian.org cannot be reached${snapshot_time:+ (tried $snapshot_time)}: pinning $MIRROR's Release"
fi

mkdir -p "$WORK"
# InRelease: the signed Release that debootstrap fetches and checks (it keeps it in the root file system)
release="$WORK/InRelease"
if [ "$source_kind" = snapshot ]; then
  curl -fsS --max-time 60 -o "$release" "http://snapshot.debian.org/archive/debian/$snapshot_time/dists/$SUITE/InRelease"
else
  curl -fsS --max-time 60 -o "$release" "$MIRROR/dists/$SUITE/InRelease" || die "cannot fetch $MIRROR/dists/$SUITE/InRelease"
fi
release_sha256="$(sha256sum "$release" | cut -d' ' -f1)"
release_date="$(sed -n 's/^Date: //p' "$release" | head -n1)"
release_version="$(sed -n 's/^Version: //p' "$release" | head -n1)"
epoch="$(date -u -d "$release_date" +%s)"
log "$SUITE $release_version, InRelease of $release_date (sha256 $release_sha256)"

if [ -f "$LOCK" ] && [ -z "$update_lock" ] && [ "$(locked INRELEASE_SHA256)" != "$release_sha256" ]; then
  die "the mirror serves another $SUITE InRelease than docker/base-image.lock pins
  lock:   $(locked RELEASE_VERSION), $(locked RELEASE_DATE), sha256 $(locked INRELEASE_SHA256)
  mirror: $release_version, $release_date, sha256 $release_sha256
A mirror keeps only the current point release and snapshot.debian.org cannot be reached, so the locked state
cannot be rebuilt here. Run scripts/base_image.sh --update-lock to pin the mirror's (then rebuild the images)."
fi

# ---- the root file system (debuerreotype, as the official images)
rootfs="$WORK/rootfs"
rm -rf "$rootfs"
t0=$(date +%s)
if [ "$source_kind" = snapshot ]; then
  debuerreotype-init "$rootfs" "$SUITE" "$snapshot_time" >"$WORK/debootstrap.log" 2>&1 \
    || { tail -n 30 "$WORK/debootstrap.log" >&2; die "debuerreotype-init failed"; }
else
  debuerreotype-init --non-debian "$rootfs" "$SUITE" "$MIRROR" >"$WORK/debootstrap.log" 2>&1 \
    || { tail -n 30 "$WORK/debootstrap.log" >&2; die "debuerreotype-init failed"; }
  # debuerreotype took the epoch from the mirror's InRelease: the same Release the lock pins?
  got="$(sha256sum "$rootfs"/var/lib/apt/lists/*_dists_"${SUITE}"_InRelease | cut -d' ' -f1)"
  [ "$got" = "$release_sha256" ] || die "the mirror changed during the build (InRelease $got): run it again"
fi
[ "$(cat "$rootfs/debuerreotype-epoch")" = "$epoch" ] || die "epoch mismatch: $(cat "$rootfs/debuerreotype-epoch") vs $epoch"
debuerreotype-minimizing-config "$rootfs"
# apt sources as in debian:12 (debian.sources: the suite, -updates, -security), on this machine's mirror
rm -f "$rootfs/etc/apt/sources.list"
cat >"$rootfs/etc/apt/sources.list.d/debian.sources" <<EOF
Types: deb
URIs: $MIRROR
Suites: $SUITE $SUITE-updates
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg

Types: deb
URIs: $SECURITY_MIRROR
Suites: $SUITE-security
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
EOF
chmod 0644 "$rootfs/etc/apt/sources.list.d/debian.sources"
chroot "$rootfs" dpkg-query -W -f '${binary:Package}=${Version}\n' | LC_ALL=C sort >"$WORK/packages"
rootfs_tar="$WORK/rootfs.tar"
debuerreotype-tar "$rootfs" "$rootfs_tar"
layer_sha="$(sha256sum "$rootfs_tar" | cut -d' ' -f1)"
layer_size="$(stat -c %s "$rootfs_tar")"
log "root file system: $(wc -l <"$WORK/packages") packages, layer $((layer_size / 1048576)) MiB, sha256 $layer_sha ($(($(date +%s) - t0)) s)"

# ---- an OCI image (and Docker archive) of that one layer with a fixed configuration
created="$(date -u -d "@$epoch" +%Y-%m-%dT%H:%M:%SZ)"
tag="$SUITE-$release_version"
[ "$source_kind" = snapshot ] && tag="$SUITE-$snapshot_time"
oci="$WORK/oci"
rm -rf "$oci"
mkdir -p "$oci/blobs/sha256"
cp "$rootfs_tar" "$oci/blobs/sha256/$layer_sha"
printf '%s' "{\"architecture\":\"amd64\",\"os\":\"linux\",\"created\":\"$created\",\
\"config\":{\"Env\":[\"PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin\"],\"Cmd\":[\"bash\"]},\
\"rootfs\":{\"type\":\"layers\",\"diff_ids\":[\"sha256:$layer_sha\"]},\
\"history\":[{\"created\":\"$created\",\"created_by\":\"scripts/base_image.sh: debuerreotype $SUITE $release_version ($source_kind)\"}]}" \
  >"$WORK/config.json"
config_sha="$(sha256sum "$WORK/config.json" | cut -d' ' -f1)"
mv "$WORK/config.json" "$oci/blobs/sha256/$config_sha"
printf '%s' "{\"schemaVersion\":2,\"mediaType\":\"application/vnd.oci.image.manifest.v1+json\",\
\"config\":{\"mediaType\":\"application/vnd.oci.image.config.v1+json\",\"digest\":\"sha256:$config_sha\",\"size\":$(stat -c %s "$oci/blobs/sha256/$config_sha")},\
\"layers\":[{\"mediaType\":\"application/vnd.oci.image.layer.v1.tar\",\"digest\":\"sha256:$layer_sha\",\"size\":$layer_size}]}" \
  >"$WORK/manifest.json"
manifest_sha="$(sha256sum "$WORK/manifest.json" | cut -d' ' -f1)"
manifest_size="$(stat -c %s "$WORK/manifest.json")"
mv "$WORK/manifest.json" "$oci/blobs/sha256/$manifest_sha"
printf '%s' '{"imageLayoutVersion":"1.0.0"}' >"$oci/oci-layout"
printf '%s' "{\"schemaVersion\":2,\"manifests\":[{\"mediaType\":\"application/vnd.oci.image.manifest.v1+json\",\
\"digest\":\"sha256:$manifest_sha\",\"size\":$manifest_size,\
\"annotations\":{\"org.opencontainers.image.ref.name\":\"$REPO:$tag\",\"io.containerd.image.name\":\"$REPO:$tag\"}}]}" \
  >"$oci/index.json"
# Docker (`docker load`) reads manifest.json; podman reads the OCI index
printf '%s' "[{\"Config\":\"blobs/sha256/$config_sha\",\"RepoTags\":[\"$REPO:$tag\"],\"Layers\":[\"blobs/sha256/$layer_sha\"]}]" \
  >"$oci/manifest.json"
archive="$WORK/hairlook-base.tar"
tar -C "$oci" --sort=name --numeric-owner --owner=0 --group=0 --mtime="@$epoch" -cf "$archive" .

# ---- load
"$ENGINE" load -i "$archive" >&2
image_id="$("$ENGINE" image inspect --format '{{.Id}}' "$REPO:$tag")"
image_id="sha256:${image_id#sha256:}"
[ "$image_id" = "sha256:$config_sha" ] || log "note: the engine names the image $image_id (config sha256:$config_sha)"
base_image="$REPO:$tag@sha256:$manifest_sha"

# ---- the lock: check it, or write it
write_lock() {
  {
    echo "# The local base image of docker/Dockerfile.* (BASE_IMAGE), written by scripts/base_image.sh --update-lock."
    echo "# SOURCE=mirror: pinned by the mirror's dists/$SUITE/InRelease (snapshot.debian.org could not be reached);"
    echo "# SOURCE=snapshot: by SNAPSHOT_TIME. Package list: docker/base-image.packages."
    echo "SUITE=$SUITE"
    echo "SOURCE=$source_kind"
    echo "MIRROR=$MIRROR"
    echo "SECURITY_MIRROR=$SECURITY_MIRROR"
    [ "$source_kind" = snapshot ] && echo "SNAPSHOT_TIME=$snapshot_time"
    echo "RELEASE_VERSION=$release_version"
    echo "RELEASE_DATE='$release_date'"
    echo "INRELEASE_SHA256=$release_sha256"
    echo "SOURCE_DATE_EPOCH=$epoch"
    echo "PACKAGES_SHA256=$(sha256sum "$WORK/packages" | cut -d' ' -f1)"
    echo "LAYER_SHA256=$layer_sha"
    echo "IMAGE_ID=sha256:$config_sha"
    echo "MANIFEST_DIGEST=sha256:$manifest_sha"
    echo "BASE_IMAGE=$base_image"
  } >"$LOCK"
  cp "$WORK/packages" "$PACKAGES_FILE"
}
if [ -n "$update_lock" ] || [ ! -f "$LOCK" ]; then
  write_lock
  log "wrote docker/base-image.lock and docker/base-image.packages"
else
  for key in LAYER_SHA256:$layer_sha IMAGE_ID:sha256:$config_sha MANIFEST_DIGEST:sha256:$manifest_sha; do
    want="$(locked "${key%%:*}")"
    if [ "$want" != "${key#*:}" ]; then
      diff <(cat "$PACKAGES_FILE") "$WORK/packages" >&2 || true
      die "not reproduced: ${key%%:*} ${key#*:}, the lock has $want"
    fi
  done
  log "reproduced docker/base-image.lock: layer, image ID and manifest digest are the same"
fi
log "image $base_image ($((layer_size / 1048576)) MiB), ID sha256:$config_sha"
echo "$base_image"
