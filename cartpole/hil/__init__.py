"""Hardware in the loop: the controller FMU against a rig, through a small Rig interface.

- :mod:`.rig`: the interface (:class:`Rig`, :class:`RigSample`), clocks, ``open_rig(url)``;
- :mod:`.rigs`: one file per backend (``sim``, ``udp``); a real card's driver is one more;
- :mod:`.protocol`: the UDP protocol of the network DAQ node and ``cartpole rig-emulator``;
- :mod:`.master`: ``cartpole hil``: pacing, estimation, safety, logging, summary.
"""
from pathlib import Path

# Where ``cartpole hil`` writes by default (created when a run starts; git-ignored).
RESULTS_DIR = Path("results") / "hil"

__all__ = ["RESULTS_DIR"]
