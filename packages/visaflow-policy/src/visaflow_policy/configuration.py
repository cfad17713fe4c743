"""`VisaFlowConfig`: the architecture of the policy transformer g_psi (LeRobot-style config/model pair).

Sizes of the inputs (`z_tokens`, `z_dim`, `lang_dim`) are filled from the feature store and the language
encoder by the trainer; the rest is the architecture. Two presets: `tiny` (CPU, trains in a minute on two
cores) and `gr1` (GR-1 sizes: hidden 384, 12 layers, 12 heads, history 10, Perceiver 3 x 4 heads x 128,
9 latents; GR-MG action CVAE: chunk 5, latent 32, 4 + 4 blocks of width 128).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from visaflow_policy.geometry import STATE_DIM, flow_feature_columns

CONFIG_NAME = "config.json"


@dataclass
class VisaFlowConfig:
    """Architecture of g_psi; see the module docstring and the package README for each choice."""

    # inputs (filled from the feature store / language encoder)
    z_tokens: int = 17
    z_dim: int = 64
    z_has_cls: bool = True
    lang_dim: int = 384
    language: str = "minilm"
    language_options: dict[str, Any] = field(default_factory=dict)
    # transformer
    hidden: int = 64
    layers: int = 2
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    # modality dropout in training: the probability that a sample's image features z (CLS + resampled latents)
    # are blanked for its whole window, so [ACT] also learns to act from state, language and flow tokens;
    # 1.0 blanks them in evaluation too (the policy without image features, an ablation)
    z_dropout: float = 0.0
    history: int = 4
    # Perceiver resampler over patch tokens
    resampler_depth: int = 1
    resampler_heads: int = 2
    resampler_dim_head: int = 32
    resampler_latents: int = 4
    # queries / heads
    chunk: int = 3
    fwd_n: int = 3
    obs_grid: int = 2
    obs_target_norm: bool = True
    # [OBS] predicts the change of the pooled target from the current step (z^_{t+j} = pool(z_t) + head);
    # the presets turn it on, False is the model of version 0.1 (checkpoints without the key load as before)
    obs_residual: bool = False
    cvae: bool = True
    cvae_latent: int = 8
    cvae_dim: int = 64
    cvae_layers: int = 1
    cvae_heads: int = 4
    arm_dim: int = 6
    state_dim: int = STATE_DIM
    # per-dimension mean / std of the state's first state_dim - 1 values (the gripper is one-hot), filled by
    # the stage-2 trainer from its training clips (LeRobot-style input normalisation); None: raw values
    state_mean: list[float] | None = None
    state_std: list[float] | None = None
    # second z stream: the gripper camera (z_gripper, same encoder), its own CLS + resampled latents per step
    gripper_stream: bool = False
    # one token per step from where each grounded entity's tracked points are (geometry.flow_geometry)
    flow_tokens: bool = False
    flow_slots: int = 3
    # the flow token's 6th feature per slot, the x-y correlation of the points (an object's tilt); the presets turn
    # it on, False is the 5-feature token of version 0.2 (checkpoints without the key load as before)
    flow_correlation: bool = False
    # two more features per slot, the direction of the points' principal axis as (cos 2θ, sin 2θ) (an elongated
    # object's yaw, which the stds and correlation give only through a division and an arctan); False: as before
    flow_axis: bool = False
    # per-feature mean / std of the flow token's flow_slots x flow_features values, filled by the trainer from the
    # clips of the stage it trains when flow_normalise (as state_mean / state_std); None: raw values (checkpoints
    # without the keys, or flow_normalise=False)
    flow_normalise: bool = True
    flow_mean: list[float] | None = None
    flow_std: list[float] | None = None
    # per-stage standardisation of the image features (AdaBN-style alignment of the two domains): each stage's
    # trainer fills z_mean / z_std from the clips it trains on, per feature, one row for the CLS token and one for
    # the patch tokens (one row for all tokens without z_has_cls), and z enters as (z - mean) / std, so stage 1's
    # hand clips and stage 2's robot frames reach the network at the same place and scale; False: raw z
    z_standardise: bool = False
    z_mean: list[list[float]] | None = None
    z_std: list[list[float]] | None = None
    # GR-MG's goal conditioning: one token per step from the goal image's z (its CLS token; `gr-mg` baseline)
    goal_token: bool = False
    # flow forecast: with K > 0 each [OBS]_j also predicts where each grounded entity's tracked points go, the
    # displacement of their centroid from step t to t + j K (flow_slots x 2, image units of [-1, 1] x
    # FLOW_FORECAST_SCALE): the semantic action flow's own motion, which a hand and a gripper share; 0: off
    flow_forecast: int = 0
    # Seer-style foresight (Tian et al. 2024, predictive inverse dynamics): [ACT] of step t also attends the [OBS]
    # queries of steps <= t, so the forecast that stage 1 trains on video feeds the action; False: GR-1's mask, in
    # which no query is a key (checkpoints without the key load as before)
    act_reads_obs: bool = False
    # inference only (LeRobot's ACT `temporal_ensemble_coeff`): the agent executes the exp(-m i)-weighted mean of
    # what the last `chunk` predictions said for the step (ACT, Zhao et al. 2023); None: the newest chunk's first
    temporal_ensemble: float | None = None

    def __post_init__(self) -> None:
        for name in ("z_tokens", "z_dim", "lang_dim", "state_dim", "hidden", "layers", "heads", "history", "chunk", "fwd_n",
                     "resampler_latents", "resampler_depth", "cvae_latent", "cvae_dim", "cvae_layers", "obs_grid", "flow_slots"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"VisaFlowConfig.{name} must be >= 1, got {getattr(self, name)}")
        if int(self.flow_forecast) < 0:
            raise ValueError(f"VisaFlowConfig.flow_forecast must be >= 0 (0: off), got {self.flow_forecast}")
        m = self.temporal_ensemble
        if m is not None and (isinstance(m, bool) or not isinstance(m, int | float) or not m >= 0):
            raise ValueError(f"VisaFlowConfig.temporal_ensemble must be a number >= 0 (ACT's m; 0 = a plain mean; "
                             f"None: off), got {m!r}")
        if not 0.0 <= self.z_dropout <= 1.0:
            raise ValueError(f"VisaFlowConfig.z_dropout must be in [0, 1], got {self.z_dropout}")
        if self.hidden % self.heads:
            raise ValueError(f"hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        if self.cvae_dim % self.cvae_heads:
            raise ValueError(f"cvae_dim ({self.cvae_dim}) must be divisible by cvae_heads ({self.cvae_heads})")
        for name in ("state_mean", "state_std"):
            value = getattr(self, name)
            if value is not None and len(value) != self.state_dim - 1:
                raise ValueError(f"VisaFlowConfig.{name} needs state_dim - 1 = {self.state_dim - 1} values, got {len(value)}")
        if self.state_std is not None and min(self.state_std) <= 0:
            raise ValueError("VisaFlowConfig.state_std must be positive")
        for name in ("flow_mean", "flow_std"):
            value = getattr(self, name)
            if value is not None and len(value) != self.flow_slots * self.flow_features:
                raise ValueError(f"VisaFlowConfig.{name} needs flow_slots x flow_features = "
                                 f"{self.flow_slots * self.flow_features} values, got {len(value)}")
        if self.flow_std is not None and min(self.flow_std) <= 0:
            raise ValueError("VisaFlowConfig.flow_std must be positive")
        for name in ("z_mean", "z_std"):
            value = getattr(self, name)
            if value is not None and (len(value) != self.z_rows or any(len(row) != self.z_dim for row in value)):
                raise ValueError(f"VisaFlowConfig.{name} needs {self.z_rows} rows of z_dim = {self.z_dim} values")
        if self.z_std is not None and min(min(row) for row in self.z_std) <= 0:
            raise ValueError("VisaFlowConfig.z_std must be positive")
        if self.z_has_cls and self.z_tokens < 2:
            raise ValueError("z_has_cls needs at least one patch token besides the CLS token (z_tokens >= 2)")

    @property
    def z_rows(self) -> int:
        """Rows of z_mean / z_std: the CLS token and the patch tokens (2), or all tokens alike (1)."""
        return 2 if self.z_has_cls else 1

    @property
    def n_patches(self) -> int:
        """Patch tokens of z (all tokens but the CLS one)."""
        return self.z_tokens - 1 if self.z_has_cls else self.z_tokens

    @property
    def obs_targets(self) -> int:
        """Tokens each [OBS] query predicts per future step: CLS + obs_grid**2 pooled patch tokens."""
        return 1 + min(self.obs_grid**2, self.n_patches)

    @property
    def flow_features(self) -> int:
        """Features per flow slot (geometry.flow_geometry): 5, + 1 with flow_correlation, + 2 with flow_axis."""
        return len(flow_feature_columns(self.flow_correlation, self.flow_axis))

    @property
    def gripper_tokens(self) -> int:
        """Gripper-camera tokens per step: its CLS + resampled latents (0 without the stream)."""
        return 1 + self.resampler_latents if self.gripper_stream else 0

    @property
    def tokens_per_step(self) -> int:
        """lang, state, CLS, resampled latents, [gripper CLS, gripper latents], [flow], [goal], [ACT], [OBS] x fwd_n,
        [PROG]."""
        return (3 + self.resampler_latents + self.gripper_tokens + int(self.flow_tokens) + int(self.goal_token) + 1
                + self.fwd_n + 1)

    def replace(self, **changes: Any) -> VisaFlowConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VisaFlowConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown VisaFlowConfig fields {unknown}; known fields: {sorted(known)}")
        return cls(**data)

    def save(self, directory: str | os.PathLike) -> Path:
        path = Path(directory) / CONFIG_NAME
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"model_type": "visaflow", **self.to_dict()}, indent=2, sort_keys=True))
        return path

    @classmethod
    def load(cls, directory: str | os.PathLike) -> VisaFlowConfig:
        path = Path(directory) / CONFIG_NAME
        if not path.is_file():
            raise FileNotFoundError(f"no {CONFIG_NAME} in {directory}: not a VisaFlowModel checkpoint folder")
        data = json.loads(path.read_text())
        data.pop("model_type", None)
        return cls.from_dict(data)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> VisaFlowConfig:
        """`tiny` or `gr1`, with field overrides."""
        if name not in PRESETS:
            raise ValueError(f"unknown VisaFlowConfig preset {name!r}; presets: {', '.join(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})


PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"obs_residual": True, "flow_correlation": True},
    "gr1": {
        "obs_residual": True, "flow_correlation": True,
        "hidden": 384, "layers": 12, "heads": 12, "history": 10, "dropout": 0.1,
        "resampler_depth": 3, "resampler_heads": 4, "resampler_dim_head": 128, "resampler_latents": 9,
        "chunk": 5, "fwd_n": 3, "obs_grid": 3, "cvae_latent": 32, "cvae_dim": 128, "cvae_layers": 4, "cvae_heads": 4,
    },
}
