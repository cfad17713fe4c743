#!/usr/bin/env bash
# Check that `visaflow data export --format lerobot` output loads in LeRobot's own LeRobotDataset.
#
# Builds an isolated venv with lerobot from PyPI (nothing of visaflow installed in it), records a tiny CALVIN-layout
# dataset with this repository's environment, exports it, and loads the export with
# LeRobotDataset(repo_id, root=...) through both of LeRobot's video decoders: prints episodes / frames, one item's
# keys and shapes, and the largest difference between LeRobot's decoded frame and the recorded one.
#
#   scripts/verify_lerobot_export.sh [WORKDIR]     (default /tmp/visaflow-lerobot-check; the venv is reused)
set -euo pipefail

WORK=${1:-/tmp/visaflow-lerobot-check}
REPO=$(cd "$(dirname "$0")/.." && pwd)
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1} MUJOCO_GL=${MUJOCO_GL:-egl}
mkdir -p "$WORK"

if [ ! -x "$WORK/venv/bin/python" ] || ! "$WORK/venv/bin/python" -c "import lerobot" 2>/dev/null; then
  uv venv -q --python 3.11 "$WORK/venv"
  uv pip install -q --python "$WORK/venv/bin/python" lerobot
fi

rm -rf "$WORK/calvin" "$WORK/lerobot"
(cd "$REPO" && uv run --no-sync visaflow data generate --scenes A --per-task 1 --val-scenes "" \
  --tasks open_drawer,turn_on_led --seed 0 --language none --out "$WORK/calvin")
(cd "$REPO" && uv run --no-sync visaflow data export --format lerobot "$WORK/calvin" "$WORK/lerobot")

"$WORK/venv/bin/python" - "$WORK" <<'EOF'
import sys
from pathlib import Path

import numpy as np
from importlib.metadata import version
from lerobot.datasets.lerobot_dataset import LeRobotDataset

work = Path(sys.argv[1])
print(f"lerobot {version('lerobot')}, datasets {version('datasets')}, torch {version('torch')}")
for backend in ("torchcodec", "pyav"):
    ds = LeRobotDataset("local/visaflow-calvin", root=work / "lerobot", video_backend=backend)
    print(f"[{backend}] episodes {ds.num_episodes}, frames {ds.num_frames}, fps {ds.fps}, tasks {len(ds.meta.tasks)}")
    try:
        item = ds[len(ds) - 1]
    except (RuntimeError, OSError) as exc:  # torchcodec needs the system's FFmpeg 4-7 shared libraries
        print(f"[{backend}] cannot decode here: {type(exc).__name__}: {str(exc).splitlines()[0]}")
        continue
    print(f"[{backend}] item {len(ds) - 1} keys:")
    for key, value in item.items():
        print(f"    {key}: {tuple(value.shape)} {value.dtype}" if hasattr(value, "shape") else f"    {key}: {value!r}")
    ep, frame = int(item["episode_index"]), int(item["frame_index"])
    start = int(np.load(work / "calvin" / "training" / "ep_start_end_ids.npy")[ep][0])
    recorded = np.load(work / "calvin" / "training" / f"episode_{start + frame:07d}.npz")["rgb_static"]
    decoded = (item["observation.images.rgb_static"].permute(1, 2, 0).numpy() * 255).round().astype(int)
    print(f"[{backend}] rgb_static vs the recorded frame: max abs difference {np.abs(decoded - recorded).max()} levels")
    robot_obs = np.load(work / "calvin" / "training" / f"episode_{start + frame:07d}.npz")["robot_obs"]
    # the parquet holds float64; LeRobot's hf_transform_to_torch makes float32 tensors of every float list
    print(f"[{backend}] observation.state == the recorded robot_obs as float32:",
          bool(np.array_equal(item["observation.state"].numpy(), robot_obs.astype(np.float32))))
EOF
