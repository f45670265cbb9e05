"""Control: the Riccati numerics, the controllers (one module each) and feasibility.

Above the configuration, below the bench: it imports ``drivers`` and ``hil.config`` only.
"""

from hil.control.base import (
    BATCH_CONTROLLERS,
    CONTROLLERS,
    BatchController,
    Controller,
    ControllerFactory,
    SDCModel,
    actuator_sdc,
    check_design,
    linear_sdc,
    make_controller,
    plans_minimum_time,
    solves_each_period,
)
from hil.control.controllers.fast_sdre import FastSDRE, FiniteHorizonLQR
from hil.control.controllers.pid import PID
from hil.control.controllers.sdre import ClassicSDRE
from hil.control.open_loop import OpenLoop
from hil.control.riccati import DesignError

__all__ = [
    "BATCH_CONTROLLERS",
    "CONTROLLERS",
    "PID",
    "BatchController",
    "ClassicSDRE",
    "Controller",
    "ControllerFactory",
    "DesignError",
    "FastSDRE",
    "FiniteHorizonLQR",
    "OpenLoop",
    "SDCModel",
    "actuator_sdc",
    "check_design",
    "linear_sdc",
    "make_controller",
    "plans_minimum_time",
    "solves_each_period",
]
