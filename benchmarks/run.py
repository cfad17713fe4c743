"""Run visaflow's performance benchmarks side by side and print a table of ratios.

    uv run python benchmarks/run.py [--only NAME[,NAME]] [--json OUT]

Each benchmark lives in `bench_<name>.py` and exposes `run() -> dict` with keys: what (str),
baseline / candidate (labels), baseline_value / candidate_value (numbers), unit, ratio, target (str),
met (bool), and optional notes. Both sides are measured in the same process, one after the other, since
these machines are noisy; the ratio is what is compared with the target.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent
ORDER = ["mask", "extract", "control", "store", "env", "eval", "stream", "train"]


def machine() -> dict:
    info = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count()}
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
    path = HERE / f"bench_{name}.py"
    spec = importlib.util.spec_from_file_location(f"bench_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, str(HERE))
    spec.loader.exec_module(module)
    return module


def fmt(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", help="comma-separated benchmark names: " + ",".join(ORDER))
    parser.add_argument("--json", type=Path, help="write results and machine info here")
    args = parser.parse_args(argv)
    names = ORDER if not args.only else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in names if n not in ORDER]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; choose from {ORDER}")
    results, started = [], time.time()
    for name in names:
        t0 = time.time()
        print(f"[{name}] running ...", file=sys.stderr, flush=True)
        try:
            row = load(name).run()
        except Exception as exc:  # one failing benchmark must not hide the others
            row = {"what": name, "error": f"{type(exc).__name__}: {exc}", "met": False}
        row = {"name": name, **row, "seconds": round(time.time() - t0, 1)}
        results.append(row)
        print(f"[{name}] {row.get('ratio', row.get('error'))} in {row['seconds']} s", file=sys.stderr, flush=True)
    header = ["name", "baseline", "candidate", "unit", "ratio", "target", "met"]
    table = [header] + [[fmt(r.get(h, "")) if h != "baseline" and h != "candidate"
                         else f"{r.get(h, '')}: {fmt(r.get(h + '_value', ''))}" for h in header] for r in results]
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for i, row in enumerate(table):
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths)))
        if i == 0:
            print("  ".join("-" * w for w in widths))
    for r in results:
        if r.get("error"):
            print(f"{r['name']}: ERROR {r['error']}")
        elif r.get("notes"):
            print(f"{r['name']}: {r['notes']}")
    total = round(time.time() - started, 1)
    print(f"total {total} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": machine(), "seconds": total, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
