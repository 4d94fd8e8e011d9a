"""carmcheck command line: ``carmcheck.cli:main`` is the console script."""

from carmcheck.cli.app import app

# Each module registers its commands on ``app``; they import heavy libraries lazily.
from carmcheck.cli import (  # noqa: E402,F401
    simulate,
    phantom,
    render,
    detect,
    calibrate,
    history,
    perturb,
    check,
    report,
    registry,
    demo,
)


def main() -> None:
    """Console-script entry point."""
    app()


__all__ = ["app", "main"]
