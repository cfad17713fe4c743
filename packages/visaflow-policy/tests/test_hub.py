"""Hub-style persistence (huggingface_hub's ModelHubMixin): save_pretrained writes config, weights and a model
card; from_pretrained takes a local folder or a hub id, resolved offline here from a pre-filled hub cache."""

from __future__ import annotations

import shutil

import pytest
import torch
from visaflow_policy import VisaFlowConfig, VisaFlowModel

CFG = {"z_tokens": 5, "z_dim": 8, "lang_dim": 8, "hidden": 32, "heads": 2, "layers": 1, "cvae_dim": 16,
       "cvae_heads": 2, "resampler_dim_head": 16}


def _inputs(cfg: VisaFlowConfig) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(3)
    return {"z": torch.randn(2, cfg.history, cfg.z_tokens, cfg.z_dim, generator=g),
            "lang": torch.randn(2, cfg.lang_dim, generator=g),
            "state": torch.randn(2, cfg.history, cfg.state_dim, generator=g),
            "valid": torch.ones(2, cfg.history, dtype=torch.bool)}


def _same_actions(a: VisaFlowModel, b: VisaFlowModel) -> bool:
    x = _inputs(a.config)
    with torch.no_grad():
        out_a, out_b = a.eval()(**x), b.eval()(**x)
    return all(torch.equal(out_a[k], out_b[k]) for k in ("arm", "gripper_logit", "obs", "progress"))


def _into_hub_cache(folder, cache, repo_id: str) -> None:
    """Copy a saved model folder into the layout huggingface_hub's cache uses: models--ORG--NAME/{refs/main,
    snapshots/REV/...}."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("0" * 40)
    shutil.copytree(folder, repo / "snapshots" / ("0" * 40))


@pytest.fixture
def model() -> VisaFlowModel:
    torch.manual_seed(0)
    return VisaFlowModel(VisaFlowConfig.preset("tiny", **CFG))


def test_save_pretrained_writes_a_model_card_with_the_config_and_the_runs_results(model, tmp_path):
    folder = model.save_pretrained(tmp_path / "m", model_card_kwargs={"results": {"avg_len": 2.5},
                                                                     "train_config": {"steps": 7}})
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    card = (folder / "README.md").read_text()
    assert "library_name: visaflow" in card and "robotics" in card
    assert '"avg_len": 2.5' in card and '"steps": 7' in card and f'"hidden": {model.config.hidden}' in card
    assert _same_actions(model, VisaFlowModel.from_pretrained(folder))


def test_a_hub_id_loads_offline_from_the_hub_cache(model, tmp_path, monkeypatch):
    _into_hub_cache(model.save_pretrained(tmp_path / "m"), tmp_path / "hub", "visaflow/tiny")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    loaded = VisaFlowModel.from_pretrained("visaflow/tiny", cache_dir=str(tmp_path / "hub"), local_files_only=True)
    assert _same_actions(model, loaded)


def test_missing_folders_and_unreachable_hub_ids_say_what_is_missing(tmp_path, monkeypatch):
    with pytest.raises(FileNotFoundError, match="neither a folder written by save_pretrained nor a hub id"):
        VisaFlowModel.from_pretrained(tmp_path / "absent")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(FileNotFoundError, match="could not fetch the policy 'visaflow/absent'.*local folder"):
        VisaFlowModel.from_pretrained("visaflow/absent", cache_dir=str(tmp_path / "hub"), local_files_only=True)


def test_the_diffusion_baseline_saves_and_loads_through_the_same_hub_mixin(tmp_path, monkeypatch):
    from visaflow_policy.baselines.diffusion import DiffusionConfig, DiffusionPolicy

    torch.manual_seed(0)
    model = DiffusionPolicy(DiffusionConfig(z_tokens=5, z_dim=8, lang_dim=8, pred_horizon=8, cond_dim=16,
                                            down_dims=[8, 16], step_embed_dim=8))
    folder = model.save_pretrained(tmp_path / "dp")
    assert sorted(p.name for p in folder.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    assert "diffusion-policy" in (folder / "README.md").read_text()
    _into_hub_cache(folder, tmp_path / "hub", "visaflow/tiny-dp")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    loaded = DiffusionPolicy.from_pretrained("visaflow/tiny-dp", cache_dir=str(tmp_path / "hub"), local_files_only=True)
    assert loaded.config == model.config
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values()))
    with pytest.raises(ValueError, match="not a 'diffusion-policy' one"):
        DiffusionPolicy.from_pretrained(VisaFlowModel(VisaFlowConfig.preset("tiny", **CFG)).save_pretrained(tmp_path / "vf"))
