"""store: training windows/s from the packed feature store vs from CALVIN's per-frame npz layout (target >= 10x).

Data: 16 annotated clips x 64 frames. The npz side is CALVIN's layout exactly as `visaflow data generate`
writes it (one `episode_%07d.npz` per frame, np.savez_compressed, rgb_static / rgb_gripper / seg_static /
actions / rel_actions / robot_obs / scene_obs, plus lang_annotations/auto_lang_ann.npy), with frames rendered
from the playtable. The store side is `visaflow_core.featurestore` holding the same clips' z float16
(T, 65, 192) (the SMALL_CONFIG MAE's shape) and robot arrays.

A window is what one training sample of the `tiny` policy needs (history 4, action chunk 3, 3 future
observations). Candidate: `visaflow_policy.datasets.WindowDataset[i]` (finetune stage: z, obs targets,
end-effector actions, state, masks), freshly opened, so every clip is read from its shard once. Baseline:
the same windows read from the npz files with `CalvinDataset.load_frame` (rgb_static, actions, rel_actions,
robot_obs of every frame the window touches), as per-frame loaders (GR-1, GR-MG) do; the image encoder the
npz path would still have to run is not counted. Same 512 windows in the same shuffled order on both sides.
"""

from __future__ import annotations

import pickle
import time

import numpy as np
from _common import INSTRUCTION, SCRATCH, language, load_text, playtable_clip

KEYS = ("rgb_static", "actions", "rel_actions", "robot_obs")


def _write_data(root, clips: int, length: int, pool: dict, cfg) -> tuple:
    """CALVIN npz split + feature store of the same clips -> (split_dir, store_dir)."""
    from visaflow_core.featurestore import FeatureStoreWriter
    from visaflow_policy.geometry import world_relative_to_absolute

    split = root / "calvin" / "training"
    (split / "lang_annotations").mkdir(parents=True, exist_ok=True)
    store_dir = root / "store"
    rng = np.random.default_rng(0)
    n_pool = len(pool["rgb_static"])
    absolute = world_relative_to_absolute(pool["robot_obs"], pool["rel_actions"])
    indx = []
    with FeatureStoreWriter(store_dir, {"encoder": "mae-small", "n_tokens": cfg.z_tokens, "D": cfg.z_dim}) as store:
        for c in range(clips):
            start = c * length
            rows = [(start + t, (c * 7 + t) % n_pool) for t in range(length)]
            for frame, k in rows:
                np.savez_compressed(split / f"episode_{frame:07d}.npz", rgb_static=pool["rgb_static"][k],
                                    rgb_gripper=pool["rgb_gripper"][k], seg_static=pool["seg_static"][k],
                                    actions=absolute[k], rel_actions=pool["rel_actions"][k].astype(np.float64),
                                    robot_obs=pool["robot_obs"][k], scene_obs=pool["scene_obs"][k])
            ks = [k for _, k in rows]
            z = rng.standard_normal((length, cfg.z_tokens, cfg.z_dim)).astype(np.float16)
            store.add(f"training_{start:07d}_{start + length - 1:07d}",
                      {"z": z, "actions": absolute[ks], "rel_actions": pool["rel_actions"][ks].astype(np.float64),
                       "robot_obs": pool["robot_obs"][ks], "scene_obs": pool["scene_obs"][ks]},
                      {"instruction": INSTRUCTION, "task": "open_drawer", "domain": "robot"})
            indx.append((start, start + length - 1))
    ann = {"language": {"ann": [INSTRUCTION] * clips, "task": ["open_drawer"] * clips, "emb": np.zeros((clips, 1, 384))},
           "info": {"indx": indx}}
    with open(split / "lang_annotations" / "auto_lang_ann.npy", "wb") as f:
        pickle.dump(ann, f)  # what np.save of a dict writes, readable with np.load(allow_pickle=True)
    np.save(split / "ep_start_end_ids.npy", np.array(indx))
    return split.parent, store_dir


def _npz_window(reader, start: int, end: int, t: int, cfg) -> dict[str, np.ndarray]:
    """The frames a window at step t of clip [start, end] touches: history t-h+1..t plus chunk / future steps."""
    lo, hi = max(0, t - cfg.history + 1), min(end - start, t + max(cfg.chunk - 1, cfg.fwd_n))
    frames = [reader.load_frame(start + f, KEYS) for f in range(lo, hi + 1)]
    return {k: np.stack([fr[k] for fr in frames]) for k in KEYS}


def run(quick: bool = False) -> dict:
    import torch
    from visaflow_core.datasets.calvin import CalvinDataset
    from visaflow_policy import VisaFlowConfig
    from visaflow_policy.datasets import CACHE_BYTES, WindowDataset, collect_clips, open_stores

    clips, length, n_windows = (2, 8, 8) if quick else (16, 64, 512)
    lang = language()
    cfg = VisaFlowConfig.preset("tiny", z_tokens=65, z_dim=192, lang_dim=int(np.asarray(lang.encode(["x"])).shape[-1]))
    root = SCRATCH / f"store-{clips}x{length}"
    t0 = time.perf_counter()
    calvin_root, store_dir = _write_data(root, clips, length, playtable_clip(16 if quick else 32), cfg)
    write_s = time.perf_counter() - t0
    npz_mb = sum(p.stat().st_size for p in (calvin_root / "training").glob("episode_*.npz")) / 2**20
    store_mb = sum(p.stat().st_size for p in store_dir.glob("*.safetensors")) / 2**20

    order = np.random.default_rng(0).permutation(clips * length)[:n_windows]
    torch.set_num_threads(1)

    def packed(cache_bytes: int = CACHE_BYTES) -> float:
        start = time.perf_counter()
        ds = WindowDataset(collect_clips(open_stores(store_dir), "finetune"), cfg, lang, "finetune", cache_bytes=cache_bytes)
        for i in order:
            ds[int(i)]
        return time.perf_counter() - start

    def npz() -> float:
        start = time.perf_counter()
        reader = CalvinDataset(calvin_root)
        spans = [(a.start, a.end) for a in reader.annotations]
        for i in order:
            a, b = spans[int(i) // length]
            _npz_window(reader, a, b, int(i) % length, cfg)
        return time.perf_counter() - start

    packed()  # warm the page cache of both layouts alike (both were just written)
    npz()
    t_npz = min(npz(), npz())
    t_packed = min(packed(), packed())
    t_packed_nocache = packed(0)  # a budget of 0 keeps only the clip just read
    wps = lambda s: n_windows / s
    return {
        "what": f"{n_windows} shuffled windows over {clips} clips x {length} frames",
        "baseline": "CALVIN npz", "baseline_value": wps(t_npz),
        "candidate": "feature store", "candidate_value": wps(t_packed),
        "unit": "windows/s", "ratio": t_npz / t_packed, "target": ">= 10x", "met": t_npz / t_packed >= 10,
        "details": {"npz_windows_per_s": wps(t_npz), "store_windows_per_s": wps(t_packed),
                    "store_no_clip_cache_windows_per_s": wps(t_packed_nocache), "npz_mb": npz_mb, "store_mb": store_mb,
                    "files_npz": clips * length, "files_store": len(list(store_dir.glob("*.safetensors"))),
                    "write_s": write_s},
        "notes": (f"store read fresh (each clip loaded once, LRU clip cache of {CACHE_BYTES / 2**30:.0f} GiB); with "
                  f"cache_bytes=0 (one clip kept: every window "
                  f"re-reads its clip's z) {wps(t_packed_nocache):.0f} windows/s = {t_npz / t_packed_nocache:.1f}x; "
                  f"npz {clips * length} files {npz_mb:.0f} MB vs {store_mb:.0f} MB in 1 shard; page cache warm both; "
                  f"1 thread; {load_text()}"),
    }
