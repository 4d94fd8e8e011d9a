"""carmcheck report (command module)."""

from carmcheck.cli.app import app  # noqa: F401
