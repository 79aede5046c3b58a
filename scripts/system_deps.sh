#!/usr/bin/env bash
# System libraries the project needs: Mesa EGL for MuJoCo's headless rendering, Chromium for the
# viewer's browser test. Installs only what is missing, and only when run as root with apt.
set -euo pipefail
need=()
ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || need+=(libegl1)
ldconfig -p 2>/dev/null | grep -q 'libEGL_mesa.so.0' || need+=(libegl-mesa0 libgl1-mesa-dri)
ldconfig -p 2>/dev/null | grep -q 'libOSMesa' || need+=(libosmesa6)
ldconfig -p 2>/dev/null | grep -q 'libGL.so.1' || need+=(libgl1)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
if ((${#need[@]})); then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing system packages: ${need[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null && apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
  else
    echo "warning: missing system packages (${need[*]}); install them with your package manager" >&2
  fi
fi
