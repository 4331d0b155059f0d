"""Error types of stewartd.

Every error derives from :class:`StewartdError` and from the built-in exception that a caller
would otherwise expect (``ValueError`` for bad input, ``ArithmeticError`` for a numerical method
that failed), so that ``except ValueError`` keeps working for callers that do not know stewartd.
Messages are written for a rig operator: what was wrong, where, and what the limit is.
"""

from __future__ import annotations

#: the kinds of error a board's link counts (``Board.link_errors``: a serial link's crc, framing,
#: sequence, timeouts, watchdog; a CAN link's framing, sequence, repeated, stale, timeouts,
#: watchdog, bus), in telemetry's order (``link_errors``). Here, at the ground, because two
#: layers that may not import each other name them: the HAL (``hal.base``) and the telemetry
#: format (``stewartd.interfaces.recording``).
LINK_ERROR_KINDS = ("crc", "framing", "sequence", "repeated", "stale", "timeouts", "watchdog", "bus")


class StewartdError(Exception):
    """Base of every error that stewartd raises on purpose."""


class MissingExtra(StewartdError, ImportError):
    """Raised when a feature needs an optional extra that is not installed; says which."""

    def __init__(self, feature: str, extra: str, library: str):
        super().__init__(f"{feature} needs {library}, which is not installed: "
                         f"pip install 'stewartd[{extra}]'", name=library)


def require_matplotlib(feature: str):
    """matplotlib's Figure and Agg canvas, or :class:`MissingExtra` naming the ``plots`` extra."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        if err.name and not err.name.startswith("matplotlib"):
            raise
        raise MissingExtra(feature, "plots", "matplotlib") from err
    return Figure, FigureCanvasAgg


class ConfigError(StewartdError, ValueError):
    """Raised when a rig configuration file cannot be read or fails validation.

    ``problems`` holds one ``(key_path, reason)`` pair per problem; the message lists them all
    with the file name, one per line.
    """

    def __init__(self, path: str, problems: list[tuple[str, str]]):
        self.path = path
        self.problems = list(problems)
        lines = [f"{path}: {key}: {reason}" if key else f"{path}: {reason}" for key, reason in problems]
        super().__init__("\n".join(lines))


class KinematicsError(StewartdError, ArithmeticError):
    """Base of kinematics failures."""


class ForwardKinematicsError(KinematicsError):
    """Raised when Newton-Raphson forward kinematics does not converge.

    Carries the iteration count, the last residual (m, largest leg) and the last iterate, so that
    monitoring can report them.
    """

    def __init__(self, message: str, iterations: int, residual_m: float, pose):
        self.iterations = iterations
        self.residual_m = residual_m
        self.pose = pose
        super().__init__(message)


class SingularPoseError(KinematicsError):
    """Raised when the Jacobian at a pose is singular (or so ill-conditioned it cannot be inverted)."""
