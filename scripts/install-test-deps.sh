#!/usr/bin/env bash
# System packages the test suite needs: Mesa for MuJoCo's headless EGL rendering and Debian's Chromium
# for the browser tests (Playwright drives /usr/bin/chromium; it never downloads a browser); e2fsprogs' chattr
# for the bad-input cases of an immutable output directory.
set -euo pipefail
need=()
[ -x /usr/bin/chromium ] || need+=(chromium)
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 e2fsprogs; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ] && ! command -v sudo >/dev/null 2>&1; then
  echo "capsviz tests need these Debian packages: ${need[*]} (install them as root)." >&2
  exit 1
fi
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO=sudo
echo "capsviz: installing ${need[*]}"
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need[@]}" >/dev/null
