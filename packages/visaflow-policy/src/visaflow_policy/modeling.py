"""`VisaFlowModel`: the GR-1-style transformer g_psi over language, state and ViSA-Flow tokens.

Per timestep the sequence holds, in order: language (frozen embedding -> linear), state (arm 6 + one-hot
gripper, GR-1 style), z CLS token, `resampler_latents` Perceiver-resampled patch tokens, with
`gripper_stream` the same two for the gripper camera's z_gripper (own projections and resampler, as GR-1
treats rgb_gripper), with `flow_tokens` one token from where the tracked points of each grounded entity
are (geometry.flow_geometry, flow_slots x config.flow_features -> linear), then the query tokens [ACT], [OBS] x fwd_n,
[PROG]. A learned timestep embedding is added to every token of a step.
Attention is causal over time; non-query tokens never attend to query tokens and a query token sees only
the non-query tokens of its own and earlier steps (and itself). Heads:

- [ACT] -> action chunk a_{t..t+k-1} (k = chunk) through a GR-MG-style CVAE: arm 6 (EE frame, scaled),
  gripper logit (target 1 = open). Inference decodes with the prior mean (latent 0).
- [OBS]_j -> z^_{t+j} for j = 1..fwd_n as `obs_targets` tokens (CLS + patch tokens average-pooled to an
  obs_grid x obs_grid grid) of the frozen encoder's z, optionally layer-normalised (`obs_target_norm`); with
  `flow_forecast` = K also each entity's centroid displacement from t to t + jK (the flow forecast).
- [PROG] -> progress p^_t in [0, 1] (sigmoid).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from visaflow_policy.configuration import VisaFlowConfig
from visaflow_policy.hub import HubModel
from visaflow_policy.perceiver import PerceiverResampler

MODEL_CARD = """---
{{ card_data }}
---

# ViSA-Flow policy

A GR-1-style transformer over language, state and Video Semantic Action Flow tokens ({{ parameters }} parameters),
trained with [visaflow](https://visaflow-web.github.io/ViSAFLOW). Load it with

```python
from visaflow_policy import VisaFlowModel
model = VisaFlowModel.from_pretrained("{{ repo_id | default('path/to/this/folder', true) }}")
```

{{ details }}
"""


def pool_obs_targets(z: torch.Tensor, config: VisaFlowConfig) -> torch.Tensor:
    """Frozen-feature [OBS] targets: z (..., z_tokens, z_dim) -> (..., obs_targets, z_dim).

    CLS token + patch tokens average-pooled to obs_grid x obs_grid (1-D pooling when the patches do not
    form a square grid), layer-normalised over z_dim when `obs_target_norm`.
    """
    c = config
    lead = z.shape[:-2]
    flat = z.reshape(-1, c.z_tokens, c.z_dim)
    cls, patches = (flat[:, 0], flat[:, 1:]) if c.z_has_cls else (flat.mean(1), flat)
    n_out = c.obs_targets - 1
    side, grid = math.isqrt(c.n_patches), math.isqrt(n_out)
    if side * side == c.n_patches and grid * grid == n_out:
        pooled = F.adaptive_avg_pool2d(patches.transpose(1, 2).reshape(-1, c.z_dim, side, side), grid)
        pooled = pooled.flatten(2).transpose(1, 2)
    else:
        pooled = F.adaptive_avg_pool1d(patches.transpose(1, 2), n_out).transpose(1, 2)
    target = torch.cat([cls[:, None], pooled], 1)
    if c.obs_target_norm:
        target = F.layer_norm(target, (c.z_dim,))
    return target.reshape(*lead, c.obs_targets, c.z_dim)


class Block(nn.Module):
    """Pre-LN transformer block; `mask` bool (B, 1, L, L) or (L, L), True = may attend."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim), nn.Dropout(dropout))
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """x (B, L, dim) -> (B, L, dim)."""
        b, n, d = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask,
                                             dropout_p=self.dropout if self.training else 0.0)
        x = x + self.drop(self.proj(out.transpose(1, 2).reshape(b, n, d)))
        return x + self.mlp(self.norm2(x))


class ActionCVAE(nn.Module):
    """GR-MG-style conditional VAE action head over the [ACT] embedding.

    Encoder: [CLS, act_emb, a_1..a_k] -> (mu, logvar) of a `cvae_latent`-d latent. Decoder:
    [latent, act_emb, q_1..q_k] -> per step arm (6) and gripper logit (1). config.cvae False: no encoder,
    a deterministic chunk decoder (latent 0).
    """

    def __init__(self, config: VisaFlowConfig):
        super().__init__()
        c, k = config.cvae_dim, config.chunk
        self.latent_dim, self.chunk = config.cvae_latent, k
        if config.cvae:  # the posterior encoder exists only for a CVAE; without it the decoder gets latent 0
            self.enc_cond = nn.Linear(config.hidden, c)
            self.enc_action = nn.Linear(config.arm_dim + 1, c)
            self.enc_cls = nn.Parameter(torch.zeros(c))
            self.enc_pos = nn.Parameter(torch.randn(k + 2, c) * 0.02)
            self.encoder = nn.ModuleList(Block(c, config.cvae_heads, 4.0, config.dropout)
                                         for _ in range(config.cvae_layers))
            self.enc_norm = nn.LayerNorm(c)
            self.to_stats = nn.Linear(c, 2 * config.cvae_latent)
        self.dec_latent = nn.Linear(config.cvae_latent, c)
        self.dec_cond = nn.Linear(config.hidden, c)
        self.dec_queries = nn.Parameter(torch.randn(k, c) * 0.02)
        self.dec_pos = nn.Parameter(torch.randn(k + 2, c) * 0.02)
        self.decoder = nn.ModuleList(Block(c, config.cvae_heads, 4.0, config.dropout) for _ in range(config.cvae_layers))
        self.dec_norm = nn.LayerNorm(c)
        self.out = nn.Linear(c, config.arm_dim + 1)

    def encode(self, cond: torch.Tensor, actions: torch.Tensor, action_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """cond (M, hidden), actions (M, k, 7), action_mask bool (M, k) -> mu, logvar (M, latent)."""
        m = cond.shape[0]
        x = torch.cat([self.enc_cls.expand(m, 1, -1), self.enc_cond(cond)[:, None], self.enc_action(actions)], 1)
        x = x + self.enc_pos
        keys = torch.cat([torch.ones(m, 2, dtype=torch.bool, device=cond.device), action_mask], 1)
        mask = keys[:, None, None, :]
        for block in self.encoder:
            x = block(x, mask)
        mu, logvar = self.to_stats(self.enc_norm(x[:, 0])).chunk(2, dim=-1)
        return mu, logvar.clamp(-10.0, 10.0)

    def decode(self, cond: torch.Tensor, latent: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """cond (M, hidden), latent (M, latent) -> arm (M, k, 6), gripper logit (M, k)."""
        m = cond.shape[0]
        x = torch.cat([self.dec_latent(latent)[:, None], self.dec_cond(cond)[:, None],
                       self.dec_queries.expand(m, -1, -1)], 1) + self.dec_pos
        for block in self.decoder:
            x = block(x)
        out = self.out(self.dec_norm(x[:, 2:]))
        return out[..., :-1], out[..., -1]


class VisaFlowModel(nn.Module, HubModel, library_name="visaflow", tags=["robotics", "visaflow", "gr-1"],
                    model_card_template=MODEL_CARD):
    """g_psi(lang_emb, z_{t-h+1:t}, s_{t-h+1:t}) -> [ACT] chunk, [OBS] z^_{t+1:t+n}, [PROG] p^_t at every step."""

    config_class = VisaFlowConfig

    def __init__(self, config: VisaFlowConfig):
        super().__init__()
        self.config = config
        h, d = config.hidden, config.z_dim
        self.z_norm = nn.LayerNorm(d)
        self.lang_proj = nn.Linear(config.lang_dim, h)
        self.arm_proj = nn.Linear(config.state_dim - 1, h)
        n_arm = config.state_dim - 1  # normalisation statistics live in the config (non-persistent buffers)
        self.register_buffer("state_mean", torch.tensor(config.state_mean or [0.0] * n_arm), persistent=False)
        self.register_buffer("state_std", torch.tensor(config.state_std or [1.0] * n_arm), persistent=False)
        if config.z_standardise:  # (z_tokens, z_dim): the CLS row on token 0, the patch row on the others
            mean = torch.tensor(config.z_mean or [[0.0] * d] * config.z_rows)
            std = torch.tensor(config.z_std or [[1.0] * d] * config.z_rows)
            which = torch.tensor([0] + [config.z_rows - 1] * (config.z_tokens - 1))
            self.register_buffer("z_mean", mean[which], persistent=False)
            self.register_buffer("z_std", std[which], persistent=False)
        self.gripper_proj = nn.Linear(2, h)
        self.state_proj = nn.Linear(2 * h, h)
        self.cls_proj = nn.Linear(d, h)
        self.resampler = PerceiverResampler(d, config.resampler_depth, config.resampler_heads,
                                            config.resampler_dim_head, config.resampler_latents)
        self.latent_proj = nn.Linear(d, h)
        if config.gripper_stream:
            self.gripper_cls_proj = nn.Linear(d, h)
            self.gripper_resampler = PerceiverResampler(d, config.resampler_depth, config.resampler_heads,
                                                        config.resampler_dim_head, config.resampler_latents)
            self.gripper_latent_proj = nn.Linear(d, h)
        if config.flow_tokens:
            self.flow_proj = nn.Linear(config.flow_slots * config.flow_features, h)
            n_flow = config.flow_slots * config.flow_features
            self.register_buffer("flow_mean", torch.tensor(config.flow_mean or [0.0] * n_flow), persistent=False)
            self.register_buffer("flow_std", torch.tensor(config.flow_std or [1.0] * n_flow), persistent=False)
        if config.goal_token:
            self.goal_proj = nn.Linear(d, h)
        self.act_query = nn.Parameter(torch.randn(h) * 0.02)
        self.obs_queries = nn.Parameter(torch.randn(config.fwd_n, h) * 0.02)
        self.prog_query = nn.Parameter(torch.randn(h) * 0.02)
        self.time_emb = nn.Embedding(config.history, h)
        self.blocks = nn.ModuleList(Block(h, config.heads, config.mlp_ratio, config.dropout) for _ in range(config.layers))
        self.norm = nn.LayerNorm(h)
        self.obs_head = nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.Linear(h, config.obs_targets * d))
        if config.obs_residual:  # predicts z_{t+j} - z_t: starts exactly at the copy-current-z baseline
            nn.init.zeros_(self.obs_head[-1].weight)
            nn.init.zeros_(self.obs_head[-1].bias)
        if config.flow_forecast:
            self.flow_head = nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.Linear(h, config.flow_slots * 2))
        self.prog_head = nn.Sequential(nn.Linear(h, h), nn.GELU(), nn.Linear(h, 1))
        self.action_head = ActionCVAE(config)
        self._layout = self._token_layout(config.history)

    # ----- sequence layout --------------------------------------------------------------------------------
    def _token_layout(self, steps: int) -> dict[str, torch.Tensor]:
        """Per token of a `steps`-step sequence: time index and bool flags (query, state, gripper stream, flow, [ACT],
        [OBS])."""
        c = self.config
        kinds = (["lang", "state", "cls"] + ["lat"] * c.resampler_latents + ["grip"] * c.gripper_tokens
                 + ["flow"] * int(c.flow_tokens) + ["goal"] * int(c.goal_token) + ["act"] + ["obs"] * c.fwd_n + ["prog"])
        per_step = len(kinds)
        time = torch.arange(steps).repeat_interleave(per_step)
        flags = {name: torch.tensor([k in kind for k in kinds]).repeat(steps)
                 for name, kind in (("query", ("act", "obs", "prog")), ("state", ("state",)), ("grip", ("grip",)),
                                    ("flow", ("flow",)), ("act", ("act",)), ("obs", ("obs",)))}
        return {"time": time, **flags}

    def attention_mask(self, valid: torch.Tensor, state_valid: torch.Tensor,
                       gripper_valid: torch.Tensor | None = None, flow_valid: torch.Tensor | None = None) -> torch.Tensor:
        """valid bool (B, h) steps present, state_valid / gripper_valid / flow_valid bool (B,) (None: all) -> mask
        bool (B, 1, L, L), True = attend."""
        steps = valid.shape[1]
        n = steps * self.config.tokens_per_step
        time, query, state, grip, flow, act, obs = (v[:n].to(valid.device) for v in self._layout.values())
        every = torch.ones(valid.shape[0], dtype=torch.bool, device=valid.device)
        gripper_valid = every if gripper_valid is None else gripper_valid
        flow_valid = every if flow_valid is None else flow_valid
        keys = ~query[None, :]
        if self.config.act_reads_obs:
            keys = keys | (act[:, None] & obs[None, :])
        allowed = keys & (time[None, :] <= time[:, None])
        key_ok = (valid[:, time] & (~state[None, :] | state_valid[:, None])
                  & (~grip[None, :] | gripper_valid[:, None]) & (~flow[None, :] | flow_valid[:, None]))
        eye = torch.eye(n, dtype=torch.bool, device=valid.device)
        return ((allowed[None] & key_ok[:, None, :]) | eye)[:, None]

    # ----- forward ----------------------------------------------------------------------------------------
    def embed_state(self, state: torch.Tensor) -> torch.Tensor:
        """state (..., state_dim): arm (geometry.state_features, normalised by the config's statistics) + gripper
        (+1 open / -1 closed, one-hot) -> (..., hidden)."""
        gripper = F.one_hot((state[..., -1] > 0).long(), 2).to(state.dtype)
        arm = (state[..., :-1] - self.state_mean.to(state.dtype)) / self.state_std.to(state.dtype)
        return self.state_proj(torch.cat([self.arm_proj(arm), self.gripper_proj(gripper)], -1))

    def forward(
        self,
        z: torch.Tensor,
        lang: torch.Tensor,
        state: torch.Tensor | None = None,
        valid: torch.Tensor | None = None,
        actions: torch.Tensor | None = None,
        action_mask: torch.Tensor | None = None,
        with_actions: bool = True,
        z_gripper: torch.Tensor | None = None,
        flow: torch.Tensor | None = None,
        goal: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Run g_psi over a history window.

        z (B, h, z_tokens, z_dim); lang (B, lang_dim); state (B, h, state_dim) or None (no state: its tokens are
        masked out, as for human videos); valid bool (B, h) (False = left padding); actions (B, h, k, 7)
        and action_mask bool (B, h, k) feed the CVAE posterior (sampled in training, its mean in eval;
        None: the prior mean, latent 0). With config.cvae False the head is a plain decoder: latent 0 always.
        z_gripper (B, h, z_tokens, z_dim) with config.gripper_stream (None: its tokens masked out, as for videos);
        flow (B, h, flow_slots, config.flow_features) with config.flow_tokens (None: masked out); goal (B, z_tokens, z_dim), the goal
        image's z, with config.goal_token (required there).
        Returns obs (B, h, fwd_n, obs_targets, z_dim), progress (B, h), with config.flow_forecast flow_forecast
        (B, h, fwd_n, flow_slots, 2) and, with `with_actions`,
        arm (B, h, k, 6), gripper_logit (B, h, k), plus mu / logvar (B, h, latent) when actions are given.
        """
        c = self.config
        if z.ndim != 4 or z.shape[2:] != (c.z_tokens, c.z_dim):
            raise ValueError(f"z must be (B, h, {c.z_tokens}, {c.z_dim}) for this model, got {tuple(z.shape)}")
        b, steps = z.shape[:2]
        if steps > c.history:
            raise ValueError(f"history window of {steps} steps exceeds the model's history {c.history}")
        if lang.shape != (b, c.lang_dim):
            raise ValueError(f"lang must be (B, {c.lang_dim}), got {tuple(lang.shape)}")
        if valid is None:
            valid = torch.ones(b, steps, dtype=torch.bool, device=z.device)
        zn = self.z_norm(self._standardise(z))
        if c.z_dropout >= 1.0 or (self.training and c.z_dropout > 0):  # 1.0: never sees z (an ablation)
            keep = torch.rand(b, device=z.device) >= c.z_dropout
            zn = zn * keep[:, None, None, None].to(zn.dtype)
        if c.z_has_cls:
            cls, patches = zn[:, :, 0], zn[:, :, 1:]
        else:
            cls, patches = zn.mean(2), zn
        latents = self.resampler(patches.reshape(b * steps, c.n_patches, c.z_dim))
        latents = self.latent_proj(latents).view(b, steps, c.resampler_latents, c.hidden)
        tok_lang = self.lang_proj(lang)[:, None, None].expand(b, steps, 1, c.hidden)
        if state is None:
            tok_state = torch.zeros(b, steps, 1, c.hidden, device=z.device, dtype=latents.dtype)
            state_valid = torch.zeros(b, dtype=torch.bool, device=z.device)
        else:
            tok_state = self.embed_state(state)[:, :, None]
            state_valid = torch.ones(b, dtype=torch.bool, device=z.device)
        queries = torch.cat([self.act_query[None], self.obs_queries, self.prog_query[None]])
        gripper_tokens, gripper_valid = self._gripper_tokens(z_gripper, b, steps, latents.dtype)
        flow_tokens, flow_valid = self._flow_tokens(flow, b, steps, latents.dtype)
        tokens = torch.cat([
            tok_lang, tok_state.to(latents.dtype), self.cls_proj(cls)[:, :, None], latents, *gripper_tokens,
            *flow_tokens, *self._goal_tokens(goal, b, steps), queries[None, None].expand(b, steps, -1, -1),
        ], 2)
        tokens = tokens + self.time_emb.weight[:steps][None, :, None]
        x = tokens.reshape(b, steps * c.tokens_per_step, c.hidden)
        mask = self.attention_mask(valid, state_valid, gripper_valid, flow_valid)
        for block in self.blocks:
            x = block(x, mask)
        x = self.norm(x).view(b, steps, c.tokens_per_step, c.hidden)
        i_act = 3 + c.resampler_latents + c.gripper_tokens + int(c.flow_tokens) + int(c.goal_token)
        x_obs = x[:, :, i_act + 1:i_act + 1 + c.fwd_n]
        obs = self.obs_head(x_obs).view(b, steps, c.fwd_n, c.obs_targets, c.z_dim)
        if c.obs_residual:
            obs = obs + pool_obs_targets(z, c)[:, :, None].to(obs.dtype)
        out: dict[str, torch.Tensor] = {
            "obs": obs,
            "progress": torch.sigmoid(self.prog_head(x[:, :, -1]).squeeze(-1)),
        }
        if c.flow_forecast:
            out["flow_forecast"] = self.flow_head(x_obs).view(b, steps, c.fwd_n, c.flow_slots, 2)
        if with_actions:
            cond = x[:, :, i_act].reshape(b * steps, c.hidden)
            if actions is not None and c.cvae:
                if action_mask is None:
                    action_mask = torch.ones(actions.shape[:3], dtype=torch.bool, device=z.device)
                mu, logvar = self.action_head.encode(cond, actions.reshape(b * steps, c.chunk, -1).to(cond.dtype),
                                                     action_mask.reshape(b * steps, c.chunk))
                latent = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar) if self.training else mu
                out["mu"], out["logvar"] = mu.view(b, steps, -1), logvar.view(b, steps, -1)
            else:
                latent = torch.zeros(b * steps, c.cvae_latent, device=z.device, dtype=cond.dtype)
            arm, grip = self.action_head.decode(cond, latent)
            out["arm"], out["gripper_logit"] = arm.view(b, steps, c.chunk, -1), grip.view(b, steps, c.chunk)
        return out

    def _goal_tokens(self, goal: torch.Tensor | None, b: int, steps: int) -> list[torch.Tensor]:
        """goal z (B, z_tokens, z_dim) -> [goal token (B, steps, 1, hidden)] with config.goal_token, else []."""
        c = self.config
        if not c.goal_token:
            if goal is not None:
                raise ValueError("goal given to a model without goal_token; retrain with goal_token on")
            return []
        if goal is None or tuple(goal.shape) != (b, c.z_tokens, c.z_dim):
            raise ValueError(f"a goal_token model needs goal (B, {c.z_tokens}, {c.z_dim}), got "
                             f"{None if goal is None else tuple(goal.shape)}")
        zn = self.z_norm(self._standardise(goal))
        cls = zn[:, 0] if c.z_has_cls else zn.mean(1)
        return [self.goal_proj(cls)[:, None, None].expand(b, steps, 1, c.hidden)]

    def _optional_input(self, x: torch.Tensor | None, name: str, switch: str, shape: tuple[int, ...],
                        n_tokens: int, dtype: torch.dtype) -> tuple[list[torch.Tensor], torch.Tensor | None] | None:
        """The cases every optional stream shares -> ([tokens], valid (B,)), or None when `x` is to be embedded.

        Off (config.<switch> False): no tokens, and `x` must be None. On and `x` None: `n_tokens` zero tokens
        per step, masked out as keys (valid False). On and `x` given: it must have `shape`.
        """
        if not getattr(self.config, switch):
            if x is not None:
                raise ValueError(f"{name} given to a model without {switch}; retrain with {switch} on")
            return [], None
        if x is None:
            b, steps = shape[:2]
            return ([torch.zeros(b, steps, n_tokens, self.config.hidden, device=self.act_query.device, dtype=dtype)],
                    torch.zeros(b, dtype=torch.bool, device=self.act_query.device))
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} must be {shape}, got {tuple(x.shape)}")
        return None

    def _gripper_tokens(self, z_gripper: torch.Tensor | None, b: int, steps: int,
                        dtype: torch.dtype) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """z_gripper (B, h, z_tokens, z_dim) or None -> ([tokens (B, h, gripper_tokens, hidden)], gripper_valid (B,))."""
        c = self.config
        shared = self._optional_input(z_gripper, "z_gripper", "gripper_stream", (b, steps, c.z_tokens, c.z_dim),
                                      c.gripper_tokens, dtype)
        if shared is not None:
            return shared
        zn = self.z_norm(z_gripper)
        cls, patches = (zn[:, :, 0], zn[:, :, 1:]) if c.z_has_cls else (zn.mean(2), zn)
        latents = self.gripper_resampler(patches.reshape(b * steps, c.n_patches, c.z_dim))
        latents = self.gripper_latent_proj(latents).view(b, steps, c.resampler_latents, c.hidden)
        return [self.gripper_cls_proj(cls)[:, :, None], latents], torch.ones(b, dtype=torch.bool, device=zn.device)

    def _flow_tokens(self, flow: torch.Tensor | None, b: int, steps: int,
                     dtype: torch.dtype) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """flow (B, h, flow_slots, config.flow_features) or None -> ([token (B, h, 1, hidden)], flow_valid (B,))."""
        shared = self._optional_input(flow, "flow", "flow_tokens", (b, steps, self.config.flow_slots, self.config.flow_features),
                                      1, dtype)
        if shared is not None:
            return shared
        flow = (flow.flatten(2).to(dtype) - self.flow_mean.to(dtype)) / self.flow_std.to(dtype)
        return [self.flow_proj(flow)[:, :, None]], torch.ones(b, dtype=torch.bool, device=flow.device)

    def _standardise(self, z: torch.Tensor) -> torch.Tensor:
        """z (..., z_tokens, z_dim) -> (z - z_mean) / z_std with config.z_standardise, else z itself."""
        if not self.config.z_standardise:
            return z
        return (z - self.z_mean.to(z.dtype)) / self.z_std.to(z.dtype)

    # ----- persistence: save_pretrained / from_pretrained / push_to_hub come from HubModel (hub.py) ----------
    def has_module(self, name: str) -> bool:
        """Whether `name` ("resampler", "blocks.0") holds tensors of this model: a name `load_matching`'s `only`
        takes. Some modules exist only with their option on (flow_head with flow_forecast)."""
        return isinstance(name, str) and any(_in_modules(k, [name]) for k in self.state_dict())

    def top_modules(self) -> list[str]:
        """The names of this model's top-level modules that hold tensors, sorted."""
        return sorted({k.split(".")[0] for k in self.state_dict()})

    def load_matching(self, state: dict[str, torch.Tensor], blend: float = 1.0,
                      only: Sequence[str] | None = None) -> dict[str, list[str]]:
        """Copy every tensor of `state` whose name and shape match; report loaded / new / mismatched / unused.
        `blend` < 1: each matching floating tensor becomes blend * state + (1 - blend) * this model's own value
        (its fresh initialisation, when called right after construction); 1 = a plain copy. `only`: module names
        (e.g. "resampler", "blocks.0") whose tensors are loaded; every other tensor keeps this model's value."""
        if not 0.0 <= blend <= 1.0:
            raise ValueError(f"blend must lie in [0, 1] (the stage-1 weights' share), got {blend}")
        own = self.state_dict()
        if only is not None:
            unknown = [m for m in only if not self.has_module(m)]
            if unknown or not only:
                raise ValueError(f"{'no module ' + ', '.join(map(repr, unknown)) if unknown else 'no module named'}"
                                 f" in this model; its modules: {', '.join(self.top_modules())}")
            state = {k: v for k, v in state.items() if _in_modules(k, only)}
        loaded = [k for k, v in state.items() if k in own and own[k].shape == v.shape]
        mismatched = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
        mixed = {k: blend * state[k].to(own[k].dtype) + (1.0 - blend) * own[k]
                 if blend < 1.0 and own[k].is_floating_point() else state[k] for k in loaded}
        self.load_state_dict(mixed, strict=False)
        return {
            "loaded": sorted(loaded),
            "new": sorted(k for k in own if k not in state or k in mismatched),
            "mismatched": sorted(mismatched),
            "unused": sorted(k for k in state if k not in own),
        }



def _in_modules(name: str, modules: Sequence[str]) -> bool:
    """Whether the tensor `name` ("blocks.0.qkv.weight") belongs to one of `modules` ("blocks", "blocks.0")."""
    return any(name == m or name.startswith(m + ".") for m in modules)


def __getattr__(name: str) -> Any:
    """`VisaFlowPolicy`, the network's name before 0.2 (kept for one release, with a DeprecationWarning)."""
    if name == "VisaFlowPolicy":
        import warnings

        warnings.warn("VisaFlowPolicy is now VisaFlowModel (the network; VisaFlowAgent is the closed-loop policy); "
                      "the old name goes in visaflow-policy 0.3", DeprecationWarning, stacklevel=2)
        return VisaFlowModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
