"""The real-time controller service.

Modules (imported on demand; importing this package imports nothing heavy):

* :mod:`~controller.service.config` -- the TOML configuration, validated into frozen dataclasses.
* :mod:`~controller.service.lifecycle` -- states and the explicit transition table.
* :mod:`~controller.service.supervisor` -- the safety supervisor, independent of the controller.
* :mod:`~controller.service.loop` -- the fixed-rate loop thread and its clock policies.
* :mod:`~controller.service.recorder` -- one crash-safe HDF5 recording per run, and its reader.
* :mod:`~controller.service.core` -- :class:`ServiceCore`, the operator commands.
* :mod:`~controller.service.main` -- ``shaketable serve``; :mod:`~controller.service.bench` --
  ``shaketable bench loop``.
* ``protocol``, ``server``, ``client``, ``ctl``, ``keys`` -- the ZeroMQ operator interface.
"""
