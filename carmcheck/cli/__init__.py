"""carmcheck command line: ``carmcheck.cli:main`` is the console script.

Each command module registers its commands on the typer app when imported (and imports heavy
libraries inside the command functions). :func:`main` imports only the module of the command
its command line names -- the other modules and typer's conversion of their options are ~12% of
a short command's start-up; ``from carmcheck.cli import app`` (the tests, the Python API) gives
the app with every command.
"""

from __future__ import annotations

import importlib
import sys

from carmcheck.cli.app import app as _app

# ``carmcheck.cli.app`` is also a submodule, whose import bound the name to the module: unbind
# it, so that ``from carmcheck.cli import app`` goes through __getattr__ below
del app  # noqa: F821

#: the command modules, in the order of ``carmcheck --help``
COMMAND_MODULES = ("simulate", "phantom", "render", "detect", "calibrate", "history", "perturb",
                   "check", "report", "registry", "serve", "demo")
#: commands that run other commands in-process: they need every module
_RUN_OTHERS = ("demo",)


def load_commands(name: str | None = None) -> None:
    """Register the command ``name`` on the app; every command when None or not a module's name."""
    if name in COMMAND_MODULES and name not in _RUN_OTHERS:
        importlib.import_module(f"carmcheck.cli.{name}")
        return
    for module in COMMAND_MODULES:
        importlib.import_module(f"carmcheck.cli.{module}")


def __getattr__(name: str):
    if name == "app":
        load_commands()
        globals()["app"] = _app
        return _app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def main() -> None:
    """Console-script entry point."""
    load_commands(next((a for a in sys.argv[1:] if not a.startswith("-")), None))
    _app()


__all__ = ["app", "main", "load_commands"]
