"""Scene files (TOML): parse, validate, and the paper's pillar scene.

The keys are the public contract (docs/scene.md). Every problem is reported as an
InputError naming the key, before anything is computed or written.
"""

from __future__ import annotations

import copy
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pbem.errors import InputError
from pbem.parameters import EWALD_TOL, EWALD_WINDOWS, QuadratureParams

# Allowed keys per section; anything else is an error (typos must not pass silently).
_DOMAIN_KEYS = {"box", "flow"}
_EWALD_KEYS = {"tol", "xi", "images"}
_MESH_KEYS = {"size", "corner_size", "corner_distance"}
_BODY_KEYS = {
    "pillar": {"kind", "name", "section", "center", "side", "radius"},
    "sphere": {"kind", "name", "center", "radius"},
    "mesh": {"kind", "name", "file"},
}
_TOP_KEYS = {"domain", "ewald", "mesh", "quadrature", "bodies", "cells", "adhesion", "time",
             "output"}
_CELLS_KEYS = {"radius", "influx_rate", "seed", "contact", "contact_distance",
               "wall_adherent", "wall_adherent_file",
               "wall_adherent_dt", "place"}
_PLACE_KEYS = {"position", "state"}
_ADHESION_KEYS = {"k", "c", "r_ad", "r_det", "r_ad_wall", "pairs", "wall_capture"}
BOND_PAIRS = ("eps", "free-eps", "wall-path")  # [adhesion] pairs: which pairs within r_ad bond (cells.new_bonds)
_TIME_KEYS = {"t_end", "dt", "scheme", "tol", "cluster_radius", "cluster_radius_max", "cluster_margin", "cluster_screen", "compression_explicit", "locate_events", "swept_bonds", "gain_adapt", "speed_limit",
              "local", "local_stages", "tracer_substeps"}
_OUTPUT_KEYS = {"every", "checkpoint_every", "average_from"}
CELL_STATES = ("free", "bonded", "wall")  # codes 0, 1, 2 in arrays and files
SCHEMES = ("rk2", "ros2", "imex2", "rosw3", "euler")
MAX_STEPS = 1e9  # [time]: t_end / dt, beyond any run
MAX_CELLS_ENTERING = 1e7  # [cells]: influx_rate * t_end, beyond any run's memory
MAX_BOND_SUBSTEPS = 1e6  # rk2: bond sub-steps per step for one bond (cells.step.Integrator.substeps)
LOCAL_SCHEMES = ("heun", "rkc")  # [time] local: rk2's integrator of its stiff local part
MAX_LOCAL_STAGES = 200

DEFAULT_TOL = EWALD_TOL
DEFAULT_SIZE = 1.5


@dataclass(frozen=True)
class Body:
    """One wall body: a z-spanning pillar, a sphere, or an imported surface mesh."""

    kind: str
    name: str
    center: tuple[float, ...] = ()
    section: str | None = None
    side: float | None = None
    radius: float | None = None
    file: Path | None = None
    key: str = ""  # "bodies[i]", for error messages

    def half_extent_xy(self) -> tuple[float, float]:
        """Return the half widths (x, y) of the body's footprint."""
        if self.kind == "pillar" and self.section == "square":
            return (self.side / 2, self.side / 2)
        return (self.radius, self.radius)


@dataclass(frozen=True)
class EwaldSpec:
    """Ewald summation request: a tolerance, or the paper's fixed truncation."""

    tol: float | None = DEFAULT_TOL
    xi: float | None = None
    images: int | None = None


@dataclass(frozen=True)
class PlacedCell:
    """A cell given explicitly in [[cells.place]]."""

    position: tuple[float, float, float]
    state: str


@dataclass(frozen=True)
class CellsSpec:
    """[cells]: point cells of radius a; influx at x = 0; wall-adherent cells (Appendix A.1)."""

    radius: float = 1.0
    influx_rate: float = 0.0            # cells per unit time through the whole inlet plane
    seed: int = 0
    wall_adherent: int = 0              # generate this many by the Appendix A.1 procedure
    wall_adherent_file: Path | None = None
    wall_adherent_dt: float | None = None  # time step of the A.1 pre-run (default time.dt)
    place: tuple[PlacedCell, ...] = ()
    contact: float = 0.0                # steric contact stiffness k_c* (mu U); 0 = off (the paper)
    contact_distance: float = 2.0       # centres closer than this push apart (a); default 2 radius


@dataclass(frozen=True)
class AdhesionSpec:
    """[adhesion]: Maxwell bonds (eqs 2.8-2.10) in units of mu, U, a."""

    k: float = 100.0                    # k* = k / (mu U)
    c: float = 1000.0                   # c* = c / (mu a)
    r_ad: float = 3.0                   # bonds form within this centre distance (a)
    r_det: float = 12.0                 # and break beyond this one (a)
    r_ad_wall: float = 1.0              # Appendix A.1: a flowing cell this close to a wall sticks
    pairs: str = "eps"                  # "eps": any pair with a wall or bonded cell bonds;
                                        # "free-eps": only a free cell with one (capture only);
                                        # "wall-path": any pair with a cell joined to a wall
    wall_capture: bool = False          # Fig. 8a: any cell within r_ad_wall of a wall sticks to it
                                        # during the run too (not only in the A.1 pre-run)


@dataclass(frozen=True)
class TimeSpec:
    """[time]: the run's end time, step and scheme (t* = t U / a)."""

    t_end: float
    dt: float = 0.05
    scheme: str = "rk2"
    tol: float = 0.2  # rk2: largest error indicator per sub-step, a; 0 = fixed steps dt
    cluster_radius: float = 0.0  # rk2: cells within it set the local mobility gain, a; 0 = off
    # a cell farther than cluster_radius from every analytic body sums its gain over its
    # distance to the nearest body, up to this (a); None: cluster_radius everywhere
    cluster_radius_max: float | None = None
    # rk2 multirate: the fraction of Gershgorin's bound the cluster gain takes; 0.6 (> 1/2)
    # damps every mode of open-flow RPY, walls screen the flow and allow less (cells.step)
    cluster_margin: float = 0.6
    # rk2 multirate: the bound with each pair's flow screened by the nearest pillar face
    # (Blake's image system) and the cell's own by Faxen's wall factor (cells.rpy)
    cluster_screen: bool = False
    # rk2 multirate: compressed bonds (f < 0 at a sub-step's start) act along their start
    # direction in the local part, so that their negative transverse stiffness (buckling) is
    # not sped up by the cluster gain; the rotation goes to the explicit part (cells.step)
    compression_explicit: bool = False
    locate_events: bool = False  # split a step at each bond's break or formation (step.Integrator._take)
    # bonds also form, at the step's end, for pairs whose straight paths over the step came
    # within r_ad, unstressed at their length then (cells.model.new_bonds): formation
    # that does not depend on how often it is looked for
    swept_bonds: bool = False
    # rk2 multirate: lower the cluster gain of the few cells behind a sub-step over tol, and let
    # it recover (cells.step, "adaptive gain")
    gain_adapt: bool = False
    speed_limit: float | None = None  # a cell faster than this (a per unit time) is a blow-up;
    # None: SPEED_LIMIT_FLOW times |domain.flow| (no limit without a flow)
    local: str = "heun"  # rk2's local part (bonds, dashpots): Heun sub-steps, or RKC2 steps
    local_stages: int = 16  # local = "rkc": the most stages per RKC2 step
    tracer_substeps: bool = True  # rk2, tol > 0: free cells take their own sub-steps in the
    # step's flow (interpolated in time) when only their error indicator exceeds tol

    @property
    def n_steps(self) -> int:
        return steps_of(self.t_end, self.dt)

    def at(self, step: int) -> float:
        """Return the time of step `step`, a/U: the one place that knows it is step * dt."""
        return step * self.dt


@dataclass(frozen=True)
class OutputSpec:
    """[output]: snapshot and checkpoint intervals (multiples of dt), averaging window start."""

    every: float
    checkpoint_every: float
    average_from: float

    def every_steps(self, dt: float) -> int:
        return steps_of(self.every, dt)

    def checkpoint_steps(self, dt: float) -> int:
        return steps_of(self.checkpoint_every, dt)


def steps_of(t: float, dt: float) -> int:
    """Return the whole number of steps dt in t (t is a multiple of dt to 1e-9)."""
    return int(round(t / dt))


@dataclass
class Scene:
    """A validated scene. `raw` is the parsed TOML, kept for overrides (pbem converge)."""

    box: tuple[float, float, float] | None
    flow: tuple[float, float, float]
    ewald: EwaldSpec | None
    mesh_size: float
    bodies: list[Body]
    raw: dict[str, Any] = field(repr=False, default_factory=dict)
    base_dir: Path = Path(".")
    mesh_corner_size: float | None = None      # edge size at square pillars' vertical edges
    mesh_corner_distance: float | None = None  # distance over which it grows to mesh_size
    quad: QuadratureParams = field(default_factory=QuadratureParams)
    cells: CellsSpec | None = None         # a dynamic run: [time] given (cells default)
    adhesion: AdhesionSpec | None = None
    time: TimeSpec | None = None
    output: OutputSpec | None = None

    @property
    def periodic(self) -> bool:
        return self.box is not None

    @property
    def dynamic(self) -> bool:
        """Return True when the scene is a time-dependent cell run ([time] given)."""
        return self.time is not None


# --------------------------------------------------------------------------- helpers

def _time_bool(tm: dict, key: str) -> bool:
    """Return [time] key as a bool (TimeSpec's default when absent); anything else is an InputError."""
    v = tm.get(key, getattr(TimeSpec, key))
    if not isinstance(v, bool):
        raise InputError(f"time.{key}", f"must be true or false, got {v!r}")
    return v


def _num(value: Any, key: str, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(key, f"must be a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise InputError(key, f"must be finite, got {value!r}")
    if positive and v <= 0:
        raise InputError(key, f"must be > 0, got {value!r}")
    if nonneg and v < 0:
        raise InputError(key, f"must be >= 0, got {value!r}")
    return v


def _vec(value: Any, key: str, n: int, positive: bool = False) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise InputError(key, f"must be a list of {n} numbers, got {value!r}")
    if len(value) != n:
        raise InputError(key, f"must have {n} components, got {len(value)}")
    return tuple(_num(v, f"{key}[{i}]", positive=positive) for i, v in enumerate(value))


def _table(value: Any, key: str) -> dict:
    if not isinstance(value, dict):
        raise InputError(key, f"must be a table, got {value!r}")
    return value


def _check_keys(d: dict, allowed: set[str], prefix: str) -> None:
    for k in d:
        if k not in allowed:
            raise InputError(f"{prefix}{k}", f"unknown key (allowed: {', '.join(sorted(allowed))})")


# --------------------------------------------------------------------------- parsing

def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene TOML file."""
    p = Path(path)
    if not p.is_file():
        raise InputError(str(path), "scene file not found")
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise InputError(str(path), f"not valid TOML ({e})") from None
    except UnicodeDecodeError:
        raise InputError(str(path), "not a text file") from None
    return parse_scene(raw, base_dir=p.parent)


def parse_scene(raw: dict[str, Any], base_dir: str | Path = ".") -> Scene:
    """Validate a parsed scene dictionary and return a Scene."""
    base_dir = Path(base_dir)
    _check_keys(raw, _TOP_KEYS, "")
    dom = _table(raw.get("domain", {}), "domain")
    _check_keys(dom, _DOMAIN_KEYS, "domain.")
    box = _vec(dom["box"], "domain.box", 3, positive=True) if "box" in dom else None
    flow = _vec(dom.get("flow", [1.0, 0.0, 0.0]), "domain.flow", 3)

    ewald = None
    if "ewald" in raw:
        ew = _table(raw["ewald"], "ewald")
        _check_keys(ew, _EWALD_KEYS, "ewald.")
        if box is None:
            raise InputError("ewald", "only for periodic scenes (set domain.box or remove [ewald])")
        if "tol" in ew and "images" in ew:
            raise InputError("ewald.images", "give either ewald.tol or ewald.images (paper mode), not both")
        xi = _num(ew["xi"], "ewald.xi", positive=True) if "xi" in ew else None
        if "images" in ew:
            im = ew["images"]
            if isinstance(im, bool) or not isinstance(im, int) or im < 1:
                raise InputError("ewald.images", f"must be a whole number >= 1, got {im!r}")
            ewald = EwaldSpec(tol=None, xi=xi, images=im)
        else:
            tol = _num(ew.get("tol", DEFAULT_TOL), "ewald.tol", positive=True)
            if tol >= 0.1:
                raise InputError("ewald.tol", f"must be < 0.1, got {tol!r}")
            if tol < 1e-12:
                raise InputError("ewald.tol", f"must be >= 1e-12 (double precision), got {tol!r}")
            ewald = EwaldSpec(tol=tol, xi=xi)
    elif box is not None:
        ewald = EwaldSpec()

    msh = _table(raw.get("mesh", {}), "mesh")
    _check_keys(msh, _MESH_KEYS, "mesh.")
    size = _num(msh.get("size", DEFAULT_SIZE), "mesh.size", positive=True)
    corner_size = corner_dist = None
    if "corner_size" in msh:
        corner_size = _num(msh["corner_size"], "mesh.corner_size", positive=True)
        if corner_size > size:
            raise InputError("mesh.corner_size", f"must be <= mesh.size ({size:g}), got {corner_size:g}")
    if "corner_distance" in msh:
        if corner_size is None:
            # Alone it would do nothing: most likely corner_size was forgotten or misspelt.
            raise InputError("mesh.corner_distance", "needs mesh.corner_size")
        corner_dist = _num(msh["corner_distance"], "mesh.corner_distance", positive=True)

    bl = raw.get("bodies", [])
    if not isinstance(bl, list):
        raise InputError("bodies", "must be an array of tables ([[bodies]])")
    bodies = [_parse_body(b, i, box, base_dir) for i, b in enumerate(bl)]
    names = [b.name for b in bodies]
    for i, n in enumerate(names):
        if names.index(n) != i:
            raise InputError(f"bodies[{i}].name", f"duplicate name {n!r}")
    if box is not None:
        for b in bodies:
            if b.kind != "mesh" and size > 0.25 * min(box):
                raise InputError("mesh.size", f"{size} is too coarse for the box (must be <= min(box)/4)")
    _check_overlaps(bodies, box)
    quad = _parse_quadrature(raw.get("quadrature", {}))
    scene = Scene(box=box, flow=flow, ewald=ewald, mesh_size=size, bodies=bodies,
                  raw=copy.deepcopy(raw), base_dir=base_dir, mesh_corner_size=corner_size,
                  mesh_corner_distance=corner_dist, quad=quad)
    _parse_dynamics(raw, scene)
    return scene


def _int(value: Any, key: str, lo: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(key, f"must be a whole number, got {value!r}")
    if value < lo:
        raise InputError(key, f"must be >= {lo}, got {value!r}")
    return value


def _multiple_of(value: float, dt: float, key: str) -> float:
    n = value / dt
    if abs(n - round(n)) > 1e-9 * max(1.0, n) or round(n) < 1:
        raise InputError(key, f"must be a whole multiple of time.dt = {dt:g}, got {value:g}")
    return value


def _parse_dynamics(raw: dict, scene: Scene) -> None:
    """Validate [cells], [[cells.place]], [adhesion], [time], [output] into scene (docs/scene.md)."""
    present = [k for k in ("cells", "adhesion", "output") if k in raw]
    if "time" not in raw:
        if present:
            raise InputError("time", f"missing: [{present[0]}] is for time-dependent runs, "
                                     "which need [time] with t_end (and dt)")
        return
    tm = _table(raw["time"], "time")
    _check_keys(tm, _TIME_KEYS, "time.")
    if "t_end" not in tm:
        raise InputError("time.t_end", "missing end time of the run (t* = t U / a)")
    t_end = _num(tm["t_end"], "time.t_end", positive=True)
    dt = _num(tm.get("dt", 0.05), "time.dt", positive=True)
    if dt > t_end:
        raise InputError("time.dt", f"must be <= time.t_end = {t_end:g}, got {dt:g}")
    scheme = tm.get("scheme", "rk2")
    if scheme not in SCHEMES:
        raise InputError("time.scheme", f"must be one of {', '.join(SCHEMES)}, got {scheme!r}")
    _multiple_of(t_end, dt, "time.t_end")
    if t_end / dt > MAX_STEPS:
        raise InputError("time.t_end" if t_end > MAX_STEPS * 0.05 else "time.dt",
                         f"t_end / dt = {t_end / dt:.3g} steps, more than a run can take "
                         f"({MAX_STEPS:g}): a larger time.dt or a smaller time.t_end")
    tol = _num(tm.get("tol", TimeSpec.tol), "time.tol", nonneg=True)
    crad = _num(tm.get("cluster_radius", TimeSpec.cluster_radius), "time.cluster_radius",
                nonneg=True)
    crmax = None
    if "cluster_radius_max" in tm:
        crmax = _num(tm["cluster_radius_max"], "time.cluster_radius_max", nonneg=True)
        if crmax < crad:
            raise InputError("time.cluster_radius_max",
                             f"must be >= time.cluster_radius = {crad:g}, got {crmax:g}")
    cmargin = _num(tm.get("cluster_margin", TimeSpec.cluster_margin), "time.cluster_margin",
                   positive=True)
    if cmargin > 1.0:
        raise InputError("time.cluster_margin", f"must be in (0, 1], got {cmargin:g}")
    screen = _time_bool(tm, "cluster_screen")
    cexp = _time_bool(tm, "compression_explicit")
    if cexp and scheme != "rk2":
        raise InputError("time.compression_explicit", f"splits the multirate step's local part: it "
                                                      f"needs time.scheme = \"rk2\", got {scheme!r}")
    locate = _time_bool(tm, "locate_events")
    swept = _time_bool(tm, "swept_bonds")
    adapt = _time_bool(tm, "gain_adapt")
    if adapt and (scheme != "rk2" or tol <= 0):
        raise InputError("time.gain_adapt", f"acts on rejected sub-steps: it needs time.scheme = "
                                            f"\"rk2\" and time.tol > 0, got {scheme!r} and {tol:g}")
    vlim = None
    if "speed_limit" in tm:
        vlim = _num(tm["speed_limit"], "time.speed_limit", positive=True)
    local = tm.get("local", TimeSpec.local)
    if local not in LOCAL_SCHEMES:
        raise InputError("time.local", f"must be one of {', '.join(LOCAL_SCHEMES)}, got {local!r}")
    stages = tm.get("local_stages", TimeSpec.local_stages)
    if isinstance(stages, bool) or not isinstance(stages, int) or not 2 <= stages <= MAX_LOCAL_STAGES:
        raise InputError("time.local_stages", f"must be a whole number in [2, {MAX_LOCAL_STAGES}], "
                                              f"got {stages!r}")
    tracers = _time_bool(tm, "tracer_substeps")
    time_spec = TimeSpec(t_end=t_end, dt=dt, scheme=scheme, tol=tol, cluster_radius=crad,
                         cluster_radius_max=crmax, cluster_margin=cmargin, cluster_screen=screen,
                         compression_explicit=cexp, locate_events=locate, swept_bonds=swept, gain_adapt=adapt, speed_limit=vlim, local=local, local_stages=stages,
                         tracer_substeps=tracers)

    out = _table(raw.get("output", {}), "output")
    _check_keys(out, _OUTPUT_KEYS, "output.")
    every = _multiple_of(_num(out["every"], "output.every", positive=True), dt, "output.every") \
        if "every" in out else dt * max(1, round(1.0 / dt))
    ck = _multiple_of(_num(out["checkpoint_every"], "output.checkpoint_every", positive=True), dt,
                      "output.checkpoint_every") \
        if "checkpoint_every" in out else dt * max(1, round(50.0 / dt))
    avg = _num(out.get("average_from", 0.25 * t_end), "output.average_from", nonneg=True)
    if avg >= t_end:
        raise InputError("output.average_from", f"must be < time.t_end = {t_end:g}, got {avg:g}")

    ad = _table(raw.get("adhesion", {}), "adhesion")
    _check_keys(ad, _ADHESION_KEYS, "adhesion.")
    d = AdhesionSpec()
    k = _num(ad.get("k", d.k), "adhesion.k", positive=True)
    c = _num(ad.get("c", d.c), "adhesion.c", positive=True)
    r_ad = _num(ad.get("r_ad", d.r_ad), "adhesion.r_ad", positive=True)
    r_det = _num(ad.get("r_det", d.r_det), "adhesion.r_det", positive=True)
    if r_det <= r_ad:
        raise InputError("adhesion.r_det", f"must be > adhesion.r_ad = {r_ad:g}, got {r_det:g}")
    r_w = _num(ad.get("r_ad_wall", d.r_ad_wall), "adhesion.r_ad_wall", positive=True)
    pairs = ad.get("pairs", d.pairs)
    if pairs not in BOND_PAIRS:
        raise InputError("adhesion.pairs", f"must be one of {', '.join(map(repr, BOND_PAIRS))}, "
                                           f"got {pairs!r}")
    capture = ad.get("wall_capture", d.wall_capture)
    if not isinstance(capture, bool):
        raise InputError("adhesion.wall_capture", f"must be true or false, got {capture!r}")

    ce = _table(raw.get("cells", {}), "cells")
    _check_keys(ce, _CELLS_KEYS, "cells.")
    radius = _num(ce.get("radius", 1.0), "cells.radius", positive=True)
    rate = _num(ce.get("influx_rate", 0.0), "cells.influx_rate", nonneg=True)
    seed = _int(ce.get("seed", 0), "cells.seed")
    contact = _num(ce.get("contact", 0.0), "cells.contact", nonneg=True)
    d_c = _num(ce.get("contact_distance", 2.0 * radius), "cells.contact_distance", positive=True)
    if d_c > 2.0 * radius * (1.0 + 1e-12):
        raise InputError("cells.contact_distance", f"must be at most 2 cells.radius = "
                                                   f"{2.0 * radius:g} (cells touch there), got {d_c:g}")
    if contact > 0 and time_spec.scheme not in ("ros2", "imex2", "rosw3"):
        raise InputError("cells.contact", f"needs time.scheme = \"ros2\" or \"imex2\" (the contact "
                                          f"is in their implicit part), got {time_spec.scheme!r}")
    box = scene.box
    if rate * time_spec.t_end > MAX_CELLS_ENTERING:
        raise InputError("cells.influx_rate", f"{rate:g} per unit time brings "
                                              f"{rate * time_spec.t_end:.3g} cells in by t_end, more "
                                              f"than {MAX_CELLS_ENTERING:g}")
    # one bond of a free cell relaxes at k/(6 pi a) + k/c (docs/dynamics.md, "Stiff bonds"): the
    # explicit schemes sub-step it, and beyond MAX_BOND_SUBSTEPS per step no run gets anywhere
    lam = k / (6.0 * math.pi * radius) + k / c
    if time_spec.scheme in ("rk2", "euler") and lam * time_spec.dt > MAX_BOND_SUBSTEPS:
        raise InputError("adhesion.k", f"a bond relaxes at {lam:.3g} per unit time (k/(6 pi a) + "
                                       f"k/c, cells.radius = {radius:g}, adhesion.c = {c:g}): "
                                       f"{lam * time_spec.dt:.3g} bond sub-steps per step of "
                                       f"{time_spec.scheme}, more than {MAX_BOND_SUBSTEPS:g}; take "
                                       "time.scheme = \"ros2\" or a smaller time.dt")
    if rate > 0 and box is None:
        raise InputError("cells.influx_rate", "needs domain.box (cells enter through the plane "
                                              "x = 0 of the periodic box)")
    if "wall_adherent" in ce and "wall_adherent_file" in ce:
        raise InputError("cells.wall_adherent_file", "give either cells.wall_adherent or "
                                                     "cells.wall_adherent_file, not both")
    n_wall = _int(ce.get("wall_adherent", 0), "cells.wall_adherent")
    if n_wall and (not scene.bodies or rate <= 0):
        raise InputError("cells.wall_adherent", "generating wall-adherent cells (Appendix A.1) "
                                                "needs bodies and cells.influx_rate > 0")
    w_dt = None
    if "wall_adherent_dt" in ce:
        w_dt = _num(ce["wall_adherent_dt"], "cells.wall_adherent_dt", positive=True)
    wfile = None
    if "wall_adherent_file" in ce:
        f = ce["wall_adherent_file"]
        if not isinstance(f, str) or not f:
            raise InputError("cells.wall_adherent_file", f"must be a file name, got {f!r}")
        wfile = Path(f) if Path(f).is_absolute() else scene.base_dir / f
        if not wfile.is_file():
            raise InputError("cells.wall_adherent_file", f"file not found: {wfile}")
    pl = ce.get("place", [])
    if not isinstance(pl, list):
        raise InputError("cells.place", "must be an array of tables ([[cells.place]])")
    placed = []
    for i, p in enumerate(pl):
        key = f"cells.place[{i}]"
        p = _table(p, key)
        _check_keys(p, _PLACE_KEYS, f"{key}.")
        if "position" not in p:
            raise InputError(f"{key}.position", "missing (x, y, z) of the cell")
        pos = _vec(p["position"], f"{key}.position", 3)
        st = p.get("state", "free")
        if st not in CELL_STATES:
            raise InputError(f"{key}.state", f"must be one of {', '.join(CELL_STATES)}, got {st!r}")
        if box is not None:
            for a in range(3):
                if not (0.0 <= pos[a] < box[a]):
                    raise InputError(f"{key}.position", f"{'xyz'[a]} = {pos[a]:g} is outside the "
                                                        f"box [0, {box[a]:g})")
        for b in scene.bodies:
            if b.kind != "mesh" and body_signed_distance(b, pos, box) < 0.0:
                raise InputError(f"{key}.position", f"{pos} is inside body {b.name!r}")
        placed.append(PlacedCell(pos, st))
    scene.cells = CellsSpec(radius=radius, influx_rate=rate, seed=seed, wall_adherent=n_wall,
                            wall_adherent_file=wfile, wall_adherent_dt=w_dt,
                            place=tuple(placed), contact=contact, contact_distance=d_c)
    scene.adhesion = AdhesionSpec(k=k, c=c, r_ad=r_ad, r_det=r_det, r_ad_wall=r_w, pairs=pairs,
                                  wall_capture=capture)
    scene.time = time_spec
    scene.output = OutputSpec(every=every, checkpoint_every=ck, average_from=avg)


def body_signed_distance(b: Body, p, box) -> float:
    """Return the signed distance (a) from point p (3,) to body b (< 0 inside; periodic images)."""
    L = box if box is not None else (None, None, None)
    if b.kind == "sphere":
        d = math.sqrt(sum(_wrap(p[k] - b.center[k], L[k]) ** 2 for k in range(3)))
        return d - b.radius
    dx = abs(_wrap(p[0] - b.center[0], L[0]))
    dy = abs(_wrap(p[1] - b.center[1], L[1]))
    if b.section == "circle":
        return math.hypot(dx, dy) - b.radius
    h = b.side / 2
    ox, oy = dx - h, dy - h
    if ox <= 0 and oy <= 0:
        return max(ox, oy)
    return math.hypot(max(ox, 0.0), max(oy, 0.0))


def _parse_quadrature(q: Any) -> QuadratureParams:
    """Validate [quadrature]: any field of QuadratureParams (docs/scene.md)."""
    import dataclasses

    q = _table(q, "quadrature")
    fields = {f.name: f for f in dataclasses.fields(QuadratureParams)}
    _check_keys(q, set(fields), "quadrature.")
    vals = {}
    for k, v in q.items():
        key = f"quadrature.{k}"
        default = getattr(QuadratureParams(), k)
        if isinstance(default, str):
            allowed = EWALD_WINDOWS if k == "ewald_window" else ("nodes", "quadrature", "edges")
            if v not in allowed:
                raise InputError(key, f"must be one of {', '.join(allowed)}, got {v!r}")
            vals[k] = v
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int) or not (1 <= v <= 32):
                raise InputError(key, f"must be a whole number in [1, 32], got {v!r}")
            vals[k] = v
        elif k in ("cell_blob", "cell_reuse"):
            vals[k] = _num(v, key, nonneg=True)
        elif k.endswith("_tol"):
            vals[k] = _num(v, key, positive=True)
            if vals[k] >= 1:
                raise InputError(key, f"must be in (0, 1), got {v!r}")
        else:
            vals[k] = _num(v, key, positive=True)
    near = vals.get("near_ratio", QuadratureParams().near_ratio)
    if vals.get("wall_local_ratio", QuadratureParams().wall_local_ratio) < near:
        raise InputError("quadrature.wall_local_ratio", f"must be >= quadrature.near_ratio = {near:g}")
    if vals.get("near_levels", 1) > 4:
        raise InputError("quadrature.near_levels", "must be <= 4 (4^levels sub-triangles)")
    return QuadratureParams(**vals)


def _parse_body(b: Any, i: int, box, base_dir: Path) -> Body:
    key = f"bodies[{i}]"
    b = _table(b, key)
    kind = b.get("kind")
    if kind not in _BODY_KEYS:
        raise InputError(f"{key}.kind", f"must be one of pillar, sphere, mesh, got {kind!r}")
    _check_keys(b, _BODY_KEYS[kind], f"{key}.")
    name = b.get("name", f"{kind}{i}")
    if not isinstance(name, str) or not name:
        raise InputError(f"{key}.name", f"must be a non-empty string, got {name!r}")
    if kind == "pillar":
        if box is None:
            raise InputError(f"{key}.kind", "a pillar spans the z period: it needs domain.box")
        section = b.get("section", "square")
        if section not in ("square", "circle"):
            raise InputError(f"{key}.section", f"must be 'square' or 'circle', got {section!r}")
        if "center" not in b:
            raise InputError(f"{key}.center", "missing (x, y) of the pillar axis")
        center = _vec(b["center"], f"{key}.center", 2)
        if section == "square":
            if "radius" in b:
                raise InputError(f"{key}.radius", "a square pillar takes 'side', not 'radius'")
            if "side" not in b:
                raise InputError(f"{key}.side", "missing side of the square section")
            return Body("pillar", name, center, "square", side=_num(b["side"], f"{key}.side", positive=True), key=key)
        if "side" in b:
            raise InputError(f"{key}.side", "a circular pillar takes 'radius', not 'side'")
        if "radius" not in b:
            raise InputError(f"{key}.radius", "missing radius of the circular section")
        return Body("pillar", name, center, "circle", radius=_num(b["radius"], f"{key}.radius", positive=True), key=key)
    if kind == "sphere":
        if "center" not in b:
            raise InputError(f"{key}.center", "missing (x, y, z) of the sphere")
        if "radius" not in b:
            raise InputError(f"{key}.radius", "missing radius of the sphere")
        return Body("sphere", name, _vec(b["center"], f"{key}.center", 3),
                    radius=_num(b["radius"], f"{key}.radius", positive=True), key=key)
    # imported mesh
    f = b.get("file")
    if not isinstance(f, str) or not f:
        raise InputError(f"{key}.file", "missing path of the surface mesh")
    p = Path(f) if Path(f).is_absolute() else base_dir / f
    if not p.is_file():
        raise InputError(f"{key}.file", f"file not found: {p}")
    return Body("mesh", name, file=p, key=key)


# --------------------------------------------------------------------------- overlaps

def _wrap(d: float, L: float | None) -> float:
    """Return the minimum-image separation of d for period L (None: not periodic)."""
    return d - L * round(d / L) if L else d


def _pillar_sq_dist(b: Body, px: float, py: float, box) -> float:
    """Return the distance from point (px, py) to the footprint of pillar b (periodic in x, y)."""
    dx = abs(_wrap(px - b.center[0], box[0]))
    dy = abs(_wrap(py - b.center[1], box[1]))
    if b.section == "circle":
        return max(math.hypot(dx, dy) - b.radius, 0.0)
    h = b.side / 2
    return math.hypot(max(dx - h, 0.0), max(dy - h, 0.0))


def _check_overlaps(bodies: list[Body], box) -> None:
    """Reject bodies that touch or overlap each other or their own periodic images."""
    L = box if box is not None else (None, None, None)
    for b in bodies:
        if b.kind == "mesh" or box is None:
            continue
        hx, hy = b.half_extent_xy()
        ext = [2 * hx, 2 * hy] + ([2 * b.radius] if b.kind == "sphere" else [])
        for k, e in enumerate(ext):
            if e >= box[k]:
                raise InputError(f"{b.key}", f"{b.name!r} overlaps its own periodic image along "
                                 f"{'xyz'[k]} (size {e:g} >= box {box[k]:g})")
    for i, a in enumerate(bodies):
        for j in range(i + 1, len(bodies)):
            b = bodies[j]
            if "mesh" in (a.kind, b.kind):
                continue
            if _overlap(a, b, L, box):
                raise InputError(f"{b.key}", f"{b.name!r} overlaps {a.name!r}")


def _overlap(a: Body, b: Body, L, box) -> bool:
    if a.kind == "sphere" and b.kind == "sphere":
        d = math.sqrt(sum(_wrap(a.center[k] - b.center[k], L[k]) ** 2 for k in range(3)))
        return d <= a.radius + b.radius
    if a.kind == "sphere" or b.kind == "sphere":
        s, p = (a, b) if a.kind == "sphere" else (b, a)
        return _pillar_sq_dist(p, s.center[0], s.center[1], box) <= s.radius
    # two pillars: both footprints periodic in x, y
    dx = abs(_wrap(a.center[0] - b.center[0], box[0]))
    dy = abs(_wrap(a.center[1] - b.center[1], box[1]))
    if a.section == "square" and b.section == "square":
        return dx <= (a.side + b.side) / 2 and dy <= (a.side + b.side) / 2
    if a.section == "circle" and b.section == "circle":
        return math.hypot(dx, dy) <= a.radius + b.radius
    sq, ci = (a, b) if a.section == "square" else (b, a)
    return _pillar_sq_dist(sq, ci.center[0], ci.center[1], box) <= ci.radius


# --------------------------------------------------------------------------- overrides

def override(scene: Scene, key: str, value: Any) -> Scene:
    """Return the scene re-validated with one dotted key (e.g. 'mesh.size') set to value."""
    raw = copy.deepcopy(scene.raw)
    parts = key.split(".")
    sections = ("domain", "ewald", "mesh", "quadrature", "cells", "adhesion", "time", "output")
    if len(parts) != 2 or parts[0] not in sections:
        raise InputError(key, f"must be SECTION.KEY with SECTION one of {', '.join(sections)} "
                              "(e.g. mesh.size)")
    sec = raw.setdefault(parts[0], {})
    if parts[0] == "ewald" and parts[1] == "tol":
        sec.pop("images", None)
    if parts[0] == "ewald" and parts[1] == "images":
        sec.pop("tol", None)
    sec[parts[1]] = value
    return parse_scene(raw, base_dir=scene.base_dir)


def parse_value(text: str) -> Any:
    """Parse one command-line value as TOML (number, list, string) or fall back to a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


# ----------------------------------------------------------------------------- TOML text
# the one writer of scene dicts (pbem sweep's run scenes, the tests' mutated scenes)
def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _is_aot(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def dump_toml(raw: dict, header: str = "") -> str:
    """Return a scene's TOML dict as TOML text (tomllib.loads gives the dict back)."""
    lines = [f"# {ln}" for ln in header.splitlines()]

    def table(path: list[str], d: dict, aot: bool = False) -> None:
        name = ".".join(_toml_key(p) for p in path)
        if path:
            lines.append("")
            lines.append(f"[[{name}]]" if aot else f"[{name}]")
        for k, v in d.items():
            if not isinstance(v, dict) and not _is_aot(v):
                lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                table(path + [k], v)
            elif _is_aot(v):
                for item in v:
                    table(path + [k], item, aot=True)

    table([], raw)
    return "\n".join(lines).lstrip("\n") + "\n"
