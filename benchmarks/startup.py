"""CLI start-up benchmark: how long ``carmcheck --help`` takes, and what it imports.

Run from the repository root (with carmcheck installed in the active environment)::

    python benchmarks/startup.py            # 15 runs of each command
    python benchmarks/startup.py --runs 40

Printed: the median and best wall time of ``python -c pass`` (the interpreter alone),
``carmcheck --help`` and ``carmcheck simulate --help``; the heavy libraries each one imported
(none should: cv2, skimage, pydicom, matplotlib, scipy are imported inside the commands that use
them); and the slowest imports by ``-X importtime`` (cumulative). Target: ``carmcheck --help`` in
at most 0.3 s.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time

HEAVY = ("cv2", "skimage", "pydicom", "matplotlib", "scipy", "numpy", "pydantic", "rich")


def _entry() -> list[str]:
    exe = shutil.which("carmcheck")
    return [exe] if exe else [sys.executable, "-m", "carmcheck"]


def time_command(cmd: list[str], runs: int) -> tuple[float, float]:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def imported(argv: list[str]) -> list[str]:
    code = (
        "import sys\nfrom carmcheck.cli import main\n"
        f"sys.argv = ['carmcheck', *{argv!r}]\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        f"print('HEAVY:', *(m for m in {HEAVY!r} if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    line = [x for x in out.stdout.splitlines() if x.startswith("HEAVY:")][-1]
    return line.split()[1:]


def slowest_imports(n: int = 12) -> list[tuple[int, str]]:
    out = subprocess.run(
        [sys.executable, "-X", "importtime", "-c", "import carmcheck.cli"],
        capture_output=True, text=True, check=True,
    )
    rows = []
    for line in out.stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _self_us, cum_us, name = line[len("import time:"):].split("|", 2)
        rows.append((int(cum_us), name.strip()))
    rows.sort(reverse=True)
    return rows[:n]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    args = ap.parse_args()
    entry = _entry()
    print(f"python {sys.version.split()[0]}, entry point {' '.join(entry)}, "
          f"{os.cpu_count()} cpus, load average {os.getloadavg()[0]:.2f} (1 min)")
    for label, cmd in (
        ("python -c pass", [sys.executable, "-c", "pass"]),
        ("carmcheck --help", [*entry, "--help"]),
        ("carmcheck simulate --help", [*entry, "simulate", "--help"]),
    ):
        med, best = time_command(cmd, args.runs)
        print(f"  {label:<28} median {med * 1e3:6.0f} ms   best {best * 1e3:6.0f} ms")
    for argv in (["--help"], ["simulate", "--help"]):
        mods = imported(argv)
        print(f"  carmcheck {' '.join(argv):<18} imports: {', '.join(mods) or 'none of ' + ', '.join(HEAVY)}")
    print("  slowest imports of carmcheck.cli (cumulative, -X importtime):")
    for cum, name in slowest_imports():
        print(f"    {cum / 1e3:7.1f} ms  {name}")
    print(f"load average at end: {os.getloadavg()[0]:.2f} (1 min)")


if __name__ == "__main__":
    main()
