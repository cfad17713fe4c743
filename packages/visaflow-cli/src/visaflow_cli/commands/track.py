"""`visaflow track`: track points through a video with any registered tracker."""

from __future__ import annotations

import json
import time
from pathlib import Path

import click

from visaflow_cli.options import option_flag, split_options


def _read_masks(path: Path, shape: tuple[int, int]):
    """A mask PNG -> bool (K, H, W): each distinct non-zero grey/label value is one entity (RGB: any non-zero)."""
    import cv2
    import numpy as np

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise click.BadParameter(f"cannot read mask image {path}", param_hint="--mask")
    if image.ndim == 3:
        image = (image[..., :3] != 0).any(-1).astype(np.uint8)
    if image.shape[:2] != shape:
        raise click.BadParameter(f"mask is {image.shape[1]}x{image.shape[0]} but the video is {shape[1]}x{shape[0]}",
                                 param_hint="--mask")
    labels = [v for v in np.unique(image) if v != 0]
    if not labels:
        raise click.BadParameter(f"mask {path} has no non-zero pixels", param_hint="--mask")
    return np.stack([image == v for v in labels])


@click.command("track")
@click.argument("video", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--tracker", "tracker_name", default="lk", show_default=True, help="Registered tracker name.")
@click.option("--queries", "queries_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="float (N, 3) .npy of (t, x, y) pixel queries.")
@click.option("--mask", "mask_path", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="Mask PNG of frame 0 (each non-zero value an entity); points are sampled inside it.")
@click.option("--points", "n_points", default=256, show_default=True, help="Points to sample inside --mask.")
@click.option("--strategy", type=click.Choice(["grid", "random"]), default="grid", show_default=True)
@option_flag("Tracker option, repeatable (e.g. -o mode=online, -o weights=ckpt.pth, -o tracker.reseed=true).")
@click.option("--max-frames", type=int, default=None, help="Track only the first N frames.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Output .npz with points (T, N, 2), visible (T, N), queries (N, 3), meta (JSON).")
@click.option("--overlay", "overlay_path", type=click.Path(dir_okay=False, path_type=Path),
              help="Also write an .mp4/.webm with the tracks drawn (rings: not visible).")
def track(video: Path, tracker_name: str, queries_path: Path | None, mask_path: Path | None, n_points: int,
          strategy: str, plugin_options: tuple[str, ...], max_frames: int | None, out_path: Path,
          overlay_path: Path | None) -> None:
    """Track points through VIDEO and save them to --out."""
    import numpy as np
    from visaflow_core import registry
    from visaflow_core.video import VideoWriter, read_video, video_info

    if (queries_path is None) == (mask_path is None):
        raise click.UsageError("give exactly one of --queries Q.npy or --mask M.png")
    frames = read_video(video, max_frames=max_frames)
    if mask_path is not None:
        from visaflow_track import sample_points

        queries = sample_points(_read_masks(mask_path, frames.shape[1:3]), n_points, strategy=strategy)
    else:
        queries = np.load(queries_path).astype(np.float32)
    try:
        options = split_options(plugin_options, ("tracker",), default="tracker")["tracker"]
        tracker = registry.create("tracker", tracker_name, **options)
    except registry.UnknownPluginError as exc:
        raise click.ClickException(str(exc)) from exc
    except TypeError as exc:  # an option the tracker does not take
        raise click.ClickException(f"tracker {tracker_name!r} rejected its options: {exc}") from exc
    except (ImportError, FileNotFoundError, ValueError) as exc:  # missing package or weights, bad option value
        raise click.ClickException(str(exc)) from exc
    t0 = time.perf_counter()
    try:
        result = tracker.track(frames, queries)
    except (ValueError, TypeError) as exc:
        raise click.ClickException(str(exc)) from exc
    seconds = time.perf_counter() - t0
    meta = {**result.meta, "video": str(video), "seconds": round(seconds, 3)}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(out_path.name + ".partial.npz")
    np.savez_compressed(tmp, points=result.points, visible=result.visible, queries=queries, meta=json.dumps(meta))
    tmp.replace(out_path)
    click.echo(f"{tracker_name}: {result.num_points} points x {result.num_frames} frames in {seconds:.2f} s "
               f"({result.visible[-1].mean():.0%} visible at the last frame) -> {out_path}")
    if overlay_path is not None:
        from visaflow_track.viz import draw_points, point_colors

        colors = point_colors(result.num_points)
        fps = video_info(video)["fps"] or 30.0
        with VideoWriter(overlay_path, fps=fps) as writer:
            for frame, pts, vis in zip(frames, result.points, result.visible):
                writer.write(draw_points(frame, pts, vis, colors))
        click.echo(f"overlay -> {overlay_path}")


COMMANDS = [track]
