"""A registry of the sample fleet for the whole-process benchmarks (start-up, perturb).

``registry(root)`` calibrates one serial of ``sample_data/fleet`` from its four AP/LAT pairs and
runs a tolerance study on it, with the installed ``carmcheck`` command (real detection and
matching), so ``check AP LAT`` and ``perturb`` are timed on a registry holding a baseline and a
study, as a user has it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FLEET = REPO / "sample_data" / "fleet"
SERIAL = "E0284"


def entry() -> list[str]:
    """The ``carmcheck`` console script of this environment (or ``python -m carmcheck``)."""
    exe = shutil.which("carmcheck")
    return [exe] if exe else [sys.executable, "-m", "carmcheck"]


def pair(serial: str = SERIAL) -> tuple[Path, Path]:
    """The serial's first stored AP/LAT pair."""
    ap = sorted((FLEET / serial).glob("*_AP.dcm"))[0]
    return ap, ap.with_name(ap.name.replace("_AP.dcm", "_LAT.dcm"))


def registry(root: Path, serial: str = SERIAL, *, study_trials: int = 200) -> Path:
    """A registry under ``root`` with the serial's baseline calibration and a tolerance study."""
    db = Path(root) / "registry.sqlite"
    env = {**os.environ, "CARMCHECK_DB": str(db)}
    images = sorted(str(p) for p in (FLEET / serial).glob("*.dcm"))
    for argv in (["calibrate", "--db", str(db), *images],
                 ["perturb", "--db", str(db), "--serial", serial, "--focal", "500",
                  "--trials", str(study_trials)]):
        subprocess.run([*entry(), *argv], env=env, check=True, stdout=subprocess.DEVNULL)
    return db
