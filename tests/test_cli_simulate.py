"""carmcheck simulate and the interim demo: exit codes, messages, the JSON contract, the plot."""

from __future__ import annotations

import json

import pytest

from carmcheck.cli import app

FAST = ["--trials", "3", "--focal-levels", "100,700", "--pp-levels", "20,200"]


def command_names():
    import typer

    group = typer.main.get_command(app)
    return sorted(group.commands)


def test_help_for_every_registered_command(runner):
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0 and "Exit codes" in res.stdout
    names = command_names()
    assert {"simulate", "demo"} <= set(names)
    for name in names:
        res = runner.invoke(app, [name, "--help"])
        assert res.exit_code == 0, (name, res.output)
        assert f"carmcheck {name}" in res.stdout


def test_simulate_help_explains_the_assumed_source_distance(runner):
    text = " ".join(runner.invoke(app, ["simulate", "--help"]).stdout.split())
    assert "The paper does not state it" in text and "74 of 500 points" in text


def test_json_contract(runner):
    res = runner.invoke(app, ["simulate", "--json", *FAST])
    assert res.exit_code == 0, res.output
    assert res.stderr == ""  # no progress bar, no notice
    doc = json.loads(res.stdout)  # stdout is exactly one JSON document
    assert list(doc) == ["kind", "points", "params", "levels"]
    assert doc["kind"] == "simulation" and isinstance(doc["points"], int) and doc["points"] == 82
    assert set(doc["params"]) >= {
        "f_ap_px", "f_lat_px", "width_px", "height_px", "pixel_spacing_mm", "cube_mm", "n_points",
        "edge_margin_px", "min_disparity_px", "source_iso_mm", "trials", "seed",
        "focal_levels_px", "pp_levels_px", "noise_px",
    }
    assert [(lv["focal_px"], lv["pp_px"]) for lv in doc["levels"]] == [
        (100.0, 20.0), (700.0, 20.0), (100.0, 200.0), (700.0, 200.0)
    ]
    for lv in doc["levels"]:
        assert set(lv) == {"focal_px", "pp_px", "trials", "failed", "rmse_mm", "reproj_px"}
        assert lv["trials"] == 3 and lv["failed"] == 0
        assert set(lv["rmse_mm"]) == {"mean", "std", "p95", "max"}
        assert set(lv["reproj_px"]) == {"AP", "LAT"}
        for view in ("AP", "LAT"):
            assert set(lv["reproj_px"][view]) == {"mean", "std"}
            assert isinstance(lv["reproj_px"][view]["mean"], float)
        assert 0 < lv["rmse_mm"]["mean"] <= lv["rmse_mm"]["p95"] <= lv["rmse_mm"]["max"]


def test_same_seed_gives_byte_identical_json(runner):
    a = runner.invoke(app, ["simulate", "--json", "--seed", "7", *FAST]).stdout
    b = runner.invoke(app, ["simulate", "--json", "--seed", "7", *FAST]).stdout
    c = runner.invoke(app, ["simulate", "--json", "--seed", "8", *FAST]).stdout
    assert a == b and a != c


def test_engines_agree_through_the_cli(runner):
    a = json.loads(runner.invoke(app, ["simulate", "--json", "--engine", "opencv", *FAST]).stdout)
    b = json.loads(runner.invoke(app, ["simulate", "--json", "--engine", "batched", *FAST]).stdout)
    assert (a["params"]["engine"], b["params"]["engine"]) == ("opencv", "batched")
    for la, lb in zip(a["levels"], b["levels"]):
        assert la["rmse_mm"]["mean"] == pytest.approx(lb["rmse_mm"]["mean"], abs=1e-4)
        assert la["reproj_px"]["LAT"]["mean"] == pytest.approx(lb["reproj_px"]["LAT"]["mean"], abs=1e-4)


def test_table_output(runner):
    res = runner.invoke(app, ["simulate", *FAST])
    assert res.exit_code == 0, res.output
    assert "Simulation study: 82 of 500 points kept, 3 trials per level, seed 0" in res.stdout
    assert "source-isocentre 400 mm (assumed; not stated in the paper)" in res.stdout
    lines = [ln.split() for ln in res.stdout.splitlines()]
    rows = [ln for ln in lines if ln and ln[0] in {"100", "700"}]
    assert [r[:2] for r in rows] == [["100", "20"], ["700", "20"], ["100", "200"], ["700", "200"]]
    assert all("±" in r[2] for r in rows)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trials", "0"], "Invalid value for '--trials': 0 is out of range; valid: an integer >= 1 and <= 1000000"),
        (["--trials", "abc"], "Invalid value for '--trials': 'abc' is not an integer; valid: an integer >= 1 and <= 1000000"),
        (["--f-ap-px", "0"], "Invalid value for '--f-ap-px': 0 is out of range; valid: a number > 0 px"),
        (["--f-lat-px", "nan"], "Invalid value for '--f-lat-px': 'nan' is not finite; valid: a number > 0 px"),
        (["--focal-levels", "100,abc"], "Invalid value for '--focal-levels': 'abc' is not a number; valid: comma-separated numbers >= 0 and below 4500 px, e.g. 100,200,300"),
        (["--focal-levels", "4500"], "Invalid value for '--focal-levels': 4500 is out of range; valid: comma-separated numbers >= 0 and below 4500 px"),
        (["--focal-levels", "100,,200"], "Invalid value for '--focal-levels': '100,,200' has an empty item; valid: comma-separated numbers >= 0 and below 4500 px, e.g. 100,200,300"),
        (["--pp-levels", "-5"], "Invalid value for '--pp-levels': -5 is out of range; valid: comma-separated numbers >= 0"),
        (["--pp-levels", "20,20"], "Invalid value for '--pp-levels': 20 is listed twice; valid: comma-separated numbers >= 0, each once"),
        (["--source-iso-mm", "70"], "Invalid value for '--source-iso-mm': 70 is out of range; valid: a number > 75 mm"),
        (["--n-points", "5"], "Invalid value for '--n-points': 5 is out of range; valid: an integer >= 6 and <= 1000000"),
        (["--noise-px", "-1"], "Invalid value for '--noise-px': -1 is out of range; valid: a number >= 0 px and <= 5 px"),
        (["--noise-px", "5.5"], "Invalid value for '--noise-px': 5.5 is out of range; valid: a number >= 0 px and <= 5 px"),
        (["--seed", "-1"], "Invalid value for '--seed': -1 is out of range; valid: an integer >= 0 and <= 9223372036854775807"),
        (["--plot", "out.jpg"], "Invalid value for '--plot': 'out.jpg' does not end in .png; valid: a FILE.png path"),
        (["--engine", "gpu"], "Invalid value for '--engine': 'gpu' is not an engine; valid: batched or opencv"),
        (["--jobs", "0"], "Invalid value for '--jobs': 0 is out of range; valid: an integer >= 1 and <= 256"),
        (["--xyzzy"], "No such option: --xyzzy"),  # a name no option resembles (click suggests near ones)
    ],
)
def test_bad_options_exit_2_with_one_line(runner, args, message):
    res = runner.invoke(app, ["simulate", *args])
    assert res.exit_code == 2, res.output
    assert res.stdout == ""
    assert res.stderr == f"carmcheck simulate: usage error: {message} (see 'carmcheck simulate --help')\n"


def test_geometry_keeping_too_few_points_exits_3(runner):
    res = runner.invoke(app, ["simulate", "--edge-margin-px", "500", "--trials", "1"])
    assert res.exit_code == 3
    assert res.stderr == (
        "carmcheck: error: the geometry keeps 0 of 500 points, at least 6 are needed; increase "
        "--n-points or --source-iso-mm, or lower --edge-margin-px or --min-disparity-px\n"
    )


def test_levels_where_every_trial_fails_exit_3_after_the_output(runner):
    # a +-3000 px principal-point error leaves PnP residuals over the limits in every trial
    res = runner.invoke(
        app, ["simulate", "--json", "--trials", "3", "--focal-levels", "100", "--pp-levels", "20,3000"]
    )
    assert res.exit_code == 3
    doc = json.loads(res.stdout)  # the result is still written, with nulls for the empty level
    assert doc["levels"][1]["failed"] == 3 and doc["levels"][1]["rmse_mm"]["mean"] is None
    assert doc["levels"][0]["failed"] == 0
    assert res.stderr.splitlines()[-1] == (
        "carmcheck: error: every trial of 1 level(s) failed (±100/±3000 px), so they have no "
        "statistics; the PnP residual checks reject fits worse than 10 px RMS or 30 px at any "
        "point; use smaller --focal-levels/--pp-levels"
    )


def test_plot_writes_a_png(runner, tmp_path):
    out = tmp_path / "fig.png"
    res = runner.invoke(app, ["simulate", "--json", "--plot", str(out), *FAST])
    assert res.exit_code == 0, res.output
    json.loads(res.stdout)  # the plot notice goes to stderr, not into the JSON
    assert res.stderr == f"carmcheck: wrote {out}\n"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    missing = tmp_path / "nope" / "fig.png"
    res = runner.invoke(app, ["simulate", "--plot", str(missing), *FAST])
    assert res.exit_code == 2 and "does not exist" in res.stderr


def test_without_the_compiled_kernel_the_study_runs_on_the_opencv_engine(runner, monkeypatch):
    """An installation without a C compiler has no kernel: the default engine says so and falls back."""
    import carmcheck.cli.simulate as sim

    monkeypatch.setattr(sim, "kernel_built", lambda: False)
    res = runner.invoke(app, ["simulate", "--json", *FAST])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["params"]["engine"] == "opencv"
    assert res.stderr == (
        "carmcheck: the batched engine was not built (no C compiler when carmcheck was installed); "
        "the study runs on the per-trial OpenCV engine, about 100x slower: reinstall with a C "
        "compiler for the fast engine\n"
    )
    res = runner.invoke(app, ["simulate", "--engine", "batched", *FAST])
    assert res.exit_code == 2
    assert "the batched engine is not available in this build" in res.stderr


def test_the_kernel_is_built_here():
    """CI builds the package with a compiler: the fast engine must be the one the tests exercise."""
    import carmcheck.cli.simulate as sim

    assert sim.kernel_built()
