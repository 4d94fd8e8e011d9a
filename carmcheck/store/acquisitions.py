"""Devices and acquisitions: the C-arms, and the image files ingested for them.

An acquisition is identified by the SHA-256 of the file's bytes: the same bytes twice are one
acquisition (never a duplicate, even from writers racing: they hold the write lock in turn).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from pydantic import BaseModel

from carmcheck.errors import RegistryError
from carmcheck.store.records import AcquisitionRecord, DeviceRecord
from carmcheck.store.schema import acquisitions as acq_t
from carmcheck.store.schema import devices as dev_t
from carmcheck.store.values import check_serial, check_view, dump, file_sha256, opt_float


class AcquisitionsAPI:
    """Devices and acquisitions (mixed into :class:`~carmcheck.store.registry.Registry`)."""

    # ---- devices ---------------------------------------------------------------------------

    def _ensure_device(self, serial: str) -> None:
        if serial in self._tx_devices:  # known in this transaction: one query, not one per call
            return
        if not self._x(sa.select(dev_t.c.serial).where(dev_t.c.serial == serial)).first():
            self._x(dev_t.insert().values(serial=serial, first_seen=self._stamp()))
        self._tx_devices.add(serial)

    def upsert_device(
        self, serial: str, *, manufacturer: str | None = None, model: str | None = None
    ) -> DeviceRecord:
        """Create the device if new; set manufacturer / model when given (others unchanged)."""
        serial = check_serial(serial)
        with self._writing():
            self._ensure_device(serial)
            changes = {k: v for k, v in (("manufacturer", manufacturer), ("model", model))
                       if v is not None}
            if changes:
                self._x(dev_t.update().where(dev_t.c.serial == serial).values(**changes))
        device = self.device(serial)
        assert device is not None
        return device

    def device(self, serial: str) -> DeviceRecord | None:
        """The device with this serial, or None."""
        rows = self._q(sa.select(dev_t).where(dev_t.c.serial == check_serial(serial)))
        return DeviceRecord(**rows[0]) if rows else None

    def devices(self) -> list[DeviceRecord]:
        """All devices, by serial."""
        return [DeviceRecord(**r) for r in self._q(sa.select(dev_t).order_by(dev_t.c.serial))]

    # ---- acquisitions ----------------------------------------------------------------------

    def add_acquisition(
        self,
        serial: str,
        path: Path | str,
        sha256: str | None = None,
        *,
        view: str | None = None,
        tags: dict | BaseModel | None = None,
        detections: Any = None,
        acquired_at: str | None = None,
        pixel_spacing_mm: float | None = None,
        created_at: datetime | None = None,
    ) -> tuple[int, bool]:
        """Record an image file; the same bytes (same SHA-256) twice change nothing.

        Parameters
        ----------
        serial : str
            DeviceSerialNumber (the device row is created if new).
        path : Path or str
            Where the file was read from (stored as given).
        sha256 : str, optional
            Hex SHA-256 of the file's bytes; computed from ``path`` when omitted.
        view : {"AP", "LAT"}, optional
        tags : dict or BaseModel, optional
            The non-identifying header tags carmcheck keeps (refused if any is a patient key).
        detections : dict, list or BaseModel, optional
            The BB detections, stored as JSON.

        Returns
        -------
        (int, bool)
            The acquisition id and whether it was created (False: already there, untouched).

        Raises
        ------
        RegistryError
            The file is already registered for another serial.
        """
        serial = check_serial(serial)
        view = check_view(view, optional=True)
        if sha256 is None:
            sha256 = file_sha256(path)
        sha256 = sha256.lower()
        if not re.fullmatch(r"[0-9a-f]{64}", sha256):
            raise ValueError(f"sha256 must be 64 hex digits, not {sha256!r}")
        if tags is not None and not isinstance(tags, (dict, BaseModel)):
            raise TypeError(f"tags must be a dict or a pydantic model, not {type(tags).__name__}")
        tags_json = dump(tags if tags is not None else {}, "tags")
        det_json = None if detections is None else dump(detections, "detections")
        with self._writing():
            row = self._x(sa.select(acq_t.c.id, acq_t.c.serial).where(acq_t.c.sha256 == sha256)
                          ).first()
            if row is not None:
                if row.serial != serial:
                    raise RegistryError(
                        f"file {path} (sha256 {sha256[:12]}...) is already registered for serial "
                        f"{row.serial}, not {serial}",
                        hint="check the --serial option and the DeviceSerialNumber tag",
                    )
                return int(row.id), False
            self._ensure_device(serial)
            res = self._x(acq_t.insert().values(
                serial=serial, path=str(path), sha256=sha256, view=view, acquired_at=acquired_at,
                pixel_spacing_mm=opt_float(pixel_spacing_mm), tags=tags_json,
                detections=det_json, created_at=self._stamp(created_at),
            ))
            return int(res.inserted_primary_key[0]), True

    def acquisition(self, acquisition_id: int) -> AcquisitionRecord | None:
        """One acquisition by id, or None."""
        rows = self._q(sa.select(acq_t).where(acq_t.c.id == acquisition_id))
        return _acquisition(rows[0]) if rows else None

    def acquisition_by_sha256(self, sha256: str) -> AcquisitionRecord | None:
        """The acquisition with these bytes, or None."""
        rows = self._q(sa.select(acq_t).where(acq_t.c.sha256 == sha256.lower()))
        return _acquisition(rows[0]) if rows else None

    def acquisitions(self, serial: str, *, view: str | None = None) -> list[AcquisitionRecord]:
        """A serial's acquisitions (optionally of one view), oldest first."""
        stmt = sa.select(acq_t).where(acq_t.c.serial == check_serial(serial))
        if view is not None:
            stmt = stmt.where(acq_t.c.view == check_view(view))
        rows = self._q(stmt.order_by(acq_t.c.created_at, acq_t.c.id))
        return [_acquisition(r) for r in rows]

    def _check_acquisitions(self, serial: str, acq_ids: Sequence[int]) -> None:
        """Every id exists and belongs to ``serial``."""
        if not acq_ids:
            return
        rows = self._x(sa.select(acq_t.c.id, acq_t.c.serial).where(acq_t.c.id.in_(acq_ids))).all()
        found = {int(r.id): r.serial for r in rows}
        missing = [a for a in acq_ids if a not in found]
        if missing:
            raise ValueError(f"unknown acquisition ids {missing}")
        other = sorted({s for s in found.values() if s != serial})
        if other:
            raise RegistryError(
                f"acquisitions of serial {', '.join(other)} cannot be used for serial {serial}",
                hint="give images of one C-arm per command",
            )


def _acquisition(row: Any) -> AcquisitionRecord:
    data = dict(row)
    data["tags"] = json.loads(data["tags"]) if data["tags"] else {}
    data["detections"] = json.loads(data["detections"]) if data["detections"] else None
    return AcquisitionRecord(**data)
