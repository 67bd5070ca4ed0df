"""The four sliding-mode control laws of the paper as sampled controllers.

Plain Python floats and :mod:`math` on the per-step path; no FMI.
"""
from .laws import (ADTSMC, ASTDTSMC, CONTROLLERS, DSMC, DTSMC, ControllerFault,
                   SlidingModeController, implicit_super_twisting, make_controller)
from .params import (DISCRETIZATION_CODES, DISCRETIZATIONS, GAIN_SET_CODES, METHOD_CODES, METHODS,
                     PRESET_GAINS, PRESETS, ControllerParams, fmu_parameters,
                     params_from_parameters, preset, validate)
from .surfaces import sat, sign, sliding_surfaces, spow

__all__ = ["ADTSMC", "ASTDTSMC", "CONTROLLERS", "DSMC", "DTSMC", "ControllerFault",
           "SlidingModeController", "make_controller", "implicit_super_twisting",
           "DISCRETIZATION_CODES", "DISCRETIZATIONS", "METHOD_CODES", "METHODS", "PRESET_GAINS", "PRESETS",
           "GAIN_SET_CODES", "fmu_parameters", "params_from_parameters",
           "ControllerParams", "preset", "validate", "sat", "sign", "sliding_surfaces", "spow"]
