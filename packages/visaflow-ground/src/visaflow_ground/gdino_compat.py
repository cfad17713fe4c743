"""groundingdino-py 0.4 on transformers 5.

groundingdino wraps its BERT text encoder in `BertModelWarper`, which copies BertModel's submodules and
calls helpers that transformers 5 removed (`get_extended_attention_mask`, `invert_attention_mask`,
`get_head_mask`) and the encoder's old arguments (`head_mask`, `past_key_values`). Its only job is to feed
BERT the 3-D sub-sentence mask (B, L, L) that keeps each phrase's tokens attending to their own phrase.

`build_model` builds the model with the BertModel itself in the warper's place and a forward pre-hook
that turns that mask into the additive (B, 1, L, L) mask the warper built, which BertModel 5 takes as is.
The state-dict keys stay `bert.embeddings.*`, `bert.encoder.*`, `bert.pooler.*`, so checkpoints load
unchanged, and the text features equal those of groundingdino with its warper on transformers 4.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any


def expand_sub_sentence_mask(bert, args: tuple, kwargs: dict[str, Any]) -> tuple[tuple, dict[str, Any]]:
    """Forward pre-hook: a boolean (B, L, L) attention_mask -> additive float (B, 1, L, L) (0 keep, dtype min)."""
    import torch

    mask = kwargs.get("attention_mask")
    if mask is not None and mask.dim() == 3:
        dtype = bert.dtype
        kwargs["attention_mask"] = (1.0 - mask[:, None].to(dtype)) * torch.finfo(dtype).min
    return args, kwargs


def text_encoder(bert_model):
    """What groundingdino builds in place of `BertModelWarper(bert_model=...)`: the BertModel, mask hook added."""
    bert_model.register_forward_pre_hook(expand_sub_sentence_mask, with_kwargs=True)
    return bert_model


@contextlib.contextmanager
def _bert_without_warper() -> Iterator[None]:
    import groundingdino.models.GroundingDINO.groundingdino as gd

    warper = gd.BertModelWarper
    gd.BertModelWarper = text_encoder
    try:
        yield
    finally:
        gd.BertModelWarper = warper


def build_model(args):
    """groundingdino.models.build_model(args) with its text encoder adapted to transformers 5."""
    from groundingdino.models import build_model as build

    with _bert_without_warper():
        return build(args)
