"""Start-up: a command imports only what it uses, so start-up cannot regress silently.

Each case runs ``carmcheck ARGS`` in a fresh interpreter (as the console script does) and lists
the heavy libraries it imported; the timings live in benchmarks/startup.py.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

#: the libraries that cost a per-image command most of its start-up (benchmarks/startup.py)
HEAVY = ("cv2", "skimage", "scipy", "matplotlib", "pydicom")


def imported(argv: list[str], names: tuple[str, ...]) -> list[str]:
    """Which of ``names`` (modules) ``carmcheck argv`` imported."""
    code = (
        "import contextlib, io, sys\n"
        "from carmcheck.cli import main\n"
        f"sys.argv = ['carmcheck', *{argv!r}]\n"
        "try:\n    with contextlib.redirect_stdout(io.StringIO()):\n        main()\n"
        "except SystemExit:\n    pass\n"
        f"print('IMPORTED', sorted(m for m in {names!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    line = out.stdout.splitlines()[-1]
    assert line.startswith("IMPORTED ")
    return eval(line[len("IMPORTED "):])  # a list literal printed above


@pytest.mark.parametrize(
    ("argv", "also"),
    [
        # the root help needs neither numpy nor pydantic (typer imports pydantic to parse a
        # sub-command's options, so a sub-command's help has it)
        (["--help"], ("numpy", "pydantic", "rich")),
        (["simulate", "--help"], ("numpy",)),
        (["perturb", "--help"], ("numpy",)),
        (["detect", "--help"], ("numpy",)),
        (["check", "--help"], ("numpy",)),
        (["serve", "--help"], ("numpy", "pynetdicom")),
        (["phantom", "show"], ()),
        # the batched engine needs neither OpenCV nor scipy
        (["simulate", "--json", "--trials", "2", "--focal-levels", "100", "--pp-levels", "20"], ("rich",)),
    ],
)
def test_light_commands_import_no_heavy_library(argv, also):
    assert imported(argv, HEAVY + also) == []


def test_a_command_loads_only_its_own_module():
    others = tuple(f"carmcheck.cli.{m}" for m in ("detect", "check", "calibrate", "report", "render"))
    assert imported(["simulate", "--help"], others) == []
    assert imported(["--help"], others) == sorted(others)  # the root help lists every command
