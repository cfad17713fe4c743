"""`visaflow compare A B`: one evaluation's Avg. Len. minus another's, paired over the sequences both ran."""

from __future__ import annotations

import json
from pathlib import Path

import click


def _pairs(first: Path, second: Path, arms: tuple[str, ...]) -> list[tuple[str, Path, Path]]:
    """[(label, first eval folder, second eval folder)]: the two folders themselves when they hold sequences.json,
    else the arms (`arms`, default: every arm both results.json list) of two run folders."""
    from visaflow_cli.experiment.catalogue import slug

    if (first / "sequences.json").is_file() and (second / "sequences.json").is_file():
        if arms:
            raise click.UsageError("--arm picks arms of two run folders; FIRST and SECOND are evaluation folders")
        return [("", first, second)]
    listed = []
    for root in (first, second):
        results = root / "results.json"
        arms_run = json.loads(results.read_text()).get("arms") if results.is_file() else None
        if not isinstance(arms_run, dict):
            raise click.UsageError(f"{root} is not a run folder (no results.json with arms): give two run folders, "
                                   "or two evaluation folders (each holding sequences.json)")
        listed.append(list(arms_run))
    both = [a for a in listed[0] if a in listed[1]]
    missing = [a for a in arms if a not in both]
    if missing:
        raise click.UsageError(f"arm(s) {', '.join(map(repr, missing))} not in both run folders; both have: "
                               f"{', '.join(map(repr, both)) or 'none'}")
    chosen = list(arms) or both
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
        for folder in (a, b):
            if not (folder / "sequences.json").is_file():
                raise click.ClickException(f"{folder} has no sequences.json: evaluate the arm first")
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


COMMANDS = [compare]
