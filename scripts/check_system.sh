#!/usr/bin/env bash
# Checks the system libraries keyloc needs and names the Debian package of each one missing.
# Run as root (as CI is), it installs them with apt-get; otherwise it prints the command and fails.
set -u
missing=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1"; }

have_lib 'libEGL.so.1' || missing+=(libegl1)
[ -e /usr/share/glvnd/egl_vendor.d/50_mesa.json ] || missing+=(libegl-mesa0)
ls /usr/lib/*/dri/swrast_dri.so /usr/lib/*/dri/kms_swrast_dri.so >/dev/null 2>&1 || missing+=(libgl1-mesa-dri)
have_lib 'libGL.so.1' || missing+=(libgl1)
have_lib 'libOSMesa.so' || missing+=(libosmesa6)          # the fallback GL platform (tested)
[ -e /usr/include/zmq.h ] || missing+=(libzmq3-dev)        # the C client test
command -v pkg-config >/dev/null 2>&1 || missing+=(pkg-config)
command -v gcc >/dev/null 2>&1 || missing+=(gcc)
[ -x /usr/bin/chromium ] || missing+=(chromium)            # the web form's browser tests

if [ ${#missing[@]} -eq 0 ]; then
  echo "system libraries: ok"
  exit 0
fi
echo "keyloc needs these Debian packages: ${missing[*]}"
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "running as root: installing them with apt-get"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq && apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null \
    && { echo "installed: ${missing[*]}"; exit 0; }
  echo "apt-get install failed" >&2
  exit 1
fi
echo "install them with: sudo apt-get install ${missing[*]}" >&2
exit 1
