"""`visaflow encode ...`: frozen-encoder utilities (pretrain a small ViT-MAE on a domain's own frames)."""

from __future__ import annotations

from pathlib import Path

import click


@click.group("encode")
def encode() -> None:
    """Frozen image encoders for ViSA-Flow features."""


@encode.command("pretrain-mae")
@click.option("--frames", "frames_dir", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="CALVIN-format folder (episode_*.npz) or a folder of videos (Something-Something-V2 layout included).")
@click.option("--out", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Output folder (save_pretrained; load with --encoder mae --encoder-weights OUT).")
@click.option("--image-size", type=int, default=None, help="[128]")
@click.option("--patch-size", type=int, default=None, help="[16]")
@click.option("--hidden-size", type=int, default=None, help="[192]")
@click.option("--layers", type=int, default=None, help="Encoder layers [4].")
@click.option("--heads", type=int, default=None, help="Attention heads [3].")
@click.option("--mask-ratio", type=float, default=None, help="[0.75]")
@click.option("--epochs", type=int, default=10, show_default=True)
@click.option("--batch-size", type=int, default=64, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True)
@click.option("--stride", type=int, default=1, show_default=True, help="Take every n-th frame.")
@click.option("--max-frames", type=int, default=None, help="Seeded random subset of at most this many frames.")
@click.option("--seed", type=int, default=0, show_default=True)
def pretrain_mae_cmd(frames_dir: Path, out: Path, image_size, patch_size, hidden_size, layers, heads, mask_ratio,
                     epochs: int, batch_size: int, lr: float, stride: int, max_frames: int | None, seed: int) -> None:
    """Pretrain a small ViT-MAE (transformers ViTMAEForPreTraining) on the frames of a dataset."""
    from visaflow_encode.pretrain_mae import SMALL_CONFIG, load_frames, pretrain_mae

    overrides = {"image_size": image_size, "patch_size": patch_size, "hidden_size": hidden_size,
                 "num_hidden_layers": layers, "num_attention_heads": heads, "mask_ratio": mask_ratio}
    config = {**SMALL_CONFIG, **{k: v for k, v in overrides.items() if v is not None}}
    if config["hidden_size"] % config["num_attention_heads"]:
        raise click.BadParameter(f"--hidden-size {config['hidden_size']} must be divisible by --heads "
                                 f"{config['num_attention_heads']}", param_hint="--heads")
    config["intermediate_size"] = 4 * config["hidden_size"]
    try:
        frames = load_frames(frames_dir, stride=stride, max_frames=max_frames, seed=seed)
        click.echo(f"pretraining ViT-MAE on {len(frames)} frames of {frames.shape[1]}x{frames.shape[2]} "
                   f"from {frames_dir}")
        pretrain_mae(frames, out, config, epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, log=click.echo)
    except (FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from exc
    click.echo(f"saved {out} (use: --encoder mae --encoder-weights {out})")


COMMANDS = [encode]
