"""visaflow-cli: the `visaflow` command composing every stage by plugin name."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("visaflow-cli")
except PackageNotFoundError:  # pragma: no cover
    __version__ = "0.0.0"
