"""Resolve model weights from a local path or a Hugging Face hub id, with errors a person can act on."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any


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


@contextlib.contextmanager
def quiet_transformers() -> Iterator[None]:
    """Silence transformers' warnings (its load report) and progress bars (loading, writing shards) meanwhile."""
    from transformers.utils import logging as hf_logging

    verbosity, bar = hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        hf_logging.set_verbosity(verbosity)
        if bar:
            hf_logging.enable_progress_bar()


def load_pretrained(model_cls: Any, path: str | os.PathLike, expected_unused: Sequence[str] = (), **kwargs: Any) -> Any:
    """`model_cls.from_pretrained(path, **kwargs)` (a transformers class) that fails on missing weights.

    A checkpoint may hold more than the class uses (ViTMAEForPreTraining's decoder for the MAE encoder, CLIP's
    vision tower for its text model): keys starting with one of `expected_unused` are fine, any other unused
    key is a warning and a missing one an error (the model would otherwise run on random weights).
    transformers' own load report and progress bar are silenced meanwhile.
    """
    import warnings

    with quiet_transformers():
        model, info = model_cls.from_pretrained(str(path), output_loading_info=True, **kwargs)
    missing = sorted(info.get("missing_keys") or [])
    if missing:
        raise ValueError(f"{path} lacks {len(missing)} weights of {model_cls.__name__} ({', '.join(missing[:3])}, ...): "
                         "not a checkpoint of this model")
    unused = sorted(k for k in info.get("unexpected_keys") or [] if not k.startswith(tuple(expected_unused)))
    if unused:
        warnings.warn(f"{path}: {len(unused)} checkpoint weights unused by {model_cls.__name__} "
                      f"({', '.join(unused[:3])}, ...)", stacklevel=2)
    return model
