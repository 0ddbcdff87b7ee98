"""Fault injection for the HIL simulator: a schedule from config, applied through the nodes'
fault objects so a scheduled fault and a run-time SDO write take the same path.

Config (``[[faults]]`` array of tables in the plant-sim TOML)::

    [[faults]]
    kind = "stiffness"    # drop | late | silent | stuck | noise | bus_off | stiffness
    node = "valve"        # valve | lvdt | accel (ignored by bus_off and stiffness)
    at_sync = 2000        # SYNC number after NMT start (lockstep: deterministic) ...
    # at_s = 2.0          # ... or seconds after NMT start (real-time mode)
    value = 0.5           # drop: per mille; late: us; noise: RMS counts; stiffness: scale;
                          # silent/stuck/bus_off: 1 (on) or 0 (off)

At run time the same faults are objects 0x2000 of each node (docs/CAN_PROTOCOL.md), written
over SDO by any CANopen client, e.g. ``canopen``'s ``node.sdo[0x2000][3].raw = 1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.canopen import protocol as P

KINDS = ("drop", "late", "silent", "stuck", "noise", "bus_off", "stiffness")
NODES = ("valve", "lvdt", "accel")
_NODE_FREE = ("bus_off", "stiffness")


class FaultConfigError(ValueError):
    """A [[faults]] entry is malformed; the message names the entry and key."""


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    node: str
    value: float
    at_sync: int | None = None
    at_s: float | None = None

    def target(self) -> tuple[str, int, int]:
        """(node role, index, sub-index) of the fault object this fault writes, and its raw value."""
        k = self.kind
        if k == "stiffness":
            return "valve", P.VALVE_FAULT_SUB_STIFFNESS_PERMILLE, round(self.value * 1000)
        if k == "bus_off":
            return "valve", P.VALVE_FAULT_SUB_BUS_OFF, int(bool(self.value))
        if k == "drop":
            return self.node, P.FAULT_SUB_DROP_PERMILLE, round(self.value)
        if k == "late":
            return self.node, P.FAULT_SUB_LATE_US, round(self.value)
        if k == "silent":
            return self.node, P.FAULT_SUB_SILENT, int(bool(self.value))
        if k == "stuck":
            return self.node, P.SENSOR_FAULT_SUB_STUCK, int(bool(self.value))
        return self.node, P.SENSOR_FAULT_SUB_NOISE_COUNTS, round(self.value)


def parse_faults(entries) -> list[FaultSpec]:
    """Validate the ``[[faults]]`` list; unknown keys and bad values are errors naming the entry."""
    out = []
    for i, e in enumerate(entries or ()):
        where = f"faults[{i}]"
        if not isinstance(e, dict):
            raise FaultConfigError(f"{where}: must be a table")
        unknown = set(e) - {"kind", "node", "at_sync", "at_s", "value"}
        if unknown:
            raise FaultConfigError(f"{where}: unknown key(s) {sorted(unknown)}")
        kind = e.get("kind")
        if kind not in KINDS:
            raise FaultConfigError(f"{where}.kind must be one of {', '.join(KINDS)}, got {kind!r}")
        node = e.get("node", "valve")
        if kind not in _NODE_FREE and node not in NODES:
            raise FaultConfigError(f"{where}.node must be one of {', '.join(NODES)}, got {node!r}")
        if kind in ("stuck", "noise") and node == "valve":
            raise FaultConfigError(f"{where}: {kind} applies to a sensor node (lvdt, accel)")
        if ("at_sync" in e) == ("at_s" in e):
            raise FaultConfigError(f"{where}: give exactly one of at_sync, at_s")
        value = e.get("value", 1)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
            raise FaultConfigError(f"{where}.value must be a finite number >= 0, got {value!r}")
        if kind == "drop" and value > 1000:
            raise FaultConfigError(f"{where}.value: drop is per mille, at most 1000")
        at_sync = e.get("at_sync")
        if at_sync is not None and (not isinstance(at_sync, int) or at_sync < 0):
            raise FaultConfigError(f"{where}.at_sync must be an integer >= 0")
        at_s = e.get("at_s")
        if at_s is not None and (not isinstance(at_s, (int, float)) or at_s < 0):
            raise FaultConfigError(f"{where}.at_s must be a number >= 0")
        out.append(FaultSpec(kind, node, float(value), at_sync, None if at_s is None else float(at_s)))
    return out


class FaultSchedule:
    """Pending scheduled faults of one session (restarted at every NMT start)."""

    def __init__(self, specs: list[FaultSpec]):
        self.specs = list(specs)
        self.restart()

    def restart(self) -> None:
        self._pending = sorted(self.specs, key=lambda s: (s.at_sync if s.at_sync is not None else -1,
                                                         s.at_s if s.at_s is not None else -1.0))
        self.applied: list[FaultSpec] = []

    def due(self, sync_count: int, t_s: float) -> list[FaultSpec]:
        """Faults whose time has come (each returned once)."""
        if not self._pending:
            return []
        now = [s for s in self._pending if (s.at_sync is not None and sync_count >= s.at_sync)
               or (s.at_s is not None and t_s >= s.at_s)]
        for s in now:
            self._pending.remove(s)
            self.applied.append(s)
        return now
