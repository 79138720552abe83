#!/usr/bin/env bash
# Fetch a software Vulkan driver (Mesa lavapipe from the bookworm-backports suite) into a project
# folder, without touching the system's apt sources. SAPIEN 3 rejects Debian 12's stock lavapipe
# (no descriptorBindingPartiallyBound); Mesa 25 from backports works.
# Usage: tmsp_gym/fetch_vulkan.sh [DEST]   (default: .vulkan; tmsp-setup-vulkan runs it into the
# per-user folder tmsp_gym.vulkan looks in)   Idempotent.
set -euo pipefail
dest=$(realpath -m "${1:-.vulkan}")
icd="$dest/lvp_icd.json"
if [ -f "$icd" ] && [ -f "$(python3 -c 'import json,sys;print(json.load(open(sys.argv[1]))["ICD"]["library_path"])' "$icd")" ]; then
  echo "vulkan: $icd already present"; exit 0
fi
command -v apt-get >/dev/null || { echo "vulkan: apt-get not found; install a Vulkan driver with descriptorBindingPartiallyBound (Mesa >= 24 lavapipe) and set VK_ICD_FILENAMES" >&2; exit 1; }

# Reuse the mirror this machine's own apt sources name, for the backports suite.
mirror=$(grep -hoE '^(URIs:|deb) +[^ ]+' /etc/apt/sources.list.d/*.sources /etc/apt/sources.list 2>/dev/null \
  | grep -v security | awk '{print $2}' | grep -E '/debian/?$' | head -n 1 || true)
[ -n "$mirror" ] || { echo "vulkan: no Debian mirror found in /etc/apt sources" >&2; exit 1; }
codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-bookworm}")

work="$dest/.apt"
mkdir -p "$work/lists/partial" "$work/cache/archives/partial" "$work/debs"
echo "deb $mirror ${codename}-backports main" > "$work/sources.list"
echo "deb $mirror ${codename} main" >> "$work/sources.list"
apt_opts=(-o "Dir::Etc::SourceList=$work/sources.list" -o "Dir::Etc::SourceParts=/dev/null"
          -o "Dir::State::Lists=$work/lists" -o "Dir::Cache=$work/cache" -o "Debug::NoLocking=1")
apt-get "${apt_opts[@]}" -qq update
cd "$work/debs"
apt-get "${apt_opts[@]}" -qq download "mesa-vulkan-drivers/${codename}-backports"
deb=$(ls mesa-vulkan-drivers_*.deb | head -n 1)
root="$dest/root"
rm -rf "$root.tmp" && dpkg -x "$deb" "$root.tmp" && rm -rf "$root" && mv "$root.tmp" "$root"

lib=$(find "$root" -name 'libvulkan_lvp.so' | head -n 1)
[ -n "$lib" ] || { echo "vulkan: libvulkan_lvp.so not found in $deb" >&2; exit 1; }
# The driver links system libraries (libLLVM-15, libxcb-*, ...) that a minimal image may lack.
missing=$(ldd "$lib" | awk '/not found/{print $1}')
if [ -n "$missing" ]; then
  echo "vulkan: the driver needs libraries this system lacks: $missing" >&2
  echo "vulkan: install them with: apt-get install $(dpkg-deb -f "$deb" Depends | sed -E 's/ *\([^)]*\)//g; s/,/ /g')" >&2
  exit 1
fi
cat > "$icd.tmp" <<JSON
{"file_format_version": "1.0.0", "ICD": {"library_path": "$lib", "api_version": "1.3.0"}}
JSON
mv "$icd.tmp" "$icd"
echo "vulkan: wrote $icd"
