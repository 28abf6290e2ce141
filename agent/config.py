"""agent.toml: the agent's configuration, validated once; unknown keys are errors.

Relative paths (machine file, spool, output, replay file) are relative to the config file's folder.
Without a file, :func:`default` gives the simulated built-in ``mcu5x`` and no Zenoh endpoint.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from machdr.shared import tomlconfig, zconf
from machdr.shared.tomlconfig import Strict

Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Frac = Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)]


class AgentSection(Strict):
    """[agent]"""

    machine: str = Field("mcu5x", description="machine file path or built-in name")
    machine_id: str | None = Field(None, pattern=r"^[a-z0-9_-]+$",
                                   description="defaults to the machine file's [machine] id")
    driver: Literal["sim", "replay", "linuxcnc"] = "sim"
    out_dir: str = "captures"
    spool_dir: str = "spool"


class AgentZenoh(zconf.ZenohSection):
    """[zenoh] of agent.toml: a client (or peer) of one router; it needs no listener, and takes
    small messages only (recommendations, acks, requests)."""

    max_message_bytes: Annotated[int, Field(ge=4 * zconf.KiB, le=1 << 30)] = 1 * zconf.MiB + 64 * zconf.KiB


class UploadSection(Strict):
    """[upload]: how a capture is sent and how long to wait for the cloud's ack."""

    chunk_size_bytes: int = Field(1 << 20, ge=4096, le=16 << 20, description="at most the "
                                  "cloud's [zenoh.max_payload_bytes] chunk (16 MiB by default)")
    match_timeout_s: Pos = Field(2.0, description="wait this long for a cloud subscriber")
    ack_timeout_s: Pos = Field(5.0, description="wait this long for the ack (all attempts)")
    attempts: int = Field(2, ge=1, le=10)


class LoopExcitation(Strict):
    """[excitation.velocity] / [excitation.position]: one loop's chirp."""

    f0_hz: Pos = 1.0
    f1_hz: Pos | None = Field(None, description="default: 0.4 x half the sample rate")
    duration_s: Pos = 10.0
    amplitude: Pos | None = Field(None, description="rad/s or m/rad; default: chosen per axis "
                                  "from the model (see docs/capture.md)")
    fade_s: Annotated[float, Field(ge=0)] = 0.1
    periods: Annotated[int, Field(ge=1, le=20)] = 1


class SteadyExcitation(Strict):
    """[excitation.steady]: constant-speed segments after the chirps (with the velocity loop),
    both ways at each speed, for the viscous damping and the Coulomb friction (docs/capture.md)."""

    enabled: bool = True
    speed_fractions: Annotated[list[Annotated[float, Field(gt=0, le=1)]],
                               Field(min_length=2, max_length=4)] = Field(
        [0.3, 1.0], description="the holds' speeds as fractions of the largest one (each speed "
        "both ways): distinct, so the damping is told from the friction")
    hold_s: Annotated[float, Field(gt=0, le=5)] = Field(0.25, description="each hold, its "
                                                        "settling included")
    ramp_s: Annotated[float, Field(gt=0, le=2)] = Field(0.05, description="each cosine ramp "
                                                        "between speeds")


class ExcitationSection(Strict):
    """[excitation]"""

    velocity: LoopExcitation = LoopExcitation()
    position: LoopExcitation = LoopExcitation()
    steady: SteadyExcitation = SteadyExcitation()
    block: Annotated[int, Field(ge=10, le=100_000)] = 1000
    plot_rate_hz: Annotated[float, Field(ge=0, le=100_000)] = 1000.0
    move_speed_mm_min: Annotated[float, Field(gt=0, le=60_000)] = Field(
        1000.0, description="peak speed of the move to a capture's --position-mm (and back)")
    move_speed_deg_min: Annotated[float, Field(gt=0, le=360_000)] = Field(
        1800.0, description="... and to a rotary axis's --position-deg")


class SafetyLimits(Strict):
    """[limits]: the safety envelope, as fractions of the machine file's limits."""

    travel_margin_mm: Annotated[float, Field(ge=0)] = 5.0
    travel_margin_deg: Annotated[float, Field(ge=0)] = 2.0
    current_fraction: Frac = Field(0.9, description="abort when |current| exceeds this x limit")
    following_error_fraction: Frac = 0.8
    predicted_current_fraction: Frac = Field(0.6, description="refuse a plan predicting more")
    auto_current_fraction: Frac = Field(0.4, description="auto amplitude: target peak current")
    auto_excursion_mm: Pos = Field(2.0, description="auto amplitude: max excursion, linear axes")
    auto_excursion_deg: Pos = Field(2.0, description="auto amplitude: max excursion, rotary axes")
    steady_excursion_mm: Pos = Field(10.0, description="constant-speed segments: max excursion, "
                                     "linear axes")
    steady_excursion_deg: Pos = Field(10.0, description="... rotary axes")
    min_fade_s: Annotated[float, Field(ge=0)] = 0.02


class SimSection(Strict):
    """[sim]: options of the simulated TNC640 driver."""

    realism: bool = True
    seed: int | None = None
    memory_file: str | None = Field(None, description="the simulated control's parameter memory; "
                                    "default <state_dir>/sim-nc-memory.json")
    write_delay_s: Annotated[float, Field(ge=0, le=5)] = Field(
        0.0, description="time per gain write, as a real control's parameter interface takes")

    def memory(self, cfg: "AgentConfig") -> Path:
        return cfg.path(self.memory_file) if self.memory_file else (
            cfg.path(cfg.daemon.state_dir) / "sim-nc-memory.json")


class ReplaySection(Strict):
    """[replay]: the capture file the replay driver plays back."""

    file: str | None = None


class LinuxcncAxis(Strict):
    """[linuxcnc.axes.<A>]: where one axis's cascade lives in HAL (``<a>``: the axis in lower
    case; the defaults are the names ``machdr-sim hal-rig`` uses, docs/linuxcnc.md)."""

    pos_pid: str | None = Field(None, description="position-loop pid component, default pid-<a>-pos")
    vel_pid: str | None = Field(None, description="velocity-loop pid component, default pid-<a>-vel")
    velocity_loop: Literal["hal", "drive"] = Field(
        "hal", description="drive: a velocity-mode amplifier closes the velocity loop; Kvp and "
        "Kvi are read-only (drive_kvp/drive_kvi, else the machine file's)")
    drive_kvp: Pos | None = None
    drive_kvi: Annotated[float, Field(ge=0, allow_inf_nan=False)] | None = None
    gate: str | None = Field(None, description="machdr_gate component, default gate-<a>")
    sched: str | None = Field(None, description="machdr_sched component between the position "
                              "feedback and the pid gains, default sched-<a>; absent from HAL: "
                              "one set of gains, schedules refused")
    biquads: list[str] | None = Field(None, description="current-setpoint biquad components in "
                                      "series, default bq-<a>-0 .. bq-<a>-3 (hal velocity loop)")
    streamer: Annotated[int, Field(ge=0, le=31)] | None = Field(
        None, description="streamer channel, default the axis's place in the machine file")
    sampler: Annotated[int, Field(ge=0, le=31)] | None = Field(
        None, description="sampler channel, default the axis's place in the machine file")


class LinuxcncSection(Strict):
    """[linuxcnc]: the LinuxCNC HAL driver (halcmd, halstreamer and halsampler as subprocesses)."""

    bin_dir: str = Field("/usr/bin", description="folder of halcmd, halstreamer, halsampler")
    timeout_s: Pos = Field(10.0, description="longest wait for a HAL command or a sample")
    prefill_s: Pos = Field(0.5, description="excitation queued in the streamer before it starts")
    axes: dict[str, LinuxcncAxis] = {}


class DaemonSection(Strict):
    """[daemon]: the long-running agent (``machdr-agent run``)."""

    state_dir: str = Field("state", description="audit log, pending recommendations, socket")
    policy: Literal["manual", "auto"] = Field("manual", description="manual: keep recommendations "
                                              "pending until `machdr-agent apply`; auto: apply "
                                              "when every check passes")
    max_step_ratio: Annotated[float, Field(gt=1, le=10)] = 2.0
    max_ff_step: Annotated[float, Field(gt=0, le=1)] = Field(
        1.0, description="a feedforward setting may move by at most this fraction of its allowed "
        "range in one recommendation (1: anywhere inside its bounds)")
    monitor_rate_hz: Annotated[float, Field(gt=0, le=10_000)] = 100.0
    monitor_block_s: Annotated[float, Field(gt=0, le=10)] = 0.1
    status_period_s: Pos = 2.0
    resend_period_s: Pos = 5.0
    lease_ms: int = Field(2000, gt=0, description="liveliness: a frozen agent is seen gone after this")
    verify: bool = Field(True, description="after applying, re-capture and compare with the prediction")
    verify_tolerance_db: Pos = Field(3.0, description="max |measured - predicted| of the closed "
                                     "position loop below its bandwidth before rolling back")
    verify_duration_s: Pos = 4.0
    verify_tracking: bool = Field(True, description="after the chirp, run the circle test's sine on "
                                  "each applied axis with its feedforward and compare the following error")
    verify_tracking_periods: Annotated[int, Field(ge=1, le=20)] = Field(
        2, description="revolutions measured (after one to settle)")
    verify_tracking_tolerance: Annotated[float, Field(gt=0, le=10)] = Field(
        0.10, description="max |measured - predicted| following error (as phasors at the test "
        "frequency), as a fraction of the predicted one")
    verify_tracking_floor_um: Pos = Field(5.0, description="... plus this much (um or urad): friction "
                                          "and the scale's resolution the linear model does not have")
    capture_every_s: Annotated[float, Field(ge=0)] = Field(0.0, description="scheduled captures "
                                                           "of every axis (0: off)")


class SecuritySection(Strict):
    """[security]: which cloud keys may sign recommendations; the key this machine signs its
    captures with."""

    public_keys: list[str] = Field([], description="PEM files of the cloud's Ed25519 public keys")
    require_signature: bool = Field(False, description="refuse unsigned recommendations "
                                    "(true in production; see docs/security.md)")
    capture_key: str | None = Field(None, description="PEM file of this machine's Ed25519 private "
                                    "key (mode 0600); set: every capture manifest is sent signed "
                                    "(the cloud lists the public key in [machines.<id>] capture_keys)")

    @model_validator(mode="after")
    def _keys(self) -> "SecuritySection":
        if self.require_signature and not self.public_keys:
            raise ValueError("require_signature needs at least one public key in public_keys")
        return self


class AgentConfig(Strict):
    """A whole agent.toml."""

    agent: AgentSection = AgentSection()
    zenoh: AgentZenoh = AgentZenoh()
    upload: UploadSection = UploadSection()
    excitation: ExcitationSection = ExcitationSection()
    limits: SafetyLimits = SafetyLimits()
    sim: SimSection = SimSection()
    replay: ReplaySection = ReplaySection()
    linuxcnc: LinuxcncSection = LinuxcncSection()
    daemon: DaemonSection = DaemonSection()
    security: SecuritySection = SecuritySection()
    base_dir: str = Field(".", exclude=True, description="folder relative paths start from")

    def path(self, p: str | None) -> Path | None:
        """A configured path resolved against the config file's folder."""
        if p is None:
            return None
        q = Path(p).expanduser()
        return q if q.is_absolute() else Path(self.base_dir) / q

    def machine_spec(self) -> str:
        """The machine file path (resolved) or a built-in name."""
        from machdr.shared.machine import BUILTIN
        m = self.agent.machine
        return m if m in BUILTIN else str(self.path(m))


def parse(data: dict, source: str = "<agent.toml>", base_dir: str = ".") -> AgentConfig:
    return tomlconfig.parse(AgentConfig, data, source, base_dir, "deploy/agent.toml")


def load(path: str | Path) -> AgentConfig:
    """Read and validate the file; a one-line ConfigError names file, key and value."""
    return tomlconfig.load(AgentConfig, path, "agent config", "deploy/agent.toml")


def default() -> AgentConfig:
    """No config file: simulated mcu5x, outputs under the current folder, no endpoint."""
    return AgentConfig()
