"""The node's pieces without a network: spool names and durable writes, the syntaxes it accepts,
case ids, event lines, the serve command's option checks, and the tests' JPEG-lossless encoder."""

from __future__ import annotations

import io
import json
import os
import socket

import numpy as np
import pydicom
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydicom.encaps import encapsulate
from pydicom.uid import JPEGLosslessSV1

import node_helpers as nh
from carmcheck.cli import app
from carmcheck.node.cases import case_id
from carmcheck.node.events import NodeEvent
from carmcheck.node.scp import transfer_syntaxes
from carmcheck.node.spool import Spool, date_dir, safe_name, safe_uid
from jpeg_lossless import encode_lossless_sv1


@pytest.mark.parametrize("text, name", [
    ("E0284", "E0284"), ("  OEC 9900/1 ", "OEC_9900_1"), ("../../etc", "_.._etc"),
    ("..", "no-serial"), ("", "no-serial"), (None, "no-serial"), ("a\x1b[2Jb", "a__2Jb"),
    ("x" * 80, "x" * 64),
])
def test_header_values_become_one_safe_path_component(text, name):
    assert safe_name(text) == name
    assert "/" not in safe_name(text) and not safe_name(text).startswith(".")


def test_uids_and_dates_name_files_or_are_hashed():
    assert safe_uid("1.2.826.0.1.3680043.8.498.1") == "1.2.826.0.1.3680043.8.498.1"
    for bad in ("../1.2", "1.2.x", "", "1." * 40):
        assert safe_uid(bad).startswith("uid-") and len(safe_uid(bad)) == 36
    assert safe_uid("../1.2") != safe_uid("1.2.x")
    assert date_dir("20250313073122") == "20250313" and date_dir("20250313") == "20250313"
    assert date_dir(None) == date_dir("2025") == date_dir("x") == "nodate"


def test_a_store_is_whole_or_absent_and_kept_once(tmp_path, monkeypatch):
    spool = Spool(tmp_path / "spool")
    assert spool.prepare() == 0
    path, new = spool.store_instance(b"abc", serial="E0284", date="20250313", uid="1.2.3")
    assert new and path == spool.images / "E0284" / "20250313" / "1.2.3.dcm"
    assert path.read_bytes() == b"abc"
    assert spool.store_instance(b"abc", serial="E0284", date="20250313", uid="1.2.3") == (path, False)
    other, new = spool.store_instance(b"abd", serial="E0284", date="20250313", uid="1.2.3")
    assert new and other.name.startswith("1.2.3.") and other.read_bytes() == b"abd"

    def full_disk(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", full_disk)
    with pytest.raises(OSError):
        spool.store_instance(b"xyz", serial="E0284", date="20250313", uid="1.2.4")
    assert not (spool.images / "E0284" / "20250313" / "1.2.4.dcm").exists()
    assert list(spool.tmp.iterdir()) == []
    monkeypatch.undo()
    (spool.tmp / "left.part").write_bytes(b"half")
    assert Spool(spool.root).prepare() == 1 and list(spool.tmp.iterdir()) == []


def test_a_rejected_instance_keeps_its_reason_beside_it(tmp_path):
    spool = Spool(tmp_path)
    spool.prepare()
    path, _ = spool.store_instance(b"junk", serial="E1272", date="20250402", uid="9.9")
    dest = spool.reject(path, "not an image")
    assert not path.exists() and dest == spool.rejected / "E1272" / "20250402" / "9.9.dcm"
    assert dest.read_bytes() == b"junk"
    assert (dest.parent / "9.9.dcm.reason.txt").read_text() == "not an image\n"


def test_decodable_lossless_syntaxes_are_preferred():
    from pynetdicom import ALL_TRANSFER_SYNTAXES
    from pydicom.pixels import get_decoder
    from pydicom.uid import UID

    order = transfer_syntaxes()
    assert sorted(order) == sorted(ALL_TRANSFER_SYNTAXES)
    assert order[:5] == ["1.2.840.10008.1.2.1", "1.2.840.10008.1.2", "1.2.840.10008.1.2.1.99",
                         "1.2.840.10008.1.2.5", "1.2.840.10008.1.2.4.70"]

    def decodable(t):
        try:
            return not UID(t).is_compressed or get_decoder(UID(t)).is_available
        except NotImplementedError:
            return False

    flags = [decodable(t) for t in order]
    assert flags == sorted(flags, reverse=True)  # every decodable syntax before the others
    assert order.index("1.2.840.10008.1.2.4.70") < order.index("1.2.840.10008.1.2.4.50")


def test_case_ids_follow_the_content():
    import datetime as dt

    when = dt.datetime(2025, 3, 13, 7, 31, 22)
    a = case_id("pair", when, "aa", "bb")
    assert a == case_id("pair", when, "aa", "bb") and a.startswith("20250313_073122_")
    assert a != case_id("pair", when, "aa", "bc")
    assert case_id("unpaired", None, "aa").startswith("nodate_")
    assert case_id("unpaired", None, "aa").endswith("_unpaired")


def test_events_are_one_line_and_their_json_leaves_out_empty_fields():
    import datetime as dt

    ev = NodeEvent(event="rejected", time=dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc),
                   file="rejected/x.dcm", reason="bad\nimage", result="results/x.json")
    assert json.loads(ev.model_dump_json(exclude_none=True)) == {
        "event": "rejected", "time": "2026-01-01T00:00:00Z", "file": "rejected/x.dcm",
        "result": "results/x.json", "reason": "bad\nimage"}
    assert ev.line().startswith("REJECTED rejected/x.dcm: bad")


@settings(max_examples=15, deadline=None)
@given(st.integers(2, 16), st.integers(1, 40), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_the_test_encoder_writes_jpeg_lossless_that_pydicom_decodes_exactly(bits, rows, cols, seed):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 2**bits, size=(rows, cols)).astype(np.uint16 if bits > 8 else np.uint8)
    ds = pydicom.dcmread(nh.fleet_pair("E0284", 0)[0])
    ds.Rows, ds.Columns = rows, cols
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = (16 if bits > 8 else 8), bits, bits - 1
    for tag in ("ShutterShape", "CenterOfCircularShutter", "RadiusOfCircularShutter"):
        delattr(ds, tag)
    ds.PixelData = encapsulate([encode_lossless_sv1(img, precision=bits)])
    ds.file_meta.TransferSyntaxUID = JPEGLosslessSV1
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=True)
    assert np.array_equal(pydicom.dcmread(io.BytesIO(buf.getvalue())).pixel_array, img)


@pytest.mark.parametrize("args, message", [
    (["--port", "70000"], "Invalid value for '--port': 70000 is out of range; valid: an integer "
                          ">= 0 and <= 65535"),
    (["--ae-title", "A_VERY_LONG_AE_TITLE"], "Invalid value for '--ae-title': "
     "'A_VERY_LONG_AE_TITLE' is not an AE title; valid: 1 to 16 printable ASCII characters, no "
     "backslash"),
    (["--allow-ae", " , "], "Invalid value for '--allow-ae': give one or more AE titles, e.g. "
                            "--allow-ae OEC9900,PACS"),
    (["--on-result", "no-such-program-here --x"], "Invalid value for '--on-result': "
     "'no-such-program-here' is not a program on PATH; give a command, e.g. --on-result "
     "/usr/local/bin/qa-notify"),
    (["--pair-timeout-s", "0"], "Invalid value for '--pair-timeout-s': 0 is out of range; valid: "
                                "a number > 0 s and <= 2592000 s"),
])
def test_serve_refuses_bad_options_with_one_line(runner, tmp_path, args, message):
    argv = ["serve", "--spool", str(tmp_path / "s"), "--port", "0", *args]
    res = runner.invoke(app, argv)
    assert res.exit_code == 2
    assert res.stderr == (f"carmcheck serve: usage error: {message} (see 'carmcheck serve "
                          "--help')\n")
    assert not (tmp_path / "s").exists()


def test_serve_on_a_port_in_use_or_an_unusable_spool_is_exit_3(runner, tmp_path):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        res = runner.invoke(app, ["serve", "--host", "127.0.0.1", "--port", str(port),
                                  "--spool", str(tmp_path / "s"), "--db", str(tmp_path / "r.db")])
    assert res.exit_code == 3
    assert res.stderr == (f"carmcheck: error: cannot listen on 127.0.0.1 port {port}: Address "
                          "already in use; choose another --port, or stop the program that "
                          "holds it\n")
    (tmp_path / "file").write_text("x")
    res = runner.invoke(app, ["serve", "--port", "0", "--spool", str(tmp_path / "file" / "s"),
                              "--db", str(tmp_path / "r.db")])
    assert res.exit_code == 3
    assert res.stderr.startswith(f"carmcheck: error: cannot use the spool {tmp_path / 'file' / 's'}: ")
