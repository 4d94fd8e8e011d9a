"""carmcheck demo (interim): runs the seed paper's simulation study until the sample data land.

The full demo (the bundled sample fleet) replaces this module later; ``--db`` is accepted now so
that ``.ci/run`` and the README's quick start already work.
"""

from __future__ import annotations

from pathlib import Path

import typer

from carmcheck.cli.app import app


@app.command("demo")
def demo(
    db: Path | None = typer.Option(
        None, "--db", metavar="PATH",
        help="Registry database for the sample-data demo (accepted but not used yet: this interim "
        "demo runs the simulation study, which writes no registry).",
    ),
) -> None:
    """Run the demo. Until the sample data are bundled this is the paper's simulation study
    ('carmcheck simulate' with its defaults: 200 trials per level, seed 0)."""
    from carmcheck.cli.output import notice
    from carmcheck.cli.simulate import run_and_show
    from carmcheck.simulation import SimulationParams

    notice(
        "carmcheck demo: the sample data are not bundled yet, so this demo runs the paper's "
        "simulation study ('carmcheck simulate' with its defaults: 200 trials per level, seed 0)"
        + ("; --db is not used by this interim demo" if db is not None else "")
    )
    run_and_show(SimulationParams(), json_out=False, plot=None, note="demo = carmcheck simulate")
