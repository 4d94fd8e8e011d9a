"""The registry under load, on SQLite and on PostgreSQL: start-up cost, transactions, eight
``carmcheck check`` processes at once, and a PostgreSQL restart in the middle of them.

Run from the repository root with carmcheck installed, and a server for the PostgreSQL half::

    eval "$(bash .ci/postgres start)"     # CARMCHECK_TEST_POSTGRES(_RESTART): a throw-away server
    python benchmarks/registry.py [--runs 30] [--writers 8] [--json out.json]
    bash .ci/postgres stop

Without CARMCHECK_TEST_POSTGRES (or ``--postgres URL``) only SQLite is measured. Parts:

1. **Opening.** ``import carmcheck.store.registry`` in a fresh interpreter (wall and CPU, modules),
   and what it adds to the imports ``carmcheck check`` needs anyway; in-process, opening an
   existing registry and creating a new one (which is when Alembic is imported), and which of
   Alembic / psycopg got imported.
2. **Transactions.** One calibrate + perturb + check worth of rows in one transaction
   (tests/registry_helpers.py ``write_batch``), and ``history`` of a serial.
3. **Writers.** Eight processes, each 25 transactions (studies; acquisitions + checks), released
   together: throughput, lock waits, rows lost or doubled.
4. **Eight checks.** ``carmcheck demo`` builds the fleet registry (SQLite, then exported and
   imported into PostgreSQL); four new AP/LAT pairs (the demo's check images with a new
   SOPInstanceUID: new bytes, same pixels) are each checked by two ``carmcheck check``
   processes at once, so that the same acquisition is registered by two processes concurrently.
   Then rows stored, acquisitions created once, the registry sound.
5. **Restart.** The same eight checks on PostgreSQL; the server is restarted (``pg_ctl restart
   -m fast``) once two checks have been stored. Exit codes, the messages of the commands that
   failed, rows stored against commands that succeeded, whole-or-nothing, and a check after it.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import resource
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from registry_helpers import (  # noqa: E402
    PG_ENV,
    PG_RESTART_ENV,
    PgSchemas,
    command_consistency_problems,
    copy_records,
    release_together,
    worker_command,
    write_batch,
)

CHECK_IMPORTS = "numpy, scipy, cv2, skimage, pydicom, pydantic, typer, rich"


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _proc(cmd: list[str], **kw) -> tuple[float, float, subprocess.CompletedProcess]:
    t, c = time.perf_counter(), _children_cpu()
    res = subprocess.run(cmd, capture_output=True, text=True, **kw)
    return time.perf_counter() - t, _children_cpu() - c, res


def _ms(xs: list[float]) -> str:
    return f"{statistics.median(xs) * 1e3:.1f} ms (max {max(xs) * 1e3:.1f})"


def opening(backends: dict[str, object], runs: int, tmp: Path) -> dict:
    out: dict = {}
    py = sys.executable
    code = "import sys, carmcheck.store.registry; print(len(sys.modules))"
    res = [_proc([py, "-c", code]) for _ in range(runs)]
    out["import"] = {"wall_s": statistics.median(r[0] for r in res),
                     "cpu_s": statistics.median(r[1] for r in res),
                     "modules": int(res[0][2].stdout)}
    base = [_proc([py, "-c", f"import {CHECK_IMPORTS}"]) for _ in range(runs)]
    both = [_proc([py, "-c", f"import {CHECK_IMPORTS}; import carmcheck.store.registry"])
            for _ in range(runs)]
    out["import_after_check_deps"] = {
        "cpu_s": statistics.median(r[1] for r in both) - statistics.median(r[1] for r in base),
        "wall_s": statistics.median(r[0] for r in both) - statistics.median(r[0] for r in base)}
    probe = ("import sys, time; t = time.perf_counter(); c = time.process_time()\n"
             "from carmcheck.store.registry import Registry\n"
             "r = Registry.open(sys.argv[1]); r.close()\n"
             "print(time.perf_counter() - t, time.process_time() - c, "
             "int('alembic' in sys.modules), int('psycopg' in sys.modules))")
    for name, make in backends.items():
        fresh, again = [], []
        for _ in range(max(3, runs // 5)):
            db = make()
            fresh.append(subprocess.run([py, "-c", probe, str(db)], capture_output=True,
                                        text=True, check=True).stdout.split())
            again.append(subprocess.run([py, "-c", probe, str(db)], capture_output=True,
                                        text=True, check=True).stdout.split())
        out[name] = {
            "create_and_migrate": {"wall_s": statistics.median(float(x[0]) for x in fresh),
                                   "cpu_s": statistics.median(float(x[1]) for x in fresh),
                                   "alembic_imported": fresh[0][2] == "1",
                                   "psycopg_imported": fresh[0][3] == "1"},
            "open_existing_in_new_process": {
                "wall_s": statistics.median(float(x[0]) for x in again),
                "cpu_s": statistics.median(float(x[1]) for x in again),
                "alembic_imported": again[0][2] == "1", "psycopg_imported": again[0][3] == "1"},
        }
        from carmcheck.store.registry import Registry

        db = make()
        Registry.open(db).close()
        walls, cpus = [], []
        for _ in range(runs):
            t, c = time.perf_counter(), time.process_time()
            Registry.open(db).close()
            walls.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
        out[name]["open_existing_in_process"] = {"wall_s": statistics.median(walls),
                                                 "cpu_s": statistics.median(cpus)}
    return out


def transactions(backends: dict[str, object], runs: int) -> dict:
    from carmcheck.store.registry import Registry

    out = {}
    for name, make in backends.items():
        rng = random.Random(7)
        with Registry.open(make()) as reg:
            walls = []
            for i in range(runs):
                t = time.perf_counter()
                write_batch(reg, f"bench{i}", rng)
                walls.append(time.perf_counter() - t)
            serial = max(("E0284", "E1272", "E1938", "E1090", "E2706"),
                         key=lambda s: len(reg.calibrations(s)))
            hist = []
            for _ in range(runs):
                t = time.perf_counter()
                h = reg.history(serial)
                hist.append(time.perf_counter() - t)
            out[name] = {"batch_tx_s": walls, "history_s": hist,
                         "history_calibrations": len(h.calibrations)}
    return out


def writers(backends: dict[str, object], n: int, per: int, tmp: Path) -> dict:
    from carmcheck.store.registry import Registry

    out = {}
    for name, make in backends.items():
        db = make()
        go = tmp / f"go-{name}"
        procs = [subprocess.Popen(worker_command("concurrent", db, w, per, go),
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                 for w in range(n)]
        release_together(go, n, procs=procs)  # imports done: they race to open (and create)
        release_together(Path(f"{go}.opened"), n, procs=procs)  # all open: they write
        t0 = time.perf_counter()
        outs = [p.communicate(timeout=600) for p in procs]
        wall = time.perf_counter() - t0
        reported = [json.loads(ln) for o, _ in outs for ln in o.splitlines()]
        with Registry.open(db, readonly=True) as reg:
            counts = reg.counts()
            problems = reg.verify()
        waits = sorted(r["waited_s"] for r in reported)
        out[name] = {
            "processes": n, "transactions": len(reported), "wall_s": wall,
            "tx_per_s": len(reported) / wall, "exit_codes": [p.returncode for p in procs],
            "wait_p50_s": statistics.median(waits), "wait_p95_s": waits[int(0.95 * len(waits))],
            "wait_max_s": waits[-1], "stderr": [e.strip()[-300:] for _, e in outs if e.strip()],
            "rows": {"studies": counts["studies"], "checks": counts["checks"],
                     "acquisitions": counts["acquisitions"]},
            "expected": {"studies": n * (per - per // 2), "checks": n * (per // 2),
                         "acquisitions": 2 * n * (per // 2)},
            "verify": problems,
        }
    return out


def _fleet_registry(tmp: Path) -> tuple[Path, list[tuple[Path, Path]]]:
    """The demo's registry and four new check pairs (new SOPInstanceUID: new sha256)."""
    import pydicom
    from pydicom.uid import generate_uid

    work = tmp / "demo"
    db = tmp / "fleet.sqlite"
    res = subprocess.run([shutil.which("carmcheck") or "carmcheck", "demo", "--db", str(db),
                          "--out-dir", str(work)], capture_output=True, text=True, cwd=REPO)
    if res.returncode not in (0, 1):
        raise SystemExit(f"carmcheck demo failed: {res.stderr[-2000:]}")
    pairs = []
    for serial_dir in sorted((work / "check").iterdir())[:4]:
        ap = next(serial_dir.glob("*_check_AP.dcm"))
        lat = next(serial_dir.glob("*_check_LAT.dcm"))
        new = []
        for src in (ap, lat):
            ds = pydicom.dcmread(src)
            ds.SOPInstanceUID = generate_uid()
            ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
            dst = tmp / "pairs" / serial_dir.name / src.name
            dst.parent.mkdir(parents=True, exist_ok=True)
            ds.save_as(dst)
            new.append(dst)
        pairs.append((new[0], new[1]))
    return db, pairs


def _copy_registry(src: Path, dst: object) -> object:
    if isinstance(dst, Path):
        shutil.copy2(src, dst)
        return dst
    return copy_records(src, dst)


def _count(db: object, table: str) -> int:
    from carmcheck.store.registry import Registry

    with Registry.open(db, readonly=True) as reg:
        return reg.counts()[table]


def eight_checks(db: object, pairs: list, *, restart: str | None = None,
                 password: str = "") -> dict:
    from carmcheck.store.registry import Registry

    before = {t: _count(db, t) for t in ("checks", "acquisitions")}
    exe = shutil.which("carmcheck") or "carmcheck"
    argvs = [[exe, "check", "--json", "--db", str(db), str(ap), str(lat)]
             for ap, lat in pairs for _ in range(2)]
    logs = Path(tempfile.mkdtemp(prefix="checks-"))
    files = [(open(logs / f"out{k}", "w+"), open(logs / f"err{k}", "w+"))  # noqa: SIM115
             for k in range(len(argvs))]
    t0, cpu0 = time.perf_counter(), _children_cpu()
    procs = [subprocess.Popen(a, stdout=o, stderr=e, text=True)
             for a, (o, e) in zip(argvs, files)]
    restarted_at = None
    if restart:
        while time.perf_counter() - t0 < 600:
            if _count(db, "checks") - before["checks"] >= 2 or all(
                    p.poll() is not None for p in procs):
                break
            time.sleep(0.05)
        restarted_at = time.perf_counter() - t0
        subprocess.run(shlex.split(restart), check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=120)
    ends: dict[int, float] = {}
    while len(ends) < len(procs) and time.perf_counter() - t0 < 900:
        for k, p in enumerate(procs):
            if k not in ends and p.poll() is not None:
                ends[k] = time.perf_counter() - t0
        time.sleep(0.02)
    outs = []
    for p, (o, e) in zip(procs, files):
        p.wait(timeout=60)
        o.seek(0)
        e.seek(0)
        outs.append((o.read(), e.read()))
        o.close()
        e.close()
    shutil.rmtree(logs, ignore_errors=True)
    cpu = _children_cpu() - cpu0
    ends_s = [ends.get(k, float("nan")) for k in range(len(procs))]
    codes = [p.returncode for p in procs]
    with Registry.open(db, readonly=True) as reg:
        counts = reg.counts()
        problems = reg.verify()
        shas = [a.sha256 for d in reg.devices() for a in reg.acquisitions(d.serial)]
    messages = sorted({e.strip().splitlines()[-1] for (o, e), c in zip(outs, codes)
                       if c not in (0, 1) and e.strip()})
    result = {
        "processes": len(procs), "exit_codes": codes, "wall_s": max(ends_s),
        "cpu_per_process_s": cpu / len(procs),
        "per_process_s": ends_s, "restart_after_s": restarted_at,
        "checks_stored": counts["checks"] - before["checks"],
        "checks_reported_stored": sum(c in (0, 1) for c in codes),
        "acquisitions_created": counts["acquisitions"] - before["acquisitions"],
        "duplicate_sha256": len(shas) - len(set(shas)), "verify": problems,
        "half_written": command_consistency_problems(db), "messages": messages,
        "password_shown": bool(password) and any(password in o + e for o, e in outs),
        "tracebacks": sum("Traceback" in e for _, e in outs),
    }
    if restart:
        res = subprocess.run(argvs[0], capture_output=True, text=True)
        result["check_after_restart_exit"] = res.returncode
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--writers", type=int, default=8)
    ap.add_argument("--per-writer", type=int, default=25)
    ap.add_argument("--postgres", default=os.environ.get(PG_ENV, ""))
    ap.add_argument("--pg-restart", default=os.environ.get(PG_RESTART_ENV, ""))
    ap.add_argument("--skip-checks", action="store_true", help="parts 1-3 only")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="carmcheck-bench-registry-"))
    counter = iter(range(10**6))
    backends: dict = {"sqlite": lambda: tmp / f"r{next(counter)}.sqlite"}
    schemas = None
    password = ""
    if args.postgres:
        from urllib.parse import urlsplit

        schemas = PgSchemas(args.postgres, "bench")
        backends["postgresql"] = schemas.fresh
        password = urlsplit(args.postgres).password or ""
    print(f"python {sys.version.split()[0]}, {os.cpu_count()} cpus, load average "
          f"{os.getloadavg()[0]:.1f}; backends: {', '.join(backends)}")
    report: dict = {"load_start": os.getloadavg()[0]}
    try:
        report["opening"] = o = opening(backends, args.runs, tmp)
        print(f"import carmcheck.store.registry: {o['import']['wall_s'] * 1e3:.0f} ms wall, "
              f"{o['import']['cpu_s'] * 1e3:.0f} ms CPU, {o['import']['modules']} modules; "
              f"after the imports of check ({CHECK_IMPORTS}): +"
              f"{o['import_after_check_deps']['cpu_s'] * 1e3:.0f} ms CPU")
        def said(flag: bool) -> str:
            return "imported" if flag else "not imported"

        for name in backends:
            new, old = o[name]["create_and_migrate"], o[name]["open_existing_in_new_process"]
            print(f"  {name}: create + migrate {new['wall_s'] * 1e3:.0f} ms "
                  f"({new['cpu_s'] * 1e3:.0f} ms CPU, Alembic {said(new['alembic_imported'])}); "
                  f"open existing in a new process {old['wall_s'] * 1e3:.0f} ms "
                  f"({old['cpu_s'] * 1e3:.0f} ms CPU, Alembic {said(old['alembic_imported'])}, "
                  f"psycopg {said(old['psycopg_imported'])}); again in-process "
                  f"{o[name]['open_existing_in_process']['wall_s'] * 1e3:.1f} ms")
        report["transactions"] = tx = transactions(backends, args.runs)
        for name, r in tx.items():
            print(f"  {name}: calibrate+perturb+check transaction {_ms(r['batch_tx_s'])}; "
                  f"history of {r['history_calibrations']} calibrations {_ms(r['history_s'])}")
        report["writers"] = w = writers(backends, args.writers, args.per_writer, tmp)
        for name, r in w.items():
            print(f"  {name}: {r['processes']} writers x {args.per_writer}: {r['transactions']} "
                  f"transactions in {r['wall_s']:.1f} s ({r['tx_per_s']:.0f}/s), exits "
                  f"{sorted(set(r['exit_codes']))}, lock wait p50 {r['wait_p50_s'] * 1e3:.1f} ms "
                  f"p95 {r['wait_p95_s'] * 1e3:.1f} ms max {r['wait_max_s'] * 1e3:.0f} ms; rows "
                  f"{r['rows']} (expected {r['expected']}); verify {r['verify'] or 'sound'}")
        if not args.skip_checks:
            fleet, pairs = _fleet_registry(tmp)
            report["checks"] = {}
            for name, make in backends.items():
                db = _copy_registry(fleet, make())
                r = eight_checks(db, pairs, password=password)
                report["checks"][name] = r
                print(f"  {name}: 8 checks at once: exits {r['exit_codes']}, {r['wall_s']:.1f} s "
                      f"wall (per process {min(r['per_process_s']):.1f}-"
                      f"{max(r['per_process_s']):.1f} s, CPU {r['cpu_per_process_s']:.2f} s "
                      f"each); checks stored {r['checks_stored']}, "
                      f"acquisitions created {r['acquisitions_created']}, duplicate sha256 "
                      f"{r['duplicate_sha256']}, verify {r['verify'] or 'sound'}, half-written "
                      f"{r['half_written'] or 'none'}")
            if "postgresql" in backends and args.pg_restart:
                db = _copy_registry(fleet, schemas.fresh())
                r = eight_checks(db, pairs, restart=args.pg_restart, password=password)
                report["restart"] = r
                print(f"  postgresql restart after {r['restart_after_s']:.1f} s: exits "
                      f"{r['exit_codes']}; checks stored {r['checks_stored']} for "
                      f"{r['checks_reported_stored']} commands that said stored; half-written "
                      f"{r['half_written'] or 'none'}; verify {r['verify'] or 'sound'}; "
                      f"tracebacks {r['tracebacks']}; password shown {r['password_shown']}; "
                      f"check after the restart: exit {r['check_after_restart_exit']}")
                for m in r["messages"]:
                    print(f"    {m}")
    finally:
        report["load_end"] = os.getloadavg()[0]
        print(f"load average at end: {report['load_end']:.1f}")
        if schemas is not None:
            schemas.close()
        if args.json:
            args.json.write_text(json.dumps(report, indent=2, default=str))
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
