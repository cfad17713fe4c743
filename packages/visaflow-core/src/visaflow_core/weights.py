"""Resolve model weights from a local path or a Hugging Face hub id, with errors a person can act on."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path


class WeightsNotFoundError(FileNotFoundError):
    """The weights a plugin needs are not reachable; the message says how to supply them."""


def _looks_like_hub_id(source: str) -> bool:
    parts = source.split("/")
    return len(parts) == 2 and all(parts) and not source.startswith((".", "/", "~"))


def resolve_weights(
    source: str | os.PathLike | None,
    *,
    what: str,
    option: str = "weights",
    files: Sequence[str] = (),
    filename: str | None = None,
) -> Path:
    """Return a local path holding the weights for `what`.

    source: a local file or folder, or a hub id ("org/name"). files: names that must exist inside a
    local folder (e.g. "config.json"). filename: for a hub id, fetch just this file instead of a snapshot.
    Hub downloads honour HF_HUB_OFFLINE and the local cache; failures raise WeightsNotFoundError.
    """
    if source is None or str(source) == "":
        raise WeightsNotFoundError(
            f"No weights given for {what}. Pass a local path or a hub id with `{option}=...` "
            f"(CLI: --{option.replace('_', '-')} or the config file)."
        )
    path = Path(source).expanduser()
    if path.exists():
        if path.is_dir():
            missing = [f for f in files if not (path / f).exists()]
            if missing:
                raise WeightsNotFoundError(
                    f"{what}: folder {path} is missing {', '.join(missing)}. Save the model there with "
                    f"`save_pretrained({str(path)!r})` or download a checkpoint that contains them."
                )
        return path
    source = str(source)
    if not _looks_like_hub_id(source):
        raise WeightsNotFoundError(
            f"{what}: {source!r} is neither an existing local path nor a hub id of the form 'org/name'."
        )
    hint = (
        f"On a machine with internet access run `hf download {source}"
        f"{' ' + filename if filename else ''} --local-dir DIR`, copy DIR here and pass `{option}=DIR`."
    )
    try:
        import huggingface_hub as hf
    except ImportError as exc:  # pragma: no cover - transformers always brings it
        raise WeightsNotFoundError(f"{what}: hub id {source!r} needs huggingface_hub installed. {hint}") from exc
    try:
        if filename is not None:
            return Path(hf.hf_hub_download(source, filename))
        return Path(hf.snapshot_download(source))
    except Exception as exc:  # offline, unknown repo, no network: all end the same way
        raise WeightsNotFoundError(
            f"{what}: could not fetch {source!r} from the Hugging Face hub ({type(exc).__name__}). {hint}"
        ) from exc
