"""Opening FMUs (FMI 2.0 and 3.0, ours or a user's): the model description and its variable rules
(``cosim.fmu.description``), the Co-Simulation stepping session (``cosim.fmu.co_simulation``),
Model Exchange instances and runs (``cosim.fmu.model_exchange``), and the FMI calls they share
(``cosim.fmu.instance``). Import from ``cosim.fmu``.
"""

from cosim.fmu.description import (FMUVariable, ModelInfo, check_start, default_initial,
                                   nearest_names, plant_parameters, read_model,
                                   require_settable_states, require_variables,
                                   settable_before_init, start_values, starts_taken)
from cosim.fmu.co_simulation import CoSimSession
from cosim.fmu.model_exchange import ModelExchangeInstance, simulate_me

__all__ = [
    "FMUVariable",
    "ModelInfo",
    "read_model",
    "require_variables",
    "plant_parameters",
    "nearest_names",
    "default_initial",
    "settable_before_init",
    "require_settable_states",
    "start_values",
    "check_start",
    "starts_taken",
    "CoSimSession",
    "ModelExchangeInstance",
    "simulate_me",
]
