#!/usr/bin/env bash
# System libraries the software Vulkan driver links against; installed only when missing.
set -euo pipefail
pkgs=(libvulkan1 libllvm15 libdrm-amdgpu1 libdrm2 libelf1 libexpat1 libwayland-client0 libx11-xcb1
      libxcb-dri3-0 libxcb-present0 libxcb-randr0 libxcb-shm0 libxcb-sync1 libxcb-xfixes0 libxcb1
      libxshmfence1 libzstd1 zlib1g)
need=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || need+=("$p"); done
[ ${#need[@]} -eq 0 ] && { echo "system: libraries present"; exit 0; }
command -v apt-get >/dev/null || { echo "system: missing ${need[*]} and no apt-get" >&2; exit 1; }
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
