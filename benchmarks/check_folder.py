"""``carmcheck check DIR`` throughput: the sample fleet's 20 pairs in one process, imports paid once.

Run from the repository root (with carmcheck installed in the active environment)::

    python benchmarks/check_folder.py             # 3 runs of each case
    python benchmarks/check_folder.py --runs 5

Set-up: ``carmcheck demo --db`` (every serial calibrated and studied). Each run is the whole
command as a user runs it, on a fresh copy of that registry: ``carmcheck check
sample_data/fleet`` (five serials in one tree: 40 images, 20 pairs, 41 files skipped) and
``carmcheck check sample_data/fleet/E1090`` (4 pairs), with ``--jobs 1`` and ``--jobs 2``.
Printed per case: wall time (median and best of the runs), CPU time of the command and its
worker processes, both per pair, and whether every run stored the same rows.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from fleet_registry import FLEET, entry  # noqa: E402


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run(db: Path, folder: Path, jobs: int) -> tuple[float, float, list]:
    cpu0 = _children_cpu()
    t0 = time.perf_counter()
    out = subprocess.run(entry() + ["check", "--json", "--db", str(db),
                          "--jobs", str(jobs), str(folder)], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"check exited {out.returncode}: {out.stderr}")
    results = [e["result"] for e in json.loads(out.stdout) if e["verdict"] in ("PASS", "FAIL")]
    return wall, _children_cpu() - cpu0, results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="carmcheck-check-bench-"))
    db = work / "fleet.sqlite"
    print(f"load average {os.getloadavg()[0]:.1f}")
    subprocess.run(entry() + ["demo", "--db", str(db), "--out-dir",
                    str(work / "demo")], check=True, stdout=subprocess.DEVNULL)
    print("| folder | pairs | --jobs | wall (median, best) | per pair (median wall) | CPU per pair "
          "| same results |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    reference: dict[str, list] = {}
    for folder in (FLEET, FLEET / "E1090"):
        for jobs in (1, 2):
            walls, cpus, same = [], [], True
            for i in range(args.runs):
                copy = work / f"run-{folder.name}-{jobs}-{i}.sqlite"
                shutil.copy2(db, copy)
                wall, cpu, results = run(copy, folder, jobs)
                walls.append(wall)
                cpus.append(cpu)
                same &= reference.setdefault(folder.name, results) == results
            n = len(reference[folder.name])
            print(f"| {folder.relative_to(FLEET.parents[1])} | {n} | {jobs} | "
                  f"{statistics.median(walls):.1f} s, {min(walls):.1f} s | "
                  f"{statistics.median(walls) / n:.2f} s | {statistics.median(cpus) / n:.2f} s | "
                  f"{'yes' if same else 'NO'} |", flush=True)
    print(f"load average {os.getloadavg()[0]:.1f}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
