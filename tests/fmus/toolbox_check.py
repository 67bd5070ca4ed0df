"""FMU Manipulation Toolbox's checkers (XSD and FMI semantics) on one FMU, offline."""
import logging

__all__ = ["toolbox_errors"]


class _Errors(logging.Handler):
    def __init__(self):
        super().__init__(logging.ERROR)
        self.messages = []

    def emit(self, record):
        self.messages.append(record.getMessage())


def toolbox_errors(path):
    """``(errors, checkers)``: the error messages every checker of the toolbox logged for
    the FMU at ``path``, and the checkers that ran (the first, the XSD one, says the FMI
    version it checked against in ``compliant_with_version``)."""
    from fmu_manipulation_toolbox.checker import get_checkers
    from fmu_manipulation_toolbox.operations import FMU

    errors = _Errors()
    logger = logging.getLogger("fmu_manipulation_toolbox")
    logger.addHandler(errors)
    try:
        with FMU(str(path)) as fmu:
            checkers = [c() for c in get_checkers()]
            for checker in checkers:
                fmu.apply_operation(checker)
    finally:
        logger.removeHandler(errors)
    return errors.messages, checkers
