#!/usr/bin/env bash
# System packages for hairlook on Debian 12 (bookworm). Idempotent: does nothing when all is installed.
# lavapipe with ray tracing needs Mesa >= 24.3 (intersection shaders), which bookworm-backports provides (25.0.x).
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

BACKPORTS_LIST=/etc/apt/sources.list.d/hairlook-bookworm-backports.sources
PKGS_MAIN=(cmake ninja-build g++ pkg-config libvulkan-dev vulkan-tools glslang-tools spirv-tools
           libopenimageio-dev openimageio-tools nlohmann-json3-dev vulkan-validationlayers
           redis-server postgresql chromium chromium-driver wrk)
PKGS_BACKPORTS=(mesa-vulkan-drivers)

need=0
for p in "${PKGS_MAIN[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || need=1
done
mesa_ver=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
case "$mesa_ver" in
  2[5-9].*|[3-9][0-9].*) ;;
  *) need=1 ;;
esac
if [ "$need" -eq 0 ]; then
  echo "setup_system: all system packages present (mesa-vulkan-drivers $mesa_ver)"
  exit 0
fi

if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
  echo "setup_system: adding bookworm-backports"
  $SUDO tee "$BACKPORTS_LIST" >/dev/null <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends "${PKGS_MAIN[@]}"
$SUDO apt-get install -y -qq --no-install-recommends -t bookworm-backports "${PKGS_BACKPORTS[@]}"
echo "setup_system: mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)"
