"""The DICOM node under test: ``carmcheck serve`` in a subprocess on a loopback port, and SCUs.

Run as a script, this file is the node with test markers (the node's own code untouched):

    python tests/node_helpers.py serve ARGS...    # carmcheck serve ARGS
    python tests/node_helpers.py drop PORT FILE N # a sender that vanishes mid-transfer

With ``CARMCHECK_TEST_STORE_PAUSE_S`` set it writes ``carmcheck-test: storing NAME`` on stderr
once an instance's temporary file is written and fsynced, and sleeps that long before the
rename (a kill then lands inside the store, before the answer); ``CARMCHECK_TEST_STORE_FAIL=N``
makes the first N renames fail as on a full disk. With
``CARMCHECK_TEST_COMMIT_PAUSE_S`` set it writes ``carmcheck-test: committed`` once a check's
transaction has committed, and sleeps before the result file is written.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve()
FLEET = HERE.parents[1] / "sample_data" / "fleet"
STORING = "carmcheck-test: storing"
COMMITTED = "carmcheck-test: committed"


def fleet_pair(serial: str, k: int) -> tuple[Path, Path]:
    """The k-th (0-based) AP/LAT pair of a sample-fleet serial."""
    aps = sorted((FLEET / serial).glob("*_AP.dcm"))
    return aps[k], aps[k].with_name(aps[k].name.replace("_AP.dcm", "_LAT.dcm"))


def carmcheck() -> list[str]:
    """The installed command (``python -m carmcheck`` in the checkout would run its source tree,
    which lacks what the install builds)."""
    import shutil

    script = shutil.which("carmcheck", path=str(Path(sys.executable).parent))
    return [script] if script else [sys.executable, "-m", "carmcheck"]


class NodeProcess:
    """``carmcheck serve --port 0 --host 127.0.0.1 --json`` in a subprocess; events collected."""

    def __init__(self, spool: Path, db: Path, *args: str, helper: bool = False,
                 env: dict | None = None, timeout_s: float = 60.0) -> None:
        prefix = [sys.executable, str(HERE)] if helper else carmcheck()
        jobs = [] if "--jobs" in args else ["--jobs", "1"]  # one reader unless a test wants more
        argv = prefix + ["serve", "--port", "0", "--host", "127.0.0.1", "--spool", str(spool),
                         "--db", str(db), "--json", *jobs, *args]
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env={**os.environ, **(env or {})})
        self.events: list[dict] = []
        self.stderr: list[str] = []
        self._cond = threading.Condition()
        threading.Thread(target=self._pump_stdout, daemon=True).start()
        threading.Thread(target=self._pump_stderr, daemon=True).start()
        self.port = self.wait_for(lambda e: e["event"] == "listening", timeout_s)["port"]

    def _pump_stdout(self) -> None:
        for line in self.proc.stdout:
            with self._cond:
                self.events.append(json.loads(line))
                self._cond.notify_all()

    def _pump_stderr(self) -> None:
        for line in self.proc.stderr:
            with self._cond:
                self.stderr.append(line.rstrip("\n"))
                self._cond.notify_all()

    def wait_for(self, pred, timeout_s: float = 30.0, *, count: int = 1):
        """The ``count``-th event (or stderr line, for a str predicate) matching ``pred``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                if isinstance(pred, str):
                    hits = [ln for ln in self.stderr if ln.startswith(pred)]
                else:
                    hits = [e for e in self.events if pred(e)]
                if len(hits) >= count:
                    return hits[count - 1]
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._more_coming()):
                    raise AssertionError(
                        f"no event after {timeout_s} s; events: {self.events[-8:]}; "
                        f"exit {self.proc.poll()}; stderr: {self.stderr[-15:]}")
                self._cond.wait(min(left, 0.2))

    def _more_coming(self) -> bool:
        return not (self.proc.stdout.closed and self.proc.stderr.closed)

    def named(self, name: str) -> list[dict]:
        with self._cond:
            return [e for e in self.events if e["event"] == name]

    def children(self) -> list[int]:
        """The node's child processes now (its readers): pids from /proc."""
        out = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == self.proc.pid:
                out.append(int(stat.parent.name))
        return out

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 60.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()


def gone(pids: list[int], timeout_s: float = 15.0) -> bool:
    """Whether every process of ``pids`` has ended within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        alive = [p for p in pids if Path(f"/proc/{p}").exists()
                 and Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
        if not alive:
            return True
        time.sleep(0.1)
    return False


def associate(port: int, *, calling: str = "TESTSCU", called: str = "CARMCHECK",
              contexts: list[tuple[str, list[str] | None]] | None = None, max_pdu: int = 0,
              handlers: list | None = None):
    """An SCU association to the node (check ``.is_established``)."""
    from pynetdicom import AE
    from pynetdicom.sop_class import Verification

    ae = AE(ae_title=calling)
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = 30
    if max_pdu:
        ae.maximum_pdu_size = max_pdu
    ae.add_requested_context(Verification)
    for uid, syntaxes in contexts or []:
        if syntaxes:
            ae.add_requested_context(uid, syntaxes)
        else:
            ae.add_requested_context(uid)
    return ae.associate("127.0.0.1", port, ae_title=called, evt_handlers=handlers or [],
                        max_pdu=max_pdu or 16382)


def send(port: int, datasets: list, *, calling: str = "TESTSCU") -> list[int | None]:
    """C-STORE each dataset over one association; the statuses (None: no answer, as from a
    node that died: the rest are not sent)."""
    contexts = sorted({(str(ds.SOPClassUID), str(ds.file_meta.TransferSyntaxUID))
                       for ds in datasets})
    assoc = associate(port, calling=calling, contexts=[(u, [t]) for u, t in contexts])
    assert assoc.is_established, "association refused"
    out = []
    try:
        for ds in datasets:
            st = assoc.send_c_store(ds) if assoc.is_established else None
            out.append(int(st.Status) if st and "Status" in st else None)
    finally:
        if assoc.is_established:
            assoc.release()
    return out


def as_syntax(ds, syntax: str, *, sop_class: str | None = None):
    """A copy of a fleet dataset re-encoded in ``syntax`` (its pixels unchanged)."""
    import copy

    from pydicom.encaps import encapsulate
    from pydicom.uid import (ExplicitVRLittleEndian, ImplicitVRLittleEndian, JPEGLosslessSV1,
                             RLELossless)

    out = copy.deepcopy(ds)
    if sop_class:
        out.SOPClassUID = sop_class
        out.file_meta.MediaStorageSOPClassUID = sop_class
    if syntax == RLELossless:
        return out
    arr = out.pixel_array
    if syntax == JPEGLosslessSV1:
        sys.path.insert(0, str(HERE.parent))
        from jpeg_lossless import encode_lossless_sv1

        out.PixelData = encapsulate([encode_lossless_sv1(arr, precision=int(out.BitsStored))])
        out["PixelData"].VR = "OB"
    elif syntax in (ExplicitVRLittleEndian, ImplicitVRLittleEndian):
        out.PixelData = arr.astype("<u2").tobytes()
        out["PixelData"].VR = "OW"
        out["PixelData"].is_undefined_length = False
    else:
        raise ValueError(syntax)
    out.file_meta.TransferSyntaxUID = syntax
    out.set_original_encoding(syntax == ImplicitVRLittleEndian, True, out.original_character_set)
    return out


def registry_checks(db: Path) -> list:
    """Every check in the registry (public API), oldest first, with its acquisitions' sha256."""
    from carmcheck.store.registry import Registry

    with Registry.open(db, readonly=True) as reg:
        out = []
        for d in reg.devices():
            for c in reg.checks(d.serial):
                shas = sorted(reg.acquisition(a).sha256 for a in c.acquisition_ids)
                out.append((d.serial, c.id, c.verdict, tuple(shas)))
        return out


# ---------------------------------------------------------------------------------------------
# the node with test markers (script mode)


def _serve(args: list[str]) -> None:
    import contextlib

    import carmcheck.node.spool as spool
    from carmcheck.store.registry import Registry

    store_pause = float(os.environ.get("CARMCHECK_TEST_STORE_PAUSE_S", "0") or 0)
    pause_from = int(os.environ.get("CARMCHECK_TEST_STORE_PAUSE_FROM", "0") or 0)
    stores = [0]
    commit_pause = float(os.environ.get("CARMCHECK_TEST_COMMIT_PAUSE_S", "0") or 0)
    fail_stores = [int(os.environ.get("CARMCHECK_TEST_STORE_FAIL", "0") or 0)]
    if store_pause or fail_stores[0]:
        real_replace = os.replace

        def replace(src, dst):
            if "/images/" in str(dst) and str(src).endswith(".part"):
                if fail_stores[0]:
                    fail_stores[0] -= 1
                    raise OSError(28, "No space left on device")
                stores[0] += 1
                if stores[0] > pause_from:
                    sys.stderr.write(f"{STORING} {Path(dst).name}\n")
                    sys.stderr.flush()
                    time.sleep(store_pause)
            return real_replace(src, dst)

        spool.os.replace = replace  # the spool module's os: the rename of a store
        # (CARMCHECK_TEST_STORE_FAIL=N: the first N stores fail as on a full disk)
    if commit_pause:
        original = Registry.transaction

        @contextlib.contextmanager
        def transaction(self):
            outer = self._depth == 0
            with original(self) as reg:
                yield reg
            if outer:
                sys.stderr.write(f"{COMMITTED}\n")
                sys.stderr.flush()
                time.sleep(commit_pause)

        Registry.transaction = transaction
    from carmcheck.cli import main

    sys.argv = ["carmcheck", *args]
    main()


def _drop(port: int, path: str, after_pdus: int) -> None:
    """Send one instance and vanish after ``after_pdus`` P-DATA PDUs of it: the process exits
    with the association open, mid-transfer, as a sender that crashes or loses its network."""
    from pydicom import dcmread
    from pynetdicom import evt
    from pynetdicom.pdu import P_DATA_TF

    ds = dcmread(path)
    sent = [0]

    def on_pdu(event):
        if isinstance(event.pdu, P_DATA_TF):
            sent[0] += 1
            if sent[0] >= after_pdus:
                sys.stdout.write(f"dropped after {sent[0]} PDUs\n")
                sys.stdout.flush()
                os._exit(0)

    assoc = associate(port, contexts=[(str(ds.SOPClassUID), [str(ds.file_meta.TransferSyntaxUID)])],
                      handlers=[(evt.EVT_PDU_SENT, on_pdu)])
    assert assoc.is_established
    assoc.send_c_store(ds)
    sys.stdout.write("sent whole\n")


if __name__ == "__main__":
    if sys.argv[1] == "serve":
        _serve(sys.argv[1:])
    elif sys.argv[1] == "drop":
        _drop(int(sys.argv[2]), sys.argv[3], int(sys.argv[4]))
    else:
        raise SystemExit(f"unknown mode {sys.argv[1]!r}")
