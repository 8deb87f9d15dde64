"""The identified model travels on ident/model as a typed message: to_message / from_message are
lossless (every array bit-exact, dicts equal), a model built from the message simulates
identically, bad messages are errors naming the field, and a model reference resolves in memory."""

from __future__ import annotations

import json

import numpy as np
import pytest

from schemas import ident_pb2
from services.identification.modelfile import (ModelFileError, from_message, load_model, model_ref, to_message,
                                               _jsonable)
from services.identification.oe import OEModel, identify


def _wire(msg):
    return ident_pb2.IdentifiedModel.FromString(msg.SerializeToString())


@pytest.fixture(scope="module")
def fitted() -> OEModel:
    """A model identified from data (covariances, FIT, sigma, initial conditions, diagnostics)."""
    rng = np.random.default_rng(3)
    true = OEModel(outputs=("driver_torque", "yaw_rate"), sections=[np.array([3.0, 9.0])],
                   coeffs=np.array([[2.0, 0.5], [1.0, -0.3]]), dt=0.01)
    u = np.convolve(rng.standard_normal(3000), np.ones(20) / 20, "same") * 0.01
    y = true.simulate(u)
    outs = {o: y[:, i] + 1e-4 * rng.standard_normal(u.size) for i, o in enumerate(true.outputs)}
    return identify(u, outs, 0.01, order=2, starts=2,
                    provenance={"source": "rec.mcap", "sha256": "ab" * 32, "t_start": 1.5, "t_end": 31.49,
                                "software_version": "ecopilot 0.1.0", "samples": 3000, "notes": ["x"]})


def _assert_same(a: OEModel, b: OEModel) -> None:
    assert a.outputs == b.outputs and a.dt == b.dt
    assert len(a.sections) == len(b.sections)
    assert all(np.array_equal(x, y) for x, y in zip(a.sections, b.sections))
    assert np.array_equal(a.coeffs, b.coeffs)
    for x, y in ((a.cov, b.cov), (a.cov_naive, b.cov_naive), (a.ic, b.ic)):
        assert (x is None and y is None) or np.array_equal(x, y)
    assert a.fit == b.fit and a.fit_identification == b.fit_identification and a.sigma == b.sigma
    assert a.provenance == b.provenance


def test_round_trip_of_an_identified_model_is_exact(fitted):
    assert fitted.cov is not None and fitted.ic is not None and fitted.fit and fitted.info
    msg = to_message(fitted, model_id="feedforward-sim", version=3)
    back = from_message(_wire(msg))
    _assert_same(fitted, back)
    assert back.info == json.loads(json.dumps(_jsonable(fitted.info)))   # diagnostics: as JSON
    # the typed fields a reader of the recording sees
    assert msg.order == 2 and msg.continuous and msg.input == "curvature" and msg.sample_time == 0.01
    assert list(msg.denominator) == fitted.denominator.tolist()
    assert [list(o.numerator) for o in msg.outputs] == fitted.numerators.tolist()
    assert list(msg.fits) == [fitted.fit[o] for o in fitted.outputs]
    assert np.array_equal(np.reshape(msg.pole_sd, (2, 2)), fitted.pole_sd())
    pv = msg.provenance
    assert (pv.source, pv.sha256, pv.t_start, pv.t_end, pv.software_version) == (
        "rec.mcap", "ab" * 32, 1.5, 31.49, "ecopilot 0.1.0")
    assert json.loads(pv.extra_json) == {"samples": 3000, "notes": ["x"]}
    assert msg.source == "rec.mcap"


def test_a_model_from_the_message_simulates_identically(fitted):
    back = from_message(_wire(to_message(fitted)))
    u = np.sin(np.linspace(0, 20, 1500)) * 0.02
    assert np.array_equal(fitted.simulate(u), back.simulate(u))
    ic = fitted.ic[:, :fitted.order]
    assert np.array_equal(fitted.simulate(u, ic=ic), back.simulate(u, ic=ic))
    assert np.array_equal(fitted.ss().A, back.ss().A)


def test_round_trip_of_a_bare_model_keeps_absent_fields_absent():
    m = OEModel(outputs=("a", "b"), sections=[np.array([2.0]), np.array([1.0, 4.0])],
                coeffs=np.array([[1.0, 0.1, -0.2], [0.0, 3.0, 1.0 / 3.0]]), dt=0.02, fit={"a": 91.5})
    back = from_message(_wire(to_message(m)))
    _assert_same(m, back)
    assert back.cov is None and back.ic is None and back.sigma == {} and back.info == {} and back.provenance == {}


def _bad(**change):
    m = OEModel(outputs=("driver_torque",), sections=[np.array([3.0, 9.0])], coeffs=np.array([[2.0, 0.5]]), dt=0.01)
    msg = to_message(m, model_id="p", version=1)
    for k, v in change.items():
        if k == "coeffs":
            del msg.outputs[0].section_coefficients[:]
            msg.outputs[0].section_coefficients.extend(v)
        elif k == "sections":
            del msg.sections[:]
            msg.sections.add().coefficients.extend(v)
        else:
            setattr(msg, k, v)
    return msg


@pytest.mark.parametrize("change, match", [
    ({"continuous": False}, "continuous is false"),
    ({"sample_time": 0.0}, "sample_time must be a number > 0, got 0.0"),
    ({"input": "speed"}, "input 'speed'"),
    ({"coeffs": [1.0]}, "output 'driver_torque': section_coefficients must be 2 finite numbers"),
    ({"coeffs": [1.0, float("nan")]}, "section_coefficients must be 2 finite numbers"),
    ({"sections": [-3.0, 9.0]}, "not a stable denominator"),
    ({"order": 3}, "do not make an order-3 denominator"),
])
def test_a_bad_message_is_an_error_naming_the_field(change, match):
    with pytest.raises(ModelFileError, match=match):
        from_message(_wire(_bad(**change)))
    with pytest.raises(ModelFileError, match="carries no model"):
        from_message(ident_pb2.IdentifiedModel(model_id="x"))


def test_a_model_reference_resolves_in_memory_without_a_file(fitted, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ref = model_ref(from_message(_wire(to_message(fitted))))
    assert ref.startswith("sha256:") and ref == model_ref(fitted)     # content-addressed
    assert load_model(ref).coeffs is not None and list(tmp_path.iterdir()) == []
    with pytest.raises(ModelFileError, match="cannot read model file"):
        load_model("sha256:" + "0" * 64)


def test_the_recorder_writes_the_model_as_a_typed_channel_and_reads_it_back(fitted, tmp_path):
    from services.bus import keys
    from services.bus.typed import make_header_fields
    from services.recorder.reader import iter_messages
    from services.recorder.writer import RecordingWriter

    key = keys.ident_model("rigA")
    assert keys.message_type(key) is ident_pb2.IdentifiedModel
    msg = make_header_fields(to_message(fitted, model_id="feedforward-rigA", version=1), seq=1, sender="identification")
    w = RecordingWriter(tmp_path / "r.mcap")
    assert w.write(key, msg.SerializeToString(), 1)
    w.close()
    (topic, back), = [(r.topic, r.message) for r in iter_messages(tmp_path / "r.mcap")]
    assert topic == key and back == msg
    _assert_same(fitted, from_message(back))


def test_a_non_finite_number_cannot_go_on_the_bus():
    m = OEModel(outputs=("a",), sections=[np.array([2.0])], coeffs=np.array([[1.0]]), dt=0.01, fit={"a": float("nan")})
    with pytest.raises(ModelFileError, match=r"model m1: non-finite fits\[0\], outputs\[0\]\.fit_percent"):
        to_message(m, model_id="m1")
