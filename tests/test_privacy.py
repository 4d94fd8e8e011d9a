"""Issue 8 item 5: no patient identifier from a DICOM header reaches any output.

A real DICOM pair (the sample fleet's E0284 pair 1) is re-tagged with distinctive values in every
Patient and Study identification attribute carmcheck's exporter can fill (PatientName, PatientID,
PatientBirthDate, OtherPatientIDs, OtherPatientNames, PatientAddress, PatientComments,
IssuerOfPatientID, AccessionNumber, StudyID, ReferringPhysicianName, PerformingPhysicianName,
OperatorsName, InstitutionName, InstitutionAddress, PatientAge) and put in a folder whose name is
not identifying. Then every command that reads images or the registry runs on it, with and
without ``--debug`` (debug logging captured), and every output is searched, case-insensitively:
stdout, stderr, log records, every file written (PNG text chunks decompressed; the HTML with its
embedded images decoded) and every row of every registry table, JSON columns included.

The HTML, JSON and text reports must also embed no path besides those the user named on the
report's command line: no temporary directory of the inputs, no home directory.
"""

from __future__ import annotations

import base64
import logging
import os
import re
import sys
import tempfile
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import bad_inputs as bi  # noqa: E402

pytestmark = pytest.mark.skipif(not bi.FLEET_AP.exists(), reason="sample_data/fleet not present")

NEEDLES = [n.lower() for n in bi.PATIENT_NEEDLES if len(n) >= 7]


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(level=logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.lines.append(f"{record.name} {record.levelname} {record.getMessage()}")
        except Exception as exc:  # noqa: BLE001 - a bad log call must not hide the others
            self.lines.append(f"unformattable record {record.msg!r}: {exc}")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """Run every command once plainly and once with --debug; return everything they left."""
    from typer.testing import CliRunner

    from carmcheck.cli import app

    root = Path(tempfile.mkdtemp(prefix="qa-run-", dir=str(tmp_path_factory.getbasetemp())))
    exports = root / "exports"
    ap, lat = bi.tagged_pair(exports, patient=bi.PATIENT)
    # the inputs really carry the identifiers (else the test proves nothing)
    raw = ap.read_bytes().lower()
    assert all(n.encode() in raw for n in NEEDLES)
    out = root / "out"
    out.mkdir()
    db = root / "registry.sqlite"

    mp = pytest.MonkeyPatch()
    bi.memoise_detection(mp)
    mp.delenv("CARMCHECK_DB", raising=False)
    cap = _Capture()
    rootlog = logging.getLogger()
    old_level = rootlog.level
    rootlog.addHandler(cap)
    rootlog.setLevel(logging.DEBUG)
    runner = CliRunner()
    results = []
    reports: dict[str, tuple[list[str], str]] = {}
    try:
        for debug in ([], ["--debug"]):
            tag = "d" if debug else "p"
            commands = [
                ["detect", "--json", str(ap), "--overlay", str(out / f"overlay_{tag}.png")],
                ["detect", str(lat)],
                ["calibrate", "--db", str(db), "--json", str(ap), str(lat)],
                ["calibrate", "--db", str(db), str(ap), str(lat), "--no-baseline"],
                ["perturb", "--db", str(db), "--serial", bi.SERIAL, "--focal", "200", "--trials",
                 "5", "--json", "--plot", str(out / f"perturb_{tag}.png")],
                ["perturb", "--db", str(db), "--serial", bi.SERIAL, "--focal", "200", "--trials",
                 "5"],
                ["check", "--db", str(db), "--json", str(ap), str(lat)],
                ["check", "--db", str(db), str(ap), str(lat)],
                ["check", "--db", str(db), str(exports)],
                ["check", "--db", str(db), "--json", str(exports)],
                ["report", bi.SERIAL, "--db", str(db)],
                ["report", bi.SERIAL, "--db", str(db), "--format", "json"],
                ["report", bi.SERIAL, "--db", str(db), "--format", "html", "--out",
                 str(out / f"report_{tag}.html")],
                ["report", "--all", "--db", str(db), "--format", "html", "--out",
                 str(out / f"fleet_{tag}.html")],
                ["report", "--all", "--db", str(db), "--format", "json"],
                ["history", bi.SERIAL, "--db", str(db), "--json"],
                ["history", bi.SERIAL, "--db", str(db)],
            ]
            for args in commands:
                res = runner.invoke(app, [*debug, *args])
                results.append((args, res.exit_code, res.stdout, res.stderr))
                if args[0] == "report":
                    reports[" ".join(args[1:])] = (args, res.stdout)
    finally:
        rootlog.removeHandler(cap)
        rootlog.setLevel(old_level)
        mp.undo()
    return {"root": root, "exports": exports, "out": out, "db": db, "results": results,
            "logs": cap.lines, "reports": reports}


def _hits(text: str) -> list[str]:
    low = text.lower()
    return [n for n in NEEDLES if n in low]


def _file_texts(path: Path) -> list[str]:
    """The file's bytes as text, plus decoded PNG text chunks and embedded base64 images."""
    data = path.read_bytes()
    texts = [data.decode("latin-1")]
    texts += bi.png_texts(data)
    if path.suffix == ".html":
        for b64 in re.findall(rb"data:image/[a-z+]+;base64,([A-Za-z0-9+/=]+)", data):
            img = base64.b64decode(b64)
            texts.append(img.decode("latin-1"))
            texts += bi.png_texts(img)
    return texts


def test_every_command_ran(run):
    for args, code, out, err in run["results"]:
        assert "Traceback" not in out + err, (args, err)
        # report / check exit 1 on FAIL verdicts; nothing here may be an error
        assert code in (0, 1), (args, code, err)
        assert "internal error" not in err, (args, err)


def test_no_identifier_on_stdout_stderr_or_in_logs(run):
    for args, _code, out, err in run["results"]:
        assert _hits(out) == [], (args, "stdout")
        assert _hits(err) == [], (args, "stderr")
    assert run["logs"], "debug logging produced no records to search"
    assert _hits("\n".join(run["logs"])) == []


def test_no_identifier_in_any_file_written(run):
    files = [p for p in run["root"].rglob("*") if p.is_file() and run["exports"] not in p.parents]
    names = {p.name for p in files}
    assert {"overlay_p.png", "perturb_p.png", "report_p.html", "fleet_d.html",
            "registry.sqlite"} <= names, names
    for p in files:
        for text in _file_texts(p):
            assert _hits(text) == [], p


def test_no_identifier_in_any_registry_row(run):
    dump = bi.dump_registry(run["db"])
    assert "acquisitions:" in dump and "calibrations:" in dump and "checks:" in dump
    assert _hits(dump) == []


def test_reports_embed_no_path_the_user_did_not_name(run):
    home = os.path.expanduser("~")
    for key, (args, stdout) in run["reports"].items():
        named = [a for a in args if a.startswith("/")]
        texts = [stdout]
        if "--out" in args:
            texts.append(Path(args[args.index("--out") + 1]).read_text(encoding="utf-8"))
        for text in texts:
            body = re.sub(r"data:image/[a-z+]+;base64,[A-Za-z0-9+/=]+", "", text)
            for name in named:
                body = body.replace(name, "")
            assert str(run["exports"]) not in body, key
            assert str(run["root"]) not in body, key
            assert tempfile.gettempdir() + "/" not in body, key
            if home not in ("/", ""):
                assert home + "/" not in body, key
