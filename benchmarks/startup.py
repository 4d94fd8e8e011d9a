"""Start-up benchmark: what each command imports and what it costs, and the per-image commands' time.

Run from the repository root (carmcheck installed in the active environment)::

    python benchmarks/startup.py             # 9 runs of each timed command
    python benchmarks/startup.py --runs 25

Printed, with the load average (nothing fails; it prints):

1. the whole-process wall time (least and median) and CPU time of ``python -c pass``, ``carmcheck --help``,
   ``carmcheck detect IMAGE --json`` (an image of the sample fleet) and ``carmcheck check AP LAT``
   (a sample-fleet pair, on a registry holding the serial's baseline and a tolerance study);
2. for every command, run once with ``python -X importtime``: the time its imports took, the
   heavy libraries it imported and its slowest imports (cumulative). Import times are wall
   times of one run: on a loaded machine read them as proportions.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import fleet_registry  # noqa: E402

HEAVY = ("cv2", "skimage", "scipy", "pydicom", "matplotlib", "numpy", "pydantic", "rich", "typer")


def load() -> str:
    return f"load average {os.getloadavg()[0]:.2f} (1 min)"


def timed(cmd: list[str], runs: int, env: dict[str, str]) -> tuple[float, float, float]:
    """Least and median wall seconds and least CPU seconds (user + sys) of ``runs`` runs (exit 0
    or 1: a FAIL verdict is a result)."""
    times, cpus = [], []
    for _ in range(runs):
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        res = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        times.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime)
        if res.returncode not in (0, 1):
            raise SystemExit(f"{' '.join(cmd)} exited {res.returncode}")
    return min(times), statistics.median(times), min(cpus)


def import_profile(argv: list[str], env: dict[str, str]) -> tuple[float, list[str], list[tuple[int, str]]]:
    """One run of ``carmcheck argv`` under ``-X importtime``: import seconds, heavy libraries
    imported, and the slowest imports (cumulative microseconds, name)."""
    code = (
        "import sys\nfrom carmcheck.cli import main\n"
        f"sys.argv = ['carmcheck', *{argv!r}]\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        f"sys.stderr.write('HEAVY: ' + ' '.join(m for m in {HEAVY!r} if m in sys.modules) + '\\n')"
    )
    out = subprocess.run([sys.executable, "-X", "importtime", "-c", code], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    rows, heavy, top = [], [], 0
    for line in out.stderr.splitlines():
        if line.startswith("HEAVY:"):
            heavy = line.split()[1:]
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        _self, cum, name = line[len("import time:"):].split("|", 2)
        if not name.startswith("  "):  # a top-level import: its cumulative time counts once
            top += int(cum)
        rows.append((int(cum), name.strip()))
    rows.sort(reverse=True)
    return top / 1e6, heavy, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=9)
    ap.add_argument("--top", type=int, default=6, help="slowest imports listed per command")
    args = ap.parse_args()
    entry = fleet_registry.entry()
    print(f"python {sys.version.split()[0]}, entry point {' '.join(entry)}, {os.cpu_count()} cpus")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print(f"building a sample-fleet registry (calibrate {fleet_registry.SERIAL}, perturb) ...",
              flush=True)
        db = fleet_registry.registry(tmp)
        env = {**os.environ, "CARMCHECK_DB": str(db)}
        ap_img, lat_img = fleet_registry.pair()
        print(f"\n1. whole process, {args.runs} runs each   [{load()}]")
        for label, cmd in (
            ("python -c pass", [sys.executable, "-c", "pass"]),
            ("carmcheck --help", [*entry, "--help"]),
            ("carmcheck detect IMAGE --json", [*entry, "detect", str(ap_img), "--json"]),
            ("carmcheck check AP LAT", [*entry, "check", str(ap_img), str(lat_img)]),
        ):
            least, med, cpu = timed(cmd, args.runs, env)
            print(f"   {label:<32} wall least {least:6.3f} s, median {med:6.3f} s; CPU least "
                  f"{cpu:6.3f} s   [{load()}]", flush=True)

        print("\n2. imports per command (one -X importtime run each)")
        commands = {
            "--help": ["--help"],
            "simulate": ["simulate", "--json", "--trials", "1", "--focal-levels", "100",
                         "--pp-levels", "20"],
            "phantom show": ["phantom", "show"],
            "phantom validate": ["phantom", "validate", str(fleet_registry.REPO / "carmcheck" / "data"
                                                             / "phantoms" / "default.json")],
            "detect": ["detect", str(ap_img), "--json"],
            "calibrate": ["calibrate", "--db", str(tmp / "other.sqlite"), *map(str, sorted(
                (fleet_registry.FLEET / fleet_registry.SERIAL).glob("*.dcm")))],
            "perturb": ["perturb", "--serial", fleet_registry.SERIAL, "--focal", "100", "--pp", "20",
                        "--trials", "1", "--json"],
            "check": ["check", str(ap_img), str(lat_img), "--json"],
            "history": ["history", fleet_registry.SERIAL, "--json"],
            "report": ["report", fleet_registry.SERIAL, "--format", "json"],
            "report --format html": ["report", fleet_registry.SERIAL, "--format", "html", "--out",
                                     str(tmp / "r.html")],
            "render": ["render", "--help"],
            "demo": ["demo", "--help"],
        }
        for label, argv in commands.items():
            secs, heavy, rows = import_profile(argv, env)
            slow = ", ".join(f"{name} {cum / 1e3:.0f}" for cum, name in rows[:args.top])
            print(f"   {label:<22} imports {secs:5.2f} s   heavy: {' '.join(heavy) or '-'}", flush=True)
            print(f"   {'':<22} slowest (ms, cumulative): {slow}")
    print(f"\n{load()}")


if __name__ == "__main__":
    main()
