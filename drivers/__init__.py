"""Drivers: the boundary between the control loop and the rig.

Backends are registered by name and imported lazily (:func:`get_driver_class`), so importing
this package imports no vendor library.
"""

from __future__ import annotations

import importlib

from drivers.base import (Driver, DriverError, DriverIOError, DriverOpenError, DriverTimeout,
                          Sample, Valid, ValveMode)

#: name -> (module, class).  Add a backend by adding a row.
BACKENDS: dict[str, tuple[str, str]] = {
    "sim": ("drivers.sim", "InProcessDriver"),
    "can": ("drivers.canopen.master", "CanOpenDriver"),
    "daq": ("drivers.daq", "DaqDriver"),
}


def get_driver_class(name: str) -> type[Driver]:
    """The driver class registered as ``name``; DriverOpenError names the choices otherwise."""
    try:
        module, cls = BACKENDS[name]
    except KeyError:
        raise DriverOpenError(f"unknown driver backend {name!r}; known: {', '.join(sorted(BACKENDS))}") from None
    return getattr(importlib.import_module(module), cls)


__all__ = ["BACKENDS", "Driver", "DriverError", "DriverIOError", "DriverOpenError", "DriverTimeout",
           "Sample", "Valid", "ValveMode", "get_driver_class"]
