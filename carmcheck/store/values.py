"""What goes into a registry column: JSON payloads, UTC time stamps, serials, views, numbers.

JSON columns hold UTF-8 JSON text on both backends (compact, NaN/inf stored as ``null``), so that
an export and a re-import give back the very text. Every payload passes the privacy rule
(:mod:`carmcheck.store.privacy`) before it is serialised.
"""

from __future__ import annotations

import hashlib
import json
import math
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from carmcheck.errors import RegistryError
from carmcheck.store.privacy import assert_no_patient_keys

VIEWS = ("AP", "LAT")


def file_sha256(path: Path | str) -> str:
    """Hex SHA-256 of a file's bytes (the acquisition identity)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays, paths, datetimes converted; NaN/inf -> None."""
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, BaseModel):
        return json.loads(obj.model_dump_json())
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, datetime):
        return obj.isoformat()
    if hasattr(obj, "tolist"):  # numpy array or scalar, without importing numpy
        return jsonable(obj.tolist())
    raise TypeError(f"cannot store {type(obj).__name__} in the registry as JSON")


def json_text(data: Any) -> str:
    """Compact JSON text of plain data (the form every JSON column holds)."""
    return json.dumps(jsonable(data), ensure_ascii=False, allow_nan=False, separators=(",", ":"))


def dump(payload: Any, where: str) -> str:
    """Serialise a result for a JSON column after the patient-key guard."""
    if isinstance(payload, BaseModel):
        data = json.loads(payload.model_dump_json())  # the model's own serialisation
    else:
        data = jsonable(payload)
    assert_no_patient_keys(data, where=where)
    return json_text(data)


def as_dict(payload: Any) -> dict:
    if isinstance(payload, BaseModel):
        return json.loads(payload.model_dump_json())
    if isinstance(payload, dict):
        return payload
    return {}


def as_utc(when: datetime) -> datetime:
    """Aware and in UTC (naive datetimes are taken as UTC)."""
    if when.tzinfo is None:
        when = when.replace(tzinfo=timezone.utc)
    return when.astimezone(timezone.utc)


def utc_text(when: datetime | None) -> str:
    """ISO 8601 UTC with microseconds (``2026-12-13T13:18:03.123456+00:00``): sorts in time."""
    return as_utc(when or datetime.now(timezone.utc)).isoformat(timespec="microseconds")


def carmcheck_version() -> str:
    from carmcheck import __version__

    return __version__


def check_serial(serial: str) -> str:
    if not isinstance(serial, str) or not serial.strip():
        raise RegistryError("a device serial must be a non-empty string", hint="pass --serial")
    return serial.strip()  # DICOM pads strings with spaces


def check_view(view: str | None, *, optional: bool = False) -> str | None:
    if view is None and optional:
        return None
    if view not in VIEWS:
        raise ValueError(f"view must be 'AP' or 'LAT', not {view!r}")
    return view


def opt_float(value: Any) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None
