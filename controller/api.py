"""Public Python API: build any of the four controllers and step it against any plant.

Example::

    from controller.api import build_controller
    from drivers.sim import InProcessDriver
    from controller.runner import run_case

    ctrl = build_controller("mrac+tvc", dt_s=1e-3)
    ctrl.load(desired_acc_m_s2)                 # the desired table acceleration, at 1/dt_s
    with InProcessDriver(rate_hz=1000, specimen_mass_kg=7500) as drv:
        result = run_case(ctrl, drv)            # or, by hand, once per sample:
        # s = drv.read(); u = ctrl.step(s.disp_m, s.acc_m_s2, s.dp_pa); drv.write(u)

The parameter files are the committed ones (controller/params/) unless paths are given.
"""

from __future__ import annotations

from pathlib import Path

from controller.base import Controller, ControllerError
from controller.controllers import TwoLoopController
from controller.params import ControllerParams, TVCGains, load_controller_params
from drivers.rig import Rig, default_rig

CONTROLLER_KINDS = ("tvc-paper", "tvc-tuned", "mrac", "mrac+tvc")


def mrac_alone_loop(params: ControllerParams) -> TVCGains:
    """The minimal stabilising inner loop of 'MRAC alone': displacement feedback only."""
    k = params.mrac_alone.k_df
    return TVCGains(k_dr=k, k_vr=0.0, k_ar=0.0, k_df=k, k_vf=0.0, k_af=0.0)


def build_controller(kind: str, dt_s: float = 1e-3, *,
                     params: ControllerParams | None = None,
                     fixed_path: str | Path | None = None,
                     tuned_path: str | Path | None = None,
                     rig: Rig | None = None) -> Controller:
    """Build controller ``kind`` (one of CONTROLLER_KINDS) for sample period ``dt_s`` [s].

    ``params`` (or the two file paths) default to the committed parameter files; ``rig``
    (default: drivers/rig.toml, :mod:`drivers.rig`) is the design's nominal table: its table
    mass and reference specimen make the MRAC reference model (Eq. 11).  The simulated
    plant's own parameters never enter the design.  The controller is ready to ``load`` a
    motion and ``step``.
    """
    if kind not in CONTROLLER_KINDS:
        raise ControllerError(f"unknown controller {kind!r}; choose one of {', '.join(CONTROLLER_KINDS)}")
    p = params or load_controller_params(fixed_path, tuned_path)
    plant = rig or default_rig()  # reference_model reads table.mass_kg and specimen.*
    if p.mrac.command_limit_v > plant.valve.command_limit_v:
        # The controller may saturate below the rig's limit, never above it.
        raise ControllerError(f"controller command_limit_v ({p.mrac.command_limit_v:g} V) exceeds the "
                              f"rig's valve.command_limit_v ({plant.valve.command_limit_v:g} V, {plant.origin})")
    if kind == "tvc-paper":
        return TwoLoopController(kind, dt_s, p, plant, p.tvc_paper, None)
    if kind == "tvc-tuned":
        return TwoLoopController(kind, dt_s, p, plant, p.tvc_tuned, None)
    if kind == "mrac+tvc":
        return TwoLoopController(kind, dt_s, p, plant, p.tvc_paper, p.mrac_gains)
    return TwoLoopController(kind, dt_s, p, plant, mrac_alone_loop(p), p.mrac_gains)


__all__ = ["CONTROLLER_KINDS", "Controller", "ControllerError", "build_controller",
           "load_controller_params"]
