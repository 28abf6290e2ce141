"""`machdr-cloud`: the cloud service command line (identify, tune, new-epoch)."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from machdr.shared.clitools import debug_option, emit_json, main_of, number_option, set_debug
from machdr.shared.errors import ConfigError, UsageError

app = typer.Typer(no_args_is_help=True, add_completion=False, rich_markup_mode="markdown",
                  help="Machine Dr. cloud service.")  # markdown: "[http] token" is not a rich tag

MachineOpt = Annotated[str, typer.Option("--machine", "-m",
                                         help="Machine TOML file or built-in name (mcu5x).")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document.")]


class Method(str, Enum):
    auto = "auto"
    two_step = "two-step"
    joint = "joint"


class Structure(str, Enum):
    full = "full"
    p_pi = "p-pi"
    held = "held"


class Solver(str, Enum):
    lsq = "lsq"
    pso = "pso"
    pso_lsq = "pso+lsq"


@app.callback()
def _root(debug: Annotated[bool, debug_option()] = False) -> None:
    set_debug(debug)


@app.command()
def version() -> None:
    """Print the installed version."""
    from importlib.metadata import version as v
    typer.echo(v("machdr"))


def _masses(specs: list[str], machine, known: bool) -> dict[str, float]:
    """--mass-kg X=250 ... and --known-mass (the machine file's plant.mt of every linear axis)."""
    out = {}
    if known:
        out = {n: a.plant.mt for n, a in machine.axes.items() if a.kind == "linear"}
    for spec in specs:
        name, _, value = spec.partition("=")
        try:
            mass = float(value)
        except ValueError:
            raise UsageError(f"--mass-kg {spec!r} is not AXIS=KG", hint="e.g. --mass-kg X=250.8") from None
        ax = machine.axis(name)
        if ax.kind != "linear" or not mass > 0:
            raise UsageError(f"--mass-kg {spec!r}: needs a linear axis and a positive mass",
                             hint="e.g. --mass-kg X=250.8")
        out[name.upper()] = mass
    return out


@app.command()
def identify(files: Annotated[list[Path], typer.Argument(help="Capture files (.mcap).")],
             machine: MachineOpt = "mcu5x",
             mass_kg: Annotated[Optional[list[str]], typer.Option(
                 "--mass-kg", help="Known table mass of a linear axis, AXIS=KG (repeatable).")] = None,
             known_mass: Annotated[bool, typer.Option(
                 "--known-mass", help="Take every linear axis's table mass from the machine file.")] = False,
             solver: Annotated[Solver, typer.Option(help="lsq (default), pso (the paper's) or pso+lsq.")] = Solver.lsq,
             json_: JsonOpt = False) -> None:
    """Identify each axis found in the capture files (velocity and position loops).

    An axis whose data cannot give a model is refused with the reason on stderr; the models of
    the other axes are still printed (all refused: exit 1)."""
    from machdr.shared import machine as machines

    from . import engine
    m = machines.load(machine)
    refused: list = []
    models = engine.identify_files(m, files, _masses(mass_kg or [], m, known_mass), solver.value,
                                   refused)
    if refused and not models:
        raise refused[0][1]
    for axis, exc in refused:   # the other axes' models are still printed
        typer.echo(f"machdr-cloud: refused axis {axis}: {exc.oneline()}", err=True)
    docs = [x.as_dict() for x in models]
    if json_:
        emit_json(docs)
        return
    typer.echo(f"{'axis':4} {'kind':7} {'jm':>10} {'bm':>9} {'mt':>9} {'k':>10} {'ct':>9} "
               f"{'f_res Hz':>9} {'zeta':>6} {'fit':>6} {'coh':>5} {'bw Hz':>6}")
    num = lambda v, f: "-" if v is None else format(v, f)  # noqa: E731
    for d in docs:
        p = d["params"]
        typer.echo(f"{d['axis']:4} {d['kind']:7} {num(p['jm'], '10.4g')} {num(p['bm'], '9.4g')} "
                   f"{num(p.get('mt'), '9.4g')} {num(p.get('k'), '10.4g')} {num(p.get('ct'), '9.4g')} "
                   f"{num(d['resonance_hz'], '9.2f')} {num(d['damping_ratio'], '6.3f')} "
                   f"{d['fit_error']:6.3f} {d['coherence_mean']:5.2f} {num(d['bw_hz'], '6.2f')}")
        for w in d["warnings"]:
            typer.echo(f"     ! {w}")


@app.command()
def stiffness(files: Annotated[list[Path], typer.Argument(help="Captures of one linear axis at several positions.")],
              machine: MachineOpt = "mcu5x",
              json_: JsonOpt = False) -> None:
    """Fit the screw's stiffness along the travel from captures taken at several positions
    (`machdr-agent capture --position-mm`): each identified alone, K/Mt against position, and
    support points for the machine file's plant.k_at (K from its table mass)."""
    from machdr.shared import capturefile
    from machdr.shared import machine as machines

    from . import engine
    from . import stiffness as stf
    m = machines.load(machine)
    caps = [capturefile.read(p) for p in files]
    axes = sorted({c.meta.axis.upper() for c in caps})
    if len(axes) != 1:
        raise ConfigError(f"captures of axes {', '.join(axes)}", hint="give captures of one axis")
    axis = axes[0]
    ax = m.axis(axis)
    if ax.kind != "linear":
        raise ConfigError(f"axis {axis} is rotary: it has no screw", hint="give a linear axis")
    pts = [stf.point(engine.identify_captures(m, [c], {axis: ax.plant.mt})[0], c.meta.start_position,
                     c.meta.capture_id, c.meta.payload_kg or 0.0, ax.plant.mt) for c in caps]
    f = stf.fit(axis, pts, ax.plant.mt)
    lo, hi = ax.travel_mm or (min(p.position_mm for p in pts), max(p.position_mm for p in pts))
    doc = {**f.as_dict(), "variation_over_travel": f.variation(lo, hi),
           "k_at": f.k_at([lo, 0.5 * (lo + hi), hi])}
    if json_:
        emit_json(doc)
        return
    for p in f.points:
        typer.echo(f"{axis} at {p.position_mm:9.2f} mm: K/Mt {p.k_mt:.6g} ± {p.k_mt_stderr:.2g} 1/s²")
    typer.echo(f"K/Mt = {f.k_mt_0:.6g} (± {f.k_mt_0_stderr:.2g}) + {f.k_mt_slope:.4g} (± "
               f"{f.k_mt_slope_stderr:.2g})·x/mm: {100 * doc['variation_over_travel']:+.1f} % over the travel")
    if doc["k_at"]:
        typer.echo("machine file: k_at = " + json.dumps([[round(x, 3), float(f"{k:.5g}")] for x, k in doc["k_at"]]))


def _load_models(path: Path) -> list:
    try:
        docs = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"models file {str(path)!r} not found",
                          hint="write it with `machdr-cloud identify ... --json > models.json`") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"models file {str(path)!r} is not JSON: {exc}",
                          hint="pass the JSON that `machdr-cloud identify --json` prints") from None
    if not isinstance(docs, list) or not docs or not all(isinstance(d, dict) and "axis" in d
                                                         for d in docs):
        raise ConfigError(f"models file {str(path)!r} is not a non-empty list of axis models",
                          hint="pass the JSON that `machdr-cloud identify --json` prints")
    from .identification import Identification
    return [Identification.parse(d, f"models file {path}") for d in docs]


@app.command()
def tune(files: Annotated[Optional[list[Path]], typer.Argument(
             help="Capture files, identified here (instead of --models): the newest of each "
                  "axis gives its model, captures at other positions or payloads are cases the "
                  "design must hold on too, repeats at one position give the run-to-run spread.")] = None,
         machine: MachineOpt = "mcu5x",
         models: Annotated[Optional[Path], typer.Option(
             "--models", help="Identified models (identify --json); default: the machine file's plant.")] = None,
         method: Annotated[Method, typer.Option(help="auto (better of both), two-step or joint.")] = Method.auto,
         verify: Annotated[bool, typer.Option(help="Cross-check each design with python-control.")] = True,
         structure: Annotated[Structure, typer.Option(
             help="full: gains, a notch at the table mode where it helps and the feedforward; "
                  "p-pi: the paper's three gains only; held: the gains with the axis's own "
                  "filters and feedforward kept.")] = Structure.full,
         circle_radius_mm: Annotated[float, number_option(
             "--circle-radius-mm", min=0.1, max=1000.0,
             help="Radius of the circle test the tracking is predicted for.")] = 10.0,
         circle_feed_mm_min: Annotated[float, number_option(
             "--circle-feed-mm-min", min=1.0, max=100_000.0,
             help="Feed of that circle test.")] = 6000.0,
         simulate: Annotated[bool, typer.Option(
             help="Run every plane's circle test on the simulated machine too, before and after "
                  "(the machine file's plant with its friction).")] = True,
         schedule: Annotated[Optional[bool], typer.Option(
             "--schedule/--no-schedule",
             help="Also schedule each linear axis's settings along its travel (axes with "
                  "plant.k_at); default: the machine file's [tuning] schedule.")] = None,
         json_: JsonOpt = False) -> None:
    """Recommend synchronised gains for every axis (nothing is written to the machine).

    Each axis's tracking x/x_ref (peak, bandwidth, and its radial and following error on the
    circle test) and every plane's circle are predicted before and after, from the linear
    model and (``--simulate``) on the simulator."""
    from machdr.shared import circle
    from machdr.shared import gains as gainset
    from machdr.shared import machine as machines

    from . import engine
    m = machines.load(machine)
    test = circle.CircleTest(circle_radius_mm * 1e-3, circle_feed_mm_min / 6e4)
    if files and models:
        raise UsageError("give capture files or --models, not both", hint="one source of models")
    caps = _captures(files) if files else []
    idents = engine.identify_captures(m, caps) if caps else _load_models(models) if models else None
    kw = dict(method=method.value, circle_test=test, structure=structure.value,
              measured=engine.identify_positions(m, caps) if caps else None)
    found = engine.tune_machine(m, idents, verify=verify, schedule=schedule, **kw)
    if caps:
        from . import spread
        found = spread.with_spread(found, spread.repeat_spreads(m, caps, idents, **kw))
    doc = found.model_dump(mode="json")
    if simulate:
        for c in doc["circle"]:
            c["simulated"] = simulated_circle(m, c["plane"], doc["axes"], test)
    if json_:
        emit_json(doc)
        return
    for g in doc["groups"]:
        typer.echo(f"group {'+'.join(g['axes'])}: common position bandwidth {g['bw_hz']:.3f} Hz "
                   f"(set by {g['limited_by']})")
    typer.echo(f"{'axis':4} {'':6} {'Kpp':>9} {'Kvp':>9} {'Kvi':>10} {'BWpos':>7} {'BWvel':>7} "
               f"{'GMv':>6} {'PMv':>6} {'GMp':>6} {'PMp':>6}  method / binding")
    f = lambda v, p=1: "inf" if v is None else f"{v:.{p}f}"  # noqa: E731
    for a in doc["axes"]:
        for label, g, pr in (("before", a["before"], a["predicted_before"]),
                             ("after", a["after"], a["predicted"])):
            v, p = pr["velocity"], pr["position"]
            tail = f"  {a['method']}; {', '.join(a['binding'])}" if label == "after" else ""
            typer.echo(f"{a['axis']:4} {label:6} {g['kpp']:9.3f} {g['kvp']:9.3f} {g['kvi']:10.2f} "
                       f"{f(p['bw_hz'], 2):>7} {f(v['bw_hz'], 1):>7} {f(v['gm_db']):>6} "
                       f"{f(v['pm_deg']):>6} {f(p['gm_db']):>6} {f(p['pm_deg']):>6}{tail}")
        extra = gainset.text(a["after"]).partition(" ")[2]
        if extra:
            typer.echo(f"     settings: {extra}")
        t0, t1 = a["predicted_before"]["tracking"], a["predicted"]["tracking"]
        typer.echo(f"     tracking on R {circle_radius_mm:g} mm at {circle_feed_mm_min:g} mm/min: radial "
                   f"{t0['circle_radial_um']:.1f} -> {t1['circle_radial_um']:.1f} um, following "
                   f"{t0['following_um']:.0f} -> {t1['following_um']:.0f} um, peak "
                   f"{t1['peak_db']:+.2f} dB")
        for line in _worst_lines(a):
            typer.echo("     " + line)
        for pt in a.get("schedule_points", []):
            g = next(x["gains"] for x in a["schedule"]["points"] if x["position_mm"] == pt["position_mm"])
            typer.echo(f"     scheduled at {pt['position_mm']:g} mm: Kpp {g['kpp']:.3f} Kvp "
                       f"{g['kvp']:.3f} Kvi {g['kvi']:.2f}, BWpos {pt['bw_hz']:.2f} Hz (this point "
                       f"alone {pt['best_bw_hz']:.2f} Hz, {pt['cases']} cases)")
        for i in a["infeasible"]:
            need = "" if i.get("needed") is None else f": needs {i['constraint']} = {i['needed']}"
            typer.echo(f"     ! infeasible {i['constraint']} (limit {i['limit']}){need} — {i['reason']}")
        if a.get("verified") and not a["verified"].get("agree", True):
            typer.echo("     ! python-control disagrees with the engine's metrics: "
                       + json.dumps(a["verified"]["diff"]))
        for line in _spread_lines(a.get("spread")):
            typer.echo("     " + line)
        k = a.get("stiffness")
        if k:
            typer.echo(f"     K along the travel (measured at {', '.join(f'{x:g}' for x in k['positions_mm'])} "
                       f"mm): {100 * k['variation_over_travel']:+.1f} % ± {100 * k['variation_stderr']:.1f} % "
                       f"over the travel (machine file {100 * k['machine_file_variation']:+.1f} %)")
            for w in k["warnings"]:
                typer.echo(f"     ! {w}")
    for c in doc["circle"]:
        sim = c.get("simulated")
        if sim:
            b, a = sim["before"], sim["after"]
            typer.echo(f"circle {c['plane']} on the simulator: roundness {b['roundness_um']:.1f} -> "
                       f"{a['roundness_um']:.1f} um, largest quadrant glitch {b['glitch_max_um']:.2f} "
                       f"-> {a['glitch_max_um']:.2f} um")
    typer.echo("nothing was written to the machine; apply with the agent after review")


def _captures(files: list[Path]) -> list:
    from machdr.shared import capturefile
    return [capturefile.read(p) for p in files]


def _worst_lines(a: dict) -> list[str]:
    """A robust design's worst case over its cases and its price in bandwidth, in two lines."""
    w = a["predicted"].get("worst")
    if not w:
        return []
    f = lambda v: "inf" if v is None else f"{v:.2f}"  # noqa: E731
    v, p = w["velocity"], w["position"]
    out = [f"worst of {w['cases']} cases: GMv {f(v['gm_db'])} PMv {f(v['pm_deg'])} GMp {f(p['gm_db'])} "
           f"PMp {f(p['pm_deg'])} (GMp at {w['case'].get('position.gm_db', '-')})"]
    r = a.get("robustness") or {}
    if r.get("nominal_bw_hz"):
        out.append(f"price of robustness: alone {r['nominal_bw_hz']:.2f} Hz on the nominal plant, "
                   f"{r['robust_bw_hz']:.2f} Hz on every case (-{r['price_pct']:.1f} %)")
    return out


def _spread_lines(sp: dict | None) -> list[str]:
    """The run-to-run spread of one axis as text (tune's output)."""
    if not sp:
        return []
    pct = lambda q: "–" if q.get("rel_std") is None else f"{100 * q['rel_std']:.2g} %"  # noqa: E731
    rng = lambda q: "–" if q.get("rel_range") is None else f"{100 * q['rel_range']:.2g} %"  # noqa: E731
    from .spread import WORDS
    parts = [f"{WORDS.get(k, k)} ±{pct(q)} (range {rng(q)})"
             for k, q in list(sp["params"].items()) + list(sp["gains"].items())]
    coh = ("" if sp.get("coherence_min") is None
           else f"; coherence γ² min {sp['coherence_min']:.2f}, mean {sp['coherence_mean']:.3f}")
    return ([f"spread over {sp['sets']} capture sets (1σ relative): " + ", ".join(parts) + coh]
            + [f"! {w}" for w in sp.get("warnings") or []])


SIMULATED_KEYS = ("max_radial_um", "min_radial_um", "roundness_um", "mean_radial_um",
                  "contour_max_mm", "quadrant_glitches")


def simulated_circle(m, plane: str, axes: list[dict], test) -> dict:
    """One plane's circle test on the simulator (friction, quantisation; one revolution, a fixed
    noise seed) at the settings before and after: ISO 230-4 style radial figures and glitches."""
    from machdr.shared.gains import Gains
    from machdr.simulator.cli import virtual_circle
    out: dict = {"source": "simulator (the machine file's plant, with friction)"}
    for which in ("before", "after"):
        g = {a["axis"]: Gains(**a[which]) for a in axes if a["axis"] in plane}
        r = virtual_circle(m, plane, g, radius_mm=test.radius_m * 1e3,
                           feed_mm_min=test.feed_m_s * 6e4, periods=1, seed=1)
        fig = {k: r[k] for k in SIMULATED_KEYS if k in r}
        fig["glitch_max_um"] = max((x["height_um"] for x in r.get("quadrant_glitches", [])), default=0.0)
        out[which] = fig
    return out


@app.command("new-epoch")
def new_epoch(config_: Annotated[Optional[Path], typer.Option("--config", "-c", help="cloud.toml.")] = None,
              data_dir: Annotated[Optional[Path], typer.Option(
                  "--data-dir", help="Overrides [cloud] data_dir.")] = None,
              json_: JsonOpt = False) -> None:
    """Start a new history epoch: every agent then accepts the next signed recommendation
    whatever its seq.

    Run it on the cloud after restoring its history from an older backup, when agents refuse
    its recommendations as stale_seq or stale_epoch (a cloud with a new, empty data directory
    starts a new epoch by itself). Safe while `machdr-cloud run` is running: the next
    recommendation carries the new epoch. Prints the epoch (unix microseconds)."""
    import datetime as dt

    from . import config
    from .store import Store
    cfg = config.load(config_) if config_ else config.default()
    path = (data_dir if data_dir is not None else cfg.path(cfg.cloud.data_dir)) / "history.db"
    if not path.exists():
        raise ConfigError(f"no history database at {path}",
                          hint="give the cloud's --config or --data-dir")
    st = Store(path)
    try:
        old, new = st.epoch(), st.new_epoch()
    finally:
        st.close()
    when = dt.datetime.fromtimestamp(new / 1e6, dt.timezone.utc).isoformat(timespec="microseconds")
    if json_:
        emit_json({"epoch": new, "previous": old, "utc": when, "database": str(path)})
        return
    typer.echo(f"history epoch {new} ({when}), was {old}: {path}")
    typer.echo("agents accept the next signed recommendation whatever its seq")


from .cli_service import register  # noqa: E402  (daemon and remote views: run, monitor, history)

register(app)
from .report import register as _register_report  # noqa: E402

_register_report(app)
from .dashboard.cli import register as _register_dashboard  # noqa: E402

_register_dashboard(app)
main = main_of(app, "machdr-cloud")
