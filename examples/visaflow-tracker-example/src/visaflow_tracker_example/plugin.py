"""Entry-point module: registers the `phasecorr` tracker and a `visaflow phasecorr-shift` command. Keep imports
here light; build in the factory (and import heavy libraries inside the command)."""

from __future__ import annotations

from visaflow_core import hookimpl


def _phasecorr(**options):
    from visaflow_tracker_example.tracker import PhaseCorrelationTracker

    return PhaseCorrelationTracker(**options)


@hookimpl
def register_trackers(register):
    """phasecorr: one global translation per frame by phase correlation (a minimal example tracker)."""
    register("phasecorr", _phasecorr)


@hookimpl
def register_commands(cli):
    """`visaflow phasecorr-shift VIDEO`: the global shift phasecorr measures between consecutive frames."""
    import click

    @cli.command("phasecorr-shift")
    @click.argument("video", type=click.Path(exists=True, dir_okay=False))
    def phasecorr_shift(video):
        """Print the (dx, dy) pixel shift between consecutive frames of VIDEO, by phase correlation."""
        import numpy as np
        from visaflow_core.video import read_video

        from visaflow_tracker_example.tracker import PhaseCorrelationTracker

        frames = read_video(video)
        centre = np.array([[0, frames.shape[2] / 2, frames.shape[1] / 2]], np.float32)
        points = PhaseCorrelationTracker().track(frames, centre).points[:, 0]
        for t, (dx, dy) in enumerate(np.diff(points, axis=0), start=1):
            click.echo(f"{t}: {dx:+.2f} {dy:+.2f}")
