#!/usr/bin/env bash
# Install everything the test suite needs on a fresh Debian machine, then run the whole suite under Xvfb.
# Usage: bash scripts/test.sh [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian packages: a virtual X server and the xcb libraries Qt's xcb platform plugin needs
# (Qt + VTK cannot render with QT_QPA_PLATFORM=offscreen), plus Mesa for EGL/GL, and chromium, in which
# the `surgapp review --web` test opens the printed URL as a person would.
DEB_PACKAGES="xvfb xauth libxcb-icccm4 libxcb-keysyms1 libxcb-cursor0 libxcb-image0 libxcb-render-util0
  libxkbcommon-x11-0 libxcb-xinerama0 libxcb-shape0 libxcb-randr0 libxcb-xfixes0 libxcb-shm0 libxcb-sync1
  libxcb-xkb1 libegl1 libgl1 libglx-mesa0 libgl1-mesa-dri chromium"
missing=""
for p in $DEB_PACKAGES; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "Installing Debian packages:$missing"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends $missing
fi

python -m pip install -q -e ".[test]"

export MPLBACKEND=Agg
exec xvfb-run -a -s "-screen 0 1600x1000x24" python -m pytest "$@"
