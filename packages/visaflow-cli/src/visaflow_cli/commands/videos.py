"""`visaflow videos generate`: hand-object interaction clips in Something-Something-V2's layout."""

from __future__ import annotations

from pathlib import Path

import click


def _size(value: str) -> tuple[int, int]:
    try:
        parts = [int(v) for v in value.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2 or min(parts) < 32:
        raise click.BadParameter(f"expected an int or HxW of at least 32 px (e.g. 200 or 240x320), got {value!r}")
    return parts[0], parts[1]


@click.group("videos")
def videos() -> None:
    """Source-domain videos: generate hand videos in SthV2's format."""


@videos.command("generate")
@click.option("--n", "n", type=click.IntRange(min=1), required=True, help="Number of clips.")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), required=True, help="Output folder.")
@click.option("--seed", default=0, show_default=True, help="Base seed; clip i depends only on (seed, i).")
@click.option("--val-fraction", default=0.1, show_default=True, type=click.FloatRange(0, 1, max_open=True),
              help="Fraction of clips written to validation.json.")
@click.option("--size", default="200", show_default=True, help="Frame size: an int (square) or HxW.")
@click.option("--fps", default=12.0, show_default=True, help="Frame rate (SthV2 is ~12 fps).")
@click.option("--min-frames", default=24, show_default=True)
@click.option("--max-frames", default=32, show_default=True)
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1),
              help="Rendering processes (the output is the same for any number).")
def generate(n: int, out: Path, seed: int, val_fraction: float, size: str, fps: float, min_frames: int,
             max_frames: int, workers: int) -> None:
    """Render N clips of a human hand manipulating objects, with labels, splits and entity masks.

    Writes <out>/<id>.webm, <id>.seg.npz, train.json, validation.json, labels.json, generator.json.
    Rerunning into the same folder with the same settings keeps the clips already written.
    """
    from visaflow_envs.videos import generate_videos

    try:
        summary = generate_videos(out, n, seed=seed, val_fraction=val_fraction, size=_size(size), fps=fps,
                                  frames=(min_frames, max_frames), workers=workers)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    click.echo(f"wrote {summary['n']} clips to {out} (train {summary['train']}, validation {summary['validation']}; "
               f"rendered {summary['rendered']}, reused {summary['reused']}) in {summary['seconds']:.1f} s")


COMMANDS = [videos]
