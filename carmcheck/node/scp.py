"""The node's DICOM side: a pynetdicom Storage SCP that answers success only for stored files.

- C-ECHO (Verification).
- C-STORE of the X-ray storage classes a C-arm or a PACS sends (:data:`STORAGE_CLASSES`) in
  every transfer syntax pynetdicom knows; of the syntaxes a sender proposes, the node accepts an
  uncompressed or lossless one it can decode before a lossy one, and one it can decode before
  one it cannot. An instance it cannot decode is still stored, then reported (rejected/).
- The called AE title must be the node's (``--ae-title``); with ``--allow-ae`` only those
  calling AE titles may associate (others are rejected: calling AE title not recognised).
- Statuses (see the DICOM-receivers field notes): 0x0000 once the instance is durably in the
  spool (or was already there); 0xA700 (out of resources) when it could not be stored, so the
  sender retries; 0xC210 (cannot understand) for a dataset that cannot be parsed at all (its
  bytes are kept in rejected/ with the reason).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from carmcheck.node.spool import Spool

__all__ = ["STORAGE_CLASSES", "transfer_syntaxes", "StoreSCP"]

#: the storage SOP classes the node accepts
STORAGE_CLASSES = {
    "1.2.840.10008.5.1.4.1.1.12.1": "X-Ray Angiographic Image Storage",
    "1.2.840.10008.5.1.4.1.1.12.1.1": "Enhanced XA Image Storage",
    "1.2.840.10008.5.1.4.1.1.12.2": "X-Ray Radiofluoroscopic Image Storage",
    "1.2.840.10008.5.1.4.1.1.12.2.1": "Enhanced XRF Image Storage",
    "1.2.840.10008.5.1.4.1.1.1.1": "Digital X-Ray Image Storage - For Presentation",
    "1.2.840.10008.5.1.4.1.1.1.1.1": "Digital X-Ray Image Storage - For Processing",
    "1.2.840.10008.5.1.4.1.1.1": "Computed Radiography Image Storage",
    "1.2.840.10008.5.1.4.1.1.7": "Secondary Capture Image Storage",
    "1.2.840.10008.5.1.4.1.1.7.2": "Multi-frame Grayscale Byte Secondary Capture Image Storage",
    "1.2.840.10008.5.1.4.1.1.7.3": "Multi-frame Grayscale Word Secondary Capture Image Storage",
}

#: uncompressed and lossless syntaxes first, then lossy ones (each group in this order)
_PREFERRED = (
    "1.2.840.10008.1.2.1",  # explicit VR little endian
    "1.2.840.10008.1.2",  # implicit VR little endian
    "1.2.840.10008.1.2.1.99",  # deflated explicit VR little endian
    "1.2.840.10008.1.2.5",  # RLE lossless
    "1.2.840.10008.1.2.4.70",  # JPEG lossless, first-order prediction
    "1.2.840.10008.1.2.4.57",  # JPEG lossless
    "1.2.840.10008.1.2.4.80",  # JPEG-LS lossless
    "1.2.840.10008.1.2.4.90",  # JPEG 2000 lossless
    "1.2.840.10008.1.2.4.201",  # HTJ2K lossless
    "1.2.840.10008.1.2.4.202",  # HTJ2K lossless RPCL
    "1.2.840.10008.1.2.2",  # explicit VR big endian (retired)
    "1.2.840.10008.1.2.4.50",  # JPEG baseline
    "1.2.840.10008.1.2.4.51",  # JPEG extended
    "1.2.840.10008.1.2.4.81",  # JPEG-LS near-lossless
    "1.2.840.10008.1.2.4.91",  # JPEG 2000
    "1.2.840.10008.1.2.4.203",  # HTJ2K
)


def _decodable(uid: str) -> bool:
    from pydicom.pixels import get_decoder
    from pydicom.uid import UID

    ts = UID(uid)
    if not ts.is_compressed:
        return True
    try:
        return get_decoder(ts).is_available
    except NotImplementedError:
        return False


def transfer_syntaxes() -> list[str]:
    """Every syntax pynetdicom knows, in the order the node prefers them (decodable first)."""
    from pynetdicom import ALL_TRANSFER_SYNTAXES

    known = list(_PREFERRED) + [t for t in ALL_TRANSFER_SYNTAXES if t not in _PREFERRED]
    return sorted(known, key=lambda t: (not _decodable(t), known.index(t)))


def _header_text(ds, keyword: str) -> str | None:
    v = ds.get(keyword)
    if v is None:
        return None
    s = str(v).strip(" \x00")
    return s or None


class StoreSCP:
    """The Storage SCP of one node.

    Parameters
    ----------
    spool : Spool
    ae_title : str
        The node's AE title; associations must call it.
    allow_ae : sequence of str
        Calling AE titles allowed to associate (empty: any).
    on_stored : callable(Path, float)
        Called with each newly stored instance and its arrival time (``time.time()``).
    on_malformed : callable(Path, str)
        Called with an instance that cannot be parsed (already in rejected/) and the reason.
    emit : callable
        The node's :class:`carmcheck.node.events.Emitter`.
    """

    def __init__(self, spool: Spool, *, ae_title: str, allow_ae: tuple[str, ...],
                 on_stored: Callable[[Path, float], None],
                 on_malformed: Callable[[Path, str], None], emit) -> None:
        self.spool = spool
        self.ae_title = ae_title
        self.allow_ae = tuple(allow_ae)
        self.on_stored = on_stored
        self.on_malformed = on_malformed
        self.emit = emit
        self._ae = None
        self._server = None

    def start(self, host: str, port: int) -> int:
        """Listen on ``host:port`` (port 0: a free one); returns the port.

        Raises
        ------
        OSError
            The port cannot be bound.
        """
        from pynetdicom import AE, evt
        from pynetdicom.sop_class import Verification

        ae = AE(ae_title=self.ae_title)
        ae.require_called_aet = True
        if self.allow_ae:
            ae.require_calling_aet = list(self.allow_ae)
        ae.maximum_associations = 32
        ae.add_supported_context(Verification)
        syntaxes = transfer_syntaxes()
        for uid in STORAGE_CLASSES:
            ae.add_supported_context(uid, syntaxes)
        handlers = [
            (evt.EVT_C_ECHO, lambda event: 0x0000),
            (evt.EVT_C_STORE, self._store),
            (evt.EVT_REJECTED, self._rejected),
        ]
        self._ae = ae
        self._server = ae.start_server((host, port), block=False, evt_handlers=handlers)
        return int(self._server.server_address[1])

    def stop(self, *, grace_s: float) -> None:
        """Accept no new association; give those open ``grace_s`` to finish, then abort them
        (a store cut short was never answered success: its sender sends it again)."""
        if self._server is None:
            return
        self._server.shutdown()
        deadline = time.monotonic() + grace_s
        while self._ae.active_associations and time.monotonic() < deadline:
            time.sleep(0.05)
        for assoc in self._ae.active_associations:
            assoc.abort()
        self._server = None

    def _rejected(self, event) -> None:
        rq = event.assoc.requestor.primitive
        calling = str(getattr(rq, "calling_ae_title", "") or "").strip()
        called = str(getattr(rq, "called_ae_title", "") or "").strip()
        if self.allow_ae and calling not in self.allow_ae:
            reason = f"calling AE title {calling!r} is not in --allow-ae"
        elif called != self.ae_title:
            reason = f"called AE title {called!r} is not this node's {self.ae_title!r}"
        else:
            reason = "too many associations at once"
        self.emit("association-refused", calling_ae=calling, reason=reason)

    def _store(self, event) -> int:
        arrived = time.time()
        uid = str(event.request.AffectedSOPInstanceUID or "")
        calling = str(event.assoc.requestor.ae_title or "").strip()
        data = event.encoded_dataset(include_meta=True)
        malformed = None
        serial = date = None
        try:
            ds = event.dataset
            serial = _header_text(ds, "DeviceSerialNumber")
            date = _header_text(ds, "AcquisitionDateTime") or _header_text(ds, "AcquisitionDate")
        except Exception as exc:  # noqa: BLE001 - pydicom raises many types on broken data
            # the type only: a parser's message may quote header values
            kind = type(exc)
            name = kind.__name__ if kind.__module__ == "builtins" else f"{kind.__module__}.{kind.__name__}"
            malformed = f"the dataset cannot be parsed ({name})"
        try:
            path, new = self.spool.store_instance(data, serial=serial, date=date, uid=uid,
                                                  rejected=malformed is not None)
            if malformed is not None:
                self.spool.write_reason(path, malformed)
        except OSError as exc:
            self.emit("store-failed", calling_ae=calling,
                      reason=f"cannot store an instance: {exc.strerror or exc}; answered "
                             "0xA700 (out of resources) so that the sender retries")
            return 0xA700
        if malformed is not None:
            self.on_malformed(path, malformed)
            return 0xC210
        self.emit("received" if new else "duplicate", file=self.spool.rel(path), calling_ae=calling)
        if new:
            self.on_stored(path, arrived)
        return 0x0000
