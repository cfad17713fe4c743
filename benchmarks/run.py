"""Run visaflow's performance benchmarks side by side and print a table of ratios.

    uv run python benchmarks/run.py [--only NAME[,NAME]] [--json OUT] [--markdown OUT] [--quick]

Each benchmark lives in `bench_<name>.py` and exposes `run(quick=False) -> dict` with keys: what (str),
baseline / candidate (labels), baseline_value / candidate_value (numbers), unit, ratio, target (str),
met (bool, or None where the figure is reported without a target), and optional notes and details.
Both sides are measured in the same process, one after the other, since these machines are noisy; the
ratio is what is compared with the target. `--quick` runs every benchmark at a tiny size (a smoke test
of the harness: its numbers mean nothing). The JSON records the machine and its load average;
`--markdown` writes the same table and notes as Markdown (the Results section of benchmarks/README.md).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).parent
ORDER = ["mask", "extract", "control", "store", "env", "eval", "stream", "train"]


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
    if hasattr(os, "getloadavg"):
        info["loadavg"] = [round(x, 2) for x in os.getloadavg()]
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["device"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"
    except ImportError:
        pass
    return info


def load(name: str):
    """Import benchmarks/bench_<name>.py (its folder goes on sys.path for the shared `_common` helpers)."""
    path = HERE / f"bench_{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    spec.loader.exec_module(module)
    return module


def fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def table(results: list[dict]) -> list[str]:
    """The printed table, one line per benchmark (the same lines go into benchmarks/README.md)."""
    header = ["name", "baseline", "candidate", "unit", "ratio", "target", "met"]
    rows = [header] + [[fmt(r.get(h)) if h not in ("baseline", "candidate")
                        else f"{r.get(h, '')}: {fmt(r.get(h + '_value'))}" for h in header] for r in results]
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return lines


def markdown(results: list[dict], info: dict, seconds: float) -> str:
    """The run as Markdown: machine line, the table of `table()` and one note per benchmark."""
    header = ["name", "baseline", "candidate", "unit", "ratio", "target", "met"]
    machine_line = (f"Machine: {info.get('cpu', '?')}, {info['cpus']} CPUs, {info['platform']}, Python "
                    f"{info['python']}, torch {info.get('torch', '?')} ({info.get('device', 'cpu')}); load average "
                    f"(1, 5, 15 min) {info.get('loadavg_start')} at the start, {info.get('loadavg_end')} at the end; "
                    f"{seconds} s in all.")
    lines = [machine_line, "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in results:
        cells = [fmt(r.get(h)) if h not in ("baseline", "candidate") else f"{r.get(h, '')}: {fmt(r.get(h + '_value'))}"
                 for h in header]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for r in results:
        text = f"ERROR {r['error']}" if r.get("error") else r.get("notes", "")
        lines.append(f"- **{r['name']}** ({r.get('seconds')} s): {text}")
    return "\n".join(lines) + "\n"


def write_json(path: Path, before: dict, quick: bool, seconds: float, results: list[dict]) -> None:
    """Results + machine info (load average at the start and now) -> path, atomically."""
    after = machine()
    info = {**after, "loadavg_start": before.get("loadavg"), "loadavg_end": after.get("loadavg")}
    info.pop("loadavg", None)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"machine": info, "quick": quick, "seconds": seconds, "results": results},
                              indent=2, default=_json_default))
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", help="comma-separated benchmark names: " + ",".join(ORDER))
    parser.add_argument("--json", type=Path, help="write results and machine info here")
    parser.add_argument("--markdown", type=Path, help="write the table and notes as Markdown here")
    parser.add_argument("--quick", action="store_true", help="tiny sizes: checks that every benchmark runs")
    args = parser.parse_args(argv)
    names = ORDER if not args.only else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in names if n not in ORDER]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; choose from {ORDER}")
    results, started, before = [], time.time(), machine()
    print(f"machine: {before.get('cpu', '?')}, {before['cpus']} cpus, load {before.get('loadavg')}", file=sys.stderr)
    for name in names:
        t0 = time.time()
        print(f"[{name}] running ...", file=sys.stderr, flush=True)
        try:
            row = load(name).run(quick=args.quick)
        except Exception as exc:  # noqa: BLE001 - one failing benchmark must not hide the others
            traceback.print_exc()
            row = {"what": name, "error": f"{type(exc).__name__}: {exc}", "met": False}
        row = {"name": name, **row, "seconds": round(time.time() - t0, 1)}
        results.append(row)
        print(f"[{name}] {fmt(row.get('ratio', row.get('error')))} in {row['seconds']} s", file=sys.stderr, flush=True)
        if args.json:  # after every benchmark, so an interrupted run keeps what it measured
            write_json(args.json, before, args.quick, round(time.time() - started, 1), results)
    print("\n".join(table(results)))
    for r in results:
        if r.get("error"):
            print(f"{r['name']}: ERROR {r['error']}")
        elif r.get("notes"):
            print(f"{r['name']}: {r['notes']}")
    total = round(time.time() - started, 1)
    print(f"total {total} s")
    if args.json:
        write_json(args.json, before, args.quick, total, results)
    if args.markdown:
        after = machine()
        info = {**after, "loadavg_start": before.get("loadavg"), "loadavg_end": after.get("loadavg")}
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(markdown(results, info, total))
    return 1 if any(r.get("error") for r in results) else 0  # a missed target is a result, not a failure


def _json_default(value):
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


if __name__ == "__main__":
    sys.exit(main())
