"""extract: ViSA-Flow feature extraction frames/s vs encoding the raw frames alone (target overhead <= 25%).

Sixteen 32-frame playtable clips (four 128-frame rollouts of the expert opening the drawer, seeds 0-3, each cut in
four; 200x200 rgb_static with its entity segmentation). Candidate: `visaflow_encode.extract.extract` writing them to a
fresh feature store the way every run extracts (local engine, `overlap=True`, `prepare_threads=2`: the next clips'
sim grounding + segmentation on their frame 0, 256 points, lk tracking, Eq. 1 mask, Eq. 2 modulation and the
encoder's resize and normalisation in two threads while clip k's network runs, so it uses the second core). Baseline: `encoder.encode(frames)` on the same raw
frames, one clip after the other. Beside them: the same extraction with one prepare thread (the 2026-12-21 default),
with `overlap=False` (one core), with lk's full pyramid for every point (the tracker before 2026-12-24), the first
four clips alone (the clip count of the 2026-12-21 results: filling and
draining the pipeline weigh more there), one clip's `FlowPipeline` call (the definition of the 2026-12-18
results), and the same comparison in `visaflow demo`'s setting (the rollouts rendered at 128 px, 128 points: there
the encoder is the larger half). All sides alternate, best of 3. Encoder: the embedded CPU default, pretrain-mae's SMALL_CONFIG ViT-MAE
(128 px, 65 tokens x 192, random weights: same cost as trained ones); the ViT-B/16 architecture of the
`mae` plugin's default checkpoint is measured too and reported in the notes. 1 torch thread.
The default lk (slow points first) and cheaper settings (`TRACKER_VARIANTS`) are timed against lk with every point
through the full pyramid (`FULL_PYRAMID`, the default before 2026-12-24) side by side (best of 3, alternating) and
compared by the IoU of their Eq. 1 mask with its mask over the clip (details and notes).
"""

from __future__ import annotations

from _common import INSTRUCTION, SCRATCH, alternate, load_text, playtable_clip, small_mae, threads

#: `visaflow demo`'s extraction: the playtable recorded at the embedded MAE's 128 px, 128 points a clip
DEMO_SIZE, DEMO_POINTS = 128, 128
#: lk with every point through the full pyramid (the default before 2026-12-24): the reference of TRACKER_VARIANTS
FULL_PYRAMID = {"slow_max_level": 3}
#: name -> (lk options, num_points): today's default (slow points first) and cheaper settings of the full pyramid
TRACKER_VARIANTS = {"slow_points_first": ({}, 256), "max_level_2": ({"max_level": 2, "slow_max_level": 2}, 256),
                    "fb_every_2": ({**FULL_PYRAMID, "fb_every": 2}, 256),
                    "win_size_11": ({**FULL_PYRAMID, "win_size": 11}, 256), "points_128": (FULL_PYRAMID, 128)}


def _tracker_variants(clip, repeats: int) -> dict:
    """{name: {"lk_ms_per_frame", "speedup", "mask_iou"}} of each TRACKER_VARIANTS entry vs lk with FULL_PYRAMID."""
    from visaflow_core import registry
    from visaflow_encode.mask import amplification_mask
    from visaflow_encode.pipeline import DEFAULT_RADIUS, FlowPipeline

    runs, masks = {}, {}
    for name, (options, points) in {"full_pyramid": (FULL_PYRAMID, 256), **TRACKER_VARIANTS}.items():
        pipe = FlowPipeline(registry.create("grounder", "sim"), registry.create("segmenter", "sim"),
                            registry.create("tracker", "lk", **options), None, num_points=points)
        queries, _ = pipe.queries(clip.frames[0], clip.instruction, clip.domain, clip.segmentation)
        tracks = pipe.tracker.track(clip.frames, queries)
        masks[name] = amplification_mask(tracks.points, tracks.visible, clip.frames.shape[1:3], DEFAULT_RADIUS) > 0
        runs[name] = lambda tracker=pipe.tracker, q=queries: tracker.track(clip.frames, q)
    best = alternate(runs, repeats)
    n, ref = len(clip.frames), masks["full_pyramid"]
    return {name: {"lk_ms_per_frame": best[name] / n * 1e3, "speedup": best["full_pyramid"] / best[name],
                   "mask_iou": float((masks[name] & ref).sum() / max((masks[name] | ref).sum(), 1))}
            for name in TRACKER_VARIANTS}


def _pipeline(encoder, num_points: int = 256, **lk_options):
    """The benchmarked FlowPipeline: sim grounding and segmentation, lk (default unless lk_options), `encoder`."""
    from visaflow_core import registry
    from visaflow_encode.pipeline import FlowPipeline

    return FlowPipeline(registry.create("grounder", "sim"), registry.create("segmenter", "sim"),
                        registry.create("tracker", "lk", **lk_options), encoder, num_points=num_points)


def _clips(length: int, count: int, rollouts: int, static_size: int = 200) -> list:
    """`rollouts` expert rollouts (seeds 0..) of length * count frames, each cut into `count` clips."""
    from visaflow_core import Clip, EntitySegmentation

    clips = []
    for seed in range(rollouts):
        data = playtable_clip(length * count, seed, static_size)
        clips += [Clip(f"bench-{seed}-{k}", data["rgb_static"][sl], INSTRUCTION, "robot", "open_drawer",
                       EntitySegmentation(data["seg_static"][sl], data["entity_names"]))
                  for k, sl in enumerate(slice(i, i + length) for i in range(0, length * count, length))]
    return clips


def _measure(encoder, clip, repeats: int) -> dict:
    pipe = _pipeline(encoder)
    arrays, info = pipe(clip)  # warm-up of both paths (first torch calls allocate)
    encoder.encode(clip.frames)
    best = alternate({"raw": lambda: encoder.encode(clip.frames), "flow": lambda: pipe(clip)}, repeats)
    stages = pipe.timings(clip, repeats=1)
    n = len(clip.frames)
    return {"raw_fps": n / best["raw"], "flow_fps": n / best["flow"], "overhead": best["flow"] / best["raw"] - 1,
            "raw_s": best["raw"], "flow_s": best["flow"], "stages_s": stages, "entities": info["entities"],
            "z_shape": list(arrays["z"].shape), "visible_fraction": info["visible_fraction"]}


def _store_extraction(encoder, clips, repeats: int, first: int | None = 4, num_points: int = 256) -> dict:
    """extract() of `clips` (2 prepare threads, 1, serial; the `first` clips alone and lk with the full pyramid unless
    first is None) vs encoding their raw frames; each call writes a new store."""
    import shutil

    from visaflow_encode.extract import extract

    pipe = _pipeline(encoder, num_points)
    calls = [0]

    def store(overlap: bool, threads: int = 2, subset=clips, pipeline=pipe) -> dict:
        calls[0] += 1
        out = SCRATCH / f"extract-store-{calls[0]}"
        summary = extract(subset, out, pipeline=pipeline, overlap=overlap, prepare_threads=threads, progress=False)
        shutil.rmtree(out)
        return summary

    def raw(subset=clips):
        for c in subset:
            encoder.encode(c.frames)

    store(True), raw()  # warm-up
    runs = {"raw": raw, "overlap": lambda: store(True), "one_thread": lambda: store(True, 1),
            "serial": lambda: store(False)}
    if first is not None:
        full = _pipeline(encoder, num_points, **FULL_PYRAMID)
        runs |= {"raw_first": lambda: raw(clips[:first]), "overlap_first": lambda: store(True, subset=clips[:first]),
                 "full_pyramid": lambda: store(True, pipeline=full)}
    best = alternate(runs, repeats)
    n = sum(len(c.frames) for c in clips)
    out = {"clips": len(clips), "frames": n, "raw_fps": n / best["raw"], "overlap_fps": n / best["overlap"],
           "serial_fps": n / best["serial"], "overhead": best["overlap"] / best["raw"] - 1,
           "one_thread_overhead": best["one_thread"] / best["raw"] - 1,
           "serial_overhead": best["serial"] / best["raw"] - 1, "seconds": best}
    if first is not None:
        out |= {"first_clips": first, "first_overhead": best["overlap_first"] / best["raw_first"] - 1,
                "full_pyramid_overhead": best["full_pyramid"] / best["raw"] - 1}
    return out


def run(quick: bool = False) -> dict:
    from transformers import ViTMAEConfig, ViTMAEModel
    from visaflow_core import registry

    length, count, rollouts = (4, 2, 2) if quick else (32, 4, 4)
    clips = _clips(length, count, rollouts)
    clip = clips[0]
    repeats = 1 if quick else 3
    with threads(1):
        encoder = registry.create("encoder", "mae", weights=str(small_mae()))
        stored = _store_extraction(encoder, clips, repeats)
        demo = _store_extraction(encoder, _clips(length, count, rollouts, DEMO_SIZE), repeats, first=None,
                                 num_points=DEMO_POINTS)
        small = _measure(encoder, clip, repeats)
        base = None
        if not quick:
            folder = SCRATCH / "mae-vit-b16"
            if not (folder / "config.json").is_file():
                ViTMAEModel(ViTMAEConfig(mask_ratio=0.0)).save_pretrained(folder)  # ViT-B/16 at 224, random weights
            base = _measure(registry.create("encoder", "mae", weights=str(folder)), clip, 2)
        variants = _tracker_variants(clip, repeats)
    st = small["stages_s"]
    notes = (f"{stored['clips']} clips x {length} frames into a feature store, small MAE {small['z_shape'][1]}x"
             f"{small['z_shape'][2]} tokens: overhead {100 * stored['overhead']:.0f}% with the next clips prepared in 2 "
             f"threads beside the encoder, {100 * stored['one_thread_overhead']:.0f}% in 1 thread, "
             f"{100 * stored['serial_overhead']:.0f}% without (one core), {100 * stored['full_pyramid_overhead']:.0f}% "
             f"with lk's full pyramid for every point (2 threads; the default before 2026-12-24); the first "
             f"{stored['first_clips']} clips alone "
             f"{100 * stored['first_overhead']:.0f}% (2 threads); one clip's FlowPipeline call "
             f"{100 * small['overhead']:.0f}%; "
             f"stages for {len(clip.frames)} frames: ground {st['ground_s'] * 1e3:.0f} ms, lk {st['track_s'] * 1e3:.0f} ms, "
             f"mask {st['mask_s'] * 1e3:.0f} ms, modulate {st['modulate_s'] * 1e3:.0f} ms, encode {st['encode_s'] * 1e3:.0f} ms")
    if base is not None:
        notes += (f"; ViT-B/16 (197x768): raw {base['raw_fps']:.1f} -> flow {base['flow_fps']:.1f} frames/s, "
                  f"overhead {100 * base['overhead']:.0f}%")
    notes += ("; lk settings (speed-up, mask IoU vs every point through the full pyramid, the default before "
              "2026-12-24): "
              + ", ".join(f"{k} {v['speedup']:.2f}x IoU {v['mask_iou']:.3f}" for k, v in variants.items()))
    notes += (f"; the demo's setting ({DEMO_SIZE}-px frames, {DEMO_POINTS} points, the same clips re-rendered): overhead "
              f"{100 * demo['overhead']:.0f}% (2 threads), {100 * demo['one_thread_overhead']:.0f}% (1 thread), "
              f"{100 * demo['serial_overhead']:.0f}% serial")
    notes += f"; entities {small['entities']}; 1 torch and 1 OpenCV thread; {load_text()}"
    return {
        "what": f"extraction of {stored['frames']} playtable frames into a feature store (sim, lk, mae small)",
        "baseline": "raw encode", "baseline_value": stored["raw_fps"],
        "candidate": "ViSA-Flow", "candidate_value": stored["overlap_fps"],
        "unit": "frames/s", "ratio": 1 + stored["overhead"], "target": "<= 1.25 (overhead <= 25%)",
        "met": stored["overhead"] <= 0.25,
        "details": {"store": stored, "demo_setting": demo, "small_mae": small, "vit_b16": base, "tracker_variants": variants},
        "notes": notes,
    }
