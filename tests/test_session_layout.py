"""The operator's Foxglove layout (deploy/foxglove/operator.json): every panel it places exists,
every message path names a topic of the key table (rig ``lab``) and a field of that topic's
message, and it shows what the operator needs (torques, y_CG, sharing indicators, safety events)."""

from __future__ import annotations

import json
from pathlib import Path

from services.bus import keys

REPO = Path(__file__).resolve().parents[1]
LAYOUT = REPO / "deploy" / "foxglove" / "operator.json"


def _leaves(node):
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


def _paths(cfg):
    for panel in cfg.values():
        for s in panel.get("paths", []):
            yield s["value"]
        for k in ("path", "topicPath"):
            if k in panel:
                yield panel[k]


def _resolve(path: str):
    """``(message class, field descriptor or None)`` of ``<key>.<field.sub>`` or a bare key."""
    topic, _, field = path.partition(".")
    cls = keys.message_type(topic)
    assert cls is not None, f"{path}: {topic!r} is not a topic of the key table"
    assert keys.split(topic)[0] == "lab", path
    desc, fd = cls.DESCRIPTOR, None
    for part in filter(None, field.split(".")):
        assert desc is not None, f"{path}: {part!r} below a scalar"
        fd = desc.fields_by_name.get(part)
        assert fd is not None, f"{path}: {desc.full_name} has no field {part!r}"
        desc = fd.message_type
    return cls, fd


def test_operator_layout_panels_and_paths_are_real():
    doc = json.loads(LAYOUT.read_text())
    cfg = doc["configById"]
    placed = _leaves(doc["layout"])
    assert sorted(placed) == sorted(cfg), "every panel placed once, every placed panel configured"
    paths = list(_paths(cfg))
    assert len(paths) >= 10
    for p in paths:
        _resolve(p)
    # what the operator needs
    needed = {"ecopilot/lab/assist/applied.torque", "ecopilot/lab/driver/input.torque",
              "ecopilot/lab/vehicle/state.lateral_offset_cg", "ecopilot/lab/metrics/live.indicators.p_m",
              "ecopilot/lab/metrics/live.indicators.t_co", "ecopilot/lab/safety/event",
              "ecopilot/lab/safety/event.kind", "ecopilot/lab/session/control"}
    assert needed <= set(paths), needed - set(paths)
    # the layout's rig is the lab profile's
    from services.runtime.profile import load_launch_profile as load_profile

    assert load_profile(REPO / "deploy" / "lab.toml").rig == "lab"
