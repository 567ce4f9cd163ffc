"""Every MQTT topic of the VDA 5050 bridge is built (and parsed) here, and only here.

VDA 5050 topics: `{interfaceName}/{majorVersion}/{manufacturer}/{serialNumber}/{subtopic}`, e.g.
`uagv/v2/Acme/0001/state`. pickcell's own station topic sits beside them, with `pickcell` as the
manufacturer level: `{interfaceName}/{majorVersion}/pickcell/{cell_id}/station`.
"""

from __future__ import annotations

from dataclasses import dataclass

from schemas.errors import ConfigError

SUBTOPICS_READ = ("order", "state", "connection")  # what the bridge subscribes to, per vehicle
STATION_MANUFACTURER = "pickcell"


@dataclass(frozen=True, order=True)
class VehicleId:
    manufacturer: str
    serial_number: str

    def __str__(self) -> str:
        return f"{self.manufacturer}/{self.serial_number}"


def _level(value: str, what: str) -> str:
    if not value or any(c in value for c in "/+#") or value.startswith("$"):
        raise ConfigError(f"invalid {what} {value!r} for an MQTT topic level: no '/', '+', '#', or leading '$'")
    return value


def vehicle_topic(interface: str, version: str, vehicle: VehicleId, subtopic: str) -> str:
    return "/".join((_level(interface, "interface name"), _level(version, "major version"),
                     _level(vehicle.manufacturer, "manufacturer"), _level(vehicle.serial_number, "serial number"),
                     _level(subtopic, "subtopic")))


def vehicle_filters(interface: str, version: str, vehicles: tuple[VehicleId, ...] | None) -> list[str]:
    """The subscriptions: each vehicle's order/state/connection, or `+/+` for every vehicle (None)."""
    if vehicles is None:
        base = f"{_level(interface, 'interface name')}/{_level(version, 'major version')}/+/+"
        return [f"{base}/{sub}" for sub in SUBTOPICS_READ]
    return [vehicle_topic(interface, version, v, sub) for v in vehicles for sub in SUBTOPICS_READ]


def station_topic(interface: str, version: str, cell_id: str) -> str:
    return "/".join((_level(interface, "interface name"), _level(version, "major version"), STATION_MANUFACTURER,
                     _level(cell_id, "cell id"), "station"))


def station_filter(interface: str, version: str) -> str:
    """Every cell's station topic (a subscription)."""
    return "/".join((_level(interface, "interface name"), _level(version, "major version"), STATION_MANUFACTURER,
                     "+", "station"))


@dataclass(frozen=True)
class ParsedTopic:
    vehicle: VehicleId
    subtopic: str


def parse_vehicle_topic(topic: str, interface: str, version: str) -> ParsedTopic | None:
    """`uagv/v2/Acme/0001/state` -> (Acme/0001, state); None for any other shape or prefix."""
    parts = topic.split("/")
    if len(parts) != 5 or parts[0] != interface or parts[1] != version or not all(parts):
        return None
    return ParsedTopic(VehicleId(parts[2], parts[3]), parts[4])
