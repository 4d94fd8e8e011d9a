"""The typer application and the one place where failures become exit codes and messages.

Command modules register themselves on :data:`app`; they import numerical and I/O modules inside
the command functions so that ``carmcheck --help`` stays fast.
"""

from __future__ import annotations

import logging
import sys
import traceback
from typing import Any

import typer
from typer.core import TyperGroup

try:  # typer >= 0.26 vendors click
    from typer._click.exceptions import ClickException, NoArgsIsHelpError, UsageError
except ImportError:  # pragma: no cover - older typer on top of click
    from click.exceptions import ClickException, UsageError

    class NoArgsIsHelpError(UsageError):  # type: ignore[no-redef]
        pass


from carmcheck.errors import EXIT_ERROR, EXIT_USAGE, CarmcheckError

PROG = "carmcheck"

#: set from ``--debug`` anywhere on the command line
DEBUG = False


def _say(message: str) -> None:
    sys.stderr.write(" ".join(message.split()) + "\n")
    sys.stderr.flush()


class CarmcheckGroup(TyperGroup):
    """Runs the command and maps every way it can end to an exit code and one stderr line."""

    def main(  # type: ignore[override]
        self,
        args: Any = None,
        prog_name: str | None = None,
        complete_var: str | None = None,
        standalone_mode: bool = True,
        **extra: Any,
    ) -> Any:
        global DEBUG
        argv = list(sys.argv[1:] if args is None else args)
        # --debug is accepted before or after the sub-command
        DEBUG = "--debug" in argv
        argv = [a for a in argv if a != "--debug"]
        if DEBUG:
            logging.basicConfig(level=logging.DEBUG, stream=sys.stderr)
        try:
            rv = super().main(
                args=argv,
                prog_name=prog_name or PROG,
                complete_var=complete_var,
                standalone_mode=False,
                **extra,
            )
            code = rv if isinstance(rv, int) else 0
        except NoArgsIsHelpError as exc:
            exc.show()
            code = EXIT_USAGE
        except UsageError as exc:
            path = exc.ctx.command_path if exc.ctx is not None else PROG
            _say(f"{path}: usage error: {exc.format_message()} (see '{path} --help')")
            code = EXIT_USAGE
        except ClickException as exc:
            _say(f"{PROG}: error: {exc.format_message()}")
            code = EXIT_USAGE
        except CarmcheckError as exc:
            if DEBUG:
                traceback.print_exc()
            _say(f"{PROG}: error: {exc}")
            code = exc.exit_code
        except typer.Abort:
            _say(f"{PROG}: aborted")
            code = 130
        except KeyboardInterrupt:
            _say(f"{PROG}: interrupted")
            code = 130
        except Exception as exc:  # noqa: BLE001 - the last line of defence: never a bare traceback
            if DEBUG:
                traceback.print_exc()
            _say(
                f"{PROG}: internal error: {type(exc).__name__}: {exc}; "
                "rerun with --debug for the traceback and report it"
            )
            code = EXIT_ERROR
        if standalone_mode:
            sys.exit(code)
        return code


app = typer.Typer(
    cls=CarmcheckGroup,
    name=PROG,
    help=(
        "C-arm calibration QA: detect phantom BBs in AP/LAT images, calibrate intrinsics, and "
        "measure how much intrinsic error the PnP-based 3D reconstruction tolerates.\n\n"
        "Exit codes: 0 success/PASS, 1 a QA verdict is FAIL, 2 usage error, "
        "3 input or analysis error. Add --debug anywhere for tracebacks."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)


@app.callback()
def _root(
    debug: bool = typer.Option(
        False, "--debug", help="Show tracebacks and debug logging (accepted anywhere)."
    ),
) -> None:
    """carmcheck."""
