"""stream: peak memory of streaming lk tracking over 300, 1000 and 3000 frames (target: flat).

Each length runs in a fresh subprocess: a 200x200 textured scene drifting and rotating (frames made one at
a time, never stored), 256 query points, `registry.create("tracker", "lk").start(frame0, queries)` then
`session.step(frame)` per frame. Measured: tracemalloc's peak of Python + NumPy allocations while tracking
(the quantity that would grow with video length) and the process's peak RSS (everything, interpreter and
libraries included). Ratio: peak at 3000 frames / peak at 300 frames. For contrast, the offline
`tracker.track(video)` on the whole video held in memory is measured at 300 and 1000 frames.
"""

from __future__ import annotations

import json
import subprocess
import sys

from _common import load_text

CHILD = r"""
import json, resource, sys, tracemalloc
import cv2, numpy as np
cv2.setNumThreads(1)
from visaflow_core import registry
from visaflow_track.synthetic import random_texture

length, mode = int(sys.argv[1]), sys.argv[2]
texture = random_texture(280, 280, seed=0)

def frame(t):
    m = cv2.getRotationMatrix2D((140, 140), 10 * np.sin(t / 40), 1.0)
    m[:, 2] += (20 * np.sin(t / 25) - 40, 20 * np.cos(t / 31) - 40)
    return cv2.warpAffine(texture, m, (200, 200), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

ys, xs = np.meshgrid(np.linspace(20, 180, 16), np.linspace(20, 180, 16), indexing="ij")
queries = np.stack([np.zeros(256), xs.ravel(), ys.ravel()], 1).astype(np.float32)
tracker = registry.create("tracker", "lk")
tracker.track(np.stack([frame(t) for t in range(3)]), queries)  # warm-up: imports and first-call buffers
tracemalloc.start()
if mode == "stream":
    session = tracker.start(frame(0), queries)
    visible = 0
    for t in range(1, length):
        points, vis = session.step(frame(t))
        visible += int(vis.sum())
    fraction = visible / (256 * (length - 1))
else:
    video = np.stack([frame(t) for t in range(length)])
    tracks = tracker.track(video, queries)
    fraction = float(tracks.visible.mean())
peak = tracemalloc.get_traced_memory()[1]
tracemalloc.stop()
print(json.dumps({"peak_mb": peak / 2**20, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "visible": fraction}))
"""


def _child(length: int, mode: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", CHILD, str(length), mode], capture_output=True, text=True,
                          timeout=900, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{mode} tracking of {length} frames failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run(quick: bool = False) -> dict:
    lengths, offline_lengths = ((10, 30), (10,)) if quick else ((300, 1000, 3000), (300, 1000))
    stream = {n: _child(n, "stream") for n in lengths}
    offline = {n: _child(n, "offline") for n in offline_lengths}
    first, last = stream[lengths[0]], stream[lengths[-1]]
    ratio = last["peak_mb"] / first["peak_mb"]
    fmt = lambda d: ", ".join(f"{n}: {v['peak_mb']:.2f} MB (RSS {v['rss_mb']:.0f})" for n, v in d.items())
    return {
        "what": "peak traced memory of streaming lk, 256 points, 200x200",
        "baseline": f"{lengths[0]} frames", "baseline_value": first["peak_mb"],
        "candidate": f"{lengths[-1]} frames", "candidate_value": last["peak_mb"],
        "unit": "MB", "ratio": ratio, "target": "<= 1.1 (flat)", "met": ratio <= 1.1,
        "details": {"stream": stream, "offline": offline},
        "notes": (f"streaming {fmt(stream)}; offline track() on the whole video {fmt(offline)}; "
                  f"visible fraction {last['visible']:.2f} at {lengths[-1]}; {load_text()}"),
    }
