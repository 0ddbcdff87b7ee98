"""The real-time controller service.

Modules (imported on demand; importing this package imports nothing heavy):

* :mod:`~controller.service.config` -- the TOML configuration, validated into frozen dataclasses.
* :mod:`~controller.service.lifecycle` -- states and the explicit transition table.
* :mod:`~controller.service.supervisor` -- safety in one module: the supervisor's rules
  (compiled checks, tiers, limits) and the actions they trigger (valve safe, hydraulics off,
  stop ramp), independent of the controller.
* :mod:`~controller.service.loop` -- the fixed-rate loop thread; :mod:`~controller.service.clocks`
  -- its clock policies (timer, driver-paced, lockstep), one object each;
  :mod:`~controller.service.mailbox` -- operator requests applied at cycle boundaries;
  :mod:`~controller.service.timing` -- its timing rings.
* :mod:`~controller.service.rings` -- lock-free SPSC rings in a shared mapping;
  :mod:`~controller.service.telemetry` -- the typed telemetry frame carried by one.
* :mod:`~controller.service.recorder` -- one crash-safe HDF5 recording per run, and its reader;
  :mod:`~controller.service.recording_rows` -- the loop's (compiled) side of it.
* :mod:`~controller.service.core` -- :class:`ServiceCore`, the operator commands.
* :mod:`~controller.service.main` -- ``shaketable serve``; :mod:`~controller.service.bench` --
  ``shaketable bench loop``.
* ``protocol``, ``server``, ``client``, ``ctl``, ``keys`` -- the ZeroMQ operator interface.
"""
