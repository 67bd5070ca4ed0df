"""Rig experiments: the gains tuned for a 0.8 m track and the swing-up settings.

The paper's Table 1 gains move the cart metres (docs/reading.md); these keep it
within the +-0.30 m soft limits. How they were found (``cartpole rig-tune``, the
README quotes both): every method's catch gains by ``--stage gains``, candidates
on the sim rig over rig variants with the Kalman filter's velocities
(:data:`RIG_METHOD_GAINS`, :data:`RIG_GAINS`); the swing-up's gains and settings
by stages 1 to 3 with the filtered differences (:data:`SWINGUP_GAINS`,
:data:`SWINGUP`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from plant.rig import RigParams
from cartpole.errors import InvalidValueError

__all__ = ["Preset", "PRESETS", "RIG_MODEL", "RIG_LQR", "RIG_GAINS", "RIG_METHOD_GAINS",
           "SWINGUP_GAINS", "SWINGUP", "gains_for", "preset_of"]


@dataclass(frozen=True)
class Preset:
    """A rig experiment.

    Attributes
    ----------
    name, description : str
    method : int
        Controller FMU ``method`` (4: ASTDTSMC).
    gains : dict
        Controller parameters over the method's paper preset (used as given).
    placed : tuple or None
        Where the operator puts pole and cart after homing (sim rig only).
    swingup : dict or None
        Energy swing-up settings; None starts balancing at once.
    handover_deg, handover_x : float
        Hand over from the swing-up to the FMU below this angle from upright
        [deg] with the cart within this distance of the centre [m]; otherwise
        the pole swings on and comes back.
    estimator : str
        Where the laws' velocities come from (``controller.estimators.ESTIMATORS``): the
        one the rig gains were tuned with.
    method_gains : dict or None
        ``{method name: gains}`` this preset runs a method other than its own with (None:
        its own ``gains`` over that method's paper preset).
    """

    name: str
    description: str
    method: int
    gains: dict
    placed: tuple | None
    swingup: dict | None = None
    handover_deg: float = 0.0
    handover_x: float = 0.1
    estimator: str = "kalman"
    method_gains: dict | None = None


# The controller's nominal model is the rig's pole and cart, as plant.rig.RigParams has them.
RIG_MODEL = {name: getattr(RigParams().cart_pole, name) for name in ("m_p", "m_c", "L", "g")}
# LQR (method 5) on the rig: the cart's Bryson scale is the track's 0.25 m (issue 14's bound),
# not the preset's 1 m (controller.lqr); no other law reads it.
RIG_LQR = {"q_x": 0.25}
# The swing-up's ASTDTSMC gains, found by stages 1 and 2 of cartpole.studies.tune with the
# filtered-difference velocities (the swing-up runs with those: with the Kalman filter's,
# every re-tuned law lost the pole within 0.5 s of the handover).
SWINGUP_GAINS = {**RIG_MODEL, "lambda1": 8.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.0,
                 "L1": 30.0, **RIG_LQR}
# ASTDTSMC over its preset, from cartpole rig-tune --stage gains (README, "Rig gains"):
# z_U caps the pole tilt the cart loop may ask for; a gentle pole surface (lambda1 = 4) and
# L1 = 8 keep the force off its limit with the Kalman filter's estimates; the integral gain
# L2 = 20 takes up the friction the master does not compensate (with the paper's L2 = 1 the
# cart ran into its soft limit on the rig variants with friction x1.5 to x1.8).
RIG_GAINS = {**RIG_MODEL, "lambda1": 4.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.0, "L1": 8.0,
             "L2": 20.0}
# Every method's rig gains over its paper preset (cartpole rig-tune --stage gains picks
# them; the README quotes the study). A preset runs its own method with its own gains; asked
# for another method (cartpole hil --method), it runs that method with these.
RIG_METHOD_GAINS = {
    "dsmc": {**RIG_MODEL, "lambda1": 6.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.0,
             "K": 150.0, "phi1": 10.0},
    # A softer cart surface (lambda2 = 0.5) damps the slow cycle the cart's Coulomb friction
    # drives (with 1, DTSMC's pole swung +-1 deg); ADTSMC's fixed gain K/phi2 = 10, not 20,
    # which the Kalman filter's lag turned into a cycle at the force limit.
    "dtsmc": {**RIG_MODEL, "lambda1": 4.0, "lambda2": 0.5, "z_U": 0.15, "phi_z": 1.0,
              "K": 150.0, "phi1": 10.0},
    "adtsmc": {**RIG_MODEL, "lambda1": 5.0, "lambda2": 0.5, "z_U": 0.15, "phi_z": 1.0,
               "K": 50.0, "phi1": 10.0, "kappa1": 0.05},
    "astdtsmc": RIG_GAINS,
    "lqr": {**RIG_MODEL, "q_theta": 0.2, "q_x": 0.25, "r_u": 3.0},
}


def gains_for(preset: "Preset", method: int) -> dict:
    """The controller parameters ``preset`` runs FMU method code ``method`` with: its own gains
    for its own method; for another, its ``method_gains`` of that method, or (None) its own
    gains over that method's paper preset."""
    import controller

    if method == preset.method or preset.method_gains is None:
        return dict(preset.gains)
    return dict(preset.method_gains[controller.METHODS[method - 1]])


# Stage 3 of cartpole.studies.tune: pump to 10 % above the upright energy with the
# acceleration capped at 5 m/s^2 and hand over at 15 degrees: the pole reaches upright
# despite friction, and the catch balances at every loop rate tried (stage 2's
# handover at the apex of a short swing, 25 degrees out, failed at 4 of 9 rates).
SWINGUP = {"k_energy": 3.0, "a_max": 5.0, "k_x": 8.0, "k_v": 1.0, "a_kick": 2.0,
           "omega_kick": 0.2, "band": 0.1, "overshoot": 0.1}

PRESETS = {
    "catch": Preset("catch", "balance from 6 degrees off upright, cart at the centre", 4,
                    RIG_GAINS, placed=(math.radians(6.0), 0.0, 0.0, 0.0),
                    method_gains=RIG_METHOD_GAINS),
    "swingup": Preset("swingup", "from hanging (-pi) to upright: energy swing-up, then the "
                                 "FMU near upright", 4, SWINGUP_GAINS, placed=None,
                      swingup=SWINGUP, handover_deg=15.0, handover_x=0.15,
                      estimator="difference"),
}


def preset_of(preset) -> Preset:
    """The :class:`Preset` a name of :data:`PRESETS` stands for, or ``preset`` itself when it
    is one already (a study's variant); raises ValueError naming the bad value."""
    if isinstance(preset, Preset):
        return preset
    if not isinstance(preset, str) or preset not in PRESETS:
        raise InvalidValueError(f"preset={preset!r} is not allowed: choose one of "
                         f"{', '.join(PRESETS)}")
    return PRESETS[preset]
