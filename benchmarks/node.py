"""DICOM node benchmark: the sample fleet sent to ``carmcheck serve`` over loopback, end to end.

Run from the repository root (with carmcheck installed in the active environment)::

    python benchmarks/node.py                 # the 5 serials, 20 pairs, 40 images
    python benchmarks/node.py --serials 2     # a quicker look

Set-up: ``carmcheck demo --db`` builds a registry in which every serial of the fleet is
calibrated and studied (the demo's own figures are in docs/benchmarks.md); each run below starts
a node on a copy of it with a fresh spool and sends the fleet's DICOM images (RLE lossless, as
committed) with pynetdicom.

Printed:

- **burst**: one sender per serial, all at once, each sending its serial's pairs AP, LAT, AP,
  LAT ...; images received and checked per second from the first C-STORE to the last result
  file, and to the last case done (HTML report written, hook run); the node's CPU time (all its
  processes: readers, report children) per image. For ``--jobs 1`` and ``--jobs 2``, with and
  without the HTML reports.
- **latency**: one pair at a time to an idle node (the next pair only when the previous case is
  done), round robin over the serials, ``--jobs 1`` and ``2``, without the HTML reports (they are
  written after the result file); the time from the LAT's C-STORE answer (client side) to its
  result file's ``checked`` event, and the node's own ``seconds`` (the LAT's arrival to the
  result file), median / 90th percentile / largest.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import node_helpers as nh  # noqa: E402

SERIALS = ("E0284", "E1272", "E1938", "E1090", "E2706")


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _datasets(serial: str) -> list:
    import pydicom

    out = []
    for k in range(4):
        out += [pydicom.dcmread(p) for p in nh.fleet_pair(serial, k)]
    return out


def _event_time(e: dict) -> float:
    return dt.datetime.fromisoformat(e["time"].replace("Z", "+00:00")).timestamp()


def _all_done(spool: Path, n: int, timeout_s: float) -> float:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        cases = list((spool / "cases").rglob("*.json"))
        if len(cases) >= n and all(json.loads(p.read_text())["state"] == "done" for p in cases):
            return time.time()
        time.sleep(0.05)
    raise SystemExit(f"the cases were not done within {timeout_s} s")


def burst(db: Path, work: Path, serials, *, jobs: int, html: bool) -> dict:
    spool = work / f"burst-j{jobs}-{'html' if html else 'nohtml'}"
    reg = work / f"{spool.name}.sqlite"
    shutil.copy2(db, reg)
    data = {s: _datasets(s) for s in serials}
    n_images = sum(len(d) for d in data.values())
    cpu0 = _children_cpu()
    node = nh.NodeProcess(spool, reg, "--jobs", str(jobs), *([] if html else ["--no-html"]),
                          timeout_s=120)
    time.sleep(2.0)  # the readers import their libraries before the first image
    t0 = time.time()
    threads = [threading.Thread(target=nh.send, args=(node.port, d), kwargs={"calling": s})
               for s, d in data.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    last = node.wait_for(lambda e: e["event"] == "checked", 900, count=n_images // 2)
    t_results = _event_time(last)
    t_done = _all_done(spool, n_images // 2, 900)
    assert node.stop() == 0
    cpu = _children_cpu() - cpu0
    verdicts = [e["verdict"] for e in node.named("checked")]
    return {"jobs": jobs, "html": html, "images": n_images, "pairs": len(verdicts),
            "pass": verdicts.count("PASS"), "to_results_s": t_results - t0,
            "to_done_s": t_done - t0, "cpu_s": cpu}


def latency(db: Path, work: Path, serials, *, jobs: int) -> dict:
    spool = work / f"latency-j{jobs}"
    reg = work / f"{spool.name}.sqlite"
    shutil.copy2(db, reg)
    data = {s: _datasets(s) for s in serials}
    # the HTML report is written after the result file: it does not change this figure
    node = nh.NodeProcess(spool, reg, "--jobs", str(jobs), "--no-html", timeout_s=120)
    time.sleep(2.0)
    client, own = [], []
    for k in range(4):
        for s in serials:
            ap, lat = data[s][2 * k], data[s][2 * k + 1]
            assoc = nh.associate(node.port, contexts=[(str(ap.SOPClassUID),
                                                       [str(ap.file_meta.TransferSyntaxUID)])])
            assert assoc.send_c_store(ap).Status == 0
            assert assoc.send_c_store(lat).Status == 0
            t_lat = time.time()
            assoc.release()
            n = len(client) + 1
            ev = node.wait_for(lambda e: e["event"] == "checked", 300, count=n)
            client.append(_event_time(ev) - t_lat)
            own.append(ev["seconds"])
            _all_done(spool, n, 300)
    assert node.stop() == 0
    return {"client": client, "own": own}


def _q(xs: list[float]) -> str:
    xs = sorted(xs)
    p90 = xs[min(len(xs) - 1, int(round(0.9 * (len(xs) - 1))))]
    return f"{statistics.median(xs):.2f} / {p90:.2f} / {xs[-1]:.2f} s"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serials", type=int, default=5, help="how many serials of the fleet")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    args = ap.parse_args()
    serials = SERIALS[: args.serials]
    work = Path(tempfile.mkdtemp(prefix="carmcheck-node-bench-"))
    db = work / "fleet.sqlite"
    print(f"load average {os.getloadavg()[0]:.1f}; work folder {work}")
    t = time.perf_counter()
    subprocess.run(nh.carmcheck() + ["demo", "--db", str(db), "--out-dir",
                    str(work / "demo"), *sum((["--serial", s] for s in serials), [])],
                   check=True, stdout=subprocess.DEVNULL)
    print(f"registry (carmcheck demo): {time.perf_counter() - t:.1f} s")
    print("\nburst: one sender per serial at once")
    print("| --jobs | HTML | images | pairs PASS | to the last result | to the last case done "
          "| images/s (results / done) | node CPU per image |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for jobs, html in ((2, True), (2, False), (1, False)):
        r = burst(db, work, serials, jobs=jobs, html=html)
        print(f"| {jobs} | {'yes' if html else 'no'} | {r['images']} | {r['pass']}/{r['pairs']} "
              f"| {r['to_results_s']:.1f} s | {r['to_done_s']:.1f} s | "
              f"{r['images'] / r['to_results_s']:.2f} / {r['images'] / r['to_done_s']:.2f} | "
              f"{r['cpu_s'] / r['images']:.2f} s |", flush=True)
    print(f"load average {os.getloadavg()[0]:.1f}")
    print("\nlatency, one pair at a time to an idle node (median / p90 / max)")
    print("| --jobs | pairs | LAT's C-STORE answered -> result file | node: LAT arrival -> result "
          "file |")
    print("| --- | --- | --- | --- |")
    for jobs in (1, 2):
        r = latency(db, work, serials, jobs=jobs)
        print(f"| {jobs} | {len(r['client'])} | {_q(r['client'])} | {_q(r['own'])} |", flush=True)
    print(f"load average {os.getloadavg()[0]:.1f}")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
