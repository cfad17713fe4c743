#!/usr/bin/env bash
# Check that `visaflow data export --format lerobot` output loads in LeRobot's own LeRobotDataset.
#
# Builds an isolated venv with lerobot from PyPI (nothing of visaflow installed in it), records a tiny CALVIN-layout
# dataset with this repository's environment, exports it, and loads the export with
# LeRobotDataset(repo_id, root=...) through both of LeRobot's video decoders: prints episodes / frames, one item's
# keys and shapes, and the largest difference between LeRobot's decoded frame and the recorded one. Then the other
# way: a dataset written by LeRobot itself (LeRobotDataset.create / add_frame / save_episode) is imported with
# `visaflow data import --format lerobot` and compared with what LeRobot wrote.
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
    # history and chunks as policies ask for them: LeRobot checks every queried timestamp against the data
    chunked = LeRobotDataset("local/visaflow-calvin", root=work / "lerobot", video_backend=backend,
                             delta_timestamps={"action": [0, 1 / 30, 2 / 30], "observation.images.rgb_static": [-1 / 30, 0]})
    item = chunked[45]
    print(f"[{backend}] with delta_timestamps, item 45: action {tuple(item['action'].shape)}, "
          f"rgb_static {tuple(item['observation.images.rgb_static'].shape)}, pads {item['action_is_pad'].tolist()}")
EOF

rm -rf "$WORK/native" "$WORK/imported"
"$WORK/venv/bin/python" - "$WORK/native" <<'EOF'
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

features = {
    "observation.images.rgb_static": {"dtype": "video", "shape": (48, 48, 3), "names": ["height", "width", "channels"]},
    "observation.state": {"dtype": "float32", "shape": (15,), "names": None},
    "action": {"dtype": "float32", "shape": (7,), "names": None},
}
ds = LeRobotDataset.create("local/native", fps=30, root=Path(sys.argv[1]), features=features, use_videos=True, vcodec="h264")
rng = np.random.default_rng(0)
for episode, (length, task) in enumerate(((7, "open the drawer"), (5, "push the button"))):
    for t in range(length):
        ds.add_frame({"observation.images.rgb_static": np.full((48, 48, 3), 20 * t + 50 * episode, np.uint8),
                      "observation.state": rng.normal(size=15).astype(np.float32),
                      "action": rng.uniform(-1, 1, 7).astype(np.float32), "task": task})
    ds.save_episode()
ds.finalize()
print(f"LeRobot wrote {ds.num_episodes} episodes, {ds.num_frames} frames")
EOF
(cd "$REPO" && uv run --no-sync visaflow data import --format lerobot "$WORK/native" "$WORK/imported")
(cd "$REPO" && uv run --no-sync python - "$WORK" <<'EOF'
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from visaflow_core.datasets.calvin import CalvinDataset

work = Path(sys.argv[1])
ds = CalvinDataset(work / "imported")
print("imported episodes", ds.episodes.tolist(), "windows", [(a.start, a.end, a.instruction) for a in ds.annotations])
state = pq.read_table(work / "native" / "data" / "chunk-000" / "file-000.parquet").column("observation.state")
written = np.array(state.to_pylist(), dtype=np.float32)
imported = np.stack([ds.load_frame(f)["robot_obs"] for f in range(len(written))])
print("robot_obs == LeRobot's observation.state:", bool(np.array_equal(imported, written)))
print("rgb_static of frame 8 (LeRobot wrote level 70):", int(np.median(ds.load_frame(8)["rgb_static"])))
EOF
)
