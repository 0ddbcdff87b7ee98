"""In-process simulated driver: the plant model behind the driver interface, in lockstep.

Every ``read`` is one SYNC, in the order :class:`plant_sim.sync.SyncStep` writes down once
for this driver and the HIL simulator: the plant advances one period with the command that
was active, the command written after the previous sample becomes active (a synchronous
RPDO is applied on the next SYNC, CiA 301), and the sensors are sampled.  Values cross
:mod:`drivers.wire` exactly as they do on the CAN bus, so this driver and the HIL plant
simulator give the controller the same numbers.

The valve obeys its mode: only ACTIVE passes the written command to the spool; HOLD and
DISABLED command the hold setpoint (0 V, spool centred).

The command crosses the wire as a valve would see it: encoded with the rig description's
volts per percent (``rig``, default drivers/rig.toml), decoded with the simulated valve's own
(``params.valve.spool_limit_v`` is its 100 %), so a rig description that differs from the
simulated plant is honoured as a real mismatch would be.  Hydraulics off unloads the
plant's supply (:meth:`plant_sim.model.TablePlant.set_hydraulics`).
"""

from __future__ import annotations

from drivers import wire
from drivers.base import Driver, Sample, Valid, ValveMode
from drivers.rig import Rig, default_rig
from plant_sim.model import TablePlant
from plant_sim.params import PlantParams, load_plant_params
from plant_sim.sync import SyncStep


class InProcessDriver(Driver):
    """Lockstep driver around :class:`plant_sim.model.TablePlant`."""

    paces_loop = True
    lockstep = True

    def __init__(self, rate_hz: float = 1000.0, specimen_mass_kg: float = 0.0, seed: int = 0,
                 params: PlantParams | None = None, hold_setpoint_v: float = 0.0,
                 rig: Rig | None = None):
        self.rig = rig = rig or default_rig()
        super().__init__(rate_hz, rig.valve.command_limit_v)
        self.params = params or load_plant_params()
        self._wire_v = (rig.valve.full_scale_v, self.params.valve.spool_limit_v)
        self.plant = TablePlant(self.params, specimen_mass_kg, control_rate_hz=rate_hz, seed=seed)
        self.hold_setpoint_v = self._checked_hold_setpoint(hold_setpoint_v)
        self.sync = SyncStep(self.plant)
        self._pending_v = 0.0
        self._seq = 0

    def warm_up(self) -> None:
        """Load the plant's compiled step into this process now (on a copy of the plant:
        nothing of this driver changes), so that the first read of a loop does not load it
        in a cycle."""
        import copy

        twin = copy.deepcopy(self.plant)
        twin.reset()
        twin.sample()                 # the first SYNC samples the plant at rest ...
        twin.advance_and_sample(0.0)  # ... every later one advances it, then samples

    def _open(self) -> None:
        self.plant.reset()
        self.sync.reset()
        self._pending_v = 0.0
        self._seq = 0

    @property
    def _active_v(self) -> float:
        """The command the spool follows this period."""
        return self.sync.active_v

    def _close(self) -> None:
        pass

    def _spool_command(self) -> float:
        if self.mode is ValveMode.ACTIVE:
            return self._pending_v
        return self._to_spool(self.hold_setpoint_v)

    def _to_spool(self, cmd_v: float) -> float:
        sent_fs, valve_fs = self._wire_v
        return wire.decode_valve(wire.encode_valve(cmd_v, sent_fs), valve_fs)

    def _read(self, timeout_s: float | None) -> Sample:
        d, a, p = wire.roundtrip_sample(*self.sync(self._spool_command))
        s = Sample(self.plant.t_s, d, a, p, Valid.ALL, self._seq)
        self._seq += 1
        return s

    def _write(self, valve_cmd_v: float) -> None:
        self._pending_v = self._to_spool(valve_cmd_v)

    def _set_mode(self, mode: ValveMode) -> None:
        pass

    def _set_hydraulics(self, on: bool) -> None:
        self.plant.set_hydraulics(on)

    def _health(self) -> dict:
        return {"t_s": self.plant.t_s, "backend": "sim"}
