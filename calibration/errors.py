"""The calibrations' one error type: data that cannot support a trustworthy calibration."""


class CalibrationRefused(ValueError):
    """The data cannot support a trustworthy calibration; the message says why."""
