#!/usr/bin/env bash
# The plugin and pipeline tests once more, in an environment pinned like Pupil Capture 3.6's own Python:
# numpy<2 (Pupil's prebuilt extensions need it) and opencv-python-headless 4.8.1.78 (Pupil ships OpenCV 4.8, whose
# ArUco API is cv2.aruco.ArucoDetector). Builds its own venv from the repo's files; the lead's .ci/run calls it.
#   PUPIL_COMPAT_VENV  where to build the venv (default .venv-pupil in the repo)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${PUPIL_COMPAT_VENV:-.venv-pupil}
PINS=$(mktemp)
trap 'rm -f "$PINS"' EXIT
printf 'numpy<2\nopencv-python-headless==4.8.1.78\n' >"$PINS"

python3 -m venv "$VENV"
. "$VENV/bin/activate"
python -m pip install -q --upgrade pip
python -m pip install -q -c "$PINS" -e '.[test]'
python - <<'PY'
import cv2, numpy
assert numpy.__version__.startswith("1."), f"numpy {numpy.__version__} is not Pupil's numpy<2"
assert cv2.__version__.startswith("4.8."), f"OpenCV {cv2.__version__} is not Pupil's 4.8"
assert hasattr(cv2.aruco, "ArucoDetector"), "OpenCV 4.8 must have cv2.aruco.ArucoDetector"
print(f"Pupil-pinned environment: numpy {numpy.__version__}, OpenCV {cv2.__version__}")
PY

# Plugins first, then the core stages they drive (only the files that exist in this checkout).
TESTS=()
for f in tests/test_capture_plugin.py tests/test_eye_plugin.py tests/test_player_plugin.py \
         tests/test_plugin_settings.py tests/test_realsense_source.py tests/test_install_plugin.py \
         tests/test_pipeline*.py tests/test_localization*.py tests/test_markers.py tests/test_marker_depth.py \
         tests/test_camera.py tests/test_eye_openness.py tests/test_eye_events.py tests/test_blink_detector.py \
         tests/test_gaze_intersection.py tests/test_recording_depth.py; do
    [ -f "$f" ] && TESTS+=("$f")
done
python -m pytest -q -p no:cacheprovider -n 2 "${TESTS[@]}"
