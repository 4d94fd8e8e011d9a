"""carmcheck check DIR on rendered images of the sample fleet (real load, detect and match):
a tree of serials, files that are no images, and --jobs."""

from __future__ import annotations

import json
import re
import shutil

import pydicom
import pytest
from pydicom.fileset import FileSet
from typer.testing import CliRunner

import fleet_fixture as ff
import node_helpers as nh
from carmcheck.cli import app
from carmcheck.store.registry import Registry

runner = CliRunner()


@pytest.fixture(scope="module")
def studied(tmp_path_factory):
    return ff.cached_studied_registry(tmp_path_factory)


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """Two pairs of E0284 with their truth sidecars and a note in one folder, two pairs of
    E1272 on a DICOM medium (a DICOMDIR and extension-less image files in its folders), and the
    fleet manifest."""
    root = tmp_path_factory.mktemp("export")
    (root / "E0284").mkdir()
    medium = FileSet()
    for k in (0, 1):
        for p in nh.fleet_pair("E0284", k):
            shutil.copy2(p, root / "E0284" / p.name)
            shutil.copy2(p.with_name(p.name + ".truth.json"), root / "E0284")
        for p in nh.fleet_pair("E1272", k):
            ds = pydicom.dcmread(p)
            ds.PatientID, ds.StudyID = "QA", "1"  # what a medium's records need
            medium.add(ds)
    medium.write(root / "E1272")
    shutil.copy2(nh.FLEET / "fleet.json", root)
    (root / "E0284" / "README").write_text("exported by PACS\n")
    return root


def _run(db, tree, *extra):
    return runner.invoke(app, ["check", "--db", str(db), *extra, str(tree)])


def _rows(db):
    """Every check in the order it was stored: serial, verdict, result, the images' sha256."""
    with Registry.open(db, readonly=True) as reg:
        checks = sorted((c for s in ("E0284", "E1272") for c in reg.checks(s)), key=lambda c: c.id)
        return [(c.serial, c.verdict, c.result,
                 sorted(reg.acquisition(a).sha256 for a in c.acquisition_ids)) for c in checks]


def test_a_tree_of_serials_checks_every_pair_and_skips_what_is_no_image(studied, tree, tmp_path):
    db1 = ff.copy_registry(studied, tmp_path / "one")
    db2 = ff.copy_registry(studied, tmp_path / "two")
    res = _run(db1, tree)
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert [ln.split()[0] for ln in lines[:4]] == ["PASS"] * 4
    assert [ln.split()[1] for ln in lines[:4]] == ["E0284", "E0284", "E1272", "E1272"]
    skipped = sorted(ln.split(":")[0].split(" ", 1)[1] for ln in lines if ln.startswith("SKIPPED"))
    assert skipped == sorted([str(tree / "E1272" / "DICOMDIR"), str(tree / "E0284" / "README"),
                              str(tree / "fleet.json")] + [
        str(p) for p in tree.rglob("*.truth.json")])
    assert (f"SKIPPED {tree / 'E1272' / 'DICOMDIR'}: {tree / 'E1272' / 'DICOMDIR'} is a DICOMDIR "
            "(the index of a DICOM medium), not an image; pass the image files it lists") in lines
    assert lines[-1] == "4 PASS, 0 FAIL, 0 not checked, 0 files unpaired, 7 files skipped"
    assert re.fullmatch(r"carmcheck check: 15 files, 4 pairs in [0-9.]+ s \([0-9.]+ s a pair, "
                        r"1 job\)\n", res.stderr)

    two = _run(db2, tree, "--json", "--jobs", "2")
    assert two.exit_code == 0, two.output
    two = json.loads(two.stdout)
    assert [e["verdict"] for e in two] == ["PASS"] * 4 + ["SKIPPED"] * 7
    assert [e["ap"] for e in two[:4]] == [ln.split()[3] for ln in lines[:4]]
    # the same rows in the same order, with the same results, whatever --jobs
    rows = _rows(db1)
    assert len(rows) == 4 and _rows(db2) == rows
    assert [e["result"] for e in two[:4]] == [r[2] for r in rows]


def test_a_missing_partner_still_makes_the_run_incomplete(studied, tree, tmp_path):
    db = ff.copy_registry(studied, tmp_path / "r")
    folder = tmp_path / "one"
    folder.mkdir()
    ap, lat = nh.fleet_pair("E0284", 0)
    shutil.copy2(ap, folder)
    shutil.copy2(ap.with_name(ap.name + ".truth.json"), folder)
    res = _run(db, folder)
    assert res.exit_code == 3
    assert res.stdout.splitlines() == [
        f"UNPAIRED {folder / ap.name}: no LAT image of serial E0284 on 2025-03-05 left to pair "
        "with",
        f"SKIPPED {folder / (ap.name + '.truth.json')}: {folder / (ap.name + '.truth.json')} is "
        "not an image carmcheck can read; pass a DICOM, PNG, TIFF or BMP file",
        "0 PASS, 0 FAIL, 0 not checked, 1 files unpaired, 1 files skipped",
    ]
