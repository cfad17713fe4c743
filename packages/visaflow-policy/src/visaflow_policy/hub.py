"""Hub-style persistence of the policy networks (huggingface_hub's ModelHubMixin), shared by `VisaFlowModel` and the
`diffusion` baseline's `DiffusionPolicy`.

A model folder holds config.json (the network's config dataclass, with a `model_type`), model.safetensors and a
generated model card (README.md). `from_pretrained` takes such a folder or a hub id (`org/name`, fetched into the
hub cache by huggingface_hub); `save_pretrained(..., push_to_hub=True, repo_id=...)` uploads.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, ClassVar

import torch
from huggingface_hub import ModelHubMixin

from visaflow_policy.configuration import CONFIG_NAME

WEIGHTS_NAME = "model.safetensors"


class HubModel(ModelHubMixin):
    """Mixed into an nn.Module whose `config` is a dataclass with `save(dir)`, `load(dir)` and `to_dict()`.

    Subclasses set `config_class` and pass the mixin's class options (library_name, tags, model_card_template:
    a card with `{{ parameters }}` and `{{ details }}`)."""

    config_class: ClassVar[type]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def _save_pretrained(self, save_directory: Path) -> None:
        """Write config.json + model.safetensors into `save_directory` (the mixin adds README.md, the card)."""
        from safetensors.torch import save_file

        self.config.save(save_directory)
        state = {k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}
        save_file(state, str(save_directory / WEIGHTS_NAME), metadata={"format": "pt"})

    def save_pretrained(self, save_directory: str | os.PathLike, **kwargs: Any) -> Path:  # type: ignore[override]
        """ModelHubMixin.save_pretrained (card, optional `push_to_hub=True, repo_id=...`); returns the folder.

        `model_card_kwargs={"train_config": {...}, "results": {...}}` puts a run's settings and numbers in the card.
        """
        super().save_pretrained(save_directory, **kwargs)
        return Path(save_directory)

    def generate_model_card(self, *args: Any, **kwargs: Any) -> Any:
        """The mixin's card with this model's config, and a run's `train_config` / `results` when given."""
        sections = {"model_config": self.config.to_dict(), **{k: kwargs.pop(k) for k in ("train_config", "results")
                                                              if kwargs.get(k) is not None}}
        details = "\n\n".join(f"### {name}\n\n```json\n{json.dumps(value, indent=2, sort_keys=True, default=str)}\n```"
                               for name, value in sections.items())
        return super().generate_model_card(*args, details=details, parameters=f"{self.num_parameters():,}", **kwargs)

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | os.PathLike, *,  # type: ignore[override]
                        map_location: str | torch.device = "cpu", **hub_kwargs: Any):
        """Load a local folder written by `save_pretrained`, or a hub id (`org/name`, via huggingface_hub)."""
        source = str(pretrained_model_name_or_path)
        if Path(source).is_dir():
            return cls._load_folder(Path(source), map_location)
        if Path(source).exists() or source.startswith((".", "/", "~")) or source.count("/") != 1:
            raise FileNotFoundError(f"{source} is neither a folder written by save_pretrained nor a hub id (org/name)")
        try:
            return super().from_pretrained(source, map_location=map_location, **hub_kwargs)
        except (OSError, ValueError) as e:  # huggingface_hub's offline, HTTP, not-found and repo-id errors
            raise FileNotFoundError(f"could not fetch the policy {source!r} from the Hugging Face Hub ({e}); "
                                    "pass a local folder written by save_pretrained instead") from e

    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: str | None = None, cache_dir: str | None = None,
                         force_download: bool = False, local_files_only: bool = False, token: str | bool | None = None,
                         map_location: str | torch.device = "cpu", **_: Any):
        """The mixin's hook for hub ids: fetch config.json + model.safetensors into the hub cache, then load."""
        from huggingface_hub import snapshot_download

        folder = snapshot_download(model_id, revision=revision, cache_dir=cache_dir, force_download=force_download,
                                   local_files_only=local_files_only, token=token,
                                   allow_patterns=[CONFIG_NAME, WEIGHTS_NAME])
        return cls._load_folder(Path(folder), map_location)

    @classmethod
    def _load_folder(cls, directory: Path, map_location: str | torch.device):
        from safetensors.torch import load_file

        weights = directory / WEIGHTS_NAME
        if not weights.is_file():
            raise FileNotFoundError(f"no {WEIGHTS_NAME} in {directory}: not a {cls.__name__} checkpoint folder")
        model = cls(cls.config_class.load(directory))
        model.load_state_dict(load_file(str(weights), device=str(map_location)))
        return model.to(map_location)
