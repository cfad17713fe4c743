"""mask: Eq. 1 + Eq. 2 fast path vs the naive definitions (every pixel against every point), bit-identical output.

224x224 frames, 1024 tracked points (90% visible), 16 frames, r = 4 px, alpha = 1; best of 3 per side,
timed by `visaflow_encode.mask.benchmark`, which also compares the outputs of both paths.
"""

from __future__ import annotations

from _common import load_text, threads


def run(quick: bool = False) -> dict:
    from visaflow_encode.mask import benchmark

    size, points, frames = ((64, 64), 64, 4) if quick else ((224, 224), 1024, 16)
    with threads(1):
        r = benchmark(size=size, num_points=points, num_frames=frames, radius=4.0, alpha=1.0, repeats=1 if quick else 3)
    if not r["identical"]:
        raise AssertionError("fast Eq. 1 + 2 output differs from the naive reference")
    naive = r["mask_naive_s"] + r["modulate_naive_s"]
    fast = r["mask_fast_s"] + r["modulate_fast_s"]
    return {
        "what": f"Eq. 1 + 2 over {frames} frames {size[0]}x{size[1]}, {points} points",
        "baseline": "naive", "baseline_value": naive * 1e3,
        "candidate": "fast", "candidate_value": fast * 1e3,
        "unit": "ms", "ratio": naive / fast, "target": ">= 20x, identical", "met": naive / fast >= 20 and r["identical"],
        "details": {**r, "identical_output": r["identical"]},
        "notes": (f"identical output: {r['identical']}; Eq. 1 alone {r['mask_naive_s'] * 1e3:.0f} -> "
                  f"{r['mask_fast_s'] * 1e3:.1f} ms ({r['mask_speedup']:.0f}x), Eq. 2 alone "
                  f"{r['modulate_naive_s'] * 1e3:.1f} -> {r['modulate_fast_s'] * 1e3:.1f} ms "
                  f"({r['modulate_speedup']:.1f}x); 1 thread; {load_text()}"),
    }
