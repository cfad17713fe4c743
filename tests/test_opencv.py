"""One OpenCV in the workspace: the headless wheel alone (groundingdino-py's opencv-python is excluded)."""

from importlib.metadata import PackageNotFoundError, version

import cv2


def _installed(name: str) -> bool:
    try:
        version(name)
    except PackageNotFoundError:
        return False
    return True


def test_exactly_one_opencv_wheel_the_headless_one():
    installed = [name for name in ("opencv-python", "opencv-python-headless") if _installed(name)]
    assert installed == ["opencv-python-headless"]


def test_cv2_is_built_without_a_gui():
    build = cv2.getBuildInformation()
    gui = [line.split(":", 1)[1].strip() for line in build.splitlines() if line.strip().startswith("GUI:")]
    assert gui == ["NONE"]
    assert not any(line.strip().startswith(("QT:", "GTK+:")) for line in build.splitlines())
