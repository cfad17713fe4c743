"""train: stage-2 training samples/s of the `tiny` policy, fp32 vs bf16 autocast (reported, no target).

`visaflow_policy.trainer.run_training("finetune", ...)` itself (data loading from the feature store,
forward, Eq. 4 loss, backward, clipping, AdamW, schedule) on a store of 16 clips x 64 frames with
z float16 (T, 65, 192), batch 32, 1 torch thread. Throughput is read from the trainer's own metrics.jsonl
(`time_s` at each logged step), from step 5 to the last step, so set-up, the start/end evaluations and
the final checkpoint are excluded. fp32 and bf16 runs alternate, best of 2 each.
"""

from __future__ import annotations

import json

import numpy as np
from _common import INSTRUCTION, SCRATCH, language, load_text, playtable_clip, threads

BATCH = 32


def _store(root, clips: int, length: int):
    """A feature store of `clips` robot clips: z float16 (T, 65, 192) and the playtable clip's robot arrays."""
    from visaflow_core.featurestore import FeatureStoreWriter
    from visaflow_policy.geometry import world_relative_to_absolute

    if (root / "index.json").is_file():
        return root
    pool = playtable_clip(32)
    absolute = world_relative_to_absolute(pool["robot_obs"], pool["rel_actions"])
    rng = np.random.default_rng(0)
    with FeatureStoreWriter(root, {"encoder": "mae-small", "n_tokens": 65, "D": 192}) as store:
        for c in range(clips):
            ks = [(c * 7 + t) % len(pool["robot_obs"]) for t in range(length)]
            store.add(f"clip{c:03d}", {"z": rng.standard_normal((length, 65, 192)).astype(np.float16),
                                       "actions": absolute[ks], "robot_obs": pool["robot_obs"][ks]},
                      {"instruction": INSTRUCTION, "task": "open_drawer", "domain": "robot"})
    return root


def _samples_per_s(store, out, bf16: bool, steps: int) -> float:
    from visaflow_policy import TrainConfig, run_training

    train = TrainConfig.for_stage("finetune", max_steps=steps, batch_size=BATCH, bf16=bf16, device="cpu", log_every=5,
                                  checkpoint_every=10**9, eval_windows=32, resume=False, progress_bar=False)
    run_training("finetune", store, out, config="tiny", train=train, language=language())
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    first, last = records[0], records[-1]
    return BATCH * (last["step"] - first["step"]) / (last["time_s"] - first["time_s"])


def run(quick: bool = False) -> dict:
    from visaflow_encode.encoders import bf16_supported

    clips, length, steps, repeats = (2, 16, 10, 1) if quick else (16, 64, 30, 2)
    store = _store(SCRATCH / f"train-store-{clips}x{length}", clips, length)
    best = {False: 0.0, True: 0.0}
    with threads(1):
        for r in range(repeats):
            for bf16 in (False, True):
                out = SCRATCH / f"train-run-{'bf16' if bf16 else 'fp32'}-{r}"
                best[bf16] = max(best[bf16], _samples_per_s(store, out, bf16, steps))
    amx = bf16_supported()
    return {
        "what": f"stage-2 training, tiny config, batch {BATCH}, {steps} steps",
        "baseline": "fp32", "baseline_value": best[False],
        "candidate": "bf16 autocast", "candidate_value": best[True],
        "unit": "samples/s", "ratio": best[True] / best[False], "target": "report", "met": None,
        "details": {"fp32_samples_per_s": best[False], "bf16_samples_per_s": best[True], "cpu_native_bf16": amx},
        "notes": (f"tiny fp32 {best[False]:.0f} samples/s, bf16 autocast {best[True]:.0f} samples/s; CPU native bf16 "
                  f"(AMX/AVX512-BF16): {amx}; 1 thread; {load_text()}"),
    }
