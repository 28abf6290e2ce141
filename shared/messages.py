"""Messages that cross a process boundary: one pydantic model each, the Zenoh payload and the MCAP
channel's JSON Schema at once.

Every model is frozen, refuses unknown fields and carries ``schema_version``; a reader that meets a
version it does not know refuses the message instead of guessing. Signals are SI (positions in m,
or rad on rotary axes). Non-finite floats travel as the JSON strings "NaN"/"Infinity" so that
every payload stays standard JSON (Foxglove and any JSON tool can read it).
"""

from __future__ import annotations

import json
from typing import Annotated, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_serializer

from .errors import MachdrError
from .gains import Gains
from .model import Loop

SCHEMA_VERSION = 1

Sha256 = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$")]
Ident = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]+$", max_length=128)]

# Signals of a Recording, in the order they are packed, with their units (linear axis; a rotary
# axis has rad instead of m).
SIGNALS = ("command", "speed_rad_s", "position", "current_a", "following_error")


class MessageError(MachdrError, ValueError):
    """A payload is not valid JSON for its model, or has an unknown schema version."""

    hint = "sender and receiver must run the same Machine Dr. schema version; upgrade the older one"


class Message(BaseModel):
    """Base of all wire/file messages: frozen, extra fields refused, versioned."""

    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="strings")
    NAME: ClassVar[str] = "machdr.Message"

    schema_version: Literal[1] = SCHEMA_VERSION

    @classmethod
    def json_schema(cls) -> dict:
        """JSON Schema of the model, titled with its wire name (as the MCAP channel schema)."""
        schema = cls.model_json_schema()
        schema["title"] = cls.NAME
        return schema

    @classmethod
    def schema_bytes(cls) -> bytes:
        return json.dumps(cls.json_schema(), sort_keys=True).encode()

    def to_bytes(self) -> bytes:
        return self.model_dump_json().encode()

    @classmethod
    def from_bytes(cls, data: bytes | str, source: str = "payload"):
        """Parse and validate; one-line MessageError naming the field on failure."""
        try:
            return cls.model_validate_json(data)
        except ValidationError as exc:
            err = exc.errors()[0]
            loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
            raise MessageError(f"{source}: not a valid {cls.NAME}: {loc}: {err['msg']}") from None


class Excitation(Message):
    """Settings of one loop's chirp (mirrors :class:`machdr.shared.chirp.Chirp`)."""

    NAME: ClassVar[str] = "machdr.Excitation"
    loop: Loop
    f0_hz: float = Field(gt=0)
    f1_hz: float = Field(gt=0)
    duration_s: float = Field(gt=0)
    amplitude: float = Field(gt=0, description="rad/s (velocity loop) or m / rad (position loop)")
    amplitude_unit: str
    amplitude_source: Literal["auto", "config", "override", "file"] = "config"
    fade_s: float = Field(ge=0)
    periods: int = Field(ge=1)
    gains: Gains | None = Field(None, description="the settings this loop ran with, where they "
                                "differ from the capture's (the position loop, feedforward off)")

    @model_serializer(mode="wrap")
    def _without_none(self, handler):
        """Serialised without ``gains`` when the loop ran the capture's settings: files and
        messages of a capture without feedforward keep their old shape and bytes."""
        out = handler(self)
        if isinstance(out, dict) and self.gains is None:
            out.pop("gains", None)
        return out


class Prediction(Message):
    """What the analytic model expects of one loop's excitation (linear model, no friction)."""

    NAME: ClassVar[str] = "machdr.Prediction"
    loop: Loop
    excursion_min: float = Field(description="lowest position relative to the start, m or rad")
    excursion_max: float = Field(description="highest position relative to the start, m or rad")
    peak_current_a: float
    peak_following_error: float = Field(description="m or rad")
    duration_s: float


class CapturePlan(Message):
    """Where one capture sits in a capture plan (``machdr-agent capture --plan``, several
    positions or ``--repeat N``): the plan's id, common to all its captures, and this capture's
    position and repeat. The cloud takes the captures of one plan, axis, position and payload
    as repeats of one another (docs/capture.md, "Capture plan")."""

    NAME: ClassVar[str] = "machdr.CapturePlan"
    plan_id: Ident
    position_index: int = Field(ge=0, description="this capture's position in the plan, from 0")
    positions: int = Field(ge=1, description="how many positions the plan has")
    repeat: int = Field(ge=0, description="this capture's repeat at its position, from 0")
    repeats: int = Field(ge=1, description="how many captures the plan takes at each position")


class SteadyRun(Message):
    """The constant-speed segments a capture runs after its chirps (docs/capture.md, "Constant
    speeds"): the velocity loop (position loop open) commanded through cosine ramps to holds at
    the speeds ``speeds_rad_s`` (motor, signed, in order), each hold ``windows[k]`` =
    [first, end) sample of its steady part, after the loop settled. The cloud fits the current
    there, i = (Be·ω + Fc·sign ω)/kt + offset, for the viscous damping and the Coulomb friction
    (docs/identification.md, "Constant speeds")."""

    NAME: ClassVar[str] = "machdr.SteadyRun"
    speeds_rad_s: list[float] = Field(min_length=1)
    windows: list[tuple[int, int]] = Field(min_length=1, description="per hold: its steady part, "
                                           "[first, end) sample of the run")
    hold_s: float = Field(gt=0, description="each hold, settling included")
    ramp_s: float = Field(gt=0, description="each cosine ramp between speeds")
    settle_s: float = Field(ge=0, description="cut from each hold's start (the loop settling)")
    prediction: Prediction


class CaptureMeta(Message):
    """Everything known about a capture when it starts (plus its final abort state on read)."""

    NAME: ClassVar[str] = "machdr.CaptureMeta"
    capture_id: Ident
    machine_id: Ident
    machine_name: str = ""
    axis: str
    axis_kind: Literal["linear", "rotary"]
    loops: list[Loop]
    gains: Gains = Field(description="gains at capture time (read from the control)")
    driver: str
    sample_rate_hz: float = Field(gt=0)
    block_size: int = Field(gt=0)
    excitation: dict[str, Excitation]
    predicted: dict[str, Prediction] = {}
    start_position: float = Field(0.0, description="axis position when the capture began, m/rad")
    payload_kg: float | None = Field(None, ge=0, allow_inf_nan=False,
                                     description="load on the table the user stated (capture "
                                     "--payload-kg), added to its mass by the identification")
    capture_plan: CapturePlan | None = Field(None, description="the capture plan this capture "
                                             "belongs to; absent for a single capture")
    steady: SteadyRun | None = Field(None, description="the constant-speed segments run after "
                                     "the chirps; absent in a capture without them")
    units: dict[str, str] = {}
    software_version: str
    created_utc: str
    host: str = ""
    aborted: bool = False
    reason: str = ""

    @model_serializer(mode="wrap")
    def _without_none(self, handler):
        """Serialised without ``payload_kg`` when none was stated, without ``capture_plan``
        outside a plan and without ``steady`` when no constant-speed segments were run: files
        of a single capture keep their old shape and bytes."""
        out = handler(self)
        if isinstance(out, dict):
            for k in ("payload_kg", "capture_plan", "steady"):
                if getattr(self, k) is None:
                    out.pop(k, None)
        return out


class SeriesBlock(Message):
    """``len(command)`` consecutive samples of one loop, from sample index ``start``."""

    NAME: ClassVar[str] = "machdr.SeriesBlock"
    loop: Loop
    seq: int = Field(ge=0)
    start: int = Field(ge=0)
    t0_ns: int = Field(description="log time of the block's first sample")
    sample_rate_hz: float = Field(gt=0)
    command: list[float]
    speed_rad_s: list[float]
    position: list[float]
    current_a: list[float]
    following_error: list[float]


class PlotSample(Message):
    """One decimated sample for plotting (Foxglove Plot panel); not used for identification."""

    NAME: ClassVar[str] = "machdr.PlotSample"
    loop: Loop
    t_s: float
    command: float
    speed_rad_s: float
    position: float
    current_a: float
    following_error: float


class LoopEnd(Message):
    """How one loop's excitation ended; ``digest`` = sha256 of its float64 LE series."""

    NAME: ClassVar[str] = "machdr.LoopEnd"
    loop: Loop
    n_samples: int = Field(ge=0)
    n_blocks: int = Field(ge=0)
    aborted: bool
    reason: str = ""
    digest: Sha256


class CaptureEnd(Message):
    """The last record of a complete capture file."""

    NAME: ClassVar[str] = "machdr.CaptureEnd"
    capture_id: Ident
    loops: dict[str, LoopEnd]
    aborted: bool
    reason: str = ""
    gains_after: Gains | None = None
    gains_restored: bool = Field(False, description="the capture found changed gains and wrote "
                                 "the snapshot back (read back and verified)")
    steady: LoopEnd | None = Field(None, description="how the constant-speed run ended (a "
                                   "velocity-loop run); absent without one")

    @model_serializer(mode="wrap")
    def _without_none(self, handler):
        """Serialised without ``steady`` when there was none: old shape and bytes."""
        out = handler(self)
        if isinstance(out, dict) and self.steady is None:
            out.pop("steady", None)
        return out


class CaptureManifest(Message):
    """Announces a capture upload; the file follows as ``n_chunks`` chunks of ``chunk_size``."""

    NAME: ClassVar[str] = "machdr.CaptureManifest"
    capture_id: Ident
    machine_id: Ident
    axis: str
    loops: list[Loop]
    filename: str
    size_bytes: int = Field(ge=0)
    sha256: Sha256
    chunk_size: int = Field(gt=0)
    n_chunks: int = Field(ge=1)
    aborted: bool
    meta: CaptureMeta


class CaptureChunk(Message):
    """Header of one chunk (the Zenoh attachment); the payload is the raw file bytes."""

    NAME: ClassVar[str] = "machdr.CaptureChunk"
    capture_id: Ident
    sha256: Sha256 = Field(description="hash of the whole file")
    index: int = Field(ge=0)
    n_chunks: int = Field(ge=1)
    offset: int = Field(ge=0)
    chunk_sha256: Sha256


class CaptureAck(Message):
    """The cloud's answer to an upload; ``stored``/``duplicate`` both mean: safe to unspool;
    ``rejected``: never storable (kept aside); ``refused``: not admitted now (unsigned where
    signing is required, a bad signature, a clock far off): kept spooled and sent again."""

    NAME: ClassVar[str] = "machdr.CaptureAck"
    capture_id: Ident
    sha256: Sha256
    machine_id: Ident
    status: Literal["stored", "duplicate", "rejected", "refused"]
    reason: str = ""
    stored_as: str = ""

    @property
    def accepted(self) -> bool:
        return self.status in ("stored", "duplicate")


ALL = (Excitation, Prediction, CapturePlan, SteadyRun, CaptureMeta, SeriesBlock, PlotSample, LoopEnd, CaptureEnd,
       CaptureManifest, CaptureChunk, CaptureAck)
