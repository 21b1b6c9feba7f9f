#!/usr/bin/env bash
# System libraries the Python packages need: libusb (Open3D imports it), EGL/Mesa (headless
# rendering through pyrender). Installed with apt-get where we are root; otherwise the exact
# command is printed.
set -u
need=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || need+=(libusb-1.0-0)
ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || need+=(libegl1)
ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so.0' || need+=(libegl-mesa0)
ldconfig -p 2>/dev/null | grep -q 'libgomp.so.1' || need+=(libgomp1)
[ -e /usr/lib/x86_64-linux-gnu/dri/swrast_dri.so ] || [ -e /usr/lib/aarch64-linux-gnu/dri/swrast_dri.so ] || need+=(libgl1-mesa-dri)
ldconfig -p 2>/dev/null | grep -q 'libGL.so.1' || need+=(libgl1)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  echo "installing system packages: ${need[*]}"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}") >/dev/null || {
    echo "apt-get install failed; run: apt-get update && apt-get install -y ${need[*]}" >&2; exit 1; }
else
  echo "bopbench needs system packages: ${need[*]}" >&2
  echo "run as root: apt-get update && apt-get install -y ${need[*]}" >&2
  exit 1
fi
