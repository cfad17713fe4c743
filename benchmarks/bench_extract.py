"""extract: ViSA-Flow feature extraction frames/s vs encoding the raw frames alone (target overhead <= 25%).

One 32-frame playtable clip (200x200 rgb_static with its entity segmentation, the expert opening the
drawer). Candidate: the whole `FlowPipeline` call (sim grounding + segmentation on frame 0, 256 points,
lk tracking, Eq. 1 mask, Eq. 2 modulation, encoding). Baseline: `encoder.encode(frames)` on the raw frames.
Both sides alternate, best of 3. Encoder: the embedded CPU default, pretrain-mae's SMALL_CONFIG ViT-MAE
(128 px, 65 tokens x 192, random weights: same cost as trained ones); the ViT-B/16 architecture of the
`mae` plugin's default checkpoint is measured too and reported in the notes. 1 torch thread.
Cheaper tracking settings (`TRACKER_VARIANTS`) are timed against the default lk side by side (best of 3,
alternating) and compared by the IoU of their Eq. 1 mask with the default's over the clip (details and notes).
"""

from __future__ import annotations

from _common import INSTRUCTION, SCRATCH, alternate, load_text, playtable_clip, small_mae, threads

#: name -> (lk options, num_points): cheaper settings whose masks differ from the default's
TRACKER_VARIANTS = {"max_level_2": ({"max_level": 2}, 256), "fb_every_2": ({"fb_every": 2}, 256),
                    "win_size_11": ({"win_size": 11}, 256), "points_128": ({}, 128)}


def _tracker_variants(clip, repeats: int) -> dict:
    """{name: {"lk_ms_per_frame", "speedup", "mask_iou"}} of each TRACKER_VARIANTS entry vs the default lk."""
    from visaflow_core import registry
    from visaflow_encode.mask import amplification_mask
    from visaflow_encode.pipeline import DEFAULT_RADIUS, FlowPipeline

    runs, masks = {}, {}
    for name, (options, points) in {"default": ({}, 256), **TRACKER_VARIANTS}.items():
        pipe = FlowPipeline(registry.create("grounder", "sim"), registry.create("segmenter", "sim"),
                            registry.create("tracker", "lk", **options), None, num_points=points)
        queries, _ = pipe.queries(clip.frames[0], clip.instruction, clip.domain, clip.segmentation)
        tracks = pipe.tracker.track(clip.frames, queries)
        masks[name] = amplification_mask(tracks.points, tracks.visible, clip.frames.shape[1:3], DEFAULT_RADIUS) > 0
        runs[name] = lambda tracker=pipe.tracker, q=queries: tracker.track(clip.frames, q)
    best = alternate(runs, repeats)
    n, ref = len(clip.frames), masks["default"]
    return {name: {"lk_ms_per_frame": best[name] / n * 1e3, "speedup": best["default"] / best[name],
                   "mask_iou": float((masks[name] & ref).sum() / max((masks[name] | ref).sum(), 1))}
            for name in TRACKER_VARIANTS}


def _measure(encoder, clip, repeats: int) -> dict:
    from visaflow_core import registry
    from visaflow_encode.pipeline import FlowPipeline

    pipe = FlowPipeline(registry.create("grounder", "sim"), registry.create("segmenter", "sim"),
                        registry.create("tracker", "lk"), encoder)
    arrays, info = pipe(clip)  # warm-up of both paths (first torch calls allocate)
    encoder.encode(clip.frames)
    best = alternate({"raw": lambda: encoder.encode(clip.frames), "flow": lambda: pipe(clip)}, repeats)
    stages = pipe.timings(clip, repeats=1)
    n = len(clip.frames)
    return {"raw_fps": n / best["raw"], "flow_fps": n / best["flow"], "overhead": best["flow"] / best["raw"] - 1,
            "raw_s": best["raw"], "flow_s": best["flow"], "stages_s": stages, "entities": info["entities"],
            "z_shape": list(arrays["z"].shape), "visible_fraction": info["visible_fraction"]}


def run(quick: bool = False) -> dict:
    from transformers import ViTMAEConfig, ViTMAEModel
    from visaflow_core import Clip, EntitySegmentation, registry

    data = playtable_clip(4 if quick else 32)
    clip = Clip("bench", data["rgb_static"], INSTRUCTION, "robot", "open_drawer",
                EntitySegmentation(data["seg_static"], data["entity_names"]))
    repeats = 1 if quick else 3
    with threads(1):
        small = _measure(registry.create("encoder", "mae", weights=str(small_mae())), clip, repeats)
        base = None
        if not quick:
            folder = SCRATCH / "mae-vit-b16"
            if not (folder / "config.json").is_file():
                ViTMAEModel(ViTMAEConfig(mask_ratio=0.0)).save_pretrained(folder)  # ViT-B/16 at 224, random weights
            base = _measure(registry.create("encoder", "mae", weights=str(folder)), clip, 2)
        variants = _tracker_variants(clip, repeats)
    st = small["stages_s"]
    notes = (f"small MAE {small['z_shape'][1]}x{small['z_shape'][2]} tokens: overhead {100 * small['overhead']:.0f}%; "
             f"stages for {len(clip.frames)} frames: ground {st['ground_s'] * 1e3:.0f} ms, lk {st['track_s'] * 1e3:.0f} ms, "
             f"mask {st['mask_s'] * 1e3:.0f} ms, modulate {st['modulate_s'] * 1e3:.0f} ms, encode {st['encode_s'] * 1e3:.0f} ms")
    if base is not None:
        notes += (f"; ViT-B/16 (197x768): raw {base['raw_fps']:.1f} -> flow {base['flow_fps']:.1f} frames/s, "
                  f"overhead {100 * base['overhead']:.0f}%")
    notes += ("; cheaper lk (speed-up, mask IoU vs default): "
              + ", ".join(f"{k} {v['speedup']:.2f}x IoU {v['mask_iou']:.3f}" for k, v in variants.items()))
    notes += f"; entities {small['entities']}; 1 thread; {load_text()}"
    return {
        "what": f"extraction of {len(clip.frames)} playtable frames (sim, lk, mae small)",
        "baseline": "raw encode", "baseline_value": small["raw_fps"],
        "candidate": "ViSA-Flow", "candidate_value": small["flow_fps"],
        "unit": "frames/s", "ratio": 1 + small["overhead"], "target": "<= 1.25 (overhead <= 25%)",
        "met": small["overhead"] <= 0.25,
        "details": {"small_mae": small, "vit_b16": base, "tracker_variants": variants},
        "notes": notes,
    }
