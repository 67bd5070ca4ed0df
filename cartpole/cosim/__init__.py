"""Co-simulation of the two FMUs: a case, the fmpy master, the same loop in-process and in other engines."""

# The FMI 3.0 instance registers itself with the master's FmuInstance.
from cartpole.cosim import fmi3  # noqa: E402,F401
