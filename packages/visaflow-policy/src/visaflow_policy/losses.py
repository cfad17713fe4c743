"""Training objectives: Eq. 3 (stage 1, [OBS] only) and Eq. 4 (stage 2, L_act + lambda_fwd L_obs + lambda_prog L_prog),
each plus lambda_flow L_flow (the MSE of the flow forecast) for a model with `flow_forecast`.

L_act = arm_weight * SmoothL1(arm) + gripper_weight * BCE(gripper) + kl_weight * KL(q(latent) || N(0, I)),
weights defaulting to GR-MG's (1.0, 0.01, 1.0); lambda_fwd 0.1 and lambda_prog 1.0 likewise.
Every term is a mean over the valid (unpadded, inside the clip) entries of the batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class LossWeights:
    """Weights of the Eq. 4 terms (GR-MG defaults)."""

    arm: float = 1.0
    gripper: float = 0.01
    kl: float = 1.0
    lambda_fwd: float = 0.1
    lambda_prog: float = 1.0
    lambda_flow: float = 0.1


def _masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """values (*mask.shape, ...) averaged over entries where mask is true (0 when none is)."""
    mask = mask.to(values.dtype)
    while mask.ndim < values.ndim:
        mask = mask.unsqueeze(-1)
    mask = mask.expand_as(values)
    return (values * mask).sum() / mask.sum().clamp_min(1.0)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """MSE over the entries where `mask` (pred's leading dims) is true: Eq. 3's [OBS] loss, pred / target
    (B, h, n, M, D) with mask (B, h, n), and the flow forecast's, (B, h, n, slots, 2) with mask (B, h, n, slots)."""
    return _masked_mean((pred.float() - target.float()) ** 2, mask)


def _with_flow(terms: dict[str, torch.Tensor], out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
               weights: LossWeights) -> dict[str, torch.Tensor]:
    """terms + {"flow"} (added to "loss" x lambda_flow) when the model forecasts the flow."""
    if "flow_forecast" in out:
        terms["flow"] = masked_mse(out["flow_forecast"], batch["flow_target"], batch["flow_mask"])
        terms["loss"] = terms["loss"] + weights.lambda_flow * terms["flow"]
    return terms


def pretrain_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
                  weights: LossWeights | None = None) -> dict[str, torch.Tensor]:
    """Stage 1 (Eq. 3): {"loss", "obs"} (+ "flow")."""
    obs = masked_mse(out["obs"], batch["obs_target"], batch["obs_mask"])
    return _with_flow({"loss": obs, "obs": obs}, out, batch, weights or LossWeights())


def finetune_loss(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor],
                  weights: LossWeights) -> dict[str, torch.Tensor]:
    """Stage 2 (Eq. 4): {"loss", "act", "arm", "gripper", "kl", "obs", "progress"} (+ "flow")."""
    amask, valid = batch["action_mask"], batch["valid"]
    arm = _masked_mean(F.smooth_l1_loss(out["arm"].float(), batch["actions"][..., :-1].float(), reduction="none"), amask)
    gripper = _masked_mean(F.binary_cross_entropy_with_logits(
        out["gripper_logit"].float(), batch["actions"][..., -1].float(), reduction="none"), amask)
    if "mu" in out:
        mu, logvar = out["mu"].float(), out["logvar"].float()
        kl = _masked_mean((-0.5 * (1 + logvar - mu**2 - logvar.exp())).sum(-1), valid)
    else:  # the prior mean (evaluation of the actions the model would execute) or no CVAE
        kl = torch.zeros((), device=arm.device)
    act = weights.arm * arm + weights.gripper * gripper + weights.kl * kl
    obs = masked_mse(out["obs"], batch["obs_target"], batch["obs_mask"])
    progress = _masked_mean((out["progress"].float() - batch["progress"].float()) ** 2, valid)
    loss = act + weights.lambda_fwd * obs + weights.lambda_prog * progress
    return _with_flow({"loss": loss, "act": act, "arm": arm, "gripper": gripper, "kl": kl, "obs": obs,
                       "progress": progress}, out, batch, weights)
