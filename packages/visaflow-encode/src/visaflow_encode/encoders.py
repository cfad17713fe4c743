"""Frozen image encoders phi of Eq. 2: frames (T, H, W, 3) in [0, 255] -> tokens float32 (T, n_tokens, D).

Tokens are the final-layer-normalised CLS token followed by the patch tokens in raster order
(n_tokens = 1 + (image_size / patch_size)^2, e.g. 197 for ViT-B/16 at 224). A Perceiver resampler,
if any, belongs to the policy.

- `mae`: ViT-MAE through transformers `ViTMAEModel` (mask_ratio 0 and an identity patch order, so no
  patch is dropped or shuffled) or through timm (`backend="timm"`, e.g. `vit_base_patch16_224.mae`).
- `dino`: DINOv2 through transformers `Dinov2Model`.

Preprocessing follows each checkpoint's image processor: MAE resizes to image_size x image_size
(bilinear), DINOv2 resizes the shortest edge (bicubic) then centre-crops; both normalise with the
checkpoint's mean/std (ImageNet by default). Resizing runs in torch with antialiasing on float
frames, so modulated float32 frames are never re-quantised to uint8.

`trace=True` (the default) runs the model as a `torch.jit.trace` of its forward (made once, after the bf16 weights
are stored, with autocast's casts recorded in it): the same tokens bit for bit (checked on a random batch when it is
made; eager is kept, with a warning, where tracing fails or differs), and the whole forward is one call that holds
Python's GIL once instead of at every op. That matters when the encoder shares the process with Python threads
(`extract` prepares the next clips in threads): beside a pure-Python loop the small MAE encoded 16 clips in 1.60 s
traced against 7.97 s eager (0.89 / 0.92 s alone).
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from visaflow_core.extras import MissingExtraError

log = logging.getLogger(__name__)

#: `weights` value of the `mae` encoder that selects the MAE shipped inside this package.
EMBEDDED = "embedded"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def embedded_mae_path() -> Path:
    """The save_pretrained folder of the embedded MAE (visaflow_encode/weights/mae-playtable).

    128 px, 16-px patches, width 192, 4 layers (65 tokens of 192); how it was made is in its training.json
    and the package README. Raises FileNotFoundError if the package was installed without it.
    """
    path = Path(__file__).parent / "weights" / "mae-playtable"
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"the embedded MAE weights are missing from {path}: reinstall visaflow-encode, or pass "
                                "-o encoder.weights=DIR (a `visaflow encode pretrain-mae` folder) or a hub id")
    return path


def bf16_supported() -> bool:
    """True when this CPU runs bf16 matmuls natively (AMX or AVX512-BF16), where bf16 autocast helps."""
    import torch

    cpu = torch.cpu
    return bool(getattr(cpu, "_is_amx_tile_supported", lambda: False)() or
                getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())


def _processor_config(path: Path) -> dict[str, Any]:
    file = path / "preprocessor_config.json" if path.is_dir() else None
    return json.loads(file.read_text()) if file is not None and file.exists() else {}


class FrozenEncoder:
    """A frozen torch image model with its preprocessing, batching and optional bf16 autocast.

    Subclasses set `self.model`, `self.image_size`, `self.resize` ("square" or "shortest"),
    `self.crop_size`, `self.interpolation`, `self.mean`, `self.std` and implement `_tokens(x)`.
    """

    model: Any
    image_size: int
    crop_size: int
    resize: str
    interpolation: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]

    def _setup(self, batch_size: int, bf16: bool | str, device: str, trace: bool = True) -> None:
        import torch

        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if bf16 not in (True, False, "auto"):
            raise ValueError(f"bf16 must be true, false or 'auto', got {bf16!r}")
        self.batch_size = int(batch_size)
        self.device = torch.device(device)
        self.bf16 = (self.device.type == "cpu" and bf16_supported()) if bf16 == "auto" else bool(bf16)
        self.model.eval().requires_grad_(False).to(self.device)
        with torch.no_grad():
            probe = self._tokens(torch.zeros(1, 3, self.crop_size, self.crop_size, device=self.device))
        self.n_tokens, self.dim = int(probe.shape[1]), int(probe.shape[2])
        if self.bf16:
            self._precast_bf16()
        self.trace = bool(trace)
        self._forward = self._traced() if self.trace else self._tokens

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        del state["_forward"]  # a traced function does not pickle: traced again on loading
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._forward = self._traced() if self.trace else self._tokens

    def _traced(self):
        """`_tokens` traced on a random batch of 2 -> the traced function, or `_tokens` itself (with a warning) where
        tracing fails or its tokens differ from eager's on that batch."""
        import torch

        example = torch.rand(2, 3, self.crop_size, self.crop_size, generator=torch.Generator().manual_seed(0))
        example = example.to(self.device)
        try:
            with (torch.no_grad(), torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16),
                  warnings.catch_warnings()):
                warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shapes fixed by crop_size, batch traced
                warnings.simplefilter("ignore", FutureWarning)  # torch 2.15 deprecates torch.jit.trace (it still works)
                traced = torch.jit.trace(self._tokens, (example,), check_trace=False)
                eager = self._tokens(example)
            with torch.inference_mode():
                same = torch.equal(traced(example), eager)
        except (RuntimeError, TypeError, ValueError, AttributeError, NotImplementedError) as err:  # not traceable
            log.warning("%s: torch.jit.trace failed (%s); running eager", type(self).__name__, err)
            return self._tokens
        if not same:
            log.warning("%s: traced tokens differ from eager ones; running eager", type(self).__name__)
            return self._tokens
        return traced

    def _precast_bf16(self) -> None:
        """Store the Linear / Conv2d weights and biases in bf16 once, as autocast would cast them on every call.

        Autocast casts a frozen weight (requires_grad False: never cached) to bf16 at each forward; the stored
        copy is that same cast, so tokens are bit-identical while a one-frame call (closed-loop control) skips
        the casts. The model then only runs under `encode`'s autocast.
        """
        import torch

        for module in self.model.modules():
            if isinstance(module, (torch.nn.Linear, torch.nn.Conv2d)):
                for name in ("weight", "bias"):
                    value = getattr(module, name)
                    if value is not None and value.dtype == torch.float32:
                        setattr(module, name, torch.nn.Parameter(value.detach().to(torch.bfloat16), requires_grad=False))

    def _preprocess(self, frames: np.ndarray):
        import torch
        import torch.nn.functional as F

        x = torch.from_numpy(np.ascontiguousarray(frames)).to(self.device, torch.float32)
        x = x.permute(0, 3, 1, 2) / 255.0  # (B, 3, H, W) in [0, 1]
        h, w = x.shape[-2:]
        if self.resize == "square":
            size = (self.image_size, self.image_size)
        else:  # shortest edge -> image_size, keep aspect ratio
            scale = self.image_size / min(h, w)
            size = (max(self.crop_size, round(h * scale)), max(self.crop_size, round(w * scale)))
        if (h, w) != size:
            x = F.interpolate(x, size=size, mode=self.interpolation, align_corners=False, antialias=True)
        if size != (self.crop_size, self.crop_size):
            top, left = (size[0] - self.crop_size) // 2, (size[1] - self.crop_size) // 2
            x = x[:, :, top: top + self.crop_size, left: left + self.crop_size]
        mean = torch.tensor(self.mean, device=self.device).view(1, 3, 1, 1)
        std = torch.tensor(self.std, device=self.device).view(1, 3, 1, 1)
        return (x - mean) / std

    def encode(self, frames: np.ndarray) -> np.ndarray:
        """frames (T, H, W, 3) uint8 or float in [0, 255] -> tokens float32 (T, n_tokens, D)."""
        return self.encode_batches(self.preprocess(frames))

    def preprocess(self, frames: np.ndarray) -> list:
        """Everything before the network: frames (T, H, W, 3) uint8 or float in [0, 255] -> the model's inputs, one
        float32 tensor (B, 3, S, S) per batch of batch_size frames. `encode_batches` runs the network on them, so
        another thread can do this part (`FlowPipeline.prepare` does)."""
        import torch

        frames = np.asarray(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"frames must be (T, H, W, 3) RGB, got shape {frames.shape}")
        if frames.dtype != np.uint8 and not np.issubdtype(frames.dtype, np.floating):
            raise TypeError(f"frames must be uint8 or float in [0, 255], got {frames.dtype}")
        with torch.inference_mode():
            return [self._preprocess(frames[i: i + self.batch_size]) for i in range(0, len(frames), self.batch_size)]

    def encode_batches(self, batches: list) -> np.ndarray:
        """`preprocess`'s batches -> tokens float32 (T, n_tokens, D)."""
        import torch

        out = np.empty((sum(len(x) for x in batches), self.n_tokens, self.dim), dtype=np.float32)
        with torch.inference_mode(), torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            i = 0
            for x in batches:
                out[i: i + len(x)] = self._forward(x).float().cpu().numpy()
                i += len(x)
        return out


class MAEEncoder(FrozenEncoder):
    """Frozen ViT-MAE encoder (kind "encoder", name "mae").

    weights: "embedded" (the default: the small MAE shipped in this package, pre-trained on playtable
    and hand-video frames, see `embedded_mae_path`), a folder saved with `save_pretrained` (ViTMAEModel or
    ViTMAEForPreTraining, e.g. from `visaflow encode pretrain-mae`) or a hub id such as
    "facebook/vit-mae-base" (transformers backend);
    for backend="timm", a checkpoint file (.safetensors / .pth) or None to let timm fetch
    `timm_model`'s pretrained weights. model_kwargs go to `timm.create_model` (e.g. img_size).
    trace: run the model as a torch.jit.trace of its forward (the same tokens; see the module docstring).
    """

    def __init__(self, weights: str | os.PathLike | None = EMBEDDED, backend: str = "transformers",
                 timm_model: str = "vit_base_patch16_224.mae", model_kwargs: dict[str, Any] | None = None,
                 batch_size: int = 32, bf16: bool | str = "auto", device: str = "cpu", trace: bool = True):
        from visaflow_core import load_pretrained, resolve_weights

        self.backend = backend
        self.mean, self.std = IMAGENET_MEAN, IMAGENET_STD
        self.resize, self.interpolation = "square", "bilinear"
        if backend == "transformers":
            import torch
            from transformers import ViTMAEModel

            if str(weights) == EMBEDDED:
                weights = embedded_mae_path()
            path = resolve_weights(weights, what="mae encoder (ViT-MAE)", files=("config.json",))
            self.model = load_pretrained(ViTMAEModel, path, expected_unused=("decoder.",), mask_ratio=0.0)
            processor = _processor_config(path)
            self.mean = tuple(processor.get("image_mean", IMAGENET_MEAN))
            self.std = tuple(processor.get("image_std", IMAGENET_STD))
            self.image_size = self.crop_size = int(self.model.config.image_size)
            num_patches = (self.image_size // self.model.config.patch_size) ** 2
            self._order = torch.arange(num_patches, dtype=torch.float32)[None]  # identity patch order
        elif backend == "timm":
            try:
                import timm
            except ImportError as exc:
                raise MissingExtraError(
                    f"the mae encoder's timm backend needs timm: pip install 'visaflow-encode[timm]' ({exc})"
                ) from exc

            kwargs = dict(model_kwargs or {})
            if weights is None:
                self.model = timm.create_model(timm_model, pretrained=True, **kwargs)
            else:
                path = resolve_weights(weights, what=f"mae encoder (timm {timm_model})", option="weights")
                self.model = timm.create_model(timm_model, pretrained=False, **kwargs)
                timm.models.load_checkpoint(self.model, str(path), strict=True)
            cfg = self.model.pretrained_cfg
            self.mean, self.std = tuple(cfg.get("mean", IMAGENET_MEAN)), tuple(cfg.get("std", IMAGENET_STD))
            self.image_size = self.crop_size = int(self.model.patch_embed.img_size[0])
        else:
            raise ValueError(f"mae backend must be 'transformers' or 'timm', got {backend!r}")
        self._setup(batch_size, bf16, device, trace)

    def _tokens(self, x):
        if self.backend == "timm":
            return self.model.forward_features(x)
        noise = self._order.to(x.device).expand(x.shape[0], -1)
        return self.model(pixel_values=x, noise=noise).last_hidden_state


class DinoEncoder(FrozenEncoder):
    """Frozen DINOv2 encoder (kind "encoder", name "dino"): weights a save_pretrained folder or hub id; trace as `mae`."""

    def __init__(self, weights: str | os.PathLike = "facebook/dinov2-small", batch_size: int = 32,
                 bf16: bool | str = "auto", device: str = "cpu", trace: bool = True):
        from transformers import Dinov2Model
        from visaflow_core import load_pretrained, resolve_weights

        path = resolve_weights(weights, what="dino encoder (DINOv2)", files=("config.json",))
        self.model = load_pretrained(Dinov2Model, path)
        processor = _processor_config(path)
        self.mean = tuple(processor.get("image_mean", IMAGENET_MEAN))
        self.std = tuple(processor.get("image_std", IMAGENET_STD))
        # The hub checkpoints' position grid is 518 px but their processor crops 224: default to that.
        crop = processor.get("crop_size", {}).get("height", min(224, self.model.config.image_size))
        shortest = processor.get("size", {}).get("shortest_edge", round(crop * 256 / 224))
        self.crop_size, self.image_size = int(crop), int(shortest)
        self.resize, self.interpolation = "shortest", "bicubic"
        self._setup(batch_size, bf16, device, trace)

    def _tokens(self, x):
        return self.model(pixel_values=x).last_hidden_state
