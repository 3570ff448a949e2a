"""The companion computer for PX4: the adaptive MSMC controller over MAVLink (see README.md).

The public API is ``__all__`` (docs/api.md); each name is imported on first use, so ``import companion``
loads nothing else. Units are SI; positions and velocities in NED, body quantities in FRD, quaternions w-x-y-z.
"""

import os

# One BLAS thread unless the user sets it: the programs multiply 3x3 matrices, and OpenBLAS's thread pool
# cost every process about 0.1 s of CPU at start-up (numpy's import) and competes with the control loop
# for the cores.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

_EXPORTS = {
    "Companion": "companion.flight.app",
    "Options": "companion.flight.app",
    "CompanionConfig": "companion.flight.settings",
    "load_settings": "companion.flight.settings",
    "Mission": "companion.flight.mission",
    "load_mission": "companion.flight.mission",
    "mission_from_segments": "companion.flight.mission",
    "Trajectory": "companion.control.trajectory",
    "Segment": "companion.control.trajectory",
    "FunctionSegment": "companion.control.trajectory",
    "Hold": "companion.control.trajectory",
    "Line": "companion.control.trajectory",
    "Reference": "companion.control.state",
    "VehicleState": "companion.control.state",
    "Controller": "companion.control.protocol",
    "ControlOutput": "companion.control.msmc",
    "MsmcController": "companion.control.msmc",
    "MsmcConfig": "companion.control.msmc",
    "make_controller": "companion.flight.controllers",
    "Phase": "companion.flight.sequence",
    "read_control": "companion.flight.flightlog",
    "CONTROL_INDEX": "companion.flight.flightlog",
}

__all__ = [
    "fly", "FlightResult", "Companion", "Options", "CompanionConfig", "load_settings",
    "Mission", "load_mission", "mission_from_segments", "Trajectory", "Segment", "FunctionSegment", "Hold", "Line",
    "Reference", "VehicleState", "Controller", "ControlOutput", "MsmcController", "MsmcConfig", "make_controller",
    "Phase", "read_control", "CONTROL_INDEX",
]

TYPE_CHECKING = False
if TYPE_CHECKING:
    from companion.control.msmc import ControlOutput, MsmcConfig, MsmcController
    from companion.control.protocol import Controller
    from companion.control.state import Reference, VehicleState
    from companion.control.trajectory import FunctionSegment, Hold, Line, Segment, Trajectory
    from companion.flight.app import Companion, Options
    from companion.flight.controllers import make_controller
    from companion.flight.flightlog import CONTROL_INDEX, read_control
    from companion.flight.mission import Mission, load_mission, mission_from_segments
    from companion.flight.sequence import Phase
    from companion.flight.settings import CompanionConfig, load_settings


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'companion' has no attribute {name!r}")
    import importlib
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


class FlightResult:
    """What ``fly`` returns: the exit code (0 completed, 1 aborted safely, as the ``companion`` command), the
    reason, the .tlog path, and ``errors``: phase name -> (control steps, RMS, max) of the position error
    norm [m] between the vehicle's estimate and the reference."""

    __slots__ = ("exit_code", "reason", "log_path", "errors")

    def __init__(self, exit_code: int, reason: str, log_path, errors: dict):
        self.exit_code, self.reason, self.log_path, self.errors = exit_code, reason, log_path, errors

    def rms(self, phase: str = "mission") -> float:
        """RMS position error [m] in ``phase``; NaN if the flight had no control step in it."""
        return self.errors[phase][1] if phase in self.errors else float("nan")

    def __repr__(self) -> str:
        return f"FlightResult(exit_code={self.exit_code}, reason={self.reason!r}, log_path='{self.log_path}')"


def fly(connect: str, mission, controller="msmc", *, settings=None, log_dir="logs", yes: bool = False,
        **options) -> FlightResult:
    """Fly ``mission`` (a ``Mission``, or a mission name or file) once over the MAVLink connection ``connect``
    (as ``companion --connect``: udpin:HOST:PORT, udpout:HOST:PORT, tcp:, a serial device) and return the result.

    ``controller``: a ``Controller``, or a name the ``companion`` command knows ("msmc" with the gains of the
    settings file, "cascade", "geometric", "px4_position"). ``settings``: a companion TOML (default
    config/companion.toml). ``yes=True`` skips the operator's confirmation. ``options``: other ``Options``
    fields (rate, quiet, log_level, ...). Call it from the main thread (it takes SIGINT and SIGTERM while it
    flies, to land). Raises what the program reports in one line: ConfigError, LinkError, LogError.
    """
    from pathlib import Path

    from companion.flight.app import Companion, Options
    from companion.flight.controllers import companion_controller
    from companion.flight.qgc_plan import load_mission_or_plan as load_mission
    from companion.flight.settings import DEFAULT_PATH, load_settings

    cfg, gains = load_settings(settings, control=options.get("control", "rates"))
    if isinstance(mission, (str, Path)):
        mission = load_mission(mission)
    if isinstance(controller, str):
        controller = companion_controller(controller, gains)
    opts = Options(connect=connect, controller=controller.name, log_dir=Path(log_dir), yes=yes,
                   config_file=str(settings) if settings is not None else f"{DEFAULT_PATH} (default)", **options)
    app = Companion(opts, cfg, controller, mission)
    code = app.run()
    errors = {str(phase): (n, rms, mx) for phase, n, rms, mx in app.step.stats.table()}
    return FlightResult(code, app.flight.reason, app.log_path, errors)
