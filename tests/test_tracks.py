"""Track loading: real exports from ../shared, built-ins, and bad files."""

import numpy as np
import pytest

from services.road.tracks import BUILTIN, CIRCUIT_SEGMENTS, TrackError, builtin_track, get_track, load_track, save_track


def test_livic_loads(livic_path):
    t = load_track(livic_path)
    assert t.length == pytest.approx(3389.5)
    assert t.curvature.min() == pytest.approx(-0.021, abs=1e-3)
    assert t.curvature.max() == pytest.approx(0.0377, abs=1e-4)


def test_scaner_export_repeated_points(scaner_path):
    t = load_track(scaner_path)
    assert np.all(np.diff(t.s) > 0)
    assert np.all(np.isfinite(t.curvature)) and np.all(np.isfinite(t.curvature_at(np.linspace(0, t.length, 5000))))
    assert any("repeated" in n for n in t.notes)


def test_builtins():
    for name in BUILTIN:
        t = builtin_track(name)
        assert t.length > 0 and np.all(np.diff(t.s) > 0)
    c = builtin_track("circuit")
    arcs = sorted({abs(k0) for (_, k0, k1) in CIRCUIT_SEGMENTS if k0 == k1 and k0 != 0})
    assert arcs[0] == 0.002 and arcs[-1] == 0.038
    assert np.max(np.abs(c.curvature)) == pytest.approx(0.038)
    assert np.count_nonzero(np.abs(c.curvature) > 0.03) * 0.5 >= 50  # one tight bend, >= 50 m long
    # geometry consistent with curvature: heading derivative equals curvature
    dh = np.diff(c.heading) / np.diff(c.s)
    np.testing.assert_allclose(dh, 0.5 * (c.curvature[1:] + c.curvature[:-1]), atol=1e-12)
    # a constant-radius arc closes on itself: R = 100 m bend positions lie on a circle
    b = builtin_track("bend")
    arc = (b.s > 160) & (b.s < 540)
    xs, ys = b.x[arc], b.y[arc]
    cx, cy = xs - 100 * np.sin(b.heading[arc]), ys + 100 * np.cos(b.heading[arc])
    assert np.ptp(cx) < 1e-3 and np.ptp(cy) < 1e-3


def test_curvature_at_and_preview():
    b = builtin_track("bend")
    assert b.curvature_at(0.0) == 0.0
    assert b.curvature_at(300.0) == pytest.approx(0.01)
    assert b.curvature_at(125.0) == pytest.approx(0.005)
    assert b.curvature_at(10_000.0) == 0.0  # straight past the end
    pv = b.preview([100.0, 200.0], [0.0, 25.0, 50.0])
    assert pv.shape == (2, 3)
    assert pv[0, 2] == pytest.approx(0.01)


def test_round_trip(tmp_path):
    c = builtin_track("circuit")
    save_track(c, tmp_path / "c.csv")
    back = load_track(tmp_path / "c.csv")
    np.testing.assert_allclose(back.curvature, c.curvature, atol=1e-9)


@pytest.mark.parametrize("body, needle", [
    ("", "is empty"),
    ("# only a comment\n", "is empty"),
    ("s,x,y,heading\n0,0,0,0\n1,1,0,0\n", "missing column(s) curvature"),
    ("s,x,y,heading,curvature\n0,0,0,0,0\n1,1,0,0,abc\n", "line 3: column 'curvature' is not a number: 'abc'"),
    ("s,x,y,heading,curvature\n0,0,0,0,0\n1,1,0,0,nan\n", "line 3: column 'curvature' is not finite"),
    ("s,x,y,heading,curvature\n0,0,0,0,0\n2,1,0,0,0\n1,2,0,0,0\n", "line 4: s decreases (2.0 then 1.0)"),
    ("s,x,y,heading,curvature\n0,0,0,0,0\n", "at least 2 data rows"),
    ("s,x,y,heading,curvature\n0,0,0,0,0\n1,1,0\n", "line 3: 3 values, expected 5"),
])
def test_bad_files_name_line_and_field(tmp_path, body, needle):
    f = tmp_path / "t.csv"
    f.write_text(body)
    with pytest.raises(TrackError) as err:
        load_track(f)
    assert needle in str(err.value)


def test_unknown_track():
    with pytest.raises(TrackError, match="neither a built-in"):
        get_track("oval")
