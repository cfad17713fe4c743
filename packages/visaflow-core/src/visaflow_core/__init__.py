"""visaflow-core: the contracts, plugin registry and IO every visaflow stage shares."""

from importlib.metadata import PackageNotFoundError, version

from visaflow_core import registry
from visaflow_core.contracts import (
    Clip,
    Detection,
    Encoder,
    EntitySegmentation,
    Env,
    Featurizer,
    Grounder,
    LanguageEncoder,
    Policy,
    Segmenter,
    Tracker,
    TrackingSession,
    Tracks,
)
from visaflow_core.hookspecs import hookimpl, hookspec
from visaflow_core.weights import WeightsNotFoundError, load_pretrained, resolve_weights

try:
    __version__ = version("visaflow-core")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = [
    "Clip",
    "Detection",
    "Encoder",
    "EntitySegmentation",
    "Env",
    "Featurizer",
    "Grounder",
    "LanguageEncoder",
    "Policy",
    "Segmenter",
    "Tracker",
    "TrackingSession",
    "Tracks",
    "WeightsNotFoundError",
    "hookimpl",
    "hookspec",
    "load_pretrained",
    "registry",
    "resolve_weights",
]
