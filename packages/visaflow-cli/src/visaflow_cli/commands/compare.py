"""`visaflow compare A B`: one evaluation's Avg. Len. minus another's, paired over the sequences both ran;
`visaflow pool RUN...`: the arms of several runs (training seeds, data seeds) pooled, with intervals over runs."""

from __future__ import annotations

import json
from pathlib import Path

import click


def _arms_of(root: Path, advice: str) -> list[str]:
    """The arms a run folder's results.json lists, in its order; a usage error ending in `advice` if it has none."""
    results = root / "results.json"
    arms_run = json.loads(results.read_text()).get("arms") if results.is_file() else None
    if not isinstance(arms_run, dict):
        raise click.UsageError(f"{root} is not a run folder (no results.json with arms): {advice}")
    return list(arms_run)


def _chosen_arms(listed: list[list[str]], arms: tuple[str, ...], where: str, who: str) -> list[str]:
    """The arms asked for (default: those every listing holds, in the first one's order); an arm some listing
    lacks is a usage error naming the shared ones. Empty when nothing is shared and nothing was asked for."""
    shared = [a for a in listed[0] if all(a in other for other in listed[1:])]
    missing = [a for a in arms if a not in shared]
    if missing:
        raise click.UsageError(f"arm(s) {', '.join(map(repr, missing))} not in {where}; {who} have: "
                               f"{', '.join(map(repr, shared)) or 'none'}")
    return list(arms) or shared


def _require_evaluated(folders) -> None:
    """A click error naming the first evaluation folder that holds no sequences.json."""
    for folder in folders:
        if not (folder / "sequences.json").is_file():
            raise click.ClickException(f"{folder} has no sequences.json: evaluate the arm first")


def _pairs(first: Path, second: Path, arms: tuple[str, ...]) -> list[tuple[str, Path, Path]]:
    """[(label, first eval folder, second eval folder)]: the two folders themselves when they hold sequences.json,
    else the arms (`arms`, default: every arm both results.json list) of two run folders."""
    from visaflow_cli.experiment.catalogue import slug

    if (first / "sequences.json").is_file() and (second / "sequences.json").is_file():
        if arms:
            raise click.UsageError("--arm picks arms of two run folders; FIRST and SECOND are evaluation folders")
        return [("", first, second)]
    advice = "give two run folders, or two evaluation folders (each holding sequences.json)"
    listed = [_arms_of(first, advice), _arms_of(second, advice)]
    chosen = _chosen_arms(listed, arms, "both run folders", "both")
    if not chosen:
        raise click.UsageError(f"{first} ({', '.join(listed[0])}) and {second} ({', '.join(listed[1])}) share no arm")
    return [(arm, first / "eval" / slug(arm), second / "eval" / slug(arm)) for arm in chosen]


@click.command("compare")
@click.argument("first", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.argument("second", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--arm", "arms", multiple=True, help="Arm of two run folders to compare (repeatable; default: every "
              "arm both ran).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write the comparison here.")
def compare(first: Path, second: Path, arms: tuple[str, ...], json_out: Path | None) -> None:
    """FIRST minus SECOND Avg. Len. over the evaluation sequences both ran (same index and tasks, so the same start
    states), with a paired 95% bootstrap: two settings of one seed, e.g. a run with more hand video against the
    demo's. FIRST and SECOND are evaluation folders (holding sequences.json) or run folders (each arm's eval/)."""
    from visaflow_cli.report import paired_difference

    report = {}
    for label, a, b in _pairs(first, second, arms):
        _require_evaluated((a, b))
        try:
            d = paired_difference(a, b)
        except ValueError as e:
            raise click.ClickException(str(e)) from None
        report[label or "evaluation"] = {"first": str(a), "second": str(b), **d}
        click.echo(f"{label + ': ' if label else ''}Avg. Len. {d['mean']:+.2f} (95% paired bootstrap "
                   f"{d['ci95'][0]:+.2f} to {d['ci95'][1]:+.2f}) over {d['sequences']} common sequences; FIRST "
                   f"completed more subtasks in {d['ahead']}, fewer in {d['behind']}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report, indent=2))
        click.echo(f"wrote {json_out}")


def _seeds(root: Path) -> str:
    """'seed S, stage 2 seed T' of a run folder's resolved config (T: finetune.seed, else the run's seed)."""
    config = json.loads((root / "config.json").read_text()) if (root / "config.json").is_file() else {}
    seed = config.get("seed")
    train = (config.get("finetune") or {}).get("seed")
    return f"seed {seed}, stage 2 seed {seed if train is None else train}"


def _held_out_arm_loss(train_dir: Path) -> float | None:
    """Stage 2's arm Smooth L1 on its held-out clips at the end of training (run.json), None when not recorded or
    scored on its training windows (no held-out clips: runs before `data.per_task` held demos out)."""
    run = train_dir / "run.json"
    record = json.loads(run.read_text()) if run.is_file() else {}
    value = (record.get("eval_end") or {}).get("arm")
    return None if value is None or "held-out" not in str(record.get("eval_on")) else float(value)


@click.command("pool")
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--arm", "arms", multiple=True, help="Arm to pool (repeatable, in this order; the first is compared "
              "with each other; default: every arm all runs ran, in the first run's order).")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), help="Write the pooled table here.")
def pool(runs: tuple[Path, ...], arms: tuple[str, ...], json_out: Path | None) -> None:
    """Pool the arms of several run folders of one setting (runs at several `--set finetune.seed=T` on the same
    data, or at several --seed): each arm's Avg. Len. per run, the mean over runs, their SD and a 95% two-level bootstrap (runs,
    then their sequences), and the first arm minus each other arm, paired within each run. One trained model per
    arm says little: a training seed alone moves an arm's Avg. Len. by up to 0.65 at 8 demos a task."""
    from visaflow_cli.experiment.catalogue import slug
    from visaflow_cli.report import pooled_arms

    listed = [_arms_of(root, "give run folders of a finished demo or run") for root in runs]
    chosen = _chosen_arms(listed, arms, "every run folder", "all")
    if not chosen:
        raise click.UsageError("the run folders share no arm")
    evaluations = {arm: [root / "eval" / slug(arm) for root in runs] for arm in chosen}
    for folders in evaluations.values():
        _require_evaluated(folders)
    try:
        pooled = pooled_arms(evaluations)
    except ValueError as e:
        raise click.ClickException(str(e)) from None
    for k, root in enumerate(runs, start=1):
        click.echo(f"run {k}: {root} ({_seeds(root)})")
    header = " | ".join(f"run {k}" for k in range(1, len(runs) + 1))
    lines = [f"| Arm | {header} | mean | SD | 95% two-level bootstrap |",
             "|---|" + "---|" * len(runs) + "---|---|---|"]
    for arm, row in pooled["arms"].items():
        cells = " | ".join(f"{v:.2f}" for v in row["runs"])
        lines.append(f"| {arm} | {cells} | {row['mean']:.2f} | {row['sd']:.2f} | "
                     f"{row['ci95'][0]:.2f}-{row['ci95'][1]:.2f} |")
    for name, row in pooled["differences"].items():
        cells = " | ".join(f"{v:+.2f}" for v in row["runs"])
        lines.append(f"| {name} | {cells} | {row['mean']:+.2f} | | {row['ci95'][0]:+.2f} to {row['ci95'][1]:+.2f} |")
    click.echo("\n".join(lines))
    for name, row in pooled["differences"].items():
        click.echo(f"{name}: ahead in {row['ahead_runs']} of {pooled['runs']} runs, behind in {row['behind_runs']}")
    for arm, row in pooled["arms"].items():
        row["held_out_arm_loss"] = [_held_out_arm_loss(root / "train" / f"finetune-{slug(arm)}") for root in runs]
        if any(v is not None for v in row["held_out_arm_loss"]):
            cells = ", ".join("-" if v is None else f"{v:.4f}" for v in row["held_out_arm_loss"])
            click.echo(f"{arm}: stage 2's held-out arm Smooth L1 per run (offline): {cells}")
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps({"runs": [str(r) for r in runs], **pooled}, indent=2))
        click.echo(f"wrote {json_out}")


COMMANDS = [compare, pool]
