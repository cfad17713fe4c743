"""`visaflow encode ...`: frozen-encoder utilities (pretrain a small ViT-MAE on a domain's own frames, probe
what an encoder's tokens carry about the robot and scene state)."""

from __future__ import annotations

import json
from pathlib import Path

import click

from visaflow_cli.options import option_flag, split_options


@click.group("encode")
def encode() -> None:
    """Frozen image encoders for ViSA-Flow features."""


@encode.command("pretrain-mae")
@click.option("--frames", "frames_dirs", required=True, multiple=True,
              type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="CALVIN-format folder (episode_*.npz) or a folder of videos (Something-Something-V2 layout "
                   "included); repeatable: the frames of every folder are pooled.")
@click.option("--eval-frames", "eval_dir", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="Held-out folder: its loss is reported beside the mean-image baseline before and after training.")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder (save_pretrained; load with --encoder mae -o encoder.weights=OUT).")
@click.option("--image-size", type=int, default=None, help="[128]")
@click.option("--patch-size", type=int, default=None, help="[16]")
@click.option("--hidden-size", type=int, default=None, help="[192]")
@click.option("--layers", type=int, default=None, help="Encoder layers [4].")
@click.option("--heads", type=int, default=None, help="Attention heads [3].")
@click.option("--mask-ratio", type=float, default=None, help="[0.75]")
@click.option("--epochs", type=int, default=10, show_default=True)
@click.option("--batch-size", type=int, default=64, show_default=True)
@click.option("--lr", type=float, default=1.5e-3, show_default=True)
@click.option("--stride", type=int, default=1, show_default=True, help="Take every n-th frame.")
@click.option("--max-frames", type=int, default=None, help="Seeded random subset of at most this many frames per folder.")
@click.option("--encoder-only", is_flag=True, help="Save only the encoder (ViTMAEModel): what the `mae` plugin loads.")
@click.option("--seed", type=int, default=0, show_default=True)
def pretrain_mae_cmd(frames_dirs: tuple[Path, ...], eval_dir: Path | None, out: Path, image_size, patch_size,
                     hidden_size, layers, heads, mask_ratio, epochs: int, batch_size: int, lr: float, stride: int,
                     max_frames: int | None, encoder_only: bool, seed: int) -> None:
    """Pretrain a small ViT-MAE (transformers ViTMAEForPreTraining) on the frames of one or more datasets.

    \b
    The embedded default (visaflow_encode/weights/mae-playtable) was made with
      visaflow encode pretrain-mae --frames allA --frames allB --frames allC --frames allD \\
        --frames hand --stride 2 --max-frames 1500 --eval-frames D20 --epochs 10 --encoder-only --out OUT
    (see visaflow-encode's README for the data commands).
    """
    import numpy as np
    from visaflow_encode.pretrain_mae import SMALL_CONFIG, load_frames, pretrain_mae

    overrides = {"image_size": image_size, "patch_size": patch_size, "hidden_size": hidden_size,
                 "num_hidden_layers": layers, "num_attention_heads": heads, "mask_ratio": mask_ratio}
    config = {**SMALL_CONFIG, **{k: v for k, v in overrides.items() if v is not None}}
    if config["hidden_size"] % config["num_attention_heads"]:
        raise click.BadParameter(f"--hidden-size {config['hidden_size']} must be divisible by --heads "
                                 f"{config['num_attention_heads']}", param_hint="--heads")
    config["intermediate_size"] = 4 * config["hidden_size"]
    try:
        frames = np.concatenate([load_frames(d, stride=stride, max_frames=max_frames, seed=seed) for d in frames_dirs])
        held_out = load_frames(eval_dir, stride=4, max_frames=256, seed=seed + 1) if eval_dir is not None else None
        click.echo(f"pretraining ViT-MAE on {len(frames)} frames of {frames.shape[1]}x{frames.shape[2]} "
                   f"from {', '.join(map(str, frames_dirs))}")
        pretrain_mae(frames, out, config, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, eval_frames=held_out,
                     encoder_only=encoder_only, log=click.echo)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"saved {out} (use: --encoder mae -o encoder.weights={out})")


@encode.command("probe")
@click.option("--encoder", "encoder_name", default="mae", show_default=True, help="Encoder plugin (visaflow plugins list).")
@option_flag("Encoder option, e.g. -o weights=DIR or -o encoder.weights=DIR (TOML values), repeatable.")
@click.option("--robot", "roots", multiple=True, required=True, type=click.Path(path_type=Path),
              help="CALVIN-layout folder (DIR or DIR/training), repeatable.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the full report (per-dimension R^2, split, timings) here.")
@click.option("--probe", "probe_kind", type=click.Choice(["ridge", "attention"]), default="ridge", show_default=True)
@click.option("--stride", type=int, default=4, show_default=True, help="Take every n-th frame of each episode.")
@click.option("--max-frames", type=int, default=3000, show_default=True, help="Seeded random subset above this.")
@click.option("--test-fraction", type=float, default=0.2, show_default=True, help="Share of EPISODES held out.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--pixels", type=int, default=32, show_default=True, help="Raw-pixel baseline: downsample to N x N.")
@click.option("--threads", type=int, default=None, help="torch intra-op threads [torch's default].")
def probe_cmd(encoder_name: str, plugin_options: tuple[str, ...], roots: tuple[Path, ...], json_out: Path | None,
              probe_kind: str, stride: int, max_frames: int, test_fraction: float, seed: int, pixels: int,
              threads: int | None) -> None:
    """R^2 on held-out episodes of a probe reading robot_obs / scene_obs / block xyz from frozen-encoder
    tokens, next to the same probe on raw downsampled pixels."""
    encoder_options = split_options(plugin_options, ("encoder",), default="encoder")["encoder"]
    if threads is not None:
        import torch

        torch.set_num_threads(threads)
    from visaflow_core import registry
    from visaflow_core.registry import UnknownPluginError
    from visaflow_encode.probe import GROUPS, probe_encoder

    try:
        enc = registry.create("encoder", encoder_name, **encoder_options)
    except UnknownPluginError as exc:
        raise click.ClickException(str(exc)) from exc
    except (FileNotFoundError, OSError, TypeError, ValueError) as exc:
        raise click.ClickException(f"cannot create encoder {encoder_name!r} with {encoder_options}: {exc}") from exc
    try:
        report = probe_encoder(enc, list(roots), stride=stride, max_frames=max_frames, test_fraction=test_fraction,
                               seed=seed, probe=probe_kind, pixels=pixels, log=click.echo)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    report["encoder"].update(name=encoder_name, options=encoder_options)

    def fmt(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.3f}"

    click.echo(f"{'group':<12} | {'encoder R^2':>11} | {'raw-pixel R^2':>13}")
    for group in GROUPS:
        click.echo(f"{group:<12} | {fmt(report['r2'][group]):>11} | {fmt(report['baseline_r2'][group]):>13}")
    click.echo(f"{probe_kind} probe, {report['n_train']} train / {report['n_val']} val / {report['n_test']} test frames")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=1, default=str))
        click.echo(f"wrote {json_out}")


COMMANDS = [encode]
