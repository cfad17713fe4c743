"""Built-in visaflow-track plugins: trackers `lk`, `cotracker` and `static`.

Factories import their modules lazily so that `visaflow plugins list` never loads OpenCV or torch.
"""

from __future__ import annotations

from visaflow_core import hookimpl


def _lk(**options):
    from visaflow_track.lk import LKTracker

    return LKTracker(**options)


def _cotracker(**options):
    from visaflow_track.cotracker import CoTrackerTracker

    return CoTrackerTracker(**options)


def _static(**options):
    from visaflow_track.static import StaticTracker

    return StaticTracker(**options)


@hookimpl
def register_trackers(register):
    """lk (OpenCV Lucas-Kanade, CPU), cotracker (CoTracker3, needs the cotracker package), static (ablation)."""
    register("lk", _lk)
    register("cotracker", _cotracker)
    register("static", _static)
