"""Key expressions of the ecopilot bus: the one place key strings are built.

The table they implement is ``schemas/README.md``. Every function takes the rig name (one key
chunk of ``[A-Za-z0-9_-]``) and returns the key expression as a ``str``. Nothing here imports
zenoh, so any room may use it.
"""

from __future__ import annotations

import re

from google.protobuf.message import Message

from schemas import (
    assist_pb2,
    clock_pb2,
    driver_pb2,
    health_pb2,
    ident_pb2,
    metrics_pb2,
    safety_pb2,
    session_pb2,
    vehicle_pb2,
)
from services.errors import InputError

#: Root of every ecopilot key.
ROOT = "ecopilot"
_CHUNK = re.compile(r"^[A-Za-z0-9_-]+$")

#: Topic suffix (after ``ecopilot/<rig>/``) -> protobuf message class, for fixed topics.
TOPICS: dict[str, type[Message]] = {
    "road/preview": vehicle_pb2.RoadPreview,
    "vehicle/state": vehicle_pb2.VehicleState,
    "driver/input": driver_pb2.DriverInput,
    "assist/command": assist_pb2.AssistCommand,
    "assist/applied": assist_pb2.AssistApplied,
    "safety/event": safety_pb2.SafetyEvent,
    "safety/command": safety_pb2.SafetyCommand,
    "metrics/live": metrics_pb2.MetricsLive,
    "metrics/trial": metrics_pb2.TrialSummary,
    "metrics/latency": metrics_pb2.LatencyStats,
    "ident/model": ident_pb2.IdentifiedModel,
    "session/control": session_pb2.SessionControl,
    "clock/tick": clock_pb2.ClockTick,
}
#: Topics published once per loop step while a loop runs: a stream of one of them that stops
#: before a recording ends lost what it published since (the recorder states it as a silence).
STEP_TOPICS = frozenset({"road/preview", "vehicle/state", "driver/input", "assist/command", "assist/applied"})
#: Per-service topic prefixes (``ecopilot/<rig>/<prefix>/<service>``) -> message class.
SERVICE_TOPICS: dict[str, type[Message]] = {"health": health_pb2.ServiceHealth}
#: Suffix of the raw channel a recorder uses for undecodable payloads.
RAW_SUFFIX = "raw"


def check_chunk(field: str, value: object) -> str:
    """Validate one key chunk (rig or service name).

    Raises
    ------
    InputError
        If ``value`` is not a non-empty string of ``[A-Za-z0-9_-]``.
    """
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise InputError(f"{field}: {value!r} is not a valid key chunk (letters, digits, '_' or '-')")
    return value


def _key(rig: str, suffix: str) -> str:
    return f"{ROOT}/{check_chunk('rig', rig)}/{suffix}"


def road_preview(rig: str) -> str:
    """``ecopilot/<rig>/road/preview`` (RoadPreview)."""
    return _key(rig, "road/preview")


def vehicle_state(rig: str) -> str:
    """``ecopilot/<rig>/vehicle/state`` (VehicleState)."""
    return _key(rig, "vehicle/state")


def driver_input(rig: str) -> str:
    """``ecopilot/<rig>/driver/input`` (DriverInput)."""
    return _key(rig, "driver/input")


def assist_command(rig: str) -> str:
    """``ecopilot/<rig>/assist/command`` (AssistCommand)."""
    return _key(rig, "assist/command")


def assist_applied(rig: str) -> str:
    """``ecopilot/<rig>/assist/applied`` (AssistApplied)."""
    return _key(rig, "assist/applied")


def safety_event(rig: str) -> str:
    """``ecopilot/<rig>/safety/event`` (SafetyEvent)."""
    return _key(rig, "safety/event")


def safety_command(rig: str) -> str:
    """``ecopilot/<rig>/safety/command`` (SafetyCommand)."""
    return _key(rig, "safety/command")


def metrics_live(rig: str) -> str:
    """``ecopilot/<rig>/metrics/live`` (MetricsLive)."""
    return _key(rig, "metrics/live")


def metrics_trial(rig: str) -> str:
    """``ecopilot/<rig>/metrics/trial`` (TrialSummary)."""
    return _key(rig, "metrics/trial")


def metrics_latency(rig: str) -> str:
    """``ecopilot/<rig>/metrics/latency`` (LatencyStats)."""
    return _key(rig, "metrics/latency")


def ident_model(rig: str) -> str:
    """``ecopilot/<rig>/ident/model`` (IdentifiedModel)."""
    return _key(rig, "ident/model")


def ident_run(rig: str) -> str:
    """``ecopilot/<rig>/ident/run``: queryable, IdentRequest in, IdentReply out."""
    return _key(rig, "ident/run")


def session_control(rig: str) -> str:
    """``ecopilot/<rig>/session/control`` (SessionControl)."""
    return _key(rig, "session/control")


def clock_tick(rig: str) -> str:
    """``ecopilot/<rig>/clock/tick`` (ClockTick)."""
    return _key(rig, "clock/tick")


def health(rig: str, service: str) -> str:
    """``ecopilot/<rig>/health/<service>`` (ServiceHealth)."""
    return _key(rig, f"health/{check_chunk('service', service)}")


def alive(rig: str, service: str) -> str:
    """``ecopilot/<rig>/alive/<service>``: the liveliness token of a service."""
    return _key(rig, f"alive/{check_chunk('service', service)}")


def received(rig: str, service: str) -> str:
    """``ecopilot/<rig>/received/<service>``: queryable of a recorder, replies (JSON) the samples per key
    it has written and flushed; ``ecopilot replay`` waits on it for delivery."""
    return _key(rig, f"received/{check_chunk('service', service)}")


def received_all(rig: str) -> str:
    """``ecopilot/<rig>/received/*``: every delivery-confirmation queryable of a rig."""
    return _key(rig, "received/*")


def alive_all(rig: str) -> str:
    """``ecopilot/<rig>/alive/*``: every liveliness token of a rig."""
    return _key(rig, "alive/*")


def all_topics(rig: str) -> str:
    """``ecopilot/<rig>/**``: everything published on a rig."""
    return _key(rig, "**")


def raw_channel(key: str) -> str:
    """Name of the recording channel for undecodable payloads of ``key``: ``<key>/raw``."""
    return f"{key}/{RAW_SUFFIX}"


def split(key: str) -> tuple[str, str]:
    """Split a concrete key into ``(rig, suffix)``.

    Raises
    ------
    InputError
        If ``key`` is not ``ecopilot/<rig>/<suffix>``.
    """
    parts = str(key).split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not _CHUNK.match(parts[1]) or not parts[2]:
        raise InputError(f"key: {key!r} is not of the form {ROOT}/<rig>/<topic>")
    return parts[1], parts[2]


def message_type(key: str) -> type[Message] | None:
    """Protobuf class carried on a concrete key, or None if the key is not in the table."""
    try:
        _, suffix = split(key)
    except InputError:
        return None
    cls = TOPICS.get(suffix)
    if cls is not None:
        return cls
    head, _, tail = suffix.partition("/")
    if head in SERVICE_TOPICS and tail and _CHUNK.match(tail):
        return SERVICE_TOPICS[head]
    return None


def service_name(key: str) -> str:
    """Service name at the end of an ``alive/<service>`` or ``health/<service>`` key."""
    _, suffix = split(key)
    head, _, tail = suffix.partition("/")
    if head not in ("alive", "health") or not _CHUNK.match(tail):
        raise InputError(f"key: {key!r} is not an alive/<service> or health/<service> key")
    return tail
