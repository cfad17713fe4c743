"""`visaflow videos generate`: hand videos in Something-Something-V2's layout (SthV2-like scenes or the playtable's tasks)."""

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
@click.option("--kind", type=click.Choice(["sthv2", "playtable"]), default="sthv2", show_default=True,
              help="sthv2: a hand with everyday objects in SthV2-like scenes; playtable: a hand doing the "
                   "playtable's tasks (the robot's scripted expert moves the objects, the robot is hidden).")
@click.option("--seed", default=0, show_default=True, help="Base seed; clip i depends only on (seed, i).")
@click.option("--val-fraction", default=0.1, show_default=True, type=click.FloatRange(0, 1, max_open=True),
              help="Fraction of clips written to validation.json.")
@click.option("--size", default="200", show_default=True, help="Frame size: an int (square) or HxW.")
@click.option("--fps", type=float, default=None, help="sthv2: frame rate [12, SthV2's]. playtable: 30 / --stride.")
@click.option("--min-frames", type=int, default=None, help="sthv2: shortest clip [24].")
@click.option("--max-frames", type=int, default=None,
              help="sthv2: longest clip [32]. playtable: most frames a task may take [120].")
@click.option("--tasks", default=None, help="playtable: comma-separated CALVIN tasks [the 8 articulated ones].")
@click.option("--stride", default=None, type=click.IntRange(min=1),
              help="playtable: keep every stride-th 30 Hz control step [1, the robot demos' time scale].")
@click.option("--workers", default=1, show_default=True, type=click.IntRange(min=1),
              help="Rendering processes (the output is the same for any number).")
def generate(n: int, out: Path, kind: str, seed: int, val_fraction: float, size: str, fps: float | None,
             min_frames: int | None, max_frames: int | None, tasks: str | None, stride: int | None,
             workers: int) -> None:
    """Render N clips of a human hand manipulating objects, with labels, splits and entity masks.

    Writes <out>/<id>.webm, <id>.seg.npz, train.json, validation.json, labels.json, generator.json.
    Rerunning into the same folder with the same settings keeps the clips already written.
    """
    from visaflow_envs.videos import generate_videos

    options: dict = {}
    if kind == "sthv2":
        wrong = [flag for flag, value in (("--tasks", tasks), ("--stride", stride)) if value is not None]
        if wrong:
            raise click.UsageError(f"{', '.join(wrong)}: options of --kind playtable")
        options["fps"] = 12.0 if fps is None else fps
        options["frames"] = (24 if min_frames is None else min_frames, 32 if max_frames is None else max_frames)
    else:
        wrong = [flag for flag, value in (("--fps", fps), ("--min-frames", min_frames)) if value is not None]
        if wrong:
            raise click.UsageError(f"{', '.join(wrong)}: options of --kind sthv2 (playtable clips run at 30 / "
                                   "--stride fps for as long as the task takes)")
        options["stride"] = 1 if stride is None else stride
        if max_frames is not None:
            options["max_frames"] = max_frames
        if tasks is not None:
            options["tasks"] = [t.strip() for t in tasks.split(",") if t.strip()]
    try:
        summary = generate_videos(out, n, seed=seed, val_fraction=val_fraction, size=_size(size), workers=workers,
                                  kind=kind, **options)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from exc
    click.echo(f"wrote {summary['n']} clips to {out} (train {summary['train']}, validation {summary['validation']}; "
               f"rendered {summary['rendered']}, reused {summary['reused']}) in {summary['seconds']:.1f} s")


COMMANDS = [videos]
