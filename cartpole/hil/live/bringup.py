"""The live view of ``cartpole rig-check``: every reading of the guided bring-up drawn, and
the page's DISARM obeyed at the next read (the pulse's included)."""
from __future__ import annotations

from cartpole.hil.live.feed import FEED_HZ
from cartpole.hil.loop import SafeStop

__all__ = ["WatchedRig", "bringup_info"]


def bringup_info(rig: str, params) -> dict:
    """What the page shows beside the traces of a rig-check of ``rig`` (its RigParams)."""
    return {"title": f"rig-check on {rig}", "rate": None, "duration": None,
            "bounds": {"x": None, "theta_deg": None, "u": params.max_force}, "tunable": {}}


class WatchedRig:
    """``rig`` with its reads copied to a live view's ``feed`` (at most :data:`FEED_HZ` a
    second) and the page's DISARM raised at the next read as ``stop`` (the check's
    :class:`~cartpole.hil.rigcheck.CheckFailed`), whose ``finally`` zeroes and disarms.
    ``u``: the force of the last output code [N] (``force_of_code``)."""

    def __init__(self, rig, feed, clock, stop, force_of_code):
        self.rig, self.feed, self.clock = rig, feed, clock
        self._stop, self._force = stop, force_of_code
        self.u = 0.0
        self.k = 0
        self._last = None

    def __getattr__(self, name):
        return getattr(self.rig, name)

    def __enter__(self):
        self.rig.__enter__()
        return self

    def __exit__(self, *exc):
        return self.rig.__exit__(*exc)

    def write_code(self, code: int) -> None:
        self.u = self._force(code)
        self.rig.write_code(code)

    def zero_output(self) -> None:
        self.u = 0.0
        self.rig.zero_output()

    def read(self):
        t = self.clock.now()
        try:
            self.feed.between_steps(self.k, t)
        except SafeStop as exc:
            raise self._stop(str(exc)) from None
        sample = self.rig.read()
        if sample is not None and (self._last is None or t - self._last >= 1.0 / FEED_HZ):
            self.feed.period(self.k, t, sample.theta, sample.x, self.u, self.u, False, 0.0, 0)
            self._last = t
        self.k += 1
        return sample
