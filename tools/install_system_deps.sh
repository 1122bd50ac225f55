#!/usr/bin/env bash
# Install the Debian packages the Python wheels need, only those that are missing.
#   libusb-1.0-0, libgl1, libgomp1, libegl1: Open3D and OpenCV shared-library dependencies
#   chromium: the headless browser the report test renders report.html in
#   libopengl0, libsm6, libice6, libx11-6, libxext6: what the pyorbslam3 wheel (make test, make peers) links
set -euo pipefail
need=()
for pkg in libusb-1.0-0 libgl1 libgomp1 libegl1 libglib2.0-0 chromium libopengl0 libsm6 libice6 libx11-6 libxext6; do
    dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -eq 0 ]; then
    exit 0
fi
echo "installing system packages: ${need[*]}"
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${need[@]}"
