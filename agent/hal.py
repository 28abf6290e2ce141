"""HAL reached through LinuxCNC's own command-line tools (``halcmd``, ``halstreamer``,
``halsampler``) as subprocesses, and the ``machdr_gate`` component the driver streams an
excitation through (docs/linuxcnc.md)."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

from machdr.shared.errors import DriverError

INSTALL_HINT = "apt-get install -y linuxcnc-uspace linuxcnc-uspace-dev"

# streamer channel: speed rad/s, position offset m|rad, loop open, recording, sample number
STREAM_CFG = "ffbbs"
# sampler channel: sample number, then scaled floats (halsampler prints floats with 6 decimals,
# so positions are sampled in nm|nrad and speeds and currents in micro-units)
SAMPLE_CFG = "sffffff"
SAMPLE_FIELDS = ("index", "pos_cmd", "pos_fb", "speed_fb", "speed_cmd", "current_cmd", "current")
SAMPLE_SCALE = (1.0, 1e9, 1e9, 1e6, 1e6, 1e6, 1e6)

GATE_BUILD = 2   # machdr_gate's ``build`` parameter: the driver refuses another version

GATE_COMP = r'''component machdr_gate "Machine Dr.: a streamed excitation into one axis's cascade; rest on abort";
description """Between the streamer and an axis's pid components (Machine Dr., docs/linuxcnc.md).
While abort is false and the axis is enabled and homed, pos-cmd = base + stream-pos and the
streamed speed command and loop switch pass through. On abort (set by the driver, or by the gate
itself when |pos-cmd - feedback| exceeds ferror) the position loop stays open while the injected
speed ramps to zero over ramp-s (pos-cmd integrating it), then the position loop holds pos-cmd.
The filter-* parameters keep the design of each current-setpoint biquad, which halcmd's 7 printed
digits of its coefficients cannot give back.""";
pin in float stream_speed "injected speed command, rad/s";
pin in float stream_pos "position command offset from base, m or rad";
pin in bit stream_open "true: position loop open (velocity-loop excitation)";
pin in bit stream_rec "true: the sample belongs to the excitation (sampler enable)";
pin in s32 stream_index "sample number of the excitation";
pin in float base "position command without excitation (motion's command), m or rad";
pin in float feedback "measured position, m or rad";
pin in bit enabled = 1 "the axis is enabled (amplifier enable)";
pin in bit homed = 1 "the axis is homed";
pin io bit abort "true: rest the axis and ignore the stream (set by the gate on a trip)";
pin out float pos_cmd "position command to the position loop, m or rad";
pin out float speed_inj "injected speed command, rad/s";
pin out bit open "true: the speed command is speed-inj (position loop open)";
pin out bit rec "sampler enable";
pin out s32 index "sample number passed to the sampler";
pin out float ferror_now "position command minus feedback, m or rad";
pin out bit tripped "the following error exceeded ferror (cleared when abort is released)";
pin out bit resting "the gate is bringing the axis to rest or holding it";
param rw float ferror = 0 "following-error trip, m or rad (0: none)";
param rw float r = 1 "R = lead/2pi, m/rad (1 on rotary axes)";
param rw float ramp_s = 0.05 "time over which an injected speed is ramped to zero on abort, s";
param rw u32 filter_type_#[4] "design of biquad i: 0 none, 1 notch, 2 lowpass";
param rw float filter_freq_#[4] "notch centre or lowpass natural frequency, Hz";
param rw float filter_width_#[4] "notch -3 dB width (Hz) or lowpass damping";
param rw float filter_depth_#[4] "notch depth, dB";
param r u32 build = 2 "version of this component";
variable double v0 = 0;
variable int ticks = 0;
variable int k = 0;
variable int nramp = 0;
function _ "pass the stream or rest the axis";
license "GPL";
include <rtapi_math.h>;
;;
FUNCTION(_) {
    if (!(abort || !enabled || !homed)) {
        pos_cmd = base + stream_pos;
        speed_inj = stream_speed;
        open = stream_open;
        rec = stream_rec;
        index = stream_index;
        resting = 0;
        tripped = 0;
        ferror_now = pos_cmd - feedback;
        if (ticks < 2) {          /* the feedback is valid from the second period on */
            ticks++;
            return;
        }
        if (ferror > 0.0 && fabs(ferror_now) > ferror) {
            tripped = 1;
            abort = 1;
        }
        return;
    }
    if (!resting) {
        resting = 1;
        v0 = open ? speed_inj : 0.0;
        k = 0;
        nramp = (int)(ramp_s / fperiod + 0.5);
    }
    rec = 0;
    if (open && k < nramp) {
        k++;
        speed_inj = v0 * (1.0 - (double)k / nramp);
        pos_cmd += r * speed_inj * fperiod;
    } else {
        open = 0;
        speed_inj = 0.0;
    }
    ferror_now = pos_cmd - feedback;
}
'''


# --- HAL access --------------------------------------------------------------------------------

class Hal:
    """halcmd, halstreamer and halsampler of one HAL session, as subprocesses."""

    def __init__(self, bin_dir: str | Path = "/usr/bin", timeout_s: float = 10.0):
        self.bin = Path(bin_dir)
        self.timeout_s = timeout_s
        if not (self.bin / "halcmd").exists():
            raise DriverError(f"{self.bin / 'halcmd'} not found: LinuxCNC is not installed",
                              hint=INSTALL_HINT)

    def tool(self, name: str) -> str:
        return str(self.bin / name)

    def sampler(self, channel: int, count: int) -> subprocess.Popen:
        """halsampler for ``count`` samples, its output line-buffered (stdbuf) so that the
        samples before a trip are not left in its stdio buffer."""
        argv = [self.tool("halsampler"), "-c", str(channel), "-n", str(count)]
        stdbuf = shutil.which("stdbuf")
        return subprocess.Popen(([stdbuf, "-oL"] if stdbuf else []) + argv, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)

    def cmd(self, lines: list[str]) -> list[str]:
        """Run halcmd commands (one process); their output lines. DriverError on any error."""
        try:
            p = subprocess.run([self.tool("halcmd"), "-s", "-f"], input="\n".join(lines) + "\n",
                               capture_output=True, text=True, timeout=self.timeout_s)
        except subprocess.TimeoutExpired:
            raise DriverError(f"halcmd did not answer in {self.timeout_s:g} s",
                              hint="is the HAL session running? (halrun, or LinuxCNC)") from None
        if p.returncode != 0:
            err = " ".join((p.stderr or p.stdout).split())[:300]
            raise DriverError(f"halcmd failed: {err}",
                              hint="start the HAL session (machdr-sim hal-rig --start, or LinuxCNC) "
                              "and check the [linuxcnc] names")
        return [ln.strip() for ln in p.stdout.splitlines() if ln.strip()]

    def get(self, names: list[str]) -> dict[str, float]:
        """Values of pins or parameters (bit TRUE/FALSE as 1.0/0.0), halcmd's 7 digits."""
        out = self.cmd([f"getp {n}" for n in names])
        if len(out) != len(names):
            raise DriverError(f"halcmd returned {len(out)} values for {len(names)} names: {out[:3]}")
        return {n: _number(v) for n, v in zip(names, out)}

    def set(self, values: dict[str, float | int | bool]) -> None:
        """Write pins (unlinked) or parameters, in order, in one halcmd process."""
        if values:
            self.cmd([f"setp {n} {_text(v)}" for n, v in values.items()])

    def alive(self) -> bool:
        """A session runs: a component besides halcmd itself (which, alone, makes and drops an
        empty HAL of its own) is loaded."""
        try:
            lines = self.cmd(["show comp"])
        except DriverError:
            return False
        return any(len(ln.split()) >= 3 and not ln.split()[2].startswith("halcmd") for ln in lines)


def _number(v: str) -> float:
    s = v.strip().upper()
    if s in ("TRUE", "FALSE"):
        return 1.0 if s == "TRUE" else 0.0
    try:
        return float(int(s, 16)) if s.startswith("0X") else float(s)
    except ValueError:
        raise DriverError(f"halcmd returned {v!r}, not a number") from None


def _text(v) -> str:
    if isinstance(v, bool):
        return "1" if v else "0"
    return repr(float(v)) if isinstance(v, float) else str(v)
