"""The command messages: their models (``COMMANDS``), request parsing and replies,
shared by every endpoint, so that a command means the same whichever way it arrives.

Error codes: ``bad_frame``, ``frame_too_large``, ``slow_client``, ``idle_timeout`` (the
connection is then closed), ``bad_request`` (the envelope, or a request larger than its
command takes), ``unknown_command``, ``bad_args``, ``permission_denied``, ``too_many_clients``,
``internal_error`` (never with internal text: the daemon's log has it, under the incident
number the message gives), and whatever a handler refuses with (:class:`CommandRefused`).
"""


from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, ClassVar

import msgpack
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from stewartd.errors import StewartdError
from stewartd.interfaces.framing import ProtocolError, _to_msgpack, frame_bytes


class RequestError(ProtocolError):
    """Raised by :func:`parse_request` for a request that is refused before any handler sees it.

    ``code`` is ``bad_request`` (the envelope), ``unknown_command`` or ``bad_args``; ``field`` is
    the dotted path of the offending value (``cmd``, ``args.duration_s``, ``args.pose.2``), or
    ``None`` when the request as a whole is wrong; ``request_id`` is the request's id when it had
    a usable one (so that the refusal can still be matched to it), else ``None``."""

    def __init__(self, code: str, message: str, field: str | None = None,
                 request_id: int | None = None):
        self.code = code
        self.message = message
        self.field = field
        self.request_id = request_id
        super().__init__(f"{code}: {field}: {message}" if field else f"{code}: {message}")


class CommandRefused(StewartdError, RuntimeError):
    """Raised by a command handler to refuse a request (wrong state, unknown scenario, a latched
    fault); the server turns it into an error reply with this ``code``, ``message`` and
    ``field``."""

    def __init__(self, code: str, message: str, field: str | None = None):
        self.code = code
        self.message = message
        self.field = field
        super().__init__(f"{code}: {message}")



# ---------------------------------------------------------------------------------------------
# Requests

_F = dict(strict=True, allow_inf_nan=False)
Real = Annotated[float, Field(**_F)]
PositiveSeconds = Annotated[float, Field(gt=0, **_F)]
MoveSeconds = Annotated[float, Field(gt=0, le=600, **_F)]
#: A pose at the edge: [surge_m, sway_m, heave_m, roll_deg, pitch_deg, yaw_deg] (a msgpack array).
#: Variadic with a length of 6 rather than a 6-tuple, so that a short pose is refused as
#: ``args.pose`` with its length rather than as a missing ``args.pose.5``.
Pose = Annotated[tuple[Real, ...], Field(min_length=6, max_length=6)]
POSE_FIELDS = ("surge_m", "sway_m", "heave_m", "roll_deg", "pitch_deg", "yaw_deg")


class Command(BaseModel):
    """Base of the argument models of the commands.

    ``moves`` says that the command moves the platform and so needs permission (see the module
    docstring). It is true unless a command says otherwise, so that a new command that forgets
    to say is refused to strangers rather than allowed."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    moves: ClassVar[bool] = True
    #: a safety command: served even on a connection over the limits (the safety lane)
    safety: ClassVar[bool] = False
    #: the largest frame (payload bytes) this command's request may take
    max_bytes: ClassVar[int] = 1024

    def needs_permission(self) -> bool:
        """Whether this request needs the permission to move the platform (the class's
        ``moves``, unless a command's arguments decide)."""
        return type(self).moves


class Status(Command):
    """The state of the daemon and the rig; ``detail`` adds per-leg values."""

    moves: ClassVar[bool] = False
    detail: Annotated[bool, Field(strict=True)] = False


class Engage(Command):
    """Pressurise and rise from the parked pose to neutral."""


class Park(Command):
    """Return to the parked pose and depressurise."""


class Stop(Command):
    """Stop the running motion and hold (a safety command: never refused for permission)."""

    moves: ClassVar[bool] = False
    safety: ClassVar[bool] = True


class Estop(Command):
    """Emergency stop (a safety command: never refused for permission)."""

    moves: ClassVar[bool] = False
    safety: ClassVar[bool] = True


class Reset(Command):
    """Clear latched faults (moves: the platform may resume from a safe state)."""


class Move(Command):
    """Move to ``pose`` ([surge_m, sway_m, heave_m, roll_deg, pitch_deg, yaw_deg]) in
    ``duration_s`` (0 < duration_s <= 600)."""

    pose: Pose
    duration_s: MoveSeconds


#: the largest scenario TOML a ``run`` request carries (a CSV profile goes by ``upload``)
MAX_SCENARIO_BYTES = 48 * 1024
#: the largest piece of a file one ``upload`` request carries
MAX_UPLOAD_CHUNK_BYTES = 48 * 1024


class Run(Command):
    """Run a scenario: a built-in name or the text of a scenario TOML; ``duration_s`` overrides
    the scenario's. A scenario whose profile is a CSV file (``profile.csv = "NAME"``) takes it
    from this connection's ``upload`` of that NAME: the daemon never opens a path a client
    names (``stewartctl run`` reads the file as its user and uploads it)."""

    max_bytes: ClassVar[int] = MAX_SCENARIO_BYTES + 1024
    scenario: Annotated[str, Field(strict=True, min_length=1, max_length=MAX_SCENARIO_BYTES)]
    duration_s: MoveSeconds | None = None


class Upload(Command):
    """A piece of a file for a later ``run`` on the same connection: ``data`` (bytes) is
    written at ``offset`` (the pieces come in order) of the upload ``name``; ``final`` closes
    it. The daemon keeps it (in its own spool file) until the connection closes or a ``run``
    takes it; ``daemon.max_upload_bytes`` bounds a connection's uploads."""

    max_bytes: ClassVar[int] = MAX_UPLOAD_CHUNK_BYTES + 1024
    name: Annotated[str, Field(strict=True, min_length=1, max_length=255)]
    offset: Annotated[int, Field(strict=True, ge=0)]
    data: Annotated[bytes, Field(strict=True, max_length=MAX_UPLOAD_CHUNK_BYTES)]
    final: Annotated[bool, Field(strict=True)] = False


class Faults(Command):
    """The latched and recent faults."""

    moves: ClassVar[bool] = False


#: the largest telemetry decimation a subscription takes (every N-th cycle)
MAX_DECIMATION = 1_000_000


class Subscribe(Command):
    """Telemetry pushed to this connection: every ``decimation``-th loop cycle, for
    ``duration_s`` (absent: until the connection closes). The reply is the recording header
    (config text and hash, fields, rows per frame); then come pushes ``{"telemetry": frame}``
    (a recording's data frame) and, when the subscription ends, ``{"telemetry_end": {"reason"}}``.
    """

    moves: ClassVar[bool] = False
    decimation: Annotated[int, Field(strict=True, ge=1, le=MAX_DECIMATION)] = 1
    duration_s: PositiveSeconds | None = None


class Setpoint(Command):
    """A host's streamed setpoint ``pose`` ([surge_m, sway_m, heave_m, roll_deg, pitch_deg,
    yaw_deg]): followed at once, rate limited in leg space; with ``interpolate``, reached in a
    straight line over one host period (a host at 30-500 Hz: no steps, one period of added
    latency). A host that streams is watched: silent for the supervisor's host timeout, the
    platform fades to neutral."""

    pose: Pose
    interpolate: Annotated[bool, Field(strict=True)] = False


class SetpointLengths(Command):
    """A host's streamed setpoint as six leg lengths ``lengths_m`` (m; the host's own
    kinematics): the pose they give (forward kinematics) is checked and followed as a
    ``setpoint``'s, ``interpolate`` likewise."""

    lengths_m: Annotated[tuple[Annotated[float, Field(gt=0, le=100, **_F)], ...],
                         Field(min_length=6, max_length=6)]
    interpolate: Annotated[bool, Field(strict=True)] = False


class Cue(Command):
    """A host's motion cues: the vehicle's specific force ``specific_force_m_s2`` (fx, fy, fz
    in body axes x forward, y right, z down: (0, 0, -g) at rest) and angular rate
    ``angular_rate_rad_s`` (p, q, r), one sample at the host's cueing rate (``[host]
    cueing_rate_hz``). The daemon's classical washout (``[host] cueing_preset``) turns them into
    a pose, followed as an interpolated ``setpoint`` with its checks."""

    specific_force_m_s2: Annotated[tuple[Annotated[float, Field(ge=-1000, le=1000, **_F)], ...],
                                   Field(min_length=3, max_length=3)]
    angular_rate_rad_s: Annotated[tuple[Annotated[float, Field(ge=-100, le=100, **_F)], ...],
                                  Field(min_length=3, max_length=3)]


class Effect(Command):
    """Fade the special effect ``name`` (``[host.effects]``) in (``enabled``) or out, over its
    own fade time; it rides on the cueing's poses (``cue``)."""

    name: Annotated[str, Field(min_length=1, max_length=64, strict=True)]
    enabled: Annotated[bool, Field(strict=True)]


class Stats(Command):
    """The loop statistics; ``reset`` starts them again (for a measurement window). Reading is
    open to every user of the socket; a reset wipes the record of missed deadlines, so it
    needs the permission to move the platform."""

    moves: ClassVar[bool] = False
    reset: Annotated[bool, Field(strict=True)] = False

    def needs_permission(self) -> bool:
        return self.reset


#: Command name -> its argument model.
COMMANDS: dict[str, type[Command]] = {
    "status": Status, "engage": Engage, "park": Park, "stop": Stop, "estop": Estop,
    "reset": Reset, "move": Move, "run": Run, "faults": Faults, "subscribe": Subscribe,
    "setpoint": Setpoint, "setpoint_lengths": SetpointLengths, "cue": Cue, "effect": Effect, "stats": Stats, "upload": Upload,
}


class _Envelope(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: Annotated[int, Field(strict=True, ge=0)]
    cmd: Annotated[str, Field(strict=True, min_length=1)]
    args: Annotated[dict[str, Any], Field(strict=True)] | None = None


def _short(value: Any, limit: int = 60) -> str:
    """A short description of an untrusted value for an error message: scalars shown (cut to
    ``limit`` characters), containers by their type and size only, so that nothing a client
    sends can make formatting recurse or echo more than a field."""
    if value is None or isinstance(value, (bool, int, float)):
        text = repr(value) if not isinstance(value, int) or abs(value) < 10**30 else "a huge integer"
    elif isinstance(value, str):
        text = repr(value[:limit])
    elif isinstance(value, (bytes, bytearray)):
        text = f"{len(value)} bytes"
    elif isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    elif isinstance(value, dict):
        return f"a map of {len(value)}"
    else:
        return f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _first_problem(err: ValidationError, prefix: str, allowed: Any = ()) -> tuple[str | None, str]:
    """The dotted field path and an operator's message for the first problem of ``err``."""
    problems = err.errors(include_url=False)
    first = problems[0]
    loc = [str(part) for part in first["loc"]]
    path = ".".join([prefix, *loc] if prefix else loc) or None
    kind = first["type"]
    if kind == "missing":
        message = "missing"
    elif kind == "extra_forbidden":
        message = "unknown key" + (f" (allowed: {', '.join(allowed)})" if allowed else
                                   " (this command takes no arguments)")
    else:
        message = f"{first['msg']} (got {_short(first.get('input'))})"
    if len(problems) > 1:
        message += f" (and {len(problems) - 1} more problem{'s' if len(problems) > 2 else ''})"
    return path, message


def parse_request(obj: Any) -> tuple[int, str, Command]:
    """Validate a decoded request and return ``(id, cmd, args)``, ``args`` an instance of
    ``COMMANDS[cmd]``. Raises :class:`RequestError` naming the first offending field."""
    raw_id = obj.get("id") if isinstance(obj, dict) else None
    request_id = raw_id if type(raw_id) is int and raw_id >= 0 else None
    if not isinstance(obj, dict):
        raise RequestError("bad_request", f"a request is a map, not a {type(obj).__name__}")
    try:
        envelope = _Envelope.model_validate(obj)
    except ValidationError as err:
        path, message = _first_problem(err, "", _Envelope.model_fields)
        raise RequestError("bad_request", message, path, request_id) from None
    model = COMMANDS.get(envelope.cmd)
    if model is None:
        raise RequestError("unknown_command", f"unknown command {_short(envelope.cmd)} "
                           f"(known: {', '.join(sorted(COMMANDS))})", "cmd", request_id)
    try:
        args = model.model_validate(envelope.args or {})
    except ValidationError as err:
        path, message = _first_problem(err, "args", model.model_fields)
        raise RequestError("bad_args", message, path, request_id) from None
    return envelope.id, envelope.cmd, args


# ---------------------------------------------------------------------------------------------
# Replies


class Encoded:
    """A result a handler has already encoded (msgpack of a map): the server splices it into
    the reply without encoding it again, so that a snapshot many clients ask for in one cycle
    (``status`` under a flood) is encoded once."""

    __slots__ = ("payload",)

    def __init__(self, result: Mapping):
        self.payload = msgpack.packb(dict(result), use_bin_type=True, default=_to_msgpack)

    @classmethod
    def from_payload(cls, payload: bytes) -> Encoded:
        """One encoded elsewhere (the loop's snapshot, relayed by the front-end process)."""
        out = cls.__new__(cls)
        out.payload = bytes(payload)
        return out


_OK_HEAD = b"\x83\xa2id"
_OK_MID = b"\xa2ok\xc3\xa6result"


def _encoded_reply(request_id: int, result: Encoded) -> bytes:
    """The frame of ``{"id": id, "ok": True, "result": <result>}`` from the encoded result."""
    body = _OK_HEAD + msgpack.packb(request_id) + _OK_MID + result.payload
    return frame_bytes(body)


def ok_reply(request_id: int, result: Mapping) -> dict:
    """``{"id": id, "ok": True, "result": result}``."""
    return {"id": request_id, "ok": True, "result": dict(result)}


def error_reply(request_id: int | None, code: str, message: str, field: str | None = None) -> dict:
    """``{"id": id or None, "ok": False, "error": {"code", "message", "field"}}``."""
    return {"id": request_id, "ok": False,
            "error": {"code": code, "message": message, "field": field}}


