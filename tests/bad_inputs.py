"""Builders for the bad (and the patient-tagged) input files of tests/test_errors.py,
tests/test_privacy.py, tests/test_determinism.py and tests/test_fuzz.py.

Every builder writes small files quickly. The only real C-arm-like images are the sample fleet's
E0284 pair 1 (``sample_data/fleet``), re-tagged with pydicom; BB detection on a 1024 x 1024 image
takes seconds on a loaded machine, so :func:`memoise_detection` lets a test session detect each
distinct pixel array once (``detect_bbs`` is a pure function of its arguments; the loader, matcher,
calibration, registry and reports still run for real on every call).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import io
import json
import sqlite3
import struct
import zlib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FLEET = REPO / "sample_data" / "fleet"
SERIAL = "E0284"
FLEET_AP = FLEET / SERIAL / "20250305_1_AP.dcm"
FLEET_LAT = FLEET / SERIAL / "20250305_1_LAT.dcm"

#: distinctive patient / study identification values: none may ever appear in any output
PATIENT = {
    "PatientName": "QZXPRIVNAME^JANETTE",
    "PatientID": "QZXPID480517",
    "PatientBirthDate": "19370422",
    "OtherPatientIDs": "QZXOTHERID2291",
    "OtherPatientNames": "QZXOTHERNAME^ROSA",
    "PatientAddress": "QZX 17 PRIVATE LANE QZXTOWN",
    "PatientComments": "QZXCOMMENT ALLERGIC",
    "IssuerOfPatientID": "QZXISSUER",
    "AccessionNumber": "QZXACC7781",
    "StudyID": "QZXSTUDY55",
    "ReferringPhysicianName": "QZXREFDOC^HOUSE",
    "PerformingPhysicianName": "QZXPERFDOC^GREY",
    "OperatorsName": "QZXOPERATOR^BOB",
    "InstitutionName": "QZXINSTITUTE GENERAL",
    "InstitutionAddress": "QZX 1 HOSPITAL ROAD",
    "StationName": "QZXSTATION7",
    "PatientSex": "F",  # too short to search for; filled because real exports carry it
    "PatientAge": "087Y",
}
#: the values searched for (PatientSex is one letter; the rest are distinctive)
PATIENT_NEEDLES = sorted(v for k, v in PATIENT.items() if k != "PatientSex") + [
    "QZXPRIVNAME", "JANETTE", "QZX",
]


# ---- detection memo -------------------------------------------------------------------------

_DETECT_CACHE: dict[tuple, object] = {}


def memoise_detection(monkeypatch) -> None:
    """Patch ``carmcheck.image.detect.detect_bbs`` so each (pixels, options) is detected only once."""
    import carmcheck.image.detect

    real = carmcheck.image.detect.detect_bbs
    real = getattr(real, "__wrapped_real__", real)

    def detect_bbs(pixels, **kw):
        a = np.ascontiguousarray(pixels)
        key = (hashlib.sha256(a.tobytes()).hexdigest(), a.shape, str(a.dtype),
               repr(sorted(kw.items())))
        if key not in _DETECT_CACHE:
            _DETECT_CACHE[key] = real(pixels, **kw)
        return _DETECT_CACHE[key]

    detect_bbs.__wrapped_real__ = real  # type: ignore[attr-defined]
    monkeypatch.setattr(carmcheck.image.detect, "detect_bbs", detect_bbs)


# ---- real images, re-tagged -----------------------------------------------------------------


def retag(src: Path, dst: Path, *, set_tags: dict | None = None, delete: tuple[str, ...] = (),
          patient: dict | None = None) -> Path:
    """Copy DICOM ``src`` to ``dst`` with tags set / deleted (pixels untouched)."""
    import pydicom

    ds = pydicom.dcmread(src)
    for k, v in (patient or {}).items():
        setattr(ds, k, v)
    for k, v in (set_tags or {}).items():
        setattr(ds, k, v)
    for k in delete:
        if k in ds:
            delattr(ds, k)
    dst.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(dst, enforce_file_format=True)
    return dst


def tagged_pair(folder: Path, *, patient: dict | None = None, prefix: str = "") -> tuple[Path, Path]:
    """E0284's fleet pair 1 as ``folder/<prefix>ap.dcm`` and ``<prefix>lat.dcm`` with ``patient``."""
    return (retag(FLEET_AP, folder / f"{prefix}ap.dcm", patient=patient),
            retag(FLEET_LAT, folder / f"{prefix}lat.dcm", patient=patient))


# ---- small synthetic files ------------------------------------------------------------------


def small_dicom(path: Path, image: np.ndarray | None = None, *, view: str = "AP",
                serial: str = "BAD0001", transfer_syntax: str = "explicit") -> Path:
    """A valid little DICOM (128 x 128 unless ``image`` says otherwise) via carmcheck.synth.export."""
    from carmcheck.synth.export import AcquisitionTags, write_dicom

    if image is None:
        image = np.random.default_rng(1).integers(900, 1100, size=(128, 128)).astype(np.uint16)
    meta = AcquisitionTags(serial=serial, view=view, sid_mm=1000.0, source_patient_mm=650.0,
                           acquired_at=dt.datetime(2026, 1, 5, 9, 0, 0))
    return write_dicom(path, image, meta=meta, transfer_syntax=transfer_syntax)


def dicom_bytes(ds, *, implicit: bool = False) -> bytes:
    """Bytes of a pydicom dataset written as a DICOM file (preamble, file meta)."""
    from pydicom.dataset import FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian

    if getattr(ds, "file_meta", None) is None or "TransferSyntaxUID" not in ds.file_meta:
        fm = FileMetaDataset()
        fm.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.12.2"
        fm.MediaStorageSOPInstanceUID = "1.2.3.4"
        fm.TransferSyntaxUID = ImplicitVRLittleEndian if implicit else ExplicitVRLittleEndian
        ds.file_meta = fm
    if "SOPClassUID" not in ds:
        ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID
    if "SOPInstanceUID" not in ds:
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
    buf = io.BytesIO()
    ds.save_as(buf, enforce_file_format=True)
    return buf.getvalue()


def _png(path: Path, img: np.ndarray) -> Path:
    import cv2

    ok, enc = cv2.imencode(".png", img)
    assert ok
    path.write_bytes(enc.tobytes())
    return path


def _palette_png(path: Path, index: np.ndarray, palette: np.ndarray) -> Path:
    """An 8-bit palette (colour type 3) PNG, written by hand (OpenCV cannot write one)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    h, w = index.shape
    raw = b"".join(b"\x00" + index[r].astype(np.uint8).tobytes() for r in range(h))
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 3, 0, 0, 0))
        + chunk(b"PLTE", palette.astype(np.uint8).tobytes())
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )
    return path


def smooth_noise(shape=(256, 256), seed: int = 3) -> np.ndarray:
    """Anatomy-like smooth random texture, uint16 (no BBs)."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    a = gaussian_filter(rng.normal(size=shape), 6.0)
    a = (a - a.min()) / (np.ptp(a) or 1.0)
    return (800 + 2400 * a + rng.normal(0, 20, size=shape)).clip(0, 4095).astype(np.uint16)


def phantom_dict() -> dict:
    from carmcheck.match.phantom import default_phantom

    return json.loads(default_phantom().model_dump_json())


def tiff_header(w: int, h: int, *, big_endian: bool = False, pages: int = 1) -> bytes:
    """A TIFF whose directories announce w x h 16-bit pages, with (almost) no pixel data."""
    o = ">" if big_endian else "<"
    out = bytearray((b"MM" if big_endian else b"II") + struct.pack(o + "HI", 42, 8))
    for k in range(pages):
        entries = [(256, 4, w), (257, 4, h), (258, 3, 16), (259, 3, 1), (262, 3, 1), (273, 4, 0),
                   (277, 3, 1), (278, 4, h), (279, 4, w * h * 2)]
        start = len(out)
        nxt = start + 2 + 12 * len(entries) + 4 if k + 1 < pages else 0
        out += struct.pack(o + "H", len(entries))
        for tag, typ, val in entries:
            out += struct.pack(o + "HHI", tag, typ, 1) + (struct.pack(o + "HH", val, 0) if typ == 3
                                                         else struct.pack(o + "I", val))
        out += struct.pack(o + "I", nxt)
    return bytes(out) + b"\x00" * 64


def build_bad_files(root: Path) -> dict[str, Path]:
    """Write every bad input file of docs/errors.md into ``root``; returns name -> path.

    Names are the placeholders of the table (``{corrupt_dcm}`` etc.).
    """
    import pydicom
    from pydicom.dataset import Dataset
    from pydicom.encaps import encapsulate

    root.mkdir(parents=True, exist_ok=True)
    f: dict[str, Path] = {}
    good = small_dicom(root / "good_small.dcm")
    raw = good.read_bytes()
    f["good_small"] = good

    f["missing"] = root / "no_such_file.dcm"
    f["empty_dir"] = root / "empty_folder"
    f["empty_dir"].mkdir(exist_ok=True)
    (f["empty_dir"] / "notes.txt").write_text("not an image\n")

    # truncated: the header survives, the pixel data is cut
    f["truncated_dcm"] = root / "truncated.dcm"
    f["truncated_dcm"].write_bytes(raw[: len(raw) - 5000])
    # cut inside the header: the 'DICM' marker is there, the elements are not
    f["header_cut_dcm"] = root / "header_cut.dcm"
    f["header_cut_dcm"].write_bytes(raw[:200])
    # corrupt: an element length in the header overwritten with garbage
    ds = pydicom.dcmread(good)
    bad = bytearray(raw)
    marker = str(ds.Manufacturer).encode()
    k = bad.find(marker)
    assert k > 0
    bad[k - 2:k] = b"\xff\xff"  # the explicit-VR LO length of Manufacturer: 65535
    f["corrupt_dcm"] = root / "corrupt.dcm"
    f["corrupt_dcm"].write_bytes(bytes(bad))

    f["not_dicom_dcm"] = root / "report.dcm"
    f["not_dicom_dcm"].write_text("Patient QA report\nnot an image at all\n")
    f["not_image"] = root / "notes.txt"
    f["not_image"].write_text("hello\n")

    nopix = pydicom.dcmread(good)
    del nopix.PixelData
    f["no_pixels_dcm"] = root / "no_pixels.dcm"
    f["no_pixels_dcm"].write_bytes(dicom_bytes(nopix))

    # claims High-Throughput JPEG 2000 (its decoder, pylibjpeg-openjpeg, is not a dependency)
    htj = pydicom.dcmread(good)
    htj.PixelData = encapsulate([b"\xff\x4f\xff\x51" + b"\x00" * 64 + b"\xff\xd9"])
    htj["PixelData"].VR = "OB"
    htj.file_meta.TransferSyntaxUID = pydicom.uid.HTJ2KLossless
    f["htj2k_dcm"] = root / "htj2k.dcm"
    buf = io.BytesIO()
    htj.save_as(buf, enforce_file_format=True)
    f["htj2k_dcm"].write_bytes(buf.getvalue())

    # JPEG 2000 (a decoder is installed: pillow) whose fragment is garbage
    j2k = pydicom.dcmread(good)
    j2k.PixelData = encapsulate([b"\x00" * 100])
    j2k["PixelData"].VR = "OB"
    j2k.file_meta.TransferSyntaxUID = pydicom.uid.JPEG2000Lossless
    f["j2k_garbage_dcm"] = root / "j2k_garbage.dcm"
    j2k.save_as(f["j2k_garbage_dcm"], enforce_file_format=True)

    # a small RLE file announcing 1000 frames of 65535 x 65535 pixels
    bomb = pydicom.dcmread(good)
    bomb.compress(pydicom.uid.RLELossless, generate_instance_uid=False)
    bomb.Rows = bomb.Columns = 65535
    bomb.NumberOfFrames = 1000
    f["bomb_dcm"] = root / "bomb.dcm"
    bomb.save_as(f["bomb_dcm"], enforce_file_format=True)

    # TIFFs: one announcing 40000 x 30000 pixels in a few hundred bytes, one whose strips are missing
    f["bomb_tif"] = root / "bomb.tif"
    f["bomb_tif"].write_bytes(tiff_header(40000, 30000))
    f["cut_tif"] = root / "cut.tif"
    f["cut_tif"].write_bytes(tiff_header(600, 600))

    # more frames announced than stored
    multi = pydicom.dcmread(good)
    multi.NumberOfFrames = 4
    f["frames_mismatch_dcm"] = root / "frames_mismatch.dcm"
    f["frames_mismatch_dcm"].write_bytes(dicom_bytes(multi))

    # colour and palette PNGs of a scene without BBs (converted to grey, then no phantom)
    noise = smooth_noise()
    f["rgb_png"] = _png(root / "rgb.png", np.dstack([noise >> 4, noise >> 5, noise >> 4]).astype(np.uint8))
    pal = np.stack([np.arange(256), np.arange(256)[::-1], np.full(256, 90)], axis=1)
    f["palette_png"] = _palette_png(root / "palette.png", (noise >> 4).astype(np.uint8), pal)
    f["tiny_png"] = _png(root / "one_pixel.png", np.array([[128]], dtype=np.uint8))
    f["blank_png"] = _png(root / "blank.png", np.full((256, 256), 1000, dtype=np.uint16))
    f["white_png"] = _png(root / "white.png", np.full((256, 256), 65535, dtype=np.uint16))
    sat = noise.astype(np.uint16) * 16
    sat[:, : int(256 * 0.97)] = 65535  # 97 % of the field clipped at the top of the range
    f["saturated_png"] = _png(root / "saturated.png", sat)
    f["noise_png"] = _png(root / "anatomy.png", noise)
    f["corrupt_png"] = root / "corrupt.png"
    f["corrupt_png"].write_bytes(f["noise_png"].read_bytes()[:300])

    # phantom files
    def ph_file(name: str, data) -> Path:
        p = root / name
        p.write_text(data if isinstance(data, str) else json.dumps(data))
        return p

    d = phantom_dict()
    nan = json.loads(json.dumps(d))
    nan["bbs"][3]["xyz_mm"][1] = float("nan")
    f["ph_nan"] = ph_file("phantom_nan.json", nan)
    dup = json.loads(json.dumps(d))
    dup["bbs"][5]["id"] = dup["bbs"][2]["id"]
    f["ph_dup"] = ph_file("phantom_dup.json", dup)
    few = json.loads(json.dumps(d))
    few["bbs"] = few["bbs"][:4]
    f["ph_few"] = ph_file("phantom_few.json", few)
    f["ph_empty"] = ph_file("phantom_empty.json", "")
    f["ph_yaml_types"] = ph_file(
        "phantom_types.yaml",
        "name: yaml-phantom\nbbs:\n" + "".join(
            f"  - {{id: B{k}, xyz_mm: [{k}, 0, {k * k}], diameter_mm: {'big' if k == 2 else 2.0}}}\n"
            for k in range(8)),
    )
    f["ph_binary"] = root / "phantom_binary.json"
    f["ph_binary"].write_bytes(b"\x89\xff\xfe binary")
    f["ph_list"] = ph_file("phantom_list.yaml", "- 1\n- 2\n")
    other = json.loads(json.dumps(d))
    other["name"] = "another-phantom"
    f["ph_other"] = ph_file("phantom_other.json", other)
    # a YAML "billion laughs": aliases expanding to 10^9 BB entries
    laughs = "a: &a [{id: x, xyz_mm: [0, 0, 0], diameter_mm: 2}, {id: x, xyz_mm: [0, 0, 0], diameter_mm: 2}]\n"
    prev = "a"
    for k in "bcdefghij":
        laughs += f"{k}: &{k} [" + ", ".join([f"*{prev}"] * 10) + "]\n"
        prev = k
    laughs += f"name: bomb\nbbs: *{prev}\n"
    f["ph_bomb"] = ph_file("phantom_bomb.yaml", laughs)
    # two BBs closer than their radii (4 mm balls 0.52 mm apart)
    overlap = json.loads(json.dumps(d))
    overlap["bbs"][7]["xyz_mm"] = [v + 0.3 for v in overlap["bbs"][2]["xyz_mm"]]
    f["ph_overlap"] = ph_file("phantom_overlap.json", overlap)
    # symmetric with its sizes: a random half and its copy turned 180 deg about z
    half = d["bbs"][::2]
    sym = {"name": "symmetric", "bbs": [
        {"id": f"{b['id']}{side}", "xyz_mm": [s * b["xyz_mm"][0], s * b["xyz_mm"][1], b["xyz_mm"][2]],
         "diameter_mm": b["diameter_mm"]}
        for b in half for side, s in (("a", 1), ("b", -1))]}
    f["ph_symmetric"] = ph_file("phantom_symmetric.json", sym)
    f.update(planar_pair(root))
    return f


def planar_pair(root: Path) -> dict[str, Path]:
    """A coplanar phantom (30 BBs on a plate turned 45 deg about y, no declared views) and one
    rendered AP and one LAT image of it (serial PLN0001), 1024 x 1024 DICOM."""
    from datetime import datetime

    from carmcheck.geometry.projection import intrinsics, rotation_y
    from carmcheck.match.phantom import BB, Phantom
    from carmcheck.synth.export import AcquisitionTags, write_image
    from carmcheck.synth.fleet import NOMINAL_F_PX, view_pose
    from carmcheck.synth.render import RenderSettings, render

    rng = np.random.default_rng(45)
    pts: list[np.ndarray] = []
    while len(pts) < 30:
        p = np.array([*rng.uniform(-45, 45, 2), 0.0])
        if np.hypot(*p[:2]) <= 50 and all(np.linalg.norm(p - q) >= 13 for q in pts):
            pts.append(p)
    plate = rotation_y(np.pi / 4)
    ph = Phantom(name="plate", bbs=[
        BB(id=f"P{k + 1:02d}", xyz_mm=tuple(float(v) for v in plate @ p), diameter_mm=4.0 if k % 4 == 0 else 2.0)
        for k, p in enumerate(pts)])
    out = {"ph_coplanar": root / "phantom_plate.json"}
    out["ph_coplanar"].write_text(ph.model_dump_json())
    for k, view in enumerate(("AP", "LAT")):
        K = intrinsics(NOMINAL_F_PX[view], 511.5, 511.5)
        R, t = view_pose(view, source_iso_mm=650.0)
        r = render(ph, K, R, t, settings=RenderSettings(), rng=np.random.default_rng(46 + k))
        meta = AcquisitionTags(serial="PLN0001", view=view, sid_mm=round(float(K[0, 0]) * 0.21, 2),
                               source_patient_mm=650.0, acquired_at=datetime(2025, 6, 3, 9, 0, k),
                               shutter_centre_px=r.truth.field_centre_px, shutter_radius_px=490.0,
                               instance_number=k + 1)
        out[f"planar_{view.lower()}"] = write_image(root / f"plate_{view}.dcm", r.image, fmt="dicom", meta=meta)
    return out


# ---- registries -----------------------------------------------------------------------------


def registry_state(db: Path) -> dict:
    """Row counts of every table and the bytes' hash of the main file (and -wal)."""
    state: dict = {}
    for suffix in ("", "-wal"):
        p = Path(f"{db}{suffix}")
        # an empty -wal holds nothing (SQLite may leave one behind after a read)
        data = p.read_bytes() if p.exists() else b""
        state[f"sha{suffix}"] = hashlib.sha256(data).hexdigest() if data else None
    if db.is_file():
        conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            tables = [r[0] for r in conn.execute(
                "SELECT name FROM sqlite_master WHERE type='table' ORDER BY name")]
            for t in tables:
                state[t] = conn.execute(f'SELECT COUNT(*) FROM "{t}"').fetchone()[0]
        except sqlite3.DatabaseError:  # not a database: its bytes are the state
            pass
        finally:
            conn.close()
    return state


def dump_registry(db: Path) -> str:
    """Every row of every table (JSON columns included), as text, for searching."""
    conn = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        out = []
        tables = [r[0] for r in conn.execute(
            "SELECT name FROM sqlite_master WHERE type='table' ORDER BY name")]
        for t in tables:
            for row in conn.execute(f'SELECT * FROM "{t}"'):
                out.append(t + ": " + " | ".join(
                    v.decode("latin-1") if isinstance(v, bytes) else str(v) for v in row))
        return "\n".join(out)
    finally:
        conn.close()


def png_texts(data: bytes) -> list[str]:
    """The text of every tEXt / zTXt / iTXt chunk of a PNG (decompressed)."""
    out = []
    if not data.startswith(b"\x89PNG\r\n\x1a\n"):
        return out
    k = 8
    while k + 8 <= len(data):
        (n,) = struct.unpack(">I", data[k:k + 4])
        kind, body = data[k + 4:k + 8], data[k + 8:k + 8 + n]
        if kind == b"tEXt":
            out.append(body.decode("latin-1"))
        elif kind == b"zTXt":
            key, _, rest = body.partition(b"\x00")
            out.append(key.decode("latin-1") + " " + zlib.decompress(rest[1:]).decode("latin-1"))
        elif kind == b"iTXt":
            key, _, rest = body.partition(b"\x00")
            flag, rest = rest[0], rest[2:]
            _lang, _, rest = rest.partition(b"\x00")
            _tkey, _, text = rest.partition(b"\x00")
            out.append(key.decode("latin-1") + " " + (zlib.decompress(text) if flag else text).decode("utf-8", "replace"))
        k += 12 + n
    return out
