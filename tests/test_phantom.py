"""The phantom model, its loader and errors, the default phantom's design, `carmcheck phantom`."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from carmcheck.cli import app
from carmcheck.errors import InputError
from carmcheck.synth.fleet import (
    NOMINAL_F_PX,
    design_default_phantom,
    fleet_spec,
    projected_gaps_px,
    view_pose,
)
from carmcheck.geometry.projection import intrinsics
from carmcheck.match.phantom import (
    CoplanarPhantomWarning,
    Phantom,
    default_phantom,
    default_phantom_path,
    load_phantom,
    parse_phantom,
)

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture(scope="module")
def ph() -> Phantom:
    return default_phantom()


def _default_dict() -> dict:
    return json.loads(default_phantom_path().read_text())


# --- the default phantom ------------------------------------------------------------------------


def test_default_phantom_is_a_size_coded_3d_phantom(ph):
    assert len(ph.bbs) >= 32
    sizes = sorted(set(ph.diameters_mm.tolist()))
    assert sizes == [2.0, 4.0]
    assert (ph.diameters_mm == 4.0).sum() == 12 and (ph.diameters_mm == 2.0).sum() == 24
    assert ph.body is not None and ph.body.material == "acrylic"
    assert all(bb.material == "steel" for bb in ph.bbs)
    # strongly non-coplanar: the thinnest direction of the BB cloud is still tens of mm thick
    sv = np.linalg.svd(ph.xyz_mm - ph.xyz_mm.mean(axis=0), compute_uv=False) / math.sqrt(len(ph.bbs))
    assert sv[-1] > 15.0
    # every BB sits inside the body with room to drill
    half = np.asarray(ph.body.size_mm) / 2
    assert np.all(np.abs(ph.xyz_mm) + ph.diameters_mm[:, None] / 2 < half - 5.0)


def test_default_phantom_has_no_symmetry(ph):
    """Each BB's (size, sorted distances to the others) signature differs from every other BB's,
    so no rigid motion or reflection other than the identity maps the phantom onto itself."""
    X, d = ph.xyz_mm, ph.diameters_mm
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    sig = np.sort(D, axis=1)[:, 1:]
    n = len(X)
    closest = min(
        np.abs(sig[i] - sig[j]).max() for i in range(n) for j in range(i + 1, n) if d[i] == d[j]
    )
    assert closest > 1.0  # mm: far above any manufacturing or detection error


def test_default_phantom_is_reproducible_from_its_design(ph):
    # the file adds the nominal beams of docs/conventions.md to the designed BBs
    assert {v: b.beam for v, b in ph.views.items()} == {"AP": (0.0, 0.0, 1.0), "LAT": (1.0, 0.0, 0.0)}
    assert design_default_phantom().model_copy(update={"views": ph.views}) == ph
    assert design_default_phantom().sha256() == ph.sha256()  # the views do not change the hash
    assert (REPO / "sample_data" / "phantoms" / "default.json").read_bytes() == (
        default_phantom_path().read_bytes()
    )


def test_default_bbs_project_apart_at_every_sample_pose(ph):
    c = 511.5
    for view in ("AP", "LAT"):
        R, t = view_pose(view)
        g = projected_gaps_px(ph, intrinsics(NOMINAL_F_PX[view], c, c), R, t)
        assert g.min() >= 2.5  # the design rule: gap >= 2.5 larger diameters at the nominal pose
    worst = np.inf
    for unit in fleet_spec(ph).units:
        for pair in unit.pairs:
            for view in ("AP", "LAT"):
                R, t = view_pose(view, source_iso_mm=unit.source_iso_mm, placement=pair.placement)
                worst = min(worst, projected_gaps_px(ph, unit.intrinsics(view).K(), R, t).min())
    assert worst > 0.5  # never touching: at least half a diameter of background between shadows


def test_projected_gaps_detect_an_overlap():
    bbs = [{"id": f"B{i}", "xyz_mm": [10.0 * i, 5.0 * (i % 2), 3.0 * i], "diameter_mm": 2.0}
           for i in range(6)]
    bbs.append({"id": "B6", "xyz_mm": [0.5, 0.0, 30.0], "diameter_mm": 2.0})  # behind B0 in AP
    p = Phantom.model_validate({"name": "x", "bbs": bbs})
    R, t = view_pose("AP")
    g = projected_gaps_px(p, intrinsics(4800, 511.5, 511.5), R, t)
    assert g[0, 6] < 0 and g.min() < 0


# --- loader and errors --------------------------------------------------------------------------


def _write(tmp_path: Path, data: dict, name: str = "p.json") -> Path:
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


def _bad_cases():
    d = _default_dict()
    dup = json.loads(json.dumps(d))
    dup["bbs"][5]["id"] = dup["bbs"][2]["id"]
    nan = json.loads(json.dumps(d))
    nan["bbs"][3]["xyz_mm"][1] = float("nan")
    inf = json.loads(json.dumps(d))
    inf["bbs"][7]["xyz_mm"][2] = float("inf")
    zero = json.loads(json.dumps(d))
    zero["bbs"][4]["diameter_mm"] = 0
    neg = json.loads(json.dumps(d))
    neg["bbs"][9]["diameter_mm"] = -2.0
    few = json.loads(json.dumps(d))
    few["bbs"] = few["bbs"][:5]
    overlap = json.loads(json.dumps(d))
    overlap["bbs"][7]["xyz_mm"] = [v + 0.3 for v in overlap["bbs"][2]["xyz_mm"]]
    ap_only = json.loads(json.dumps(d))
    ap_only["views"] = {"AP": {"beam": [0, 0, 1]}}
    close = json.loads(json.dumps(d))
    close["views"] = {"AP": {"beam": [0, 0, 1]}, "LAT": {"beam": [0, 0.17, 1]}}
    zero_beam = json.loads(json.dumps(d))
    zero_beam["views"] = {"AP": {"beam": [0, 0, 0]}, "LAT": {"beam": [1, 0, 0]}}
    return {
        "duplicate": (dup, "BB #6 (id 'L03'), field 'id': duplicate of the id of BB #3"),
        "nan": (nan, "BB #4 (id 'L04'), field 'xyz_mm': coordinates must be finite numbers"),
        "inf": (inf, "BB #8 (id 'L08'), field 'xyz_mm': coordinates must be finite numbers"),
        "zero": (zero, "BB #5 (id 'L05'), field 'diameter_mm': must be a positive number of millimetres"),
        "negative": (neg, "BB #10 (id 'L10'), field 'diameter_mm': must be a positive number of millimetres"),
        "few": (few, "field 'bbs': has 5 BBs; at least 6 are needed"),
        "overlap": (overlap, "BB #8 (id 'L08'), field 'xyz_mm': 0.52 mm from BB #3 (id 'L03'), closer than "
                             "their radii (4.00 mm together): the balls would overlap"),
        "one view": (ap_only, "field 'views': declares AP; declare the beams of both AP and LAT"),
        "views alike": (close, "field 'views': the AP and LAT beams are 10 degrees apart; at least 45 are "
                               "needed to tell the views apart"),
        "zero beam": (zero_beam, "field 'views.AP.beam': must be a finite, non-zero direction [x, y, z]"),
    }


@pytest.mark.parametrize("case", list(_bad_cases()))
def test_validate_reports_each_bad_case_with_exit_3(tmp_path, case):
    data, detail = _bad_cases()[case]
    path = _write(tmp_path, data)
    with pytest.raises(InputError):
        load_phantom(path)
    res = runner.invoke(app, ["phantom", "validate", str(path)])
    assert res.exit_code == 3
    assert res.stdout == ""
    assert res.stderr == (
        f"carmcheck: error: phantom file {path}: {detail}; fix the file (docs/phantom.md)\n"
    )


def test_validate_default_phantom_and_yaml(tmp_path):
    res = runner.invoke(app, ["phantom", "validate", str(default_phantom_path())])
    assert res.exit_code == 0, res.stderr
    assert res.stdout.startswith("valid: 36 BBs (12 x 4 mm, 24 x 2 mm), non-coplanar, extent ")
    assert res.stdout.splitlines()[1:] == [
        "views: AP beam (0, 0, 1), LAT beam (1, 0, 0)",
        "symmetries (every BB on a BB within 0.5 mm): none",
        "near-symmetries (at least 75 % of the BBs on BBs within 0.5 mm): none",
    ]
    assert res.stderr == ""
    import yaml

    y = tmp_path / "p.yaml"
    y.write_text(yaml.safe_dump(_default_dict()))
    assert load_phantom(y) == default_phantom()


def test_coplanar_phantom_validates_with_one_warning_line(tmp_path):
    d = _default_dict()
    for bb in d["bbs"]:
        bb["xyz_mm"][2] = 0.0
    path = _write(tmp_path, d)
    with pytest.warns(CoplanarPhantomWarning):
        load_phantom(path)
    res = runner.invoke(app, ["phantom", "validate", str(path)])
    assert res.exit_code == 0
    assert res.stdout.startswith("valid: 36 BBs (12 x 4 mm, 24 x 2 mm), coplanar, ")
    assert res.stderr == (
        f"carmcheck: warning: {path}: phantom 'carmcheck-default': all BBs are coplanar; calibration "
        "needs depth, which one image of a plane cannot give: calibrate needs several images per view "
        "at different tilts\n"
    )


def test_validate_missing_and_unparsable_files(tmp_path):
    res = runner.invoke(app, ["phantom", "validate", str(tmp_path / "nope.json")])
    assert res.exit_code == 3
    assert res.stderr.startswith(f"carmcheck: error: cannot read phantom file {tmp_path / 'nope.json'}")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    res = runner.invoke(app, ["phantom", "validate", str(bad)])
    assert res.exit_code == 3
    assert res.stderr.startswith(f"carmcheck: error: phantom file {bad} is not valid JSON: ")
    res = runner.invoke(app, ["phantom", "validate"])
    assert res.exit_code == 2


def test_show_table_and_json():
    res = runner.invoke(app, ["phantom", "show"])
    assert res.exit_code == 0, res.stderr
    for bb in default_phantom().bbs:
        assert f" {bb.id} " in res.stdout
    assert "carmcheck-default: 36 BBs (12 x 4 mm, 24 x 2 mm)" in res.stdout
    assert "views: AP beam (0, 0, 1), LAT beam (1, 0, 0)" in res.stdout
    assert "symmetries (every BB on a BB within 0.5 mm): none" in res.stdout
    res = runner.invoke(app, ["phantom", "show", "--json"])
    assert res.exit_code == 0
    data = json.loads(res.stdout)
    assert data.pop("symmetries") == {"tol_mm": 0.5, "with_sizes": [], "geometry_only": [], "near_fraction": 0.75,
                                      "near": []}
    assert Phantom.model_validate(data) == default_phantom()


# --- views, symmetries ---------------------------------------------------------------------------


def test_declared_views_and_the_hash():
    d = _default_dict()
    d["views"] = {"AP": {"beam": [0, 2, 0]}, "LAT": {"beam": [-1, 0, 0]}}
    ph = parse_phantom(json.dumps(d), fmt="json")
    assert np.allclose(ph.beam("AP"), [0, 1, 0]) and np.allclose(ph.beam("LAT"), [-1, 0, 0])
    # the beams label the views of the same BBs: the registry's hash of the geometry stays
    assert ph.sha256() == default_phantom().sha256() and ph != default_phantom()
    del d["views"]
    assert parse_phantom(json.dumps(d), fmt="json").beam("AP") is None


def _designed(tmp_path, ph) -> Path:
    p = tmp_path / f"{ph.name}.json"
    p.write_text(ph.model_dump_json())
    return p


def test_validate_warns_when_only_the_sizes_break_a_symmetry(tmp_path):
    import phantom_designs as pd

    path = _designed(tmp_path, pd.helix_4_large())
    res = runner.invoke(app, ["phantom", "validate", str(path)])
    assert res.exit_code == 0, res.stderr
    assert res.stdout.splitlines()[1:] == [
        "views: not declared (the view of an image comes from its tags or --view)",
        "symmetry of the positions within 0.5 mm, broken by the sizes: 2-fold axis (1.00, 0.00, 0.00) through "
        "(0.0, 0.0, 0.0) mm (8 of 32 BBs land on a BB of another size)",
        "near-symmetries (at least 75 % of the BBs on BBs within 0.5 mm): 32; the largest, a 22.5 deg screw about "
        "(0.00, 0.00, -1.00) through (0.0, 0.0, 0.0) mm, 3.0 mm along it, puts 31 of 32 BBs on BBs, 8 of them "
        "on a BB of another size",
    ]
    assert res.stderr.splitlines() == [
        f"carmcheck: warning: {path}: phantom 'helix-4-large': only the BB sizes break its symmetry, a 2-fold "
        "rotation (180 deg) about (1.00, 0.00, 0.00) through (0.0, 0.0, 0.0) mm: every view relies on the BBs "
        "it moves onto a BB of another size being visible (8 of them: H03, H05, H10, H13, H20, H23, ...)",
        f"carmcheck: warning: {path}: phantom 'helix-4-large': only the BB sizes break 32 near-symmetries, the "
        "largest a 22.5 deg screw about (0.00, 0.00, -1.00) through (0.0, 0.0, 0.0) mm, 3.0 mm along it "
        "putting 31 of its 32 BBs on BBs: every view relies on the BBs it moves onto a BB of another size being "
        "visible (8 of them: H03, H04, H10, H11, H20, H21, ...)",
    ]
    res = runner.invoke(app, ["phantom", "validate", "--json", str(path)])
    assert res.exit_code == 0
    out = json.loads(res.stdout)
    assert out["valid"] and out["bbs"] == 32 and out["views"] is None and len(out["warnings"]) == 2
    sym = out["symmetries"]["geometry_only"]
    assert [(s["kind"], s["order"], s["mapped"], s["size_breaks"]) for s in sym] == [("rotation", 2, 32, 8)]


def test_a_phantom_symmetric_with_its_sizes_is_refused(tmp_path):
    from match_cases import symmetric_phantom

    path = _designed(tmp_path, symmetric_phantom(np.random.default_rng(5)))
    for cmd in (["phantom", "validate", str(path)], ["phantom", "show", str(path)]):
        res = runner.invoke(app, cmd)
        assert res.exit_code == 3 and res.stdout == ""
        assert res.stderr.startswith(
            f"carmcheck: error: phantom file {path}: phantom 'symmetric-z' is symmetric: a 2-fold rotation (180 "
            "deg) about (0.00, 0.00, 1.00) through (0.0, 0.0, "
        )
        assert res.stderr.endswith(
            "mm puts every BB on a BB of its size (B01a on B01b, ...), so no image can tell the two assignments "
            "apart; use a phantom without this symmetry, or give its BBs different sizes (docs/phantom.md)\n"
        )


# --- fuzz: only a Phantom or an InputError ------------------------------------------------------


def _only_phantom_or_input_error(text: str, fmt: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", CoplanarPhantomWarning)
        try:
            out = parse_phantom(text, fmt=fmt, source="fuzz")
        except InputError as exc:
            assert "\n" not in str(exc)
            return
    assert isinstance(out, Phantom)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(text=st.text(max_size=300), fmt=st.sampled_from(["json", "yaml"]))
def test_parse_phantom_fuzz_random_text(text, fmt):
    _only_phantom_or_input_error(text, fmt)


_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-10**30, 10**30),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
)
_bb = st.fixed_dictionaries(
    {"id": st.one_of(st.text(max_size=3), _scalars),
     "xyz_mm": st.one_of(st.lists(_scalars, max_size=4), st.lists(st.floats(allow_nan=True), min_size=3, max_size=3))},
    optional={"diameter_mm": _scalars, "material": st.sampled_from(["steel", "gold", 3])},
)


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=st.fixed_dictionaries(
        {"name": st.one_of(st.text(max_size=4), _scalars), "bbs": st.one_of(st.lists(_bb, max_size=9), _scalars)},
        optional={"body": st.one_of(_scalars, st.fixed_dictionaries({"size_mm": st.lists(_scalars, max_size=3)})),
                  "extra": _scalars},
    ),
    fmt=st.sampled_from(["json", "yaml"]),
)
def test_parse_phantom_fuzz_structured(data, fmt):
    if fmt == "json":
        text = json.dumps(data)
    else:
        import yaml

        text = yaml.safe_dump(data)
    _only_phantom_or_input_error(text, fmt)


def test_huge_coordinates_are_an_input_error():
    d = _default_dict()
    d["bbs"][0]["xyz_mm"] = [1e308, -1e308, 1e308]
    with pytest.raises(InputError, match=r"BB #1 \(id 'L01'\), field 'xyz_mm': coordinates must be within"):
        parse_phantom(json.dumps(d), fmt="json")
