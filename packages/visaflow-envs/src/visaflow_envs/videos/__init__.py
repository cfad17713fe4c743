"""Hand-object interaction videos in Something-Something-V2's on-disk layout (the embedded source domain).

`generate_videos(out, n, seed)` renders clips of an articulated human hand pushing, lifting, putting
into, taking out of, opening, closing, sliding, turning and spinning objects (pybullet TinyRenderer);
`generate_videos(out, n, seed, kind="playtable")` renders the hand doing the playtable's own tasks, the
objects moved by the scripted expert's hidden robot (`videos.playtable`).
"""

from visaflow_envs.videos.actions import TEMPLATES, fill_template
from visaflow_envs.videos.generate import GeneratorConfig, generate_videos, motion_report

__all__ = ["TEMPLATES", "GeneratorConfig", "fill_template", "generate_videos", "motion_report"]
