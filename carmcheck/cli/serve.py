"""carmcheck serve: a DICOM node that checks each C-arm's AP/LAT pair as it arrives."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from carmcheck.cli.app import app
from carmcheck.cli.history import db_option


def _ae_title(option: str, value: str) -> str:
    """An AE title: 1 to 16 printable ASCII characters, no backslash, not only spaces."""
    title = value.strip()
    if not title or len(title) > 16 or "\\" in title or not all(32 <= ord(c) < 127 for c in title):
        raise typer.BadParameter(
            f"{value!r} is not an AE title; valid: 1 to 16 printable ASCII characters, no "
            "backslash", param_hint=f"'{option}'")
    return title


@app.command("serve")
def serve_command(
    port: str = typer.Option(..., "--port", metavar="P",
                             help="TCP port to listen on (0: any free port, named on start)."),
    spool: Path = typer.Option(..., "--spool", metavar="DIR", file_okay=False,
                               help="Folder for received images, results and the node's state."),
    ae_title: str = typer.Option("CARMCHECK", "--ae-title", metavar="AE",
                                 help="The node's AE title (senders must call it)."),
    allow_ae: Optional[str] = typer.Option(
        None, "--allow-ae", metavar="AE1,AE2",
        help="Only these calling AE titles may send (default: any)."),
    host: str = typer.Option("0.0.0.0", "--host", metavar="ADDR",
                             help="Address to listen on (default: every interface)."),
    on_result: Optional[str] = typer.Option(
        None, "--on-result", metavar="CMD",
        help="Run CMD RESULT_FILE after each result (mail, ticket); see docs/dicom-node.md."),
    pair_timeout_s: str = typer.Option(
        "3600", "--pair-timeout-s", metavar="S",
        help="Report an image whose partner has not arrived after S seconds."),
    jobs: str = typer.Option("2", "--jobs", metavar="N", help="Processes reading the images."),
    max_rmse_mm: str = typer.Option("0.5", "--max-rmse-mm", metavar="MM",
                                    help="Criterion of each check: 3D RMSE of the pair."),
    html: bool = typer.Option(True, "--html/--no-html",
                              help="Write the serial's HTML report beside each check's result."),
    db: Optional[Path] = db_option(),
    as_json: bool = typer.Option(False, "--json",
                                 help="One JSON status line per event on stdout."),
) -> None:
    """A DICOM Storage SCP that checks each C-arm's AP/LAT pair as it arrives.

    Accepts C-ECHO and C-STORE of XA, enhanced XA, RF, enhanced RF, DX, CR and secondary capture
    images. Each instance is written durably into the spool (answered success only once it is
    on disk); AP and LAT images are paired by serial, acquisition date and view; each pair of a
    serial with a baseline and a tolerance study gets the routine check of carmcheck check, a
    result file in DIR/results/SERIAL/ (the check's JSON, or the reason it was refused) and the
    HTML report beside it, and --on-result runs with the result file. SIGTERM or Ctrl-C: the
    checks in flight finish and the node exits 0; a restart picks up from the spool.
    """
    import shutil
    import shlex

    from carmcheck.cli.simulate import parse_number

    n_port = parse_number("--port", port, integer=True, minimum=0, maximum=65535)
    timeout = parse_number("--pair-timeout-s", pair_timeout_s, minimum=0, exclusive=True,
                           maximum=30 * 86400, unit="s")
    n_jobs = parse_number("--jobs", jobs, integer=True, minimum=1, maximum=64)
    crit = parse_number("--max-rmse-mm", max_rmse_mm, minimum=0, exclusive=True, unit="mm")
    title = _ae_title("--ae-title", ae_title)
    allowed = tuple(_ae_title("--allow-ae", a) for a in (allow_ae or "").split(",") if a.strip())
    if allow_ae is not None and not allowed:
        raise typer.BadParameter("give one or more AE titles, e.g. --allow-ae OEC9900,PACS",
                                 param_hint="'--allow-ae'")
    if on_result is not None:
        try:
            argv = shlex.split(on_result)
        except ValueError as exc:
            raise typer.BadParameter(f"{on_result!r} cannot be split into a command ({exc})",
                                     param_hint="'--on-result'") from exc
        if not argv or shutil.which(argv[0]) is None:
            raise typer.BadParameter(
                f"{argv[0] if argv else on_result!r} is not a program on PATH; give a command, "
                "e.g. --on-result /usr/local/bin/qa-notify", param_hint="'--on-result'")

    import signal

    from carmcheck.node.events import Emitter
    from carmcheck.node.service import Node, NodeConfig

    emit = Emitter(as_json=as_json)
    node = Node(NodeConfig(spool=spool, port=n_port, db=db, host=host, ae_title=title,
                           allow_ae=allowed, on_result=on_result, pair_timeout_s=timeout,
                           jobs=n_jobs, max_rmse_mm=crit, html=html), emit)

    def stop(signum, _frame) -> None:
        if node.stop_requested:
            import os

            emit("stopped", reason="second signal: stopped at once; the spool is resumed at "
                                   "the next start")
            os._exit(130)
        node.request_stop()

    node.open()
    previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        code = node.run()
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    raise typer.Exit(code)
