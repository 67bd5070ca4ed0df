/* cartpole_doStepIO, one definition for both binaries that export it: the shim of the
 * Python FMUs (fmu_src/shim/fmi2_shim.c) and the native plant (fmu_src/native/
 * cartpole_plant.c). Included where fmi2SetReal, fmi2DoStep, fmi2GetReal and EXPORT are
 * defined. */
/* Not FMI: our master's one call per FMU per step (README, "Speed"). fmi2SetReal(in),
 * fmi2DoStep(t, h), fmi2GetReal(out): the three exported calls themselves, in that order,
 * so every check, status and message is theirs; a status above fmi2Warning stops the
 * batch (the master stops there too). Returns the highest status of the three calls
 * (fmi2OK or fmi2Warning), or that of the one that failed plus CARTPOLE_IO_CALL times
 * its place (0 fmi2SetReal, 1 fmi2DoStep, 2 fmi2GetReal). Saves two foreign calls of the
 * host's (~0.5 us each from Python's ctypes). */
#define CARTPOLE_IO_CALL 8
EXPORT int cartpole_doStepIO(fmi2Component c, const fmi2ValueReference in_vr[], size_t nin,
                             const fmi2Real in[], fmi2Real t, fmi2Real h, fmi2Boolean noSetPrior,
                             const fmi2ValueReference out_vr[], size_t nout, fmi2Real out[]) {
    fmi2Status worst = fmi2SetReal(c, in_vr, nin, in);
    if (worst > fmi2Warning) return worst;
    fmi2Status status = fmi2DoStep(c, t, h, noSetPrior);
    if (status > fmi2Warning) return status + CARTPOLE_IO_CALL;
    if (status > worst) worst = status;
    status = fmi2GetReal(c, out_vr, nout, out);
    if (status > fmi2Warning) return status + 2 * CARTPOLE_IO_CALL;
    return status > worst ? status : worst;
}
