"""`visaflow data generate | pack | export | import | info | language`: CALVIN-format demonstrations, the packed
format, LeRobotDataset v3.0 both ways, a summary, and how far CALVIN's validation instructions are from the training
paraphrases."""

from __future__ import annotations

import json
from pathlib import Path

import click


def _csv(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


@click.group("data")
def data() -> None:
    """Robot demonstrations in CALVIN's layout: record, pack, inspect."""


@data.command("generate")
@click.option("--env", "env_name", type=click.Choice(["playtable", "franka"]), default="playtable", show_default=True)
@click.option("--scenes", default="A,B,C", show_default=True, help="Training scenes (comma-separated; playtable only).")
@click.option("--per-task", type=click.IntRange(min=1), default=None,
              help="Demonstrations per task and training scene [playtable 2; franka the paper's 46 / 54 / 50 per setting].")
@click.option("--val-scenes", default="D", show_default=True,
              help="Validation scenes ('' for none); franka has one scene: any value records a validation split.")
@click.option("--val-per-task", default=1, show_default=True, help="Demonstrations per task and validation scene.")
@click.option("--tasks", default=None, help="Only these tasks (comma-separated; default all 34). Franka: settings "
              "move_container, pick_eggplant, move_container+pick_eggplant (default all three).")
@click.option("--seed", default=0, show_default=True)
@click.option("--noise", default=0.05, show_default=True, help="Std of the expert's arm action noise (CALVIN units).")
@click.option("--start-noise", "start_noise", default=0.0, show_default=True, type=click.FloatRange(min=0),
              help="Start each demonstration with the tcp moved by up to this many cm in a seeded direction.")
@click.option("--pushes", default=0.0, show_default=True, type=click.FloatRange(0, 1),
              help="Franka: per-step rate of DART-style pushes on the way to a grasp (the recorded action stays the expert's).")
@click.option("--language", default="minilm", show_default=True, help="Language encoder for ['language']['emb'] ('none': zeros).")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path))
def generate(env_name, scenes, per_task, val_scenes, val_per_task, tasks, seed, noise, start_noise, pushes, language,
             out) -> None:
    """Record expert demonstrations into OUT/training (train scenes) and OUT/validation; resumable."""
    language = None if language.lower() in ("", "none") else language
    if env_name == "franka":
        from visaflow_envs.franka.recording import SETTINGS, check_setting, record_franka

        try:
            settings = [check_setting(s) for s in _csv(tasks) or SETTINGS]
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--tasks") from exc
        splits = [("training", per_task)] + ([("validation", val_per_task)] if _csv(val_scenes) else [])
        for split, k in splits:
            summary = record_franka(out, settings, per_task=k, split=split, seed=seed, noise=noise,
                                    start_noise_cm=start_noise, pushes=pushes, language=language)
            click.echo(f"{split}: {summary['episodes']} episodes ({summary['windows']} annotated windows), "
                       f"{summary['frames']} frames, {summary['failed_attempts']} failed attempts re-drawn -> {summary['path']}")
        return
    if pushes:
        raise click.BadParameter("pushes are recorded on --env franka only", param_hint="--pushes")
    from visaflow_envs.calvin.recording import record_split

    splits = [("training", _csv(scenes), per_task or 2)]
    if _csv(val_scenes):
        splits.append(("validation", _csv(val_scenes), val_per_task))
    for split, split_scenes, k in splits:
        summary = record_split(out, split=split, scenes=split_scenes, per_task=k, tasks=_csv(tasks), seed=seed,
                               noise=noise, language=language, env_name=env_name, start_noise_cm=start_noise)
        click.echo(f"{split}: {summary['episodes']} episodes, {summary['frames']} frames, "
                   f"{summary['failed_attempts']} failed attempts re-drawn -> {summary['path']}")


@data.command("pack")
@click.option("--root", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path), help="CALVIN dataset root.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False, path_type=Path))
@click.option("--split", "splits", default="training,validation", show_default=True, help="Splits to pack (missing ones are skipped).")
@click.option("--percent", type=float, default=None, help="Keep the first K per task for this % of CALVIN (5, 10, 50, 100).")
@click.option("--per-task", type=int, default=None, help="Keep the first K annotated windows per task.")
@click.option("--shard-frames", default=4096, show_default=True, help="Frames per shard file.")
@click.option("--keys", default=None, help="Per-frame keys to pack (comma-separated; default the Clip keys + seg_static).")
def pack(root, out, splits, percent, per_task, shard_frames, keys) -> None:
    """Convert the annotated windows of a CALVIN dataset to shards (one safetensors file each) + index.json."""
    from tqdm.auto import tqdm
    from visaflow_core.datasets.calvin import DEFAULT_KEYS, CalvinDataset, pack_calvin, select_split

    key_list = tuple(_csv(keys)) if keys else DEFAULT_KEYS

    for split in _csv(splits):
        if not (root / split).is_dir():
            click.echo(f"{split}: not in {root}, skipped")
            continue
        total = len(select_split(CalvinDataset(root, split).annotations, percent=percent, per_task=per_task))
        with tqdm(total=total, desc=f"pack {split}", unit="window", disable=None) as bar:
            path = pack_calvin(root, out, split=split, percent=percent, per_task=per_task, keys=key_list,
                               shard_frames=shard_frames, progress=bar.update)
        click.echo(f"{split}: {total} windows -> {path}")


@data.command("export")
@click.option("--format", "fmt", type=click.Choice(["lerobot"]), required=True, help="Target format (LeRobotDataset v3.0).")
@click.option("--split", default="training", show_default=True, help="Split of DIR to export.")
@click.option("--fps", default=30, show_default=True, help="Frame rate of the demonstrations (CALVIN: 30 Hz).")
@click.option("--robot-type", default="franka", show_default=True, help="info.json robot_type.")
@click.argument("root", type=click.Path(exists=True, file_okay=False, path_type=Path), metavar="DIR")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path), metavar="OUT")
def export(fmt, split, fps, robot_type, root, out) -> None:
    """Convert the CALVIN-layout split DIR/<split> into a LeRobotDataset v3.0 folder OUT (parquet + MP4 + meta/).

    \b
    Load it with LeRobot:  LeRobotDataset("local/calvin", root=OUT)
    """
    from visaflow_core.datasets.lerobot import export_lerobot

    summary = export_lerobot(root, out, split=split, fps=fps, robot_type=robot_type)
    click.echo(f"{split}: {summary['episodes']} episodes, {summary['frames']} frames, {summary['tasks']} tasks -> {summary['path']}")


@data.command("import")
@click.option("--format", "fmt", type=click.Choice(["lerobot"]), required=True, help="Source format (LeRobotDataset v3.0).")
@click.option("--split", default="training", show_default=True, help="Split folder to write under OUT.")
@click.argument("src", type=click.Path(exists=True, file_okay=False, path_type=Path), metavar="IN")
@click.argument("out", type=click.Path(file_okay=False, path_type=Path), metavar="OUT")
def import_(fmt, split, src, out) -> None:
    """Convert the LeRobotDataset v3.0 folder IN into CALVIN's layout OUT/<split>/ (per-frame npz + annotations)."""
    from visaflow_core.datasets.lerobot import import_lerobot

    summary = import_lerobot(src, out, split=split)
    how = "CALVIN files from meta/calvin" if summary["sidecar"] else "frame ids and language windows derived"
    click.echo(f"{split}: {summary['episodes']} episodes, {summary['frames']} frames ({how}) -> {summary['path']}")


@data.command("info")
@click.option("--root", required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--split", default="training", show_default=True)
@click.option("--packed", is_flag=True, help="ROOT is `visaflow data pack` output.")
@click.option("--percent", type=float, default=None, help="Count only the first-K-per-task split of this %.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path))
def info(root, split, packed, percent, json_out) -> None:
    """Annotated windows per scene and task, and the keys / shapes of the first window."""
    from collections import Counter

    from visaflow_core.datasets.calvin import CalvinDataset, PackedCalvinDataset, select_split

    ds = PackedCalvinDataset(root, split) if packed else CalvinDataset(root, split)
    anns = select_split(ds.annotations, percent=percent)
    if not anns:
        raise click.ClickException(f"{root}/{split} has no annotations")
    per_scene = Counter(a.scene for a in anns)
    tasks_per_scene = {str(s): len({a.task for a in anns if a.scene == s}) for s in per_scene}
    clip = ds.clip(anns[0])
    shapes = {"frames": [str(clip.frames.dtype), list(clip.frames.shape)]}
    shapes.update({k: [str(v.dtype), list(v.shape)] for k, v in clip.extras.items()})
    if clip.segmentation is not None:
        shapes["segmentation"] = [str(clip.segmentation.ids.dtype), list(clip.segmentation.ids.shape)]
    report = {"split": split, "windows": len(anns), "per_scene": {str(k): v for k, v in per_scene.items()},
              "tasks_per_scene": tasks_per_scene, "per_task": dict(Counter(a.task for a in anns)), "first_window": shapes,
              "entities": None if clip.segmentation is None else sorted(set(clip.segmentation.names.values()))}
    click.echo(f"{split}: {len(anns)} annotated windows")
    for scene, n in sorted(report["per_scene"].items()):
        click.echo(f"  scene {scene}: {n} windows over {tasks_per_scene[scene]} tasks")
    for key, (dtype, shape) in shapes.items():
        click.echo(f"  {key:<12} {dtype:<8} {tuple(shape)}")
    if json_out is not None:
        json_out.write_text(json.dumps(report, indent=2))


def language_confusion(encoder, train: dict[str, list[str]], validation: dict[str, str]) -> dict:
    """Is each task's validation sentence nearest (cosine) to its own training paraphrases?

    encoder.encode(list[str]) -> (B, D) (re-normalised here). Per task: own / other best cosine to a
    paraphrase and to a task centroid (mean paraphrase embedding), their margins (own - other, > 0 is
    right) and the nearest other paraphrase; summary counts of the tasks that are wrong.
    """
    import numpy as np

    tasks = list(validation)
    texts = [t for task in tasks for t in train[task]]
    owner = np.array([i for i, task in enumerate(tasks) for _ in train[task]])
    emb = np.asarray(encoder.encode(texts + [validation[t] for t in tasks]), dtype=np.float64)
    if emb.ndim != 2 or len(emb) != len(texts) + len(tasks):
        raise click.ClickException(f"language encoder returned shape {emb.shape}, expected ({len(texts) + len(tasks)}, D)")
    emb /= np.linalg.norm(emb, axis=1, keepdims=True).clip(1e-12)
    para, val = emb[: len(texts)], emb[len(texts):]
    centroids = np.stack([para[owner == i].mean(0) for i in range(len(tasks))])
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True).clip(1e-12)
    cos_para, cos_cent = val @ para.T, val @ centroids.T
    report: dict = {"tasks": {}}
    for i, task in enumerate(tasks):
        own, other = owner == i, owner != i
        j = int(np.flatnonzero(other)[cos_para[i, other].argmax()])
        c = np.delete(cos_cent[i], i)
        k = int(np.delete(np.arange(len(tasks)), i)[c.argmax()])
        report["tasks"][task] = {
            "validation": validation[task],
            "paraphrase_own": float(cos_para[i, own].max()), "paraphrase_other": float(cos_para[i, j]),
            "paraphrase_margin": float(cos_para[i, own].max() - cos_para[i, j]),
            "nearest_other": {"task": tasks[owner[j]], "text": texts[j]},
            "centroid_own": float(cos_cent[i, i]), "centroid_other": float(cos_cent[i, k]),
            "centroid_margin": float(cos_cent[i, i] - cos_cent[i, k]), "nearest_other_centroid": tasks[k],
        }
    rows = report["tasks"].values()
    report["summary"] = {"tasks": len(tasks),
                         "nearer_other_paraphrase": sum(r["paraphrase_margin"] <= 0 for r in rows),
                         "nearer_other_centroid": sum(r["centroid_margin"] <= 0 for r in rows)}
    return report


@data.command("language")
@click.option("--language", "name", default="minilm", show_default=True, help="Registered language encoder.")
@click.option("--root", "roots", multiple=True, type=click.Path(exists=True, file_okay=False, path_type=Path),
              help="Also compare with the annotations recorded in ROOT/<split> (repeatable; one paraphrase per clip).")
@click.option("--split", default="training", show_default=True, help="Split of each --root.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path))
def language(name, roots, split, json_out) -> None:
    """Per task: is CALVIN's validation instruction nearer its own training paraphrases than another task's?"""
    from visaflow_core import registry
    from visaflow_core.datasets.calvin import CalvinDataset
    from visaflow_core.datasets.calvin_tasks import TRAIN_INSTRUCTIONS, VALIDATION_INSTRUCTION

    encoder = registry.create("language", name)
    tables = {"paraphrases": TRAIN_INSTRUCTIONS}
    if roots:
        recorded: dict[str, set[str]] = {}
        for root in roots:
            for ann in CalvinDataset(root, split).annotations:
                recorded.setdefault(ann.task, set()).add(ann.instruction)
        missing = sorted(set(VALIDATION_INSTRUCTION) - set(recorded))
        if missing:
            raise click.ClickException(f"the --root splits annotate no window of {', '.join(missing)}")
        tables["recorded"] = {task: sorted(v) for task, v in recorded.items()}
    report = {"language": name, "roots": [str(r) for r in roots]}
    for label, train in tables.items():
        result = report[label] = language_confusion(encoder, train, VALIDATION_INSTRUCTION)
        n = sum(len(train[t]) for t in VALIDATION_INSTRUCTION)
        click.echo(f"\n{label}: validation instruction vs {n} training sentences ({name}, cosine)")
        click.echo(f"{'task':<24} {'paraphrase':>10} {'margin':>7}  {'centroid':>8} {'margin':>7}  nearest other sentence")
        for task, r in result["tasks"].items():
            para = "own" if r["paraphrase_margin"] > 0 else "OTHER"
            cent = "own" if r["centroid_margin"] > 0 else "OTHER"
            click.echo(f"{task:<24} {para:>10} {r['paraphrase_margin']:+7.3f}  {cent:>8} {r['centroid_margin']:+7.3f}  "
                       f"{r['nearest_other']['task']}: {r['nearest_other']['text']!r}")
        s = result["summary"]
        click.echo(f"{s['nearer_other_paraphrase']} of {s['tasks']} validation instructions are nearer another task's "
                   f"training sentence ({s['nearer_other_centroid']} of {s['tasks']} nearer another task's centroid)")
    if json_out is not None:
        json_out.write_text(json.dumps(report, indent=2))

COMMANDS = [data]
