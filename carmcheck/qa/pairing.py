"""Group a folder of exported images into AP/LAT pairs, by serial and acquisition date.

A PACS or a C-arm export is a flat folder of files; the routine check needs AP/LAT pairs of one
unit. Pairing is pure: it takes what the loader found out about each file (serial, view,
acquisition time, content hash, or why the file could not be read) and returns the pairs plus
every file it could not pair, each with the reason. Nothing is dropped silently.

Rules
-----
- Files are grouped by ``(serial, acquisition date)``.
- Inside a group, AP and LAT images are paired greedily by the smallest difference in
  acquisition time (ties broken by file name), so several pairs taken on one day pair up in
  the order they were taken.
- A file whose content (sha256) repeats an earlier file is a duplicate and is listed, not
  checked twice.
- A file without a serial, a view or an acquisition time cannot be paired and is listed.

:func:`pair_files` pairs a whole folder at once (``carmcheck check DIR``); :func:`partner_for`
pairs one image as it arrives with the images still waiting (the DICOM node), by the same rules.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable
from typing import Literal

from pydantic import BaseModel, ConfigDict

__all__ = [
    "FileInfo", "ImagePair", "Unpaired", "Pairing", "pair_files", "pairing_problem", "pair_key",
    "partner_for",
]

View = Literal["AP", "LAT"]


class FileInfo(BaseModel):
    """What the loader learnt about one file (or why it could not read it).

    ``error`` set means the file could not be read as an image; the other fields are then
    ignored.
    """

    model_config = ConfigDict(frozen=True)

    path: str
    serial: str | None = None
    view: View | None = None
    acquired_at: dt.datetime | None = None
    sha256: str | None = None
    error: str | None = None


class ImagePair(BaseModel):
    """One AP image and one LAT image of the same serial taken on the same date."""

    model_config = ConfigDict(frozen=True)

    serial: str
    date: dt.date
    ap: FileInfo
    lat: FileInfo


class Unpaired(BaseModel):
    """A file that is not part of any pair, and why."""

    model_config = ConfigDict(frozen=True)

    path: str
    reason: str


class Pairing(BaseModel):
    """The pairs found in a folder, in (serial, date, time) order, and every file left over."""

    pairs: list[ImagePair]
    unpaired: list[Unpaired]


def _basename(path: str) -> str:
    return path.replace("\\", "/").rsplit("/", 1)[-1]


def _name(info: FileInfo) -> str:
    return _basename(info.path)


def _seconds_apart(a: dt.datetime, b: dt.datetime) -> float:
    # naive and aware datetimes cannot be subtracted: compare wall-clock times then
    if (a.tzinfo is None) != (b.tzinfo is None):
        a, b = a.replace(tzinfo=None), b.replace(tzinfo=None)
    return abs((a - b).total_seconds())


def pairing_problem(info: FileInfo) -> str | None:
    """Why ``info`` can never be paired (no serial, no view, no acquisition time), or None."""
    if not info.serial:
        return "no DeviceSerialNumber"
    if info.view is None:
        return "view unknown (no PositionerPrimaryAngle); check AP LAT by hand"
    if info.acquired_at is None:
        return "no acquisition date; check AP LAT by hand"
    return None


def pair_key(info: FileInfo) -> tuple[str, dt.date]:
    """``(serial, acquisition date)``: the images that may pair share it."""
    assert info.serial and info.acquired_at is not None
    return info.serial, info.acquired_at.date()


def _candidates(aps: list[FileInfo], lats: list[FileInfo]) -> list[tuple]:
    """AP x LAT combinations, best first: nearest acquisition times, then file names."""
    return sorted(
        (_seconds_apart(a.acquired_at, b.acquired_at), _name(a), _name(b), i, j)
        for i, a in enumerate(aps)
        for j, b in enumerate(lats)
    )


def partner_for(new: FileInfo, waiting: Iterable[FileInfo]) -> FileInfo | None:
    """The waiting image a newly arrived one pairs with, or None.

    Parameters
    ----------
    new : FileInfo
        The arrival (serial, view and acquisition time set: :func:`pairing_problem` is None).
    waiting : iterable of FileInfo
        Images that arrived before and are not paired yet.

    Returns
    -------
    FileInfo or None
        Of the waiting images with the same serial and acquisition date and the other view, the
        one nearest in acquisition time (ties broken by file name).
    """
    others = [w for w in waiting if w.view not in (None, new.view) and w.serial == new.serial
              and w.acquired_at is not None and w.acquired_at.date() == new.acquired_at.date()]
    if not others:
        return None
    aps, lats = ([new], others) if new.view == "AP" else (others, [new])
    _, _, _, i, j = _candidates(aps, lats)[0]
    return lats[j] if new.view == "AP" else aps[i]


def pair_files(files: Iterable[FileInfo], *, serial: str | None = None) -> Pairing:
    """Pair AP and LAT images by serial and acquisition date.

    Parameters
    ----------
    files : iterable of FileInfo
        One entry per file found in the folder.
    serial : str, optional
        Serial to use for files that carry none (``--serial``). Files that carry a different
        serial are still grouped under their own.

    Returns
    -------
    Pairing
        ``pairs`` sorted by serial, date and AP acquisition time; ``unpaired`` lists every other
        file with the reason, sorted by path.
    """
    unpaired: list[Unpaired] = []
    seen_hash: dict[str, str] = {}
    groups: dict[tuple[str, dt.date], list[FileInfo]] = {}
    for info in sorted(files, key=lambda f: f.path):
        if info.error:
            unpaired.append(Unpaired(path=info.path, reason=info.error))
            continue
        if info.sha256 and info.sha256 in seen_hash:
            unpaired.append(
                Unpaired(
                    path=info.path,
                    reason=f"same content as {_basename(seen_hash[info.sha256])}",
                )
            )
            continue
        if info.sha256:
            seen_hash[info.sha256] = info.path
        info = info.model_copy(update={"serial": info.serial or serial})
        problem = pairing_problem(info)
        if problem is not None:
            hint = "; give --serial" if not info.serial else ""
            unpaired.append(Unpaired(path=info.path, reason=problem + hint))
            continue
        groups.setdefault(pair_key(info), []).append(info)

    pairs: list[ImagePair] = []
    for (unit, day), members in sorted(groups.items()):
        aps = [m for m in members if m.view == "AP"]
        lats = [m for m in members if m.view == "LAT"]
        candidates = _candidates(aps, lats)
        used_a: set[int] = set()
        used_b: set[int] = set()
        for _, _, _, i, j in candidates:
            if i in used_a or j in used_b:
                continue
            used_a.add(i)
            used_b.add(j)
            pairs.append(ImagePair(serial=unit, date=day, ap=aps[i], lat=lats[j]))
        for i, a in enumerate(aps):
            if i not in used_a:
                unpaired.append(
                    Unpaired(
                        path=a.path,
                        reason=f"no LAT image of serial {unit} on {day.isoformat()} left to "
                        "pair with",
                    )
                )
        for j, b in enumerate(lats):
            if j not in used_b:
                unpaired.append(
                    Unpaired(
                        path=b.path,
                        reason=f"no AP image of serial {unit} on {day.isoformat()} left to "
                        "pair with",
                    )
                )
    pairs.sort(key=lambda p: (p.serial, p.date, p.ap.acquired_at.replace(tzinfo=None), p.ap.path))
    unpaired.sort(key=lambda u: u.path)
    return Pairing(pairs=pairs, unpaired=unpaired)
