"""Pretrain a small ViT-MAE (transformers ViTMAEForPreTraining) on a domain's own frames.

The result is saved with `save_pretrained` (plus a `preprocessor_config.json` and `training.json`),
so `registry.create("encoder", "mae", weights=DIR)` loads it as the frozen encoder of the embedded
default without downloading weights.

Frame sources (`load_frames`): a CALVIN-format folder (episode_*.npz with rgb_static, in the root or
in training/), or any folder of videos (*.mp4, *.webm, searched recursively; Something-Something-V2
layout included).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_core.weights import quiet_transformers

#: The small default: 128 px, 16-px patches (64 patches + CLS = 65 tokens), width 192, 4 layers.
SMALL_CONFIG: dict[str, Any] = {
    "image_size": 128, "patch_size": 16, "hidden_size": 192, "num_hidden_layers": 4, "num_attention_heads": 3,
    "intermediate_size": 768, "decoder_hidden_size": 128, "decoder_num_hidden_layers": 2,
    "decoder_num_attention_heads": 4, "decoder_intermediate_size": 512, "mask_ratio": 0.75, "norm_pix_loss": True,
}
VIDEO_SUFFIXES = (".mp4", ".webm", ".avi", ".mkv", ".mov")


def _calvin_files(root: Path) -> list[Path]:
    for folder in (root, root / "training"):
        files = sorted(folder.glob("episode_*.npz"))
        if files:
            return files
    return []


def load_frames(source: str | Path, stride: int = 1, max_frames: int | None = None, seed: int = 0) -> np.ndarray:
    """Training frames uint8 (N, H, W, 3) from a CALVIN-format folder or a folder of videos.

    Every `stride`-th frame is taken; with more than `max_frames` a seeded random subset is kept.
    """
    from visaflow_core.video import iter_frames

    root = Path(source)
    if not root.is_dir():
        raise FileNotFoundError(f"--frames {root} is not a folder (give a CALVIN-format dataset or a folder of videos)")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    frames: list[np.ndarray] = []
    npz = _calvin_files(root)
    if npz:
        for path in npz[::stride]:
            with np.load(path) as data:
                if "rgb_static" not in data.files:
                    raise ValueError(f"{path} has no rgb_static array (not a CALVIN frame)")
                frames.append(data["rgb_static"])
    else:
        videos = sorted(p for p in root.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES)
        if not videos:
            raise FileNotFoundError(
                f"{root} holds neither CALVIN frames (episode_*.npz) nor videos ({', '.join(VIDEO_SUFFIXES)})"
            )
        for path in videos:
            frames.extend(iter_frames(path, stride=stride))
    sizes = {f.shape for f in frames}
    if len(sizes) > 1:  # videos of mixed sizes: bring all to the first size
        import cv2

        h, w = frames[0].shape[:2]
        frames = [f if f.shape[:2] == (h, w) else cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) for f in frames]
    out = np.stack(frames)
    if max_frames is not None and len(out) > max_frames:
        keep = np.sort(np.random.default_rng(seed).choice(len(out), max_frames, replace=False))
        out = out[keep]
    return out


def build_mae(config):
    """ViTMAEForPreTraining(config) with the decoder's fixed 2-D sin-cos position table filled in.

    transformers (4.57) runs the decoder's own sin-cos initialisation and then `_init_weights`, which
    zeros `decoder.decoder_pos_embed` (frozen, requires_grad=False) and the mask token: the decoder then
    cannot tell one masked patch from another and the reconstruction loss stays near chance (0.96 after
    30 epochs on playtable frames, vs 0.16 with the table). MAE's own code fills the table; so do we.
    """
    from transformers import ViTMAEForPreTraining

    model = ViTMAEForPreTraining(config)
    decoder = model.decoder
    num_patches = decoder.decoder_pos_embed.shape[1] - 1
    decoder.initialize_weights(num_patches)
    if not bool(decoder.decoder_pos_embed.abs().sum() > 0):
        raise RuntimeError("ViT-MAE decoder position table is still zero after initialisation (transformers changed?)")
    return model


def _pixels(frames: np.ndarray, image_size: int):
    """uint8 (B, H, W, 3) -> ImageNet-normalised float (B, 3, S, S), the `mae` encoder's preprocessing."""
    import torch
    import torch.nn.functional as F

    from visaflow_encode.encoders import IMAGENET_MEAN, IMAGENET_STD

    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float() / 255.0
    if x.shape[-2:] != (image_size, image_size):
        x = F.interpolate(x, size=(image_size, image_size), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def _targets(model, pixels):
    """The MAE's reconstruction targets (B, patches, patch_size**2 * 3), normalised per patch when norm_pix_loss."""
    target = model.patchify(pixels)
    if model.config.norm_pix_loss:
        mean, var = target.mean(-1, keepdim=True), target.var(-1, keepdim=True)
        target = (target - mean) / (var + 1.0e-6) ** 0.5
    return target


def evaluate_mae(model, frames: np.ndarray, reference: np.ndarray, seed: int = 0, batch_size: int = 64) -> dict[str, float]:
    """Held-out reconstruction loss beside the trivial baselines, on frames uint8 (N, H, W, 3).

    - loss: the MAE's own masked-patch loss (seeded masks, eval mode);
    - mean_image: predicting, for every patch position, the mean target over `reference` frames (the
      training frames), the best constant image;
    - zero: predicting 0 (with norm_pix_loss, 1.0 = chance).
    """
    import torch

    size = int(model.config.image_size)
    was_training = model.training
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        mean_target = sum(_targets(model, _pixels(reference[i: i + batch_size], size)).sum(0)
                          for i in range(0, len(reference), batch_size)) / len(reference)
        sums = {"loss": 0.0, "mean_image": 0.0, "zero": 0.0}
        for i in range(0, len(frames), batch_size):
            pixels = _pixels(frames[i: i + batch_size], size)
            n = len(pixels)
            noise = torch.rand(n, mean_target.shape[0], generator=generator)
            sums["loss"] += float(model(pixel_values=pixels, noise=noise).loss) * n
            target = _targets(model, pixels)
            sums["mean_image"] += float(((target - mean_target) ** 2).mean()) * n
            sums["zero"] += float((target**2).mean()) * n
    model.train(was_training)
    return {k: v / len(frames) for k, v in sums.items()}


def pretrain_mae(frames: np.ndarray, out: str | Path, config: dict[str, Any] | None = None, *, epochs: int = 10,
                 batch_size: int = 64, lr: float = 1e-3, weight_decay: float = 0.05, warmup_epochs: float = 1.0,
                 seed: int = 0, bf16: bool | str = "auto", progress: bool | None = None,
                 eval_frames: np.ndarray | None = None, encoder_only: bool = False,
                 log: Callable[[str], None] | None = None) -> Path:
    """Train ViTMAEForPreTraining on frames uint8 (N, H, W, 3), save to `out`; returns `out`.

    config: ViTMAEConfig fields over SMALL_CONFIG. AdamW with linear warmup then cosine decay;
    frames are resized (bilinear, antialiased) to config image_size and ImageNet-normalised, the same
    preprocessing the `mae` encoder applies. training.json records the mean loss per epoch and, with
    `eval_frames` (held-out frames), `evaluate_mae` before and after training. encoder_only saves the
    ViTMAEModel alone (what the `mae` encoder loads; the decoder is only needed to continue pre-training).
    """
    import torch
    from tqdm.auto import tqdm
    from transformers import ViTImageProcessor, ViTMAEConfig

    from visaflow_encode.encoders import IMAGENET_MEAN, IMAGENET_STD, bf16_supported

    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be uint8 (N, H, W, 3), got {frames.dtype} {frames.shape}")
    if len(frames) == 0 or epochs < 1 or batch_size < 1:
        raise ValueError(f"need frames, epochs >= 1 and batch_size >= 1 (got {len(frames)}, {epochs}, {batch_size})")
    cfg = ViTMAEConfig(**{**SMALL_CONFIG, **(config or {})})
    if cfg.image_size % cfg.patch_size:
        raise ValueError(f"image_size {cfg.image_size} must be a multiple of patch_size {cfg.patch_size}")
    torch.manual_seed(seed)
    model = build_mae(cfg).train()
    use_bf16 = bf16_supported() if bf16 == "auto" else bool(bf16)
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay, betas=(0.9, 0.95))
    steps_per_epoch = math.ceil(len(frames) / batch_size)
    total, warmup = epochs * steps_per_epoch, max(1, int(warmup_epochs * steps_per_epoch))
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: (s + 1) / warmup if s < warmup else 0.5 * (1 + math.cos(math.pi * (s - warmup) / max(1, total - warmup))))
    held_out = np.asarray(eval_frames) if eval_frames is not None and len(eval_frames) else None
    eval_start = evaluate_mae(model, held_out, frames, seed) if held_out is not None else None
    generator = torch.Generator().manual_seed(seed)
    history, start = [], time.perf_counter()
    bar = tqdm(total=total, desc="pretrain-mae", unit="step", disable=None if progress is None else not progress)
    for epoch in range(epochs):
        order = torch.randperm(len(frames), generator=generator).numpy()
        losses = []
        for i in range(0, len(frames), batch_size):
            pixels = _pixels(frames[np.sort(order[i: i + batch_size])], cfg.image_size)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
                loss = model(pixel_values=pixels).loss
            optimizer.zero_grad(set_to_none=True)
            loss.float().backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            schedule.step()
            losses.append(float(loss.detach()))
            bar.update(1)
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), "lr": schedule.get_last_lr()[0]})
        if log is not None:
            log(f"epoch {epoch + 1}/{epochs}: loss {history[-1]['loss']:.4f}")
    bar.close()
    eval_end = evaluate_mae(model, held_out, frames, seed) if held_out is not None else None
    if eval_end is not None and log is not None:
        log(f"held-out loss {eval_end['loss']:.4f} (mean image {eval_end['mean_image']:.4f}, zero {eval_end['zero']:.4f})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with quiet_transformers():
        (model.vit if encoder_only else model).save_pretrained(out)
    ViTImageProcessor(size={"height": cfg.image_size, "width": cfg.image_size}, image_mean=list(IMAGENET_MEAN),
                      image_std=list(IMAGENET_STD)).save_pretrained(out)
    (out / "training.json").write_text(json.dumps({
        "frames": len(frames), "frame_size": list(frames.shape[1:3]), "epochs": epochs, "batch_size": batch_size,
        "lr": lr, "weight_decay": weight_decay, "seed": seed, "bf16": use_bf16, "seconds": time.perf_counter() - start,
        "eval_frames": 0 if held_out is None else len(held_out), "eval_start": eval_start, "eval_end": eval_end,
        "history": history,
    }, indent=1))
    return out
