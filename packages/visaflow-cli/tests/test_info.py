"""`visaflow info` reports the cv2 that is imported, not a hard-coded wheel name."""

import json
from importlib.metadata import packages_distributions

import cv2
from click.testing import CliRunner
from visaflow_cli.commands import plugins
from visaflow_cli.main import cli


def test_opencv_summary_names_the_wheel_that_owns_the_loaded_binary():
    summary = plugins.opencv_summary()
    installed = sorted(set(packages_distributions()["cv2"]))
    assert summary["version"] == cv2.__version__
    assert summary["distribution"] in installed and summary["installed"] == ", ".join(installed)
    assert summary["gui"] == "NONE" and summary["distribution"] == "opencv-python-headless"
    assert plugins._binary_owner(["numpy"]) is None  # a wheel without cv2/ owns nothing


def test_info_json_carries_the_opencv_report(monkeypatch):
    monkeypatch.setattr(plugins, "render_backends", dict)  # the render probes are not what is tested here
    result = CliRunner().invoke(cli, ["info", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["opencv"] == plugins.opencv_summary()
    assert int(report["optional"]["transformers"].split(".")[0]) >= 5
