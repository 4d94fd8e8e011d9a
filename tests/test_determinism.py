"""Issue 8 item 6: the same inputs and seed give byte-identical JSON apart from time stamps.

Each command runs twice, each time into a fresh registry at the same path, and the two stdout
documents are compared byte for byte after the values of the time-stamp fields (``TIMESTAMPS``:
when a record was written or a report generated, and ``days``, a difference of such stamps) are
replaced by a placeholder. ``acquired_at`` is not a time stamp of the run: it comes from the image
header and must be identical.

Detection itself (pylinac issue #407: repeated analysis of one image moved the BB) is checked
without any memo: the same image detected twice in one process, from a copied and from a
Fortran-ordered array, and once more in a separate process, gives bit-identical centres.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import bad_inputs as bi  # noqa: E402

pytestmark = pytest.mark.skipif(not bi.FLEET_AP.exists(), reason="sample_data/fleet not present")

#: the fields whose value is the wall-clock time of the run (or a difference of such times)
TIMESTAMPS = ("created_at", "generated_at", "calibrated_at", "first_seen", "tolerance_study_at",
              "last_check_at", "last_calibration_at", "study_at")
_STAMP = re.compile(r'("(?:%s)": )("[^"]*"|null)' % "|".join(TIMESTAMPS))
_DAYS = re.compile(r'("days": )(-?[0-9.eE+-]+|null)')


def untimed(text: str) -> str:
    """``text`` with every time-stamp value replaced by ``"T"`` (the rest byte for byte)."""
    return _DAYS.sub(r'\1"T"', _STAMP.sub(r'\1"T"', text))


def _invoke(args: list[str]) -> str:
    from typer.testing import CliRunner

    from carmcheck.cli import app

    res = CliRunner().invoke(app, args)
    assert res.exit_code in (0, 1), (args, res.exit_code, res.stderr)
    json.loads(res.stdout)
    return res.stdout


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The workflow twice, each into a fresh registry at the same path: {command: [out1, out2]}."""
    root = tmp_path_factory.mktemp("determinism")
    ap, lat = bi.tagged_pair(root / "images")
    reg_dir = root / "reg"
    db = reg_dir / "registry.sqlite"
    mp = pytest.MonkeyPatch()
    bi.memoise_detection(mp)
    mp.delenv("CARMCHECK_DB", raising=False)
    commands = {
        "simulate": ["simulate", "--json", "--trials", "20", "--seed", "3", "--focal-levels",
                     "100,300", "--pp-levels", "20,100", "--noise-px", "0.1"],
        "detect": ["detect", "--json", str(ap)],
        "calibrate": ["calibrate", "--db", str(db), "--json", str(ap), str(lat)],
        "perturb": ["perturb", "--db", str(db), "--json", "--serial", bi.SERIAL, "--focal",
                    "300", "--trials", "20", "--seed", "7", "--holdout", "6"],
        "check": ["check", "--db", str(db), "--json", str(ap), str(lat)],
        "check DIR": ["check", "--db", str(db), "--json", str(root / "images")],
        "report": ["report", bi.SERIAL, "--db", str(db), "--format", "json"],
        "report --all": ["report", "--all", "--db", str(db), "--format", "json"],
        "history": ["history", bi.SERIAL, "--db", str(db), "--json"],
    }
    out: dict[str, list[str]] = {k: [] for k in commands}
    try:
        for _ in range(2):
            if reg_dir.exists():
                shutil.rmtree(reg_dir)
            for name, args in commands.items():
                out[name].append(_invoke(args))
        other_seed = [*commands["perturb"]]
        other_seed[other_seed.index("7")] = "8"
        out["perturb seed 8"] = [_invoke(other_seed)]
    finally:
        mp.undo()
    return out


@pytest.mark.parametrize("name", ["simulate", "detect", "calibrate", "perturb", "check",
                                  "check DIR", "report", "report --all", "history"])
def test_same_inputs_same_json_apart_from_timestamps(runs, name):
    first, second = runs[name]
    assert untimed(first) == untimed(second)


def test_timestamps_are_the_only_difference(runs):
    """The placeholder hides only the fields named: the documents really differ in them."""
    assert runs["report"][0] != runs["report"][1]  # generated_at moves on
    assert '"generated_at": "T"' in untimed(runs["report"][0])
    for name in ("simulate", "detect", "calibrate", "perturb"):  # no time stamp at all
        assert runs[name][0] == runs[name][1], name


def test_another_seed_gives_another_study(runs):
    assert untimed(runs["perturb"][0]) != untimed(runs["perturb seed 8"][0])


# ---- detection: bit-identical centres ---------------------------------------------------------


def _centres(det) -> np.ndarray:
    return np.array([[b.x, b.y, b.diameter_px] for b in det.bbs], dtype=float)


@pytest.fixture(scope="module")
def crop(tmp_path_factory):
    """A 384 x 384 window of the AP image holding several BBs, as a 16-bit PNG."""
    import cv2

    from carmcheck.image.load import load_image

    px = load_image(bi.FLEET_AP).pixels
    window = np.ascontiguousarray(px[320:704, 320:704])
    p = tmp_path_factory.mktemp("crop") / "crop.png"
    cv2.imwrite(str(p), window.astype(np.uint16))
    return p


def test_repeated_detection_gives_bit_identical_centres(crop):
    from carmcheck.image.detect import detect_bbs
    from carmcheck.image.load import load_image

    px = load_image(crop).pixels
    kw = dict(diameter_px_range=(8.0, 40.0), polarity="dark")
    a = detect_bbs(px, **kw)
    b = detect_bbs(px.copy(), **kw)
    c = detect_bbs(np.asfortranarray(px), **kw)
    assert len(a.bbs) >= 6
    assert _centres(a).tobytes() == _centres(b).tobytes() == _centres(c).tobytes()
    assert [r.model_dump() for r in a.rejected] == [r.model_dump() for r in c.rejected]


def test_detection_in_another_process_is_bit_identical(crop):
    from typer.testing import CliRunner

    from carmcheck.cli import app

    args = ["detect", "--json", "--no-match", "--bb-diameter-px", "8,40", "--polarity", "dark",
            str(crop)]
    here = CliRunner().invoke(app, args)
    assert here.exit_code == 0, here.stderr
    there = subprocess.run([sys.executable, "-m", "carmcheck", *args], capture_output=True,
                           text=True, timeout=300, check=False)
    assert there.returncode == 0, there.stderr
    assert there.stdout == here.stdout
    doc = json.loads(here.stdout)
    assert len(doc["bbs"]) >= 6

