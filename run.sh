#!/usr/bin/env bash
# Set-up and entry point for a fresh Debian/Ubuntu machine with Python 3.10+.
#   ./run.sh demo    set up, then generate a synthetic sequence, run SLAM on it, evaluate it
#   ./run.sh test    set up, then run the whole test suite (in a real ROS 2 environment when
#                    there is one: /opt/ros/jazzy, else the underlay built from ../shared/ros2)
#   ./run.sh setup   set up only
# Set-up is idempotent: Debian libraries only when missing, the virtual env (.venv) once, and
# the Python packages again only when setup.py or a native helper's source changes (the
# editable install builds each kinect_slam/*/_*_native.cpp, with its headers _*.h, into a
# _*_native*.so beside it), or when a helper is missing or did not load after the last install.
set -euo pipefail
cd "$(dirname "$0")"
ROOT=$PWD
VENV=${KINECT_SLAM_VENV:-$ROOT/.venv}
PYTHON=${PYTHON:-python3}

as_root() { if [ "$(id -u)" = 0 ]; then "$@"; else sudo "$@"; fi; }

debian_libraries() {
  # open3d's wheel links libusb, libGL and libgomp; g++ builds the native helpers, and the PNG
  # decoder's opens libdeflate; venv needs python3-venv on Debian
  local wanted=(libusb-1.0-0 libgl1 libgomp1 g++ libdeflate0) missing=()
  command -v dpkg-query >/dev/null || return 0
  for package in "${wanted[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q 'install ok installed' \
      || missing+=("$package")
  done
  if ! "$PYTHON" -c 'import ensurepip, venv' 2>/dev/null; then
    missing+=("python3-venv")
  fi
  if [ ${#missing[@]} -gt 0 ]; then
    echo "installing Debian packages: ${missing[*]}"
    as_root apt-get update -qq
    DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
}

python_packages() {
  if [ ! -x "$VENV/bin/python" ]; then
    echo "creating virtual environment $VENV"
    "$PYTHON" -m venv "$VENV"
  fi
  local stamp="$VENV/.kinect_slam-installed" want helpers sources
  sources=$(ls kinect_slam/*/_*_native.cpp | wc -l)
  want=$(cat setup.py $( (ls kinect_slam/*/_*_native.cpp kinect_slam/*/_*.h 2>/dev/null || true) \
    | sort) | sha256sum | cut -d' ' -f1)
  helpers=$( (ls kinect_slam/*/_*_native*.so 2>/dev/null || true) | wc -l)
  if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ] || [ "$helpers" -lt "$sources" ]; then
    echo "installing Python packages into $VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
    # a failed build must not leave an old one behind
    rm -f kinect_slam/*/_*_native*.so
    "$VENV/bin/python" -m pip install -q -e ".[test,ros,batch,viewer]"
    # pip reports nothing when an optional helper fails to build: check that each loads
    if "$VENV/bin/python" -c 'from kinect_slam.mapping import octree_native as o, cloud_native as c
from kinect_slam.frontend import gicp_native as g, refine_native as r, match_native as m
from kinect_slam.frontend import ransac_native as s
from kinect_slam.io import png_native as p
assert o.helper() and c.helper() and g.helper() and r.helper() and m.helper() and p.helper()
assert s.helper()' \
      2>/dev/null; then
      echo "$want" > "$stamp"
    else
      echo "warning: the native helpers did not build (is g++ installed?); the octree falls" \
           "back to pyoctomap's slower insertion, the map cloud to numpy, GICP to open3d's, the" \
           "refinement and RANSAC's scoring to numpy, the matching and PNG decoding to" \
           "OpenCV's, and ./run.sh tries again next time" >&2
    fi
  fi
}

setup() { debian_libraries; python_packages; }

test_tools() {
  # what the tests drive as a user would: a terminal (tmux) and a browser (Chromium); where
  # they cannot be installed, the tests that need them skip
  local wanted=(tmux chromium) missing=()
  command -v dpkg-query >/dev/null || return 0
  for package in "${wanted[@]}"; do
    dpkg-query -W -f='${Status}' "$package" 2>/dev/null | grep -q 'install ok installed' \
      || missing+=("$package")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "installing Debian packages for the tests: ${missing[*]}"
    { as_root apt-get update -qq && DEBIAN_FRONTEND=noninteractive \
        as_root apt-get install -y -qq "${missing[@]}" >/dev/null; } \
      || echo "warning: could not install ${missing[*]}; the tests that need them skip" >&2
  fi
}

ros_environment() {
  # The real colcon, ros2 CLI, launch, tf2 and octomap_msgs for the tests: /opt/ros/jazzy, else
  # the underlay ../shared/ros2 builds on top of the venv into .ros2-underlay (about 3 minutes
  # once; the script returns at once while its stamp is current). Sourced for pytest; its tests
  # skip when neither exists.
  local setup_file="" underlay="$ROOT/.ros2-underlay"
  if [ -f /opt/ros/jazzy/setup.bash ]; then
    setup_file=/opt/ros/jazzy/setup.bash
  elif [ -x "$ROOT/../shared/ros2/build-underlay.sh" ]; then
    "$ROOT/../shared/ros2/build-underlay.sh" "$VENV" "$underlay" \
      || { echo "error: the ROS 2 underlay did not build, see $underlay/build.log" >&2; exit 1; }
    setup_file=$underlay/setup.bash
  fi
  if [ -n "$setup_file" ]; then
    set +u; . "$setup_file"; set -u
    export KINECT_SLAM_ROS_SETUP=$setup_file  # the tests fail, not skip, if it did not work
  fi
}

case "${1:-}" in
  setup) setup ;;
  demo) setup; shift; exec "$VENV/bin/python" -m kinect_slam demo "$@" ;;
  test) setup; test_tools; ros_environment; shift
        # arguments name what to run (default: testpaths of setup.cfg, the whole suite)
        exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider "$@" ;;
  *) echo "usage: ./run.sh demo [DIR] | test [pytest args] | setup" >&2; exit 2 ;;
esac
