"""`visaflow ground IMAGE --instruction ... --grounder G --segmenter S --out masks.png`."""

from __future__ import annotations

import json
from pathlib import Path

import click

from visaflow_cli.options import option_flag, split_options


def _load_segmentation(path: Path):
    """An .npz with `ids` int (H, W) and `names` (a JSON object {id: name}) -> EntitySegmentation."""
    import numpy as np
    from visaflow_core import EntitySegmentation

    with np.load(path, allow_pickle=False) as data:
        if "ids" not in data or "names" not in data:
            raise click.BadParameter(f"{path} must hold arrays 'ids' (H, W) and 'names' (JSON text)", param_hint="--segmentation")
        return EntitySegmentation(data["ids"], {int(k): v for k, v in json.loads(str(data["names"])).items()})


@click.command("ground")
@click.argument("image", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--instruction", "-i", required=True, help='Task instruction, e.g. "lift the red block".')
@click.option("--domain", type=click.Choice(["robot", "human"]), default="robot", show_default=True)
@click.option("--phrases", help="Comma-separated entity phrases instead of parsing the instruction.")
@click.option("--manipulator", help='Manipulator phrase (default: "gripper" for robot, "hand" for human; or "robot arm").')
@click.option("--grounder", "-g", "grounder_name", default="gdino", show_default=True, help="Grounder plugin name.")
@click.option("--segmenter", "-s", "segmenter_name", default="sam", show_default=True, help="Segmenter plugin name.")
@option_flag("A plugin option (repeatable), e.g. -o grounder.weights=PATH, -o grounder.checkpoint=PATH, "
             "-o grounder.text_encoder=DIR, -o segmenter.checkpoint=sam_vit_b_01ec64.pth, -o segmenter.weights=DIR.")
@click.option("--box-threshold", type=float, help="gdino / hf-gdino box threshold (default 0.35).")
@click.option("--text-threshold", type=float, help="gdino / hf-gdino text threshold (default 0.25).")
@click.option("--segmentation", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="For the sim plugins: .npz with 'ids' (H, W) and 'names' (JSON {id: name}).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=Path("masks.png"), show_default=True,
              help="Overlay image with boxes and masks.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write detections and warnings here.")
def ground(image: Path, instruction: str, domain: str, phrases: str | None, manipulator: str | None, grounder_name: str,
           segmenter_name: str, plugin_options: tuple[str, ...],
           box_threshold: float | None, text_threshold: float | None, segmentation: Path | None, out: Path,
           json_out: Path | None) -> None:
    """Ground the instruction's entities on IMAGE, segment them and draw boxes and masks."""
    import numpy as np
    from PIL import Image
    from visaflow_core import WeightsNotFoundError, registry
    from visaflow_core.registry import UnknownPluginError
    from visaflow_ground import entities, ground_and_segment
    from visaflow_ground.draw import overlay

    frame = np.asarray(Image.open(image).convert("RGB"))
    if phrases:
        wanted = [p.strip() for p in phrases.split(",") if p.strip()]
    else:
        wanted = entities(instruction, domain, manipulator=manipulator)
    options = split_options(plugin_options, ("grounder", "segmenter"))
    g_opts = options["grounder"]
    if box_threshold is not None:
        g_opts["box_threshold"] = box_threshold
    if text_threshold is not None:
        g_opts["text_threshold"] = text_threshold
    context = {}
    if segmentation is not None:
        context["segmentation"] = _load_segmentation(segmentation)
    try:
        grounder = registry.create("grounder", grounder_name, **g_opts)
        segmenter = registry.create("segmenter", segmenter_name, **options["segmenter"])
        result = ground_and_segment(frame, wanted, grounder, segmenter, **context)
    except (UnknownPluginError, WeightsNotFoundError, ValueError, TypeError, ImportError) as exc:
        raise click.ClickException(str(exc)) from exc
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(overlay(frame, result)).save(out)
    click.echo(f"entities: {', '.join(wanted)}")
    for det, mask in zip(result.detections, result.masks):
        box = ", ".join(f"{v:.1f}" for v in det.box)
        click.echo(f"  {det.phrase:<16} score {det.score:.3f}  box [{box}]  mask {int(mask.sum())} px")
    for warning in result.warnings:
        click.echo(f"warning: {warning}", err=True)
    if json_out is not None:
        report = {
            "image": str(image), "instruction": instruction, "phrases": wanted, "grounder": grounder_name,
            "segmenter": segmenter_name, "missing": result.missing, "warnings": result.warnings,
            "detections": [{"phrase": d.phrase, "score": d.score, "box_xyxy": list(d.box), "mask_pixels": int(m.sum())}
                           for d, m in zip(result.detections, result.masks)],
        }
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=2))
    click.echo(f"wrote {out}")


COMMANDS = [ground]
