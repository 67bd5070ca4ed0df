"""The four sliding-mode control laws of the paper and the LQR baseline as sampled controllers.

Plain Python floats and :mod:`math` on the per-step path; no FMI.
"""
from .laws import (ADTSMC, ASTDTSMC, CONTROLLERS, DSMC, DTSMC, ControllerFault,
                   SlidingModeController, implicit_super_twisting, make_controller, retune)
from .lqr import LQR, lqr_gain
from .params import (DISCRETIZATION_CODES, DISCRETIZATIONS, ESTIMATOR_CODES, ESTIMATORS,
                     PAPER_METHODS, GAIN_SET_CODES, METHOD_CODES, METHODS,
                     PRESET_GAINS, PRESETS, TUNABLE_GAINS, ControllerParams, check_used,
                     fmu_parameters, methods_using,
                     params_from_parameters, preset, validate)
from .surfaces import sat, sign, sliding_surfaces, spow

__all__ = ["LQR", "lqr_gain", "ESTIMATOR_CODES", "ESTIMATORS", "PAPER_METHODS", "ADTSMC", "ASTDTSMC", "CONTROLLERS", "DSMC", "DTSMC", "ControllerFault",
           "SlidingModeController", "make_controller", "retune", "TUNABLE_GAINS", "implicit_super_twisting",
           "DISCRETIZATION_CODES", "DISCRETIZATIONS", "METHOD_CODES", "METHODS", "PRESET_GAINS", "PRESETS",
           "GAIN_SET_CODES", "fmu_parameters", "params_from_parameters",
           "ControllerParams", "check_used", "methods_using", "preset", "validate", "sat", "sign", "sliding_surfaces", "spow"]
