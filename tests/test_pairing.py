"""Pairing a folder of exports into AP/LAT pairs by serial and acquisition date."""

from __future__ import annotations

import datetime as dt

from hypothesis import given, settings
from hypothesis import strategies as st

from carmcheck.qa.pairing import FileInfo, pair_files, pairing_problem, partner_for


def _f(path, serial="E0284", view="AP", when="2026-03-01T10:00:00", sha=None, error=None):
    return FileInfo(
        path=path,
        serial=serial,
        view=view,
        acquired_at=dt.datetime.fromisoformat(when) if when else None,
        sha256=sha or path,
        error=error,
    )


def test_one_pair_per_serial_and_date():
    files = [
        _f("b/lat1.dcm", view="LAT", when="2026-03-01T10:01:00"),
        _f("b/ap1.dcm", view="AP", when="2026-03-01T10:00:00"),
        _f("b/ap2.dcm", view="AP", when="2026-04-01T09:00:00"),
        _f("b/lat2.dcm", view="LAT", when="2026-04-01T09:02:00"),
        _f("c/ap.dcm", serial="E1272", view="AP", when="2026-03-01T11:00:00"),
        _f("c/lat.dcm", serial="E1272", view="LAT", when="2026-03-01T11:00:30"),
    ]
    result = pair_files(files)
    assert [(p.serial, p.date.isoformat(), p.ap.path, p.lat.path) for p in result.pairs] == [
        ("E0284", "2026-03-01", "b/ap1.dcm", "b/lat1.dcm"),
        ("E0284", "2026-04-01", "b/ap2.dcm", "b/lat2.dcm"),
        ("E1272", "2026-03-01", "c/ap.dcm", "c/lat.dcm"),
    ]
    assert result.unpaired == []


def test_two_pairs_on_one_day_pair_by_time():
    files = [
        _f("ap_a.dcm", view="AP", when="2026-03-01T08:00:00"),
        _f("lat_b.dcm", view="LAT", when="2026-03-01T14:00:40"),
        _f("ap_b.dcm", view="AP", when="2026-03-01T14:00:00"),
        _f("lat_a.dcm", view="LAT", when="2026-03-01T08:01:00"),
    ]
    result = pair_files(files)
    assert [(p.ap.path, p.lat.path) for p in result.pairs] == [
        ("ap_a.dcm", "lat_a.dcm"),
        ("ap_b.dcm", "lat_b.dcm"),
    ]


def test_leftovers_are_listed_with_reasons():
    files = [
        _f("ap.dcm", view="AP"),
        _f("lat.dcm", view="LAT", when="2026-03-01T10:00:10"),
        _f("extra_ap.dcm", view="AP", when="2026-03-01T12:00:00"),
        _f("other_day.dcm", view="LAT", when="2026-03-02T10:00:00"),
        _f("noview.dcm", view=None),
        _f("noserial.dcm", serial=None),
        _f("nodate.dcm", when=None),
        _f("copy.dcm", view="AP", sha="ap.dcm"),
        _f("notes.txt", error="not a readable image (unknown format)"),
    ]
    result = pair_files(files)
    assert [(p.ap.path, p.lat.path) for p in result.pairs] == [("ap.dcm", "lat.dcm")]
    reasons = {u.path: u.reason for u in result.unpaired}
    assert reasons == {
        "copy.dcm": "same content as ap.dcm",
        "extra_ap.dcm": "no LAT image of serial E0284 on 2026-03-01 left to pair with",
        "nodate.dcm": "no acquisition date; check AP LAT by hand",
        "noserial.dcm": "no DeviceSerialNumber; give --serial",
        "noview.dcm": "view unknown (no PositionerPrimaryAngle); check AP LAT by hand",
        "notes.txt": "not a readable image (unknown format)",
        "other_day.dcm": "no AP image of serial E0284 on 2026-03-02 left to pair with",
    }


def test_serial_option_fills_missing_serials_only():
    files = [
        _f("ap.dcm", serial=None, view="AP"),
        _f("lat.dcm", serial=None, view="LAT"),
        _f("x_ap.dcm", serial="E1090", view="AP"),
    ]
    result = pair_files(files, serial="E2706")
    assert [(p.serial, p.ap.path) for p in result.pairs] == [("E2706", "ap.dcm")]
    assert [u.path for u in result.unpaired] == ["x_ap.dcm"]


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["E0284", "E1272", None]),
            st.sampled_from(["AP", "LAT", None]),
            st.integers(0, 3),  # day
            st.integers(0, 86399),  # second of the day
        ),
        max_size=14,
    )
)
def test_every_file_is_accounted_for_exactly_once(specs):
    files = [
        FileInfo(
            path=f"f{i:02d}.dcm",
            serial=s,
            view=v,
            acquired_at=dt.datetime(2026, 1, 1 + d) + dt.timedelta(seconds=sec),
            sha256=f"h{i}",
        )
        for i, (s, v, d, sec) in enumerate(specs)
    ]
    result = pair_files(files)
    used = [p.ap.path for p in result.pairs] + [p.lat.path for p in result.pairs]
    used += [u.path for u in result.unpaired]
    assert sorted(used) == sorted(f.path for f in files)
    for p in result.pairs:
        assert p.ap.view == "AP" and p.lat.view == "LAT"
        assert p.ap.serial == p.lat.serial
        assert p.ap.acquired_at.date() == p.lat.acquired_at.date() == p.date


def test_an_arrival_pairs_with_the_nearest_waiting_image_of_the_other_view():
    waiting = [
        _f("ap_a.dcm", view="AP", when="2026-03-01T08:00:00"),
        _f("ap_b.dcm", view="AP", when="2026-03-01T14:00:00"),
        _f("ap_c.dcm", serial="E1272", view="AP", when="2026-03-01T14:00:00"),
        _f("ap_d.dcm", view="AP", when="2026-03-02T14:00:00"),
        _f("lat_x.dcm", view="LAT", when="2026-03-01T14:00:00"),
    ]
    assert partner_for(_f("lat_b.dcm", view="LAT", when="2026-03-01T14:01:00"), waiting).path == "ap_b.dcm"
    assert partner_for(_f("lat_a.dcm", view="LAT", when="2026-03-01T08:00:50"), waiting).path == "ap_a.dcm"
    assert partner_for(_f("ap_e.dcm", view="AP", when="2026-03-01T13:00:00"), waiting).path == "lat_x.dcm"
    assert partner_for(_f("lat_y.dcm", view="LAT", when="2026-03-03T14:00:00"), waiting) is None
    assert partner_for(_f("lat_z.dcm", serial="E2706", view="LAT"), waiting) is None


def test_what_can_never_pair_says_why():
    assert pairing_problem(_f("a.dcm")) is None
    assert pairing_problem(_f("a.dcm", serial=None)) == "no DeviceSerialNumber"
    assert pairing_problem(_f("a.dcm", view=None)).startswith("view unknown")
    assert pairing_problem(_f("a.dcm", when=None)).startswith("no acquisition date")


@settings(max_examples=60, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["E0284", "E1272", "E1938"]),
            st.integers(0, 2),  # day
            st.integers(0, 20),  # slot of the day (an hour apart)
            st.integers(20, 120),  # LAT after AP, seconds
            st.booleans(),  # the LAT arrives first
        ),
        max_size=10, unique_by=lambda t: (t[0], t[1], t[2]),
    )
)
def test_pairing_on_arrival_finds_the_pairs_of_a_folder(specs):
    """Pairs taken an hour or more apart, sent pair after pair (either view first): pairing each
    image as it arrives gives exactly the pairs ``pair_files`` finds in the folder."""
    arrivals = []
    for i, (serial, day, slot, delay, lat_first) in enumerate(specs):
        t = dt.datetime(2026, 1, 1 + day, 6) + dt.timedelta(hours=slot)
        ap = FileInfo(path=f"p{i}_AP.dcm", serial=serial, view="AP", acquired_at=t, sha256=f"a{i}")
        lat = FileInfo(path=f"p{i}_LAT.dcm", serial=serial, view="LAT",
                       acquired_at=t + dt.timedelta(seconds=delay), sha256=f"l{i}")
        arrivals += [lat, ap] if lat_first else [ap, lat]
    waiting, pairs = [], set()
    for new in arrivals:
        partner = partner_for(new, waiting)
        if partner is None:
            waiting.append(new)
        else:
            waiting.remove(partner)
            ap, lat = (new, partner) if new.view == "AP" else (partner, new)
            pairs.add((ap.path, lat.path))
    assert waiting == []
    assert pairs == {(p.ap.path, p.lat.path) for p in pair_files(arrivals).pairs}
