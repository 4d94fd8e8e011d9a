"""carmcheck serve over a real network: the node in a subprocess on a loopback port, pynetdicom's
SCU sending images of the sample fleet (E0284 and E1272, whose baselines come from ground truth:
tests/fleet_fixture.py)."""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pydicom
import pytest
from pydicom.uid import (ExplicitVRLittleEndian, HTJ2KLossless, ImplicitVRLittleEndian,
                         JPEGBaseline8Bit, JPEGLosslessSV1, RLELossless)

import fleet_fixture as ff
import node_helpers as nh
from registry_helpers import command_consistency_problems

XA = "1.2.840.10008.5.1.4.1.1.12.1"
DX = "1.2.840.10008.5.1.4.1.1.1.1"
CR = "1.2.840.10008.5.1.4.1.1.1"
PATIENT = {"PatientName": "DOE^JANE", "PatientID": "PID-77123", "PatientBirthDate": "19700101"}


@pytest.fixture(scope="module")
def studied(tmp_path_factory):
    return ff.cached_studied_registry(tmp_path_factory)


@pytest.fixture
def db(studied, tmp_path):
    return ff.copy_registry(studied, tmp_path / "reg")


def _pair(serial: str, k: int, syntax: str = RLELossless, sop_class: str | None = None):
    out = []
    for p in nh.fleet_pair(serial, k):
        ds = pydicom.dcmread(p)
        for key, value in PATIENT.items():
            setattr(ds, key, value)
        out.append(nh.as_syntax(ds, syntax, sop_class=sop_class))
    return out


def _results(spool: Path) -> dict[str, dict]:
    return {p.relative_to(spool).as_posix(): json.loads(p.read_text())
            for p in sorted((spool / "results").rglob("*.json"))}


def _no_patient_data(spool: Path, node: nh.NodeProcess) -> None:
    texts = [json.dumps(node.events), "\n".join(node.stderr)]
    for p in spool.rglob("*"):
        texts.append(str(p))
        if p.is_file() and p.suffix in (".json", ".html", ".txt"):
            texts.append(p.read_text(errors="replace"))
    for value in PATIENT.values():
        assert not any(value in t for t in texts), value


def test_echo_and_refused_ae_titles(db, tmp_path):
    node = nh.NodeProcess(tmp_path / "spool", db, "--allow-ae", "OEC9900,PACS", "--no-html")
    try:
        ok = nh.associate(node.port, calling="OEC9900")
        assert ok.is_established
        assert ok.send_c_echo().Status == 0
        ok.release()
        stranger = nh.associate(node.port, calling="INTRUDER")
        assert stranger.is_rejected
        wrong_node = nh.associate(node.port, calling="PACS", called="OTHERNODE")
        assert wrong_node.is_rejected
        ev = node.wait_for(lambda e: e["event"] == "association-refused"
                           and e["calling_ae"] == "INTRUDER")
        assert ev["reason"] == "calling AE title 'INTRUDER' is not in --allow-ae"
        ev = node.wait_for(lambda e: e["event"] == "association-refused"
                           and e["calling_ae"] == "PACS")
        assert ev["reason"] == "called AE title 'OTHERNODE' is not this node's 'CARMCHECK'"
        second = subprocess.run(nh.carmcheck() + ["serve", "--port", "0",
                                 "--spool", str(tmp_path / "spool"), "--db", str(db)],
                                capture_output=True, text=True, timeout=60)
        assert second.returncode == 3
        assert second.stderr == (f"carmcheck: error: the spool {tmp_path / 'spool'} is in use "
                                 "by another carmcheck serve; give each node its own --spool\n")
    finally:
        assert node.stop() == 0
    assert [e["event"] for e in node.events][-2:] == ["stopping", "stopped"]


def test_four_senders_at_once_every_pair_checked_once(db, tmp_path):
    """RLE RF, explicit-VR DX, implicit-VR XA and JPEG-lossless CR pairs from four senders at
    once: four PASS results, each with one hook run, four checks stored (the HTML reports, 3 s
    of CPU each, are left to the restart test)."""
    spool = tmp_path / "spool"
    hook_log = tmp_path / "hook.log"
    hook = tmp_path / "hook.py"
    hook.write_text("import os, sys\n"
                    f"open({str(hook_log)!r}, 'a').write(sys.argv[1] + ' ' + "
                    "os.environ['CARMCHECK_STATUS'] + '\\n')\n")
    sends = {
        "S1": _pair("E0284", 0, RLELossless),
        "S2": _pair("E0284", 1, ExplicitVRLittleEndian, DX),
        "S3": _pair("E1272", 0, ImplicitVRLittleEndian, XA),
        "S4": _pair("E1272", 1, JPEGLosslessSV1, CR),
    }
    node = nh.NodeProcess(spool, db, "--jobs", "2", "--no-html", "--on-result",
                          f"{sys.executable} {hook}")
    statuses: dict[str, list] = {}
    try:
        threads = [threading.Thread(target=lambda k=k, d=d: statuses.__setitem__(
            k, nh.send(node.port, d, calling=k))) for k, d in sends.items()]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert statuses == {k: [0, 0] for k in sends}
        checked = [node.wait_for(lambda e: e["event"] == "checked", 120, count=i)
                   for i in range(1, 5)]
        deadline = time.monotonic() + 120  # the hooks run after the result files
        while time.monotonic() < deadline and not (
                hook_log.exists() and len(hook_log.read_text().splitlines()) >= 4):
            time.sleep(0.2)
    finally:
        assert node.stop() == 0
    assert sorted(e["verdict"] for e in checked) == ["PASS"] * 4
    assert all(e["status"] == 0 and e["seconds"] > 0 for e in checked)
    results = _results(spool)
    assert sorted(results) == sorted(e["result"] for e in checked)
    assert len({e["serial"] + e["date"] for e in checked}) == 4
    for rel, doc in results.items():
        assert doc["kind"] == "check" and doc["verdict"] == "PASS" and doc["status"] == 0
        assert set(doc["files"]) == {"AP", "LAT"}
        assert not (spool / rel).with_suffix(".html").exists()
    lines = sorted(hook_log.read_text().splitlines())
    assert lines == sorted(f"{spool / rel} 0" for rel in results)
    # the images: one file each, named by serial, acquisition date and SOP instance UID
    images = sorted(p.relative_to(spool).as_posix() for p in (spool / "images").rglob("*.dcm"))
    expected = sorted(f"images/{ds.DeviceSerialNumber}/{ds.AcquisitionDateTime[:8]}/"
                      f"{ds.SOPInstanceUID}.dcm" for d in sends.values() for ds in d)
    assert images == expected
    # the registry: one check per pair, of exactly the pair's two images
    checks = nh.registry_checks(db)
    assert len(checks) == 4
    pairs = {tuple(sorted(c["sha256"].values())) for c in
             (json.loads(p.read_text()) for p in (spool / "cases").rglob("*.json"))}
    assert {c[3] for c in checks} == pairs
    assert {c[1] for c in checks} == {doc["check_id"] for doc in results.values()}
    assert command_consistency_problems(db) == []
    cases = [json.loads(p.read_text()) for p in (spool / "cases").rglob("*.json")]
    assert sorted(c["state"] for c in cases) == ["done"] * 4
    _no_patient_data(spool, node)


def test_a_sender_that_drops_mid_transfer_leaves_nothing_and_the_node_serves_on(db, tmp_path):
    """Dropped mid-transfer: nothing stored. Then a store that fails (a full disk) is answered
    0xA700 so that the sender retries; the retry is stored, a third copy kept once."""
    spool = tmp_path / "spool"
    ap, _ = nh.fleet_pair("E0284", 2)
    node = nh.NodeProcess(spool, db, "--no-html", helper=True,
                          env={"CARMCHECK_TEST_STORE_FAIL": "1"})
    try:
        drop = subprocess.run([sys.executable, str(nh.HERE), "drop", str(node.port), str(ap), "8"],
                              capture_output=True, text=True, timeout=60)
        assert drop.stdout.startswith("dropped after 8 PDUs"), drop.stdout + drop.stderr
        assoc = nh.associate(node.port)
        assert assoc.send_c_echo().Status == 0
        assoc.release()
        assert list((spool / "images").rglob("*")) == [] and list((spool / "tmp").iterdir()) == []
        assert nh.send(node.port, [pydicom.dcmread(ap)] * 3) == [0xA700, 0, 0]
        failed = node.wait_for(lambda e: e["event"] == "store-failed")
        assert failed["reason"] == ("cannot store an instance: No space left on device; answered "
                                    "0xA700 (out of resources) so that the sender retries")
        node.wait_for(lambda e: e["event"] == "duplicate")
    finally:
        assert node.stop() == 0
    assert list((spool / "tmp").iterdir()) == []
    assert [e["event"] for e in node.events].count("received") == 1
    assert len(list((spool / "images").rglob("*.dcm"))) == 1


def _truncated(ds):
    out = nh.as_syntax(ds, ExplicitVRLittleEndian)
    out.PixelData = out.PixelData[: len(out.PixelData) // 3]
    return out


def _htj2k(ds):
    from pydicom.encaps import encapsulate

    out = nh.as_syntax(ds, ExplicitVRLittleEndian)
    out.PixelData = encapsulate([b"\xff\x4f\xff\x51" + bytes(64) + b"\xff\xd9"])
    out["PixelData"].VR = "OB"
    out["PixelData"].is_undefined_length = True
    out.file_meta.TransferSyntaxUID = HTJ2KLossless
    return out


def _jpeg_baseline(ds):
    from PIL import Image
    from pydicom.encaps import encapsulate

    out = nh.as_syntax(ds, ExplicitVRLittleEndian)
    arr8 = (out.pixel_array >> (int(out.BitsStored) - 8)).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(arr8).save(buf, format="JPEG", quality=95)
    out.BitsAllocated, out.BitsStored, out.HighBit = 8, 8, 7
    out.PixelData = encapsulate([buf.getvalue()])
    out["PixelData"].VR = "OB"
    out["PixelData"].is_undefined_length = True
    out.file_meta.TransferSyntaxUID = JPEGBaseline8Bit
    return out


def _unparseable(path: Path) -> Path:
    """A file whose dataset cannot be parsed at all: a sequence whose first item is no item."""
    import struct

    from pydicom.dataset import FileMetaDataset
    from pydicom.filebase import DicomBytesIO
    from pydicom.filewriter import write_file_meta_info
    from pydicom.uid import generate_uid

    rf, uid = "1.2.840.10008.5.1.4.1.1.12.2", generate_uid()
    fm = FileMetaDataset()
    fm.MediaStorageSOPClassUID, fm.MediaStorageSOPInstanceUID = rf, uid
    fm.TransferSyntaxUID = ExplicitVRLittleEndian
    meta = DicomBytesIO()
    meta.is_little_endian, meta.is_implicit_VR = True, False
    write_file_meta_info(meta, fm, enforce_standard=True)

    def ui(elem: int, value: str) -> bytes:
        v = value.encode() + b"\0" * (len(value) % 2)
        return struct.pack("<HH", 0x0008, elem) + b"UI" + struct.pack("<H", len(v)) + v

    body = (ui(0x0016, rf) + ui(0x0018, uid) + struct.pack("<HH", 0x0008, 0x1115) + b"SQ\0\0"
            + b"\xff" * 4 + struct.pack("<HHI", 0x1234, 0x5678, 4) + b"abcd")
    path.write_bytes(bytes(128) + b"DICM" + meta.getvalue() + body)
    return path


def test_bad_instances_are_kept_in_rejected_with_their_reason(db, tmp_path, monkeypatch):
    """An unparseable dataset is answered 0xC210 and kept; a truncated one and one in a syntax
    without a decoder are accepted, then rejected with their reason and a result file; a
    JPEG-baseline pair is decoded and checked; the node goes on."""
    spool = tmp_path / "spool"
    ap, lat = (pydicom.dcmread(p) for p in nh.fleet_pair("E0284", 3))
    bad = [_truncated(pydicom.dcmread(nh.fleet_pair("E1272", 2)[0])),
           _htj2k(pydicom.dcmread(nh.fleet_pair("E1272", 2)[1]))]
    garbage = _unparseable(tmp_path / "garbage.dcm")
    node = nh.NodeProcess(spool, db, "--no-html")
    try:
        from pynetdicom import _config

        monkeypatch.setattr(_config, "STORE_SEND_CHUNKED_DATASET", True)  # the bytes as they are
        assoc = nh.associate(node.port, contexts=[("1.2.840.10008.5.1.4.1.1.12.2",
                                                   [ExplicitVRLittleEndian])])
        assert assoc.send_c_store(garbage).Status == 0xC210
        assoc.release()
        monkeypatch.undo()
        unparsed = node.wait_for(lambda e: e["event"] == "rejected", 60)
        assert nh.send(node.port, bad) == [0, 0]
        rejected = [node.wait_for(lambda e: e["event"] == "rejected", 60, count=i)
                    for i in (2, 3)]
        assert nh.send(node.port, [_jpeg_baseline(ap), _jpeg_baseline(lat)]) == [0, 0]
        done = node.wait_for(lambda e: e["event"] in ("checked", "refused"), 60)
    finally:
        assert node.stop() == 0
    reasons = {Path(e["file"]).name: e["reason"] for e in rejected}
    truncated = reasons[f"{bad[0].SOPInstanceUID}.dcm"]
    assert "is corrupt or truncated (pixel data has" in truncated
    assert (f"is compressed as {HTJ2KLossless.name} and no decoder for it is installed; "
            "install one: pip install pylibjpeg pylibjpeg-openjpeg") in reasons[
        f"{bad[1].SOPInstanceUID}.dcm"]
    for e in rejected:
        assert e["file"].startswith("rejected/E1272/") and (spool / e["file"]).is_file()
        reason_file = spool / (e["file"] + ".reason.txt")
        assert reason_file.read_text() == e["reason"] + "\n"
        doc = json.loads((spool / e["result"]).read_text())
        assert doc == {"kind": "rejected", "status": 3, "serial": "E1272", "date": "2025-04-02",
                       "reason": e["reason"], "files": {"image": e["file"]}}
    assert list((spool / "images" / "E1272").rglob("*.dcm")) == []
    assert unparsed["reason"] == "the dataset cannot be parsed (OSError)"
    assert unparsed["file"].startswith("rejected/no-serial/nodate/")
    from pynetdicom.dsutils import split_dataset

    body = garbage.read_bytes()[split_dataset(garbage)[1]:]  # kept as sent, under its file meta
    assert (spool / unparsed["file"]).read_bytes().endswith(body)
    assert (spool / (unparsed["file"] + ".reason.txt")).read_text() == unparsed["reason"] + "\n"
    assert json.loads((spool / unparsed["result"]).read_text())["kind"] == "rejected"
    assert done["event"] == "checked" and done["verdict"] in ("PASS", "FAIL")


def test_timeouts_unknown_serials_and_hooks_are_reported_and_stop_finishes_in_flight(db, tmp_path):
    spool = tmp_path / "spool"
    lone_ap = pydicom.dcmread(nh.fleet_pair("E0284", 2)[0])
    noview = pydicom.dcmread(nh.fleet_pair("E1272", 3)[0])
    del noview.PositionerPrimaryAngle
    unknown = _pair("E1938", 0)
    last = _pair("E1272", 2)
    node = nh.NodeProcess(spool, db, "--no-html", "--pair-timeout-s", "1.5",
                          "--on-result", "sh -c 'exit 7'")
    try:
        assert nh.send(node.port, [lone_ap, noview, *unknown]) == [0] * 4
        unpaired = [node.wait_for(lambda e: e["event"] == "unpaired", 30, count=i)
                    for i in (1, 2)]
        refused = node.wait_for(lambda e: e["event"] == "refused", 30)
        node.wait_for(lambda e: e["event"] == "hook-failed", 30, count=3)
        assert nh.send(node.port, last) == [0, 0]
        node.wait_for(lambda e: e["event"] == "paired" and e["serial"] == "E1272")
        code = node.stop(signal.SIGTERM)  # right after pairing: the check is in flight
    finally:
        node.stop()
    assert code == 0
    lone = next(e for e in unpaired if e["file"].startswith("images/E0284/"))
    assert lone["view"] == "AP"
    assert lone["reason"] == "no LAT image of serial E0284 on 2025-03-28 arrived within 1.5 s"
    noview_ev = next(e for e in unpaired if e["file"].startswith("images/E1272/"))
    assert noview_ev["reason"] == "view unknown (no PositionerPrimaryAngle); check AP LAT by hand"
    assert refused["serial"] == "E1938" and refused["status"] == 3
    assert refused["reason"].startswith("serial E1938 is not in the registry; serials in the "
                                        "registry")
    doc = json.loads((spool / refused["result"]).read_text())
    assert doc["kind"] == "refused" and doc["status"] == 3 and doc["reason"] == refused["reason"]
    for e in unpaired:
        doc = json.loads((spool / e["result"]).read_text())
        assert doc["kind"] == "unpaired" and doc["status"] == 3 and doc["reason"] == e["reason"]
    assert {e["reason"] for e in node.named("hook-failed")} == {"--on-result exited 7"}
    names = [e["event"] for e in node.events]
    assert names.index("checked") < names.index("stopped")
    assert [c[0] for c in nh.registry_checks(db)] == ["E1272"]
    cases = [json.loads(p.read_text()) for p in (spool / "cases").rglob("*.json")]
    assert all(c["state"] == "done" for c in cases) and len(cases) == 4


def test_sigkill_in_a_store_and_after_a_commit_then_restarts_lose_nothing(db, tmp_path):
    """Killed inside the LAT's store (not answered), restarted; the sender sends the LAT again;
    killed between the check's commit and its result file; restarted: one result, one check."""
    spool = tmp_path / "spool"
    ap, lat = _pair("E0284", 1)
    node = nh.NodeProcess(spool, db, "--no-html", helper=True,
                          env={"CARMCHECK_TEST_STORE_PAUSE_S": "60",
                               "CARMCHECK_TEST_STORE_PAUSE_FROM": "1"})
    answers: list = []
    sender = threading.Thread(target=lambda: answers.extend(nh.send(node.port, [ap, lat])))
    sender.start()
    node.wait_for(nh.STORING, 30)
    readers = node.children()
    assert readers  # the reader started with the node, and may still be importing
    assert node.stop(signal.SIGKILL) == -signal.SIGKILL
    assert nh.gone(readers)  # a reader whose node is killed ends itself
    sender.join(60)
    assert answers == [0, None]  # the LAT was never answered: its sender sends it again
    assert [p.name for p in (spool / "images").rglob("*.dcm")] == [f"{ap.SOPInstanceUID}.dcm"]
    assert len(list((spool / "tmp").iterdir())) == 1  # the LAT's partial write

    node = nh.NodeProcess(spool, db, "--no-html", helper=True,
                          env={"CARMCHECK_TEST_COMMIT_PAUSE_S": "60"})
    assert node.named("recovered")[0]["counts"] == {
        "cases resumed": 0, "images read again": 1, "partial writes removed": 1}
    assert nh.send(node.port, [lat]) == [0]
    node.wait_for(nh.COMMITTED, 60)
    readers = node.children()
    assert node.stop(signal.SIGKILL) == -signal.SIGKILL
    assert nh.gone(readers)
    checks = nh.registry_checks(db)
    assert len(checks) == 1 and list((spool / "results").rglob("*.json")) == []

    hook_log = tmp_path / "hook.log"
    node = nh.NodeProcess(spool, db, "--on-result", f"sh -c 'echo \"$0\" >> {hook_log}'")
    try:
        assert node.named("recovered")[0]["counts"]["cases resumed"] == 1
        ev = node.wait_for(lambda e: e["event"] == "checked", 60)
        deadline = time.monotonic() + 120  # the hook runs after the HTML report
        while time.monotonic() < deadline and not hook_log.exists():
            time.sleep(0.2)
    finally:
        assert node.stop() == 0
    assert ev["check_id"] == checks[0][1] and ev["verdict"] == "PASS"
    assert hook_log.read_text() == f"{spool / ev['result']}\n"
    html = (spool / ev["result"]).with_suffix(".html").read_text()
    assert html.startswith("<!DOCTYPE html>") and "E0284" in html
    _no_patient_data(spool, node)
    assert nh.registry_checks(db) == checks
    assert list(_results(spool)) == [ev["result"]]
    assert command_consistency_problems(db) == []
    assert len(list((spool / "images").rglob("*.dcm"))) == 2
    assert list((spool / "tmp").iterdir()) == []

