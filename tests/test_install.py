"""The installed environment: exactly one OpenCV distribution provides `cv2`.

opencv-python, opencv-contrib-python and opencv-python-headless all write the same `cv2`
package; with two installed, which one is imported depends on the install order."""

from __future__ import annotations

from importlib import metadata


def _cv2_providers() -> list[str]:
    names = set()
    for dist in metadata.distributions():
        files = dist.files or []
        if any(str(f).replace("\\", "/").startswith("cv2/") for f in files):
            names.add(dist.metadata["Name"].lower())
    return sorted(names)


def test_opencv_python_headless_is_the_only_cv2_provider():
    assert _cv2_providers() == ["opencv-python-headless"]
