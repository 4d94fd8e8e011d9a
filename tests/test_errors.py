"""Issue 8 item 1: every row of the table in docs/errors.md, run through the real command line.

The table is parsed from the document itself, so the document and the test cannot drift: each
row's command runs in-process (typer's CliRunner) with its placeholders replaced by files built by
tests/bad_inputs.py, and the test asserts the exit code, stderr being exactly the row's one-line
message, stdout as the row says, no traceback, and the registry unchanged (row counts of every
table and the file bytes) where the row says so. Rows naming ``{db_readonly}``,
``{db_unreadable}`` or ``{db_locked_dir}`` run in a forked child as user nobody, since root
ignores file modes.

The real images (E0284's fleet pair 1) are detected once per session (tests/bad_inputs.py,
``memoise_detection``); loading, matching and everything after run for real in every row.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import sqlite3
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import bad_inputs as bi  # noqa: E402
import fleet_fixture as ff  # noqa: E402

DOC = bi.REPO / "docs" / "errors.md"
NOBODY = 65534
#: rows run as user nobody: root ignores file modes
_AS_NOBODY = ("db_readonly", "db_unreadable", "db_locked_dir")


def parse_table(text: str) -> list[dict]:
    """The rows between ``<!-- cases:start -->`` and ``<!-- cases:end -->``."""
    body = text.split("<!-- cases:start -->", 1)[1].split("<!-- cases:end -->", 1)[0]
    lines = [ln.strip() for ln in body.strip().splitlines() if ln.strip().startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = []
    for ln in lines[2:]:
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", ln.strip().strip("|"))]
        assert len(cells) == len(head), ln
        row = dict(zip(head, (c.replace("\\|", "|").strip("`") for c in cells)))
        rows.append({
            "case": row["case"], "command": row["command"], "exit": int(row["exit"]),
            "message": row["message (stderr)"], "stdout": row["stdout"],
            "registry": row["registry"],
        })
    return rows


ROWS = parse_table(DOC.read_text(encoding="utf-8"))


def test_the_table_is_complete():
    """Every case of issue 8 item 1 has a row (names as in the table)."""
    cases = " / ".join(r["case"] for r in ROWS)
    for needle in ("truncated DICOM", "corrupt DICOM", "non-DICOM file named .dcm",
                   "without pixel data", "without its decoder", "RGB PNG", "palette PNG",
                   "1 x 1", "blank", "saturated", "something else", "NaN", "duplicate ids",
                   "too few BBs", "swapped", "same view twice", "two serials",
                   "missing pixel spacing", "read-only registry", "unreadable registry",
                   "newer schema"):
        assert needle in cases, needle
    assert len({r["case"] for r in ROWS}) == len(ROWS), "case names must be unique"
    assert all(r["exit"] in (0, 2, 3) for r in ROWS)


# ---- inputs ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Every placeholder but the per-row registries; in a directory user nobody can reach."""
    root = Path(tempfile.mkdtemp(prefix="carmcheck-errors-", dir="/tmp"))
    root.chmod(0o755)
    files = {k: str(v) for k, v in bi.build_bad_files(root / "bad").items()}
    real = root / "real"
    ap, lat = bi.tagged_pair(real)
    files.update(
        ap=str(ap), lat=str(lat),
        ap_again=str(bi.retag(bi.FLEET_AP, real / "ap_again.dcm", set_tags={"InstanceNumber": 7})),
        lat_e1272=str(bi.retag(bi.FLEET_LAT, real / "lat_e1272.dcm",
                               set_tags={"DeviceSerialNumber": "E1272"})),
        ap_no_view=str(bi.retag(bi.FLEET_AP, real / "ap_no_view.dcm",
                                delete=("PositionerPrimaryAngle",))),
        ap_no_spacing=str(bi.retag(bi.FLEET_AP, real / "ap_no_spacing.dcm",
                                   delete=("ImagerPixelSpacing",))),
        lat_no_spacing=str(bi.retag(bi.FLEET_LAT, real / "lat_no_spacing.dcm",
                                    delete=("ImagerPixelSpacing",))),
        missing_db=str(root / "nowhere" / "registry.sqlite"),
        missing_png=str(root / "nowhere" / "overlay.png"),
        jpg_out=str(root / "overlay.jpg"),
    )
    for p in [root, *root.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    studied = ff.cached_studied_registry(tmp_path_factory, trials=5)
    yield {"root": root, "files": files, "studied": studied}
    for p in [root, *root.rglob("*")]:
        if p.is_dir():
            p.chmod(0o755)
    shutil.rmtree(root, ignore_errors=True)


def _registries(world, where: Path) -> dict[str, str]:
    """Fresh copies for one row: the row may write, the next row must not see it."""
    from carmcheck.store.registry import SCHEMA_VERSION

    where.mkdir(parents=True)
    where.chmod(0o755)
    out = {"schema": str(SCHEMA_VERSION)}
    db = ff.copy_registry(world["studied"], where / "a")
    out["db"] = str(db)
    newer = ff.copy_registry(world["studied"], where / "b")
    conn = sqlite3.connect(newer)
    conn.execute("INSERT INTO schema_migrations VALUES (99, '2031-01-01T00:00:00+00:00', 'x')")
    conn.commit()
    conn.close()
    out["db_newer"] = str(newer)
    garbage = where / "garbage.sqlite"
    garbage.write_bytes(os.urandom(4096))
    out["db_garbage"] = str(garbage)
    (where / "adir").mkdir()
    out["db_dir"] = str(where / "adir")
    blocker = where / "afile"
    blocker.write_text("")
    out["db_under_file"] = str(blocker / "registry.sqlite")
    out["db_under_file_parent"] = str(blocker)
    ro = ff.copy_registry(world["studied"], where / "ro")
    unread = ff.copy_registry(world["studied"], where / "unread")
    for p in [where, *where.rglob("*")]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    locked = where / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    out["db_locked_dir"] = str(locked / "registry.sqlite")
    out["db_locked_dir_parent"] = str(locked)
    ro.chmod(0o444)
    unread.chmod(0o200)
    out["db_readonly"] = str(ro)
    out["db_unreadable"] = str(unread)
    return out


def _matches(template: str, values: dict, err: str) -> bool:
    """``err`` is the one line of ``template`` with its placeholders filled ({n}, {detail}: any)."""
    wild = {"n": "\0N\0", "detail": "\0D\0"}
    text = template.format(**values, **wild)
    pattern = re.escape(text).replace(re.escape("\0N\0"), r"[0-9a-f]+").replace(
        re.escape("\0D\0"), r"(?: \([^;]*\))?")
    return re.fullmatch(pattern + "\n", err) is not None


def _invoke(args: list[str], *, as_nobody: bool) -> tuple[int, str, str]:
    from typer.testing import CliRunner

    from carmcheck.cli import app

    if not as_nobody or os.geteuid() != 0:
        res = CliRunner().invoke(app, args)
        return res.exit_code, res.stdout, res.stderr
    # load what the command may import while the files are still readable, then drop privileges
    import carmcheck.cli.qa_records  # noqa: F401
    import carmcheck.store.registry  # noqa: F401
    import carmcheck.qa.tolerance  # noqa: F401
    from carmcheck.match.phantom import default_phantom

    default_phantom()  # package data may sit in a venv user nobody cannot read

    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        try:
            os.close(r)
            os.setgid(NOBODY)
            os.setuid(NOBODY)
            res = CliRunner().invoke(app, args)
            os.write(w, json.dumps([res.exit_code, res.stdout, res.stderr]).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        data = fh.read()
    os.waitpid(pid, 0)
    code, out, err = json.loads(data)
    return code, out, err


@pytest.mark.parametrize("row", ROWS, ids=[r["case"] for r in ROWS])
def test_row(row, world, tmp_path, monkeypatch):
    bi.memoise_detection(monkeypatch)
    monkeypatch.delenv("CARMCHECK_DB", raising=False)
    regs = _registries(world, Path(world["root"]) / "regs" / re.sub(r"\W+", "_", row["case"]))
    values = {**world["files"], **regs}
    args = [a.format(**values) for a in shlex.split(row["command"])]
    message = row["message"].format(n="{n}", detail="{detail}", **values)
    db_key = next((k for k in ("db", "db_newer", "db_garbage", "db_readonly", "db_unreadable")
                   if "{" + k + "}" in row["command"]), None)
    db = Path(values[db_key]) if db_key else None
    before = bi.registry_state(db) if db is not None and row["registry"] == "unchanged" else None

    as_nobody = any("{%s}" % k in row["command"] for k in _AS_NOBODY)
    code, out, err = _invoke(args, as_nobody=as_nobody)

    assert "Traceback" not in out + err, err
    assert code == row["exit"], f"exit {code}\nstdout: {out[:500]}\nstderr: {err}"
    if row["exit"] == 0:
        assert message in err.splitlines(), err
    else:
        assert any(_matches(alt, values, err) for alt in row["message"].split("` or `")), err
    if row["stdout"] == "empty":
        assert out == ""
    elif row["stdout"] == "json":
        json.loads(out)
    elif row["stdout"] == "listing":
        assert out.strip() and ("UNPAIRED" in out or "SKIPPED" in out)
    if before is not None:
        assert bi.registry_state(db) == before
    if row["registry"] == "written":
        from carmcheck.store.registry import Registry

        with Registry.open(db, readonly=True) as reg:
            assert reg.counts()["calibrations"] > 0


def test_debug_adds_the_traceback_and_keeps_the_line(world, monkeypatch):
    """--debug (anywhere) prints the traceback first; the last line is still the row's message."""
    from typer.testing import CliRunner

    from carmcheck.cli import app

    monkeypatch.delenv("CARMCHECK_DB", raising=False)
    f = world["files"]
    res = CliRunner().invoke(app, ["detect", "--json", f["truncated_dcm"], "--debug"])
    assert res.exit_code == 3
    assert res.stdout == ""
    assert res.stderr.startswith("Traceback (most recent call last):")
    assert res.stderr.splitlines()[-1] == (
        f"carmcheck: error: DICOM file {f['truncated_dcm']} is corrupt or truncated (pixel data "
        "has 27768 of the 32768 bytes the header announces); export or copy the file again")


def test_a_colour_png_of_a_radiograph_is_converted_and_used(world, tmp_path):
    """The decision of docs/errors.md: colour is converted to grey, and a real phantom image in
    an RGB PNG (here tinted, 16 bits per channel) is detected and matched like its DICOM."""
    import cv2
    import numpy as np
    from typer.testing import CliRunner

    from carmcheck.cli import app
    from carmcheck.image.load import load_image

    grey = load_image(bi.FLEET_AP).pixels.astype(np.uint16)
    bgr = np.dstack([grey, grey, (grey * 0.9).astype(np.uint16)])  # a warm tint
    p = tmp_path / "screenshot.png"
    assert cv2.imwrite(str(p), bgr)
    loaded = load_image(p)
    assert loaded.meta.photometric == "colour (converted to grey)"
    res = CliRunner().invoke(app, ["detect", "--json", str(p)])
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["match"]["matched"] >= 30
    assert len({b["id"] for b in doc["bbs"] if b["id"]}) == doc["match"]["matched"]
