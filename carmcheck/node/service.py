"""The node: received instances become checked pairs, result files, reports and hook runs.

Threads and processes
---------------------
- pynetdicom's association threads store each instance (:mod:`carmcheck.node.scp`) and queue it.
- The coordinator (the thread that calls :meth:`Node.run`) owns the pairing state: it sends each
  instance to be read (load, detect, match: :func:`carmcheck.qa.routine.ingest_file`) in a pool
  of ``jobs`` worker processes, pairs what comes back (:func:`carmcheck.qa.pairing.partner_for`),
  writes each new pair's case file, and reports images left unpaired after the timeout.
- Case threads do the rest of a case: the routine check (:func:`carmcheck.qa.routine
  .check_ingested`, the path ``carmcheck check`` runs), the result file, the HTML report
  (``carmcheck report`` in a child process), ``--on-result``. The cases of one serial run one
  after the other, so each report shows its own pair; serials run side by side.

What is on disk, and how each step survives a stop at any moment, is in :mod:`carmcheck.node
.cases`; a restart (:meth:`Node.open`) resumes every case that is not done and reads every
received instance that has no case yet.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import multiprocessing
import os
import queue
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from carmcheck.errors import InputError, RegistryError
from carmcheck.node.cases import Case, NodeResult, case_id
from carmcheck.node.events import Emitter
from carmcheck.node.spool import Spool
from carmcheck.qa.pairing import FileInfo, pair_key, pairing_problem, partner_for
from carmcheck.qa.routine import FileIngest, ingest_file

__all__ = ["NodeConfig", "Node"]

#: seconds ``--on-result`` may run before it is stopped
HOOK_TIMEOUT_S = 300.0
#: seconds the HTML report of one case may take
REPORT_TIMEOUT_S = 600.0
#: a registry that cannot be used is retried after this long, doubling up to a minute
RETRY_START_S = 2.0


@dataclass(frozen=True)
class NodeConfig:
    """The options of ``carmcheck serve``."""

    spool: Path
    port: int
    db: Path | None = None
    host: str = "0.0.0.0"
    ae_title: str = "CARMCHECK"
    allow_ae: tuple[str, ...] = ()
    on_result: str | None = None
    pair_timeout_s: float = 3600.0
    jobs: int = 2
    max_rmse_mm: float = 0.5
    #: write the HTML report beside each check's result file
    html: bool = True
    #: seconds open associations get to finish when the node stops
    grace_s: float = 10.0


@dataclass
class _Waiting:
    info: FileInfo
    ingest: FileIngest
    arrived: float


@dataclass
class _Counts:
    lock: threading.Lock = field(default_factory=threading.Lock)
    running: int = 0


def _worker_init(parent: int) -> None:
    # a terminal's Ctrl-C and a service manager's SIGTERM reach the whole process group: the
    # readers finish their image, and the node shuts them down when it has drained
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # a node killed outright cannot shut them down: a reader whose node is gone ends itself
    # (the node's pid comes from the node: it may be gone before this reader has started)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(0)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


def _carmcheck() -> list[str]:
    """The installed ``carmcheck`` command: the console script beside this interpreter (``python
    -m carmcheck`` would import a source tree in the working directory instead, if there is one)."""
    script = shutil.which("carmcheck", path=str(Path(sys.executable).parent))
    return [script] if script else [sys.executable, "-m", "carmcheck"]


def warm_up() -> bool:
    """Import what reading an image needs (a worker pays it once, before the first image)."""
    import carmcheck.image.detect  # noqa: F401
    import carmcheck.match.matcher  # noqa: F401
    from carmcheck.match.phantom import default_phantom

    default_phantom()
    return True


class Node:
    """One DICOM node. :meth:`open`, then :meth:`run` until :meth:`request_stop`."""

    def __init__(self, config: NodeConfig, emit: Emitter) -> None:
        self.cfg = config
        self.emit = emit
        self.spool = Spool(config.spool)
        self.port: int | None = None
        self._q: queue.Queue = queue.Queue()
        self._stop = threading.Event()
        self._waiting: dict[tuple, list[_Waiting]] = {}
        self._reading: dict[str, tuple[float, int]] = {}  # rel path -> (arrived, attempts)
        self._known: set[str] = set()  # rel paths being read, waiting or in a case
        self._pool: cf.ProcessPoolExecutor | None = None
        self._pool_lock = threading.Lock()
        self._cases = cf.ThreadPoolExecutor(max_workers=max(2, config.jobs),
                                            thread_name_prefix="case")
        self._serial_locks: dict[str, threading.Lock] = {}
        self._locks_lock = threading.Lock()
        self._running = _Counts()
        self._scp = None

    # ---- start and stop ----------------------------------------------------------------------

    def open(self) -> None:
        """Prepare the spool, check the registry, start the readers, resume, listen.

        Raises
        ------
        InputError
            The spool cannot be used or the port cannot be bound.
        RegistryError
            The registry cannot be opened.
        """
        import logging
        import warnings

        from carmcheck.node.scp import StoreSCP
        from carmcheck.store.registry import Registry

        # pydicom's warnings about a received header may quote its values (patient names among
        # them): the node keeps them off its log; what a bad file does is in its result
        warnings.filterwarnings("ignore", module="pydicom")
        logging.getLogger("pydicom").setLevel(logging.ERROR)

        try:
            if not self.spool.lock():
                raise InputError(f"the spool {self.cfg.spool} is in use by another carmcheck "
                                 "serve", hint="give each node its own --spool")
            removed = self.spool.prepare()
        except OSError as exc:
            raise InputError(f"cannot use the spool {self.cfg.spool}: {exc.strerror or exc}",
                             hint="choose a writable folder with --spool") from exc
        with Registry.open(self.cfg.db):
            pass
        self._scp = StoreSCP(self.spool, ae_title=self.cfg.ae_title, allow_ae=self.cfg.allow_ae,
                             on_stored=lambda p, t: self._q.put(("stored", p, t)),
                             on_malformed=lambda p, r: self._q.put(("malformed", p, r)),
                             emit=self.emit)
        try:  # stores that come in now wait in the queue until run()
            self.port = self._scp.start(self.cfg.host, self.cfg.port)
        except OSError as exc:
            raise InputError(
                f"cannot listen on {self.cfg.host} port {self.cfg.port}: {exc.strerror or exc}",
                hint="choose another --port, or stop the program that holds it",
            ) from exc
        try:
            import carmcheck.geometry.calibrate  # noqa: F401 - the first check pays no import
            import carmcheck.qa.check  # noqa: F401

            self._new_pool()
            counts = self._resume()
        except BaseException:
            self._scp.stop(grace_s=0)
            self.close()
            raise
        counts["partial writes removed"] = removed
        self.emit("recovered", counts=counts)
        self.emit("listening", port=self.port, ae_title=self.cfg.ae_title,
                  file=str(self.spool.root))

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def request_stop(self) -> None:
        """Stop accepting, finish what is in flight, then :meth:`run` returns (signal-safe)."""
        self._stop.set()
        self._q.put(("stop",))

    def close(self) -> None:
        self._cases.shutdown(wait=True)
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

    def run(self) -> int:
        """Serve until :meth:`request_stop`; returns 0 once everything in flight is done."""
        stopped_scp: threading.Thread | None = None
        tick = min(1.0, max(0.05, self.cfg.pair_timeout_s / 4))
        while True:
            try:
                item = self._q.get(timeout=tick)
            except queue.Empty:
                item = None
            if item is not None:
                self._handle(item)
            self._expire()
            if self._stop.is_set():
                if stopped_scp is None:
                    self.emit("stopping")
                    stopped_scp = threading.Thread(
                        target=self._scp.stop, kwargs={"grace_s": self.cfg.grace_s}, daemon=True)
                    stopped_scp.start()
                if not stopped_scp.is_alive() and not self._reading and self._q.empty():
                    break
        self.close()
        self.emit("stopped", counts={"images waiting for a partner":
                                     sum(len(w) for w in self._waiting.values())})
        return 0

    # ---- the readers ------------------------------------------------------------------------

    def _new_pool(self, broken: cf.ProcessPoolExecutor | None = None) -> cf.ProcessPoolExecutor:
        from carmcheck.parallel import single_threaded_children

        with self._pool_lock:
            if self._pool is not None and self._pool is not broken:
                return self._pool
            if self._pool is not None:
                self._pool.shutdown(wait=False, cancel_futures=True)
            pool = cf.ProcessPoolExecutor(max_workers=self.cfg.jobs,
                                          mp_context=multiprocessing.get_context("spawn"),
                                          initializer=_worker_init, initargs=(os.getpid(),))
            with single_threaded_children():  # the workers start now, with these variables
                for _ in range(self.cfg.jobs):
                    pool.submit(warm_up)
            self._pool = pool
            return pool

    def _read(self, path: Path, arrived: float, attempts: int = 0) -> None:
        rel = self.spool.rel(path)
        if attempts == 0:
            if rel in self._known:  # listed by the restart and queued by its store
                return
            self._known.add(rel)
        self._reading[rel] = (arrived, attempts)
        fut = self._pool.submit(ingest_file, str(path))
        fut.add_done_callback(lambda f: self._q.put(("read", path, f)))

    def _read_now(self, path: Path) -> FileIngest:
        """Read one image from a case thread (a resumed pair)."""
        for attempt in range(2):
            pool = self._pool
            try:
                return pool.submit(ingest_file, str(path)).result()
            except cf.process.BrokenProcessPool:
                self._new_pool(broken=pool)
        return FileIngest(path=str(path), readable=False,
                          error=f"{path}: reading the image stopped its reader process twice")

    # ---- the coordinator --------------------------------------------------------------------

    def _handle(self, item: tuple) -> None:
        kind = item[0]
        if kind == "stored":
            self._read(item[1], item[2])
        elif kind == "malformed":
            self._submit(self._reject_case, item[1], item[2], moved=True)
        elif kind == "read":
            self._on_read(item[1], item[2])

    def _on_read(self, path: Path, fut: cf.Future) -> None:
        rel = self.spool.rel(path)
        arrived, attempts = self._reading.pop(rel)
        try:
            fi: FileIngest = fut.result()
        except Exception as exc:  # noqa: BLE001 - a reader process died (a crashing decoder)
            if isinstance(exc, cf.process.BrokenProcessPool):
                self._new_pool(broken=self._pool if self._pool is not None else None)
            if attempts < 1:
                self._read(path, arrived, attempts + 1)
                return
            fi = FileIngest(path=str(path), readable=False,
                            error=f"{path}: reading the image failed twice ({type(exc).__name__})")
        if not fi.readable:
            self._known.discard(rel)  # moved to rejected/: the same instance sent again is new
            self._submit(self._reject_case, path, fi.error or "cannot be read", moved=False)
            return
        meta = fi.header
        info = FileInfo(path=rel, serial=meta.serial, view=meta.view,
                        acquired_at=meta.acquired_at, sha256=meta.sha256)
        problem = pairing_problem(info)
        if problem is not None:
            hint = ("; the node pairs by serial: send images that carry DeviceSerialNumber, or "
                    "check them with carmcheck check AP LAT --serial S") if not info.serial else ""
            self._submit(self._unpaired_case, info, problem + hint)
            return
        key = pair_key(info)
        waiting = self._waiting.setdefault(key, [])
        partner = partner_for(info, [w.info for w in waiting])
        if partner is None:
            waiting.append(_Waiting(info, fi, arrived))
            return
        other = next(w for w in waiting if w.info is partner)
        waiting.remove(other)
        if not waiting:
            del self._waiting[key]
        mine = _Waiting(info, fi, arrived)
        ap, lat = (mine, other) if info.view == "AP" else (other, mine)
        case = Case(
            id=case_id("pair", ap.info.acquired_at, ap.info.sha256, lat.info.sha256),
            kind="pair", state="paired", serial=info.serial, date=key[1].isoformat(),
            images={"AP": ap.info.path, "LAT": lat.info.path},
            sha256={"AP": ap.info.sha256, "LAT": lat.info.sha256},
        )
        self._write_case(case)  # the pair is taken: a restart resumes it, never pairs it anew
        self.emit("paired", serial=case.serial, date=case.date, files=case.images)
        self._submit(self._pair_case, case, {"AP": ap.ingest, "LAT": lat.ingest},
                     max(ap.arrived, lat.arrived))

    def _expire(self) -> None:
        """Report the images whose partner did not arrive within the timeout.

        An image expires only once every image that arrived within its window has been read
        (a partner still in the readers' queue is no missing partner).
        """
        now = time.time()
        reading_since = min((t for t, _ in self._reading.values()), default=float("inf"))
        for key in list(self._waiting):
            for w in list(self._waiting[key]):
                window_end = w.arrived + self.cfg.pair_timeout_s
                if now >= window_end and reading_since > window_end:
                    self._waiting[key].remove(w)
                    other = "LAT" if w.info.view == "AP" else "AP"
                    self._submit(self._unpaired_case, w.info,
                                 f"no {other} image of serial {key[0]} on {key[1].isoformat()} "
                                 f"arrived within {self.cfg.pair_timeout_s:g} s")
            if not self._waiting[key]:
                del self._waiting[key]

    def _resume(self) -> dict[str, int]:
        """Resume the cases that are not done; read the instances that have no case."""
        taken: set[str] = set()
        resumed = 0
        for f in self.spool.case_files():
            try:
                case = Case.model_validate_json(f.read_bytes())
            except (OSError, ValueError) as exc:
                self.emit("internal-error", file=self.spool.rel(f),
                          reason=f"case file cannot be read ({type(exc).__name__}); left alone")
                continue
            taken.update(case.images.values())
            self._known.update(case.images.values())
            if case.state == "done":
                continue
            resumed += 1
            if case.state == "paired":
                self._submit(self._pair_case, case, None, None)
            else:
                self._submit(self._finish, case)
        pending = [p for p in self.spool.received() if self.spool.rel(p) not in taken]
        for p in pending:
            self._read(p, p.stat().st_mtime)
        return {"cases resumed": resumed, "images read again": len(pending)}

    # ---- cases ------------------------------------------------------------------------------

    def _submit(self, fn, *args, **kwargs) -> None:
        def run():
            try:
                fn(*args, **kwargs)
            except Exception as exc:  # noqa: BLE001 - a bug must not stop the node
                self.emit("internal-error", reason=f"{type(exc).__name__}: {exc}; the case is "
                          "resumed at the next start")
        self._cases.submit(run)

    def _serial_lock(self, serial: str | None) -> threading.Lock:
        with self._locks_lock:
            return self._serial_locks.setdefault(serial or "", threading.Lock())

    def _write_case(self, case: Case) -> None:
        self.spool.write_json(self.spool.case_file(case.serial, case.id),
                              case.model_dump(mode="json"))

    def _pair_case(self, case: Case, ingests: dict | None, arrived: float | None) -> None:
        from carmcheck.qa.routine import CheckRefused, check_ingested, one_line, stored_check
        from carmcheck.store.registry import Registry

        with self._serial_lock(case.serial):
            delay = RETRY_START_S
            while True:
                try:
                    with Registry.open(self.cfg.db) as reg:
                        outcome = stored_check(reg, case.serial, case.sha256["AP"],
                                               case.sha256["LAT"])
                        if outcome is None:
                            if ingests is None:
                                ingests = {v: self._read_now(self.spool.path(p))
                                           for v, p in case.images.items()}
                            broken = next((f for f in ingests.values() if f.acquisition is None),
                                          None)
                            if broken is not None:
                                outcome = CheckRefused(serial=case.serial,
                                                       error=broken.error or "cannot be read")
                            else:
                                outcome = check_ingested(
                                    reg, {v: f.acquisition for v, f in ingests.items()},
                                    serial=case.serial, phantom_file=None,
                                    max_rmse_mm=self.cfg.max_rmse_mm)
                    break
                except RegistryError as exc:
                    self.emit("registry-error", serial=case.serial, reason=str(exc))
                    if self._stop.wait(delay):
                        return  # the case stays paired: the next start checks it
                    delay = min(2 * delay, 60.0)
            result = self.spool.result_file(case.serial, case.id)
            rel = self.spool.rel(result)
            seconds = None
            if isinstance(outcome, CheckRefused):
                doc = NodeResult(kind="refused", status=outcome.status, serial=case.serial,
                                 date=case.date, reason=outcome.error, files=case.images)
                self.spool.write_json(result, doc.model_dump(mode="json"))
                case = case.model_copy(update={"state": "reported", "result": rel,
                                               "status": outcome.status})
                self._write_case(case)
                if arrived is not None:
                    seconds = round(time.time() - arrived, 3)
                self.emit("refused", serial=case.serial, date=case.date, files=case.images,
                          result=rel, status=outcome.status, reason=outcome.error,
                          seconds=seconds)
            else:
                doc = outcome.result.model_dump(mode="json")
                doc.update(status=outcome.status, check_id=outcome.check_id, files=case.images)
                self.spool.write_json(result, doc)
                case = case.model_copy(update={"state": "reported", "result": rel,
                                               "status": outcome.status,
                                               "check_id": outcome.check_id})
                self._write_case(case)
                if arrived is not None:
                    seconds = round(time.time() - arrived, 3)
                self.emit("checked", serial=case.serial, date=case.date, files=case.images,
                          result=rel, status=outcome.status, verdict=outcome.result.verdict,
                          check_id=outcome.check_id, seconds=seconds,
                          summary=one_line(outcome.result, case.images["AP"],
                                           case.images["LAT"]))
            self._finish(case, locked=True)

    def _unpaired_case(self, info: FileInfo, reason: str) -> None:
        view = info.view or "image"
        case = Case(
            id=case_id("unpaired", info.acquired_at, info.sha256 or info.path),
            kind="unpaired", state="reported", serial=info.serial,
            date=info.acquired_at.date().isoformat() if info.acquired_at else None,
            images={view: info.path}, sha256={view: info.sha256 or ""}, reason=reason,
        )
        result = self.spool.result_file(case.serial, case.id)
        doc = NodeResult(kind="unpaired", serial=case.serial, date=case.date, reason=reason,
                         files=case.images)
        self.spool.write_json(result, doc.model_dump(mode="json"))
        case = case.model_copy(update={"result": self.spool.rel(result), "status": doc.status})
        self._write_case(case)
        self.emit("unpaired", serial=case.serial, date=case.date, view=info.view, file=info.path,
                  result=case.result, status=doc.status, reason=reason)
        self._finish(case)

    def _reject_case(self, path: Path, reason: str, *, moved: bool) -> None:
        """An instance that cannot be read: result, reason beside it in rejected/, the hook."""
        dest = path if moved else self.spool.rejected_path(path)
        with path.open("rb") as fh:
            sha = hashlib.file_digest(fh, "sha256").hexdigest()
        base = self.spool.rejected if moved else self.spool.images
        serial_dir, date_dir = (path.relative_to(base).parts + ("", ""))[:2]
        serial = None if serial_dir == "no-serial" else serial_dir
        date = (f"{date_dir[:4]}-{date_dir[4:6]}-{date_dir[6:]}" if date_dir.isdigit()
                else None)
        case = Case(id=case_id("rejected", None, sha), kind="rejected", state="reported",
                    serial=serial, date=date, images={"image": self.spool.rel(dest)},
                    sha256={"image": sha}, reason=reason)
        result = self.spool.result_file(serial, case.id)
        doc = NodeResult(kind="rejected", serial=serial, date=date, reason=reason,
                         files=case.images)
        self.spool.write_json(result, doc.model_dump(mode="json"))
        case = case.model_copy(update={"result": self.spool.rel(result), "status": doc.status})
        self._write_case(case)
        if not moved:
            self.spool.reject(path, reason)
        self.emit("rejected", serial=serial, file=case.images["image"], result=case.result,
                  status=doc.status, reason=reason)
        self._finish(case)

    def _finish(self, case: Case, *, locked: bool = False) -> None:
        """A reported case: its HTML report (a check), ``--on-result``, then done."""
        is_check = case.kind == "pair" and case.check_id is not None
        if is_check and self.cfg.html:
            if locked:
                self._report(case)
            else:
                with self._serial_lock(case.serial):
                    self._report(case)
        if self.cfg.on_result:
            self._hook(case)
        self._write_case(case.model_copy(update={"state": "done"}))

    def _report(self, case: Case) -> None:
        """``carmcheck report SERIAL --format html`` beside the result file."""
        dest = self.spool.result_file(case.serial, case.id, ".html")
        tmp = self.spool.tmp / f"{case.id}.{threading.get_ident()}.html"
        # the report's figures cost seconds of CPU: niced, so that checks keep their latency
        nice = shutil.which("nice")
        argv = ([nice, "-n", "10"] if nice else []) + _carmcheck() + [
            "report", "--format", "html", "--out", str(tmp)]
        if self.cfg.db is not None:
            argv += ["--db", str(self.cfg.db)]
        argv += ["--", case.serial]
        try:
            proc = subprocess.run(argv, capture_output=True, text=True,
                                  timeout=REPORT_TIMEOUT_S, start_new_session=True)
        except (OSError, subprocess.TimeoutExpired) as exc:
            self.emit("report-failed", serial=case.serial, result=case.result,
                      reason=f"{type(exc).__name__}: {exc}")
            return
        if proc.returncode in (0, 1) and tmp.is_file():
            self.spool.adopt(tmp, dest)
            return
        last = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
        with contextlib.suppress(OSError):
            tmp.unlink()
        self.emit("report-failed", serial=case.serial, result=case.result, reason=last)

    def _hook(self, case: Case) -> None:
        result = self.spool.path(case.result)
        argv = shlex.split(self.cfg.on_result) + [str(result)]
        env = dict(os.environ, CARMCHECK_RESULT=str(result), CARMCHECK_KIND=case.kind,
                   CARMCHECK_STATUS=str(case.status), CARMCHECK_SERIAL=case.serial or "")
        try:
            err = sys.stderr.fileno()
        except (AttributeError, OSError, ValueError):  # stderr is no file (an embedding caller)
            err = None
        try:
            # its output goes to stderr: stdout carries the --json status lines alone
            proc = subprocess.run(argv, env=env, cwd=self.spool.root, stdin=subprocess.DEVNULL,
                                  stdout=subprocess.DEVNULL if err is None else err,
                                  stderr=err, timeout=HOOK_TIMEOUT_S,
                                  start_new_session=True)
        except (OSError, subprocess.TimeoutExpired) as exc:
            self.emit("hook-failed", result=case.result, reason=f"{type(exc).__name__}: {exc}")
            return
        if proc.returncode != 0:
            self.emit("hook-failed", result=case.result,
                      reason=f"--on-result exited {proc.returncode}")
