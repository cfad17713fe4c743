"""`visaflow extract`: a dataset's clips -> ViSA-Flow feature store (resumable, local or Ray)."""

from __future__ import annotations

from pathlib import Path

import click

from visaflow_cli.options import FLOW_STAGES, option_flag, split_options


def iter_dataset(dataset: Path, fmt: str, split: str, percent: float | None, stride: int = 1,
                 max_frames: int | None = None, size: int | None = None):
    """(clips iterator, count) of a CALVIN-format or Something-Something-V2-format dataset folder."""
    if fmt == "calvin":
        from visaflow_core.datasets.calvin import CalvinDataset, select_split

        ds = CalvinDataset(dataset, split)
        chosen = select_split(ds.annotations, percent=percent)
        return (ds.clip(a) for a in chosen), len(chosen)
    from visaflow_core.datasets.sthv2 import SthV2Dataset

    if percent is not None:
        raise click.BadParameter("--percent applies to --format calvin only", param_hint="--percent")
    ds = SthV2Dataset(dataset, split, stride=stride, max_frames=max_frames, size=size)
    return ds.iter_clips(), len(ds)


@click.command("extract")
@click.option("--dataset", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Dataset folder (CALVIN layout or Something-Something-V2 layout).")
@click.option("--format", "fmt", type=click.Choice(["calvin", "sthv2"]), default="calvin", show_default=True)
@click.option("--split", default=None, help="Split to read [calvin: training, sthv2: train].")
@click.option("--grounder", default="sim", show_default=True)
@click.option("--segmenter", default="sim", show_default=True)
@click.option("--tracker", default="lk", show_default=True, help="'static' is the w/o Trace ablation.")
@click.option("--encoder", default="mae", show_default=True)
@click.option("--encoder-weights", default=None, help="Encoder weights: a local folder/file or a hub id.")
@option_flag("A plugin option, e.g. -o tracker.win_size=21 -o encoder.bf16=false (repeatable).")
@click.option("--radius", type=float, default=None, help="Mask radius r in pixels [encode default: 4].")
@click.option("--alpha", type=float, default=None, help="Amplification alpha [encode default: 1].")
@click.option("--points", type=int, default=None, help="Query points per clip [encode default: 256].")
@click.option("--no-segmentation", is_flag=True, help="w/o Seg ablation: points on a grid over the whole image.")
@click.option("--no-manipulator", is_flag=True, help="w/o Hand ablation: do not ground the gripper / hand.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path), help="Feature store folder.")
@click.option("--engine", type=click.Choice(["local", "ray"]), default="local", show_default=True)
@click.option("--workers", type=int, default=2, show_default=True, help="Ray workers (engine ray).")
@click.option("--address", default=None, help="Ray cluster address (engine ray; default: start a local Ray).")
@click.option("--percent", type=float, default=None, help="CALVIN: first K annotations per task for this % of ABC.")
@click.option("--stride", type=int, default=1, show_default=True, help="sthv2: keep every n-th frame.")
@click.option("--max-frames", type=int, default=None, help="sthv2: cap clip length (after the stride).")
@click.option("--size", type=int, default=None, help="sthv2: resize frames to SIZE x SIZE.")
@click.option("--clips-per-shard", type=int, default=32, show_default=True)
@click.option("--z-dtype", type=click.Choice(["float16", "float32"]), default="float16", show_default=True)
@click.option("--extras", default=None, help="Comma-separated clip extras to store [every non-image extra].")
@click.option("--threads", type=int, default=None, help="torch threads for the local engine.")
def extract_cmd(dataset: Path, fmt: str, split: str | None, grounder: str, segmenter: str, tracker: str, encoder: str,
                encoder_weights: str | None, plugin_options: tuple[str, ...],
                radius: float | None, alpha: float | None, points: int | None, no_segmentation: bool,
                no_manipulator: bool, out: Path, engine: str, workers: int, address: str | None,
                percent: float | None, stride: int, max_frames: int | None, size: int | None, clips_per_shard: int, z_dtype: str, extras: str | None,
                threads: int | None) -> None:
    """Ground, segment, track, amplify and encode every clip into a sharded feature store.

    Rerunning the same command resumes: stored clips are skipped and the final store equals that of
    an uninterrupted run.
    """
    from visaflow_core import WeightsNotFoundError
    from visaflow_core.featurestore import FeatureStoreError
    from visaflow_core.registry import UnknownPluginError
    from visaflow_encode.extract import extract
    from visaflow_encode.pipeline import DEFAULT_ALPHA, DEFAULT_NUM_POINTS, DEFAULT_RADIUS
    from visaflow_ground import entities

    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    options = split_options(plugin_options, FLOW_STAGES)
    if encoder_weights is not None:
        options["encoder"]["weights"] = encoder_weights
    spec = {
        "grounder": grounder, "segmenter": segmenter, "tracker": tracker, "encoder": encoder,
        **{f"{stage}_options": options[stage] for stage in FLOW_STAGES},
        "radius": DEFAULT_RADIUS if radius is None else radius,
        "alpha": DEFAULT_ALPHA if alpha is None else alpha,
        "num_points": DEFAULT_NUM_POINTS if points is None else points,
        "use_segmentation": not no_segmentation, "manipulator": not no_manipulator, "entities": entities,
    }
    split = split or ("training" if fmt == "calvin" else "train")
    if fmt == "calvin" and (stride != 1 or max_frames is not None or size is not None):
        raise click.BadParameter("--stride, --max-frames and --size apply to --format sthv2 only", param_hint="--format")
    try:
        clips, total = iter_dataset(dataset, fmt, split, percent, stride, max_frames, size)
        summary = extract(clips, out, spec, engine=engine, num_workers=workers, address=address,
                          clips_per_shard=clips_per_shard, z_dtype=z_dtype, total=total,
                          extras=None if extras is None else [e.strip() for e in extras.split(",") if e.strip()],
                          meta={"dataset": str(dataset.resolve()), "format": fmt, "split": split,
                                "percent": percent, "stride": stride, "max_frames": max_frames, "size": size})
    except (UnknownPluginError, WeightsNotFoundError, FeatureStoreError, FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"{out}: {summary['stored']} clips ({summary['written']} new, {summary['skipped']} already stored, "
               f"{summary['warnings']} warnings) in {summary['seconds']:.1f} s")
    for bad in summary["rejected"]:
        click.echo(f"warning: clip {bad['clip']} not stored: {bad['reason']}", err=True)


COMMANDS = [extract_cmd]
