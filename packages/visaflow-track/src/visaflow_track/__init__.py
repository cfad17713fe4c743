"""visaflow-track: point sampling in masks, point trackers (lk, cotracker, static) and TAP-Vid metrics.

`sample_points` is visaflow_core.sampling's, the one sampler every package uses (re-exported here).

Usable alone (core + numpy + OpenCV):

    from visaflow_core import registry
    from visaflow_track import sample_points
    queries = sample_points(masks, 256)                     # masks bool (K, H, W) -> (N, 3) (t, x, y)
    tracks = registry.create("tracker", "lk").track(video, queries)   # Tracks (T, N, 2), (T, N)
"""

from importlib.metadata import PackageNotFoundError, version

from visaflow_core.sampling import sample_points

from visaflow_track.metrics import THRESHOLDS, tapvid_metrics

try:
    __version__ = version("visaflow-track")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0"

__all__ = ["THRESHOLDS", "sample_points", "tapvid_metrics"]
