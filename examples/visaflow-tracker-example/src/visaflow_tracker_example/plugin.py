"""Entry-point module: registers the `phasecorr` tracker. Keep imports here light; build in the factory."""

from __future__ import annotations

from visaflow_core import hookimpl


def _phasecorr(**options):
    from visaflow_tracker_example.tracker import PhaseCorrelationTracker

    return PhaseCorrelationTracker(**options)


@hookimpl
def register_trackers(register):
    """phasecorr: one global translation per frame by phase correlation (a minimal example tracker)."""
    register("phasecorr", _phasecorr)
