"""Rig experiments: the gains tuned for a 0.8 m track and the swing-up settings.

The paper's Table 1 gains move the cart metres (docs/reading.md); these keep it
within the +-0.30 m soft limits. How they were found (``cartpole rig-tune``;
docs/explanation/rig-presets.md quotes both): every method's catch gains by ``--stage gains``, candidates
on the sim rig over rig variants with the presets' model filter
(:data:`RIG_METHOD_GAINS`, :data:`RIG_GAINS`); every method's swing-up gains by
``--stage swingup``, on the 60 s swing-up over rig variants
(:data:`SWINGUP_METHOD_GAINS`); the swing-up's pump by ``--stage pump``, over rig
variants (:data:`SWINGUP`); its handover window by hand (the ``swingup`` preset;
docs/explanation/rig-presets.md, "The handover window").
"""
from __future__ import annotations

import math
import types
from dataclasses import dataclass

from plant.rig import RigParams
from cartpole.errors import InvalidValueError

__all__ = ["HANDOVER_FIELDS", "Preset", "PRESETS", "RIG_MODEL", "RIG_LQR", "RIG_GAINS", "RIG_METHOD_GAINS",
           "SWINGUP_GAINS", "SWINGUP_METHOD_GAINS", "SWINGUP", "COULOMB_COMPENSATION",
           "check_coulomb_compensation", "gains_for",
           "preset_of"]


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
    swingup : Mapping or None
        Energy swing-up settings (:data:`controller.swingup.SWING_UP_SETTINGS`), kept as a
        read-only copy once checked; None starts balancing at once.
    handover_deg, handover_x : float
        Hand over from the swing-up to the FMU below this angle from upright
        [deg] with the cart within this distance of the centre [m]; otherwise
        the pole swings on and comes back.
    handover_mode_deg : float
        And with the pole's unstable mode ``theta + tau omega`` within this many
        degrees of upright (``tau`` the pole's time constant,
        :func:`cartpole.hil.loop.pole_time_constant`; inf: not checked): where the pole
        would be a time constant from now, what a catch from rest at that angle has to
        undo. A pole coming up slowly passes; one falling away, or racing over the top,
        does not.
    handover_v : float
        And with the cart's speed within this many m/s (inf: not checked).
    estimator : str
        Where the laws' states come from (``controller.estimators.MASTER_ESTIMATORS``):
        ``model``, the filter that predicts the motion from the force applied, which keeps
        the encoders' quantization and noise out of the force (docs/chattering.md).
    coulomb_compensation : float
        The share (0 to 1) of the rig file's Coulomb friction that the master adds to the
        FMU's force in the direction of the cart's estimated speed
        (:class:`cartpole.hil.loop.Compensation`); 0: none, the laws' integral terms take
        it up.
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
    handover_mode_deg: float = math.inf
    handover_v: float = math.inf
    estimator: str = "model"
    method_gains: dict | None = None
    coulomb_compensation: float = 0.0

    def __post_init__(self):
        from controller.swingup import check_settings

        if self.swingup is not None:
            try:
                checked = check_settings(self.swingup)
            except ValueError as exc:
                raise InvalidValueError(str(exc)) from None
            # read-only, a copy: what was checked is what runs (not the caller's dict)
            object.__setattr__(self, "swingup", types.MappingProxyType(checked))
        for name in ("handover_deg", "handover_x", "handover_mode_deg", "handover_v"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                if name == "handover_deg" and v == 0 and self.swingup is None:
                    continue                     # no swing-up: no handover
                raise InvalidValueError(f"{name}={v!r} is not allowed: a number > 0 (inf: "
                                        "not checked)")
        check_coulomb_compensation(self.coulomb_compensation)


def check_coulomb_compensation(share) -> float:
    """``share`` if it is a share of the Coulomb friction the master may cancel (a number from
    0 to 1); raises InvalidValueError naming the bad value."""
    if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 <= share <= 1:
        raise InvalidValueError(f"coulomb_compensation={share!r} is not allowed: a number from "
                                "0 to 1 (the share of the rig file's F_coulomb)")
    return float(share)


# The controller's nominal model is the rig's pole and cart, as plant.rig.RigParams has them.
RIG_MODEL = {name: getattr(RigParams().cart_pole, name) for name in ("m_p", "m_c", "L", "g")}
# LQR (method 5) on the rig: the cart's Bryson scale is the track's 0.25 m (issue 14's bound),
# not the preset's 1 m (controller.lqr); no other law reads it.
RIG_LQR = {"q_x": 0.25}
# The swing-up's former ASTDTSMC gains (stages 1 and 2 of cartpole.studies.tune, with the
# filtered differences): a force at its limit, the chattering reference of the estimation
# study and of the implicit law's test; the swing-up now runs SWINGUP_METHOD_GAINS.
SWINGUP_GAINS = {**RIG_MODEL, "lambda1": 8.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.0,
                 "L1": 30.0}
# The rig designs' cure of the 8-8.5 Hz limit cycle that quantized encoders drive through the
# Kalman filter's lag (docs/chattering.md): zdot, the finite difference of z (an acceleration
# of the cart's velocity estimate), through a 1 Hz low pass; for ASTDTSMC also a boundary
# layer of its super-twisting term at the S1 noise the filter leaves (phi_st = 0.15 rad/s).
CURE = {"zdot_cutoff": 1.0}
# ASTDTSMC over its preset: z_U caps the pole tilt the cart loop may ask for; a gentle pole
# surface (lambda1 = 4) keeps the force off its limit with the Kalman filter's estimates; the
# integral gain L2 = 20 takes up the friction the master does not compensate (with the
# paper's L2 = 1 the cart ran into its soft limit on the rig variants with friction x1.5 to
# x1.8). With the cure, a gentler cart surface (lambda2 = 0.3) damps the slow cycle the cart's
# Coulomb friction drives; L1 = 12 and phi_st = 0.15 rad/s (L1/phi_st^(1/2) = 31 in the layer)
# hold the pole closest within the force's bounds (cartpole rig-tune --stage gains;
# docs/explanation/rig-presets.md, "Rig gains").
RIG_GAINS = {**RIG_MODEL, "lambda1": 4.0, "lambda2": 0.3, "z_U": 0.15, "phi_z": 1.0, "L1": 12.0,
             "L2": 20.0, "phi_st": 0.15, **CURE}
# Every method's rig gains over its paper preset (cartpole rig-tune --stage gains picks
# them; docs/explanation/rig-presets.md quotes the study). A preset runs its own method with its own gains; asked
# for another method (cartpole hil --method), it runs that method with these.
RIG_METHOD_GAINS = {
    # The winners of `cartpole rig-tune --stage gains` with the presets' force-model filter
    # (docs/results/rig_tune_gains.md): its smooth force left room for stiffer surfaces and
    # switching gains than the Kalman filter's lag allowed. A soft cart surface (lambda2 0.3
    # to 0.5) still damps the slow cycle the cart's Coulomb friction drives.
    "dsmc": {**RIG_MODEL, "lambda1": 6.0, "lambda2": 0.5, "z_U": 0.15, "phi_z": 1.0,
             "K": 250.0, "phi1": 10.0, **CURE},
    "dtsmc": {**RIG_MODEL, "lambda1": 6.0, "lambda2": 0.5, "z_U": 0.15, "phi_z": 1.0,
              "K": 150.0, "phi1": 10.0, **CURE},
    "adtsmc": {**RIG_MODEL, "lambda1": 5.0, "lambda2": 0.3, "z_U": 0.15, "phi_z": 1.0,
               "K": 100.0, "phi1": 10.0, "kappa1": 0.05, **CURE},
    "astdtsmc": RIG_GAINS,
    "lqr": {**RIG_MODEL, "q_theta": 0.1, "q_x": 0.25, "r_u": 3.0},
}


def gains_for(preset: "Preset", method: int) -> dict:
    """The controller parameters ``preset`` runs FMU method code ``method`` with: its own gains
    for its own method; for another, its ``method_gains`` of that method, or (None) its own
    gains over that method's paper preset."""
    import controller

    if method == preset.method or preset.method_gains is None:
        return dict(preset.gains)
    return dict(preset.method_gains[controller.METHODS[method - 1]])


# The swing-up's settings. The pump asks for a cart speed of 0.45 m/s that reverses as the pole
# passes the bottom (controller.swingup.swing_up_force), through a speed loop of 30 1/s, the
# acceleration capped at 5 m/s^2, but at 1 m/s^2 within 0.8 rad (46 deg) of upright, where the
# pole coasts up: a last push there left the cart running into the hands of the balancing
# law. The energy target starts 15 % above the upright energy and is corrected by each pass's
# miss (adapt = 1, controller.swingup.EnergyTarget): the model's energy is wrong on a rig whose
# pole is not the calibrated one. The centring's damping k_v = 3 1/s outweighs the negative
# damping the master's friction compensation gives a cart with half the calibrated friction
# (0.5 x 5.4 N s/m over 1.17 kg: 2.3 1/s). v_pump, k_vel and k_x: cartpole rig-tune --stage
# pump, over 33 rigs of seed 1 (docs/results/rig_tune_pump.md): the stage's pick
# (tests/studies/test_rig_study.py holds it within one rig of the best).
SWINGUP = {"v_pump": 0.45, "q_band": 0.1, "k_vel": 30.0, "a_max": 5.0, "k_x": 8.0, "k_v": 3.0,
           "a_kick": 2.0, "omega_kick": 0.2, "band": 0.1, "overshoot": 0.15, "adapt": 1.0,
           "coast": 0.8, "a_coast": 1.0}
# Every method's swing-up gains over its paper preset, with the presets' model filter and the
# swing-up preset's handover window (cartpole rig-tune --stage swingup over 33 rigs of seed 1;
# docs/explanation/rig-presets.md). z_U / phi_z is the pole tilt the cart loop asks per m/s
# of S2: after the handover it stops the cart the catch set moving.
SWINGUP_METHOD_GAINS = {     # `cartpole rig-tune --stage swingup` (docs/results/rig_tune_swingup.md)
    "dsmc": {**RIG_MODEL, "lambda1": 8.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.0,
             "K": 150.0, "phi1": 10.0, **CURE},
    "dtsmc": {**RIG_MODEL, "lambda1": 6.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.5,
              "K": 150.0, "phi1": 10.0, **CURE},
    "adtsmc": {**RIG_MODEL, "lambda1": 7.0, "lambda2": 1.0, "z_U": 0.15, "phi_z": 1.5,
               "K": 100.0, "phi1": 10.0, "kappa1": 0.05, **CURE},
    # a steeper pole surface than the catch's, a softer super-twisting term (L1 12 met every
    # target on fewer rigs here)
    "astdtsmc": {**RIG_GAINS, "lambda1": 5.0, "L1": 8.0},
    "lqr": {**RIG_MODEL, "q_theta": 0.1, "q_x": 0.25, "r_u": 5.0},
}

# The share of the rig's Coulomb friction the master cancels while the FMU balances, the same
# for both presets and every method: the winner of cartpole rig-tune --stage coulomb
# (docs/results/rig_tune_coulomb.md; docs/explanation/rig-presets.md, "Coulomb compensation").
COULOMB_COMPENSATION = 0.5

# The Preset fields that set the swing-up's handover window (a tuning candidate's "swingup"
# may set them beside the swing-up law's settings).
HANDOVER_FIELDS = ("handover_deg", "handover_x", "handover_mode_deg", "handover_v")

PRESETS = {
    "catch": Preset("catch", "balance from 6 degrees off upright, cart at the centre", 4,
                    RIG_GAINS, placed=(math.radians(6.0), 0.0, 0.0, 0.0),
                    method_gains=RIG_METHOD_GAINS, coulomb_compensation=COULOMB_COMPENSATION),
    "swingup": Preset("swingup", "from hanging (-pi) to upright: energy swing-up, then the "
                                 "FMU near upright", 4, SWINGUP_METHOD_GAINS["astdtsmc"],
                      placed=None, swingup=SWINGUP, handover_deg=12.0, handover_x=0.15,
                      handover_mode_deg=3.0, handover_v=0.25,
                      method_gains=SWINGUP_METHOD_GAINS,
                      coulomb_compensation=COULOMB_COMPENSATION),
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
