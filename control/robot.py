"""From points to robots: the robots' physics, sensing and network faults as run options.

:class:`RobotModel` is what worldsim (the physics), the in-process simulation and the
agents must agree on. Its default is today's point robot (single integrator, no limits,
no noise): every run with the default is bit for bit the run it was before.

* ``dynamics``: ``single`` (dp/dt = u) or ``unicycle`` (a differential-drive robot with
  pose (x, y, theta), driven through the near-identity diffeomorphism: the agent controls
  the point z = (x, y) + l (cos theta, sin theta) at ``lookahead`` l ahead of the axle, as
  Robotarium's ``si_to_uni`` mappings do; see :mod:`worldsim.dynamics`).
* ``vmax`` (length unit / s), ``wmax`` (rad / s): speed and turn-rate limits. A command is
  scaled as a whole (direction kept), never clipped per component.
* ``radius``: the body's radius R (None: delta); two robots closer than 2R touch.
* ``safety``: ``none`` or ``barrier`` (worldsim's barrier certificate, :mod:`worldsim.barrier`).
* ``position_noise`` sigma, ``noise_seed``: each robot localizes itself with an isotropic
  Gaussian error (sigma per axis), drawn per (seed, tick, robot); it uses that estimate for
  its own cell and sends it to the others.
* ``delta_margin`` M: the agents contract Q by delta + M (worldsim still checks the true
  delta). A unicycle adds its lookahead l to it (:attr:`agent_margin`).

:class:`NetFaults` is the lossy, late network: each position message between agents is
lost with probability ``loss`` and otherwise late by a uniform random time in [0, ``delay``]
seconds, seeded.

Parsers raise :class:`control.options.OptionError` with one line naming the option.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .cliargs import needless
from .options import OptionError

__all__ = ["RobotModel", "NetFaults", "DYNAMICS", "SAFETY", "DEFAULT_LOOKAHEAD",
           "agent_problem", "noise_margin", "parse_delay", "check_robot_model",
           "check_faults", "lossy_tick_timeout", "add_robot_arguments", "robot_model_from_args",
           "faults_from_args", "robot_cli_args"]

DYNAMICS = ("single", "unicycle")
SAFETY = ("none", "barrier")
#: Robotarium's projection distance (its robots' radius is about 0.055 m).
DEFAULT_LOOKAHEAD = 0.05


#: the robot options' upper bound: coordinates are at most 1e12 (protocol.scenario)
MAX_ROBOT_VALUE = 1e12


def _positive_or_none(name: str, v) -> None:
    if v is None:
        return
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
        raise OptionError(f"{name} must be a finite number > 0, got {v!r}")
    if v > MAX_ROBOT_VALUE:
        raise OptionError(f"{name} must be at most {MAX_ROBOT_VALUE:g}, got {v!r}")


@dataclass(frozen=True)
class RobotModel:
    """The robots of a run (see the module docstring). The default is the point robot."""

    dynamics: str = "single"
    vmax: float | None = None
    wmax: float | None = None
    lookahead: float = DEFAULT_LOOKAHEAD
    radius: float | None = None
    safety: str = "none"
    barrier_gain: float = 0.5
    position_noise: float = 0.0
    noise_seed: int = 0
    delta_margin: float = 0.0

    @property
    def unicycle(self) -> bool:
        return self.dynamics == "unicycle"

    @property
    def agent_margin(self) -> float:
        """How much more than delta the agents contract Q by: the unicycle's lookahead
        (the body's centre is within l of the controlled point) plus ``delta_margin``."""
        return (self.lookahead if self.unicycle else 0.0) + self.delta_margin

    def body_radius(self, delta: float) -> float:
        return float(delta if self.radius is None else self.radius)

    @property
    def is_default(self) -> bool:
        return self == RobotModel()

    def replace(self, **changes) -> "RobotModel":
        return dataclasses.replace(self, **changes)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def check_robot_model(model: RobotModel) -> RobotModel:
    """The model, or OptionError naming the first bad option."""
    if model.dynamics not in DYNAMICS:
        raise OptionError(f"--dynamics must be one of {', '.join(DYNAMICS)}, got {model.dynamics!r}")
    if model.safety not in SAFETY:
        raise OptionError(f"--safety must be one of {', '.join(SAFETY)}, got {model.safety!r}")
    _positive_or_none("--vmax", model.vmax)
    _positive_or_none("--wmax", model.wmax)
    _positive_or_none("--lookahead", model.lookahead)
    _positive_or_none("--robot-radius", model.radius)
    if model.wmax is not None and not model.unicycle:
        raise OptionError("--wmax needs --dynamics unicycle (a point robot does not turn)")
    if not (0.0 < model.barrier_gain <= 1.0):
        raise OptionError(f"--barrier-gain must be in (0, 1], got {model.barrier_gain!r}")
    for name, v in (("--position-noise", model.position_noise),
                    ("--delta-margin", model.delta_margin)):
        if not math.isfinite(v) or v < 0:
            raise OptionError(f"{name} must be a finite number >= 0, got {v!r}")
        if v > MAX_ROBOT_VALUE:
            raise OptionError(f"{name} must be at most {MAX_ROBOT_VALUE:g}, got {v!r}")
    return model


def noise_margin(sigma: float, *, agents: int, ticks: int, risk: float = 1e-3) -> float:
    """The margin m that keeps every true position in Q_delta with probability >= 1 - risk.

    With a localization error e ~ N(0, sigma^2 I_2) drawn afresh each tick, a robot that
    contracts by delta' = delta + m moves along a segment inside Q_delta' that starts at
    its *estimate*; the true segment is that one shifted by -e, so its clearance is at
    least delta' - |e|. It stays in Q_delta whenever |e| <= m. |e| is Rayleigh:
    P(|e| > m) = exp(-m^2 / (2 sigma^2)); a union bound over agents x ticks gives
    m = sigma * sqrt(2 ln(agents * ticks / risk)).

    >>> round(noise_margin(0.01, agents=10, ticks=1000, risk=1e-3), 4)
    0.0568
    >>> noise_margin(0.0, agents=10, ticks=1000)
    0.0
    """
    if sigma < 0 or agents < 1 or ticks < 1 or not (0 < risk < 1):
        raise ValueError(f"need sigma >= 0, agents >= 1, ticks >= 1, 0 < risk < 1; got "
                         f"{sigma!r}, {agents!r}, {ticks!r}, {risk!r}")
    return float(sigma * math.sqrt(2.0 * math.log(agents * ticks / risk)))


@dataclass(frozen=True)
class NetFaults:
    """Position messages between agents: lost with probability ``loss``, otherwise late
    by a uniform random time in [0, ``delay``] seconds; decided per message from ``seed``."""

    loss: float = 0.0
    delay: float = 0.0
    seed: int = 0

    @property
    def active(self) -> bool:
        return self.loss > 0.0 or self.delay > 0.0


def check_faults(f: NetFaults) -> NetFaults:
    if not (0.0 <= f.loss < 1.0):
        raise OptionError(f"--loss must be in [0, 1), got {f.loss!r}")
    if not math.isfinite(f.delay) or f.delay < 0 or f.delay > MAX_DELAY_S:
        raise OptionError(f"--delay must be in [0, {MAX_DELAY_S:g}] s, got {f.delay!r}")
    return f


def lossy_tick_timeout(faults: NetFaults, dt: float) -> float | None:
    """The agents' tick timeout on a faulty network (None: the default, 30 s).

    A robot team does not stall for 30 s because one position message was lost: it waits
    at most for the latest a message can be (``delay``) plus one control period (dt), then
    goes on with what it knows (a cell it cannot certify moves only as far as its
    knowledge justifies, or it asks who is there)."""
    if not faults.active:
        return None
    return float(faults.delay + dt)


#: --delay's upper bound, seconds
MAX_DELAY_S = 3600.0


def parse_delay(text: str, *, dt: float, bounded: bool = True) -> float:
    """``--delay``: ``150ms`` (milliseconds) or ``2t`` (ticks of the scenario's dt) -> s.

    >>> parse_delay("150ms", dt=0.1), parse_delay("2t", dt=0.1), parse_delay("0", dt=0.1)
    (0.15, 0.2, 0.0)
    """
    s = str(text).strip().lower()
    try:
        if s.endswith("ms"):
            v = float(s[:-2]) / 1000.0
        elif s.endswith("ticks"):
            v = float(s[:-5]) * dt
        elif s.endswith("t"):
            v = float(s[:-1]) * dt
        elif float(s) == 0.0:
            v = 0.0
        else:
            raise OptionError(f"--delay {text}: give a unit: MSms (e.g. 150ms) or TICKSt (e.g. 2t)")
    except ValueError:
        raise OptionError(f"--delay: expected MSms or TICKSt, got {text!r}") from None
    if not math.isfinite(v) or v < 0:
        raise OptionError(f"--delay must be >= 0, got {text!r}")
    if bounded and v > MAX_DELAY_S:
        raise OptionError(f"--delay must be at most {MAX_DELAY_S:g} s (a message later than "
                          f"that is lost: --loss), got {text!r}")
    return round(v, 12)


def agent_problem(problem, margin: float):
    """The problem the agents plan in: Q contracted by delta + ``margin``.

    ``margin`` 0 returns ``problem`` itself (the default runs are untouched). The
    scenario is kept as it is (its ``delta`` is the true one, which worldsim checks);
    only the environment changes. Raises OptionError when Q_{delta+margin} is empty."""
    if margin <= 0:
        return problem
    from viscover.geometry import build_environment

    from .problem import Problem

    env = problem.env
    region = env.region
    new = build_environment(region.exterior.coords, [h.coords for h in region.interiors],
                            delta=env.delta + float(margin), arc_segments=env.arc_segments)
    if new.free.is_empty:
        raise OptionError(f"--delta-margin / --lookahead: the agents would plan in Q contracted "
                          f"by delta + {margin:g} = {env.delta + margin:g}, which is empty")
    return Problem(scenario=problem.scenario, env=new, density=problem.density)


def check_robot_on_map(plan, problem, robot: "RobotModel", extra=()) -> None:
    """What the robot options mean on this map, checked before a run: a point robot's
    start (and each ``extra`` point, e.g. spawn points) must lie in the Q it plans in,
    ``plan.env`` (Q contracted by delta + --delta-margin), or it holds still for the
    whole run; a localization error of more than a tenth of the map puts the estimates
    anywhere (outside Q they hold still, and the run looks converged). Raises
    OptionError naming the option. (A unicycle's start is its axle centre, which needs
    only Q_delta; its lookahead point gets a heading that fits, or a refusal.)"""
    size = problem.env.scale
    if robot.position_noise > 0.1 * size:
        raise OptionError(f"--position-noise {robot.position_noise:g}: more than a tenth of "
                          f"the map's size ({size:.3g}); no robot localizes that badly and "
                          "still covers anything")
    if robot.unicycle or robot.agent_margin <= 0 or plan is problem:
        return
    env = plan.env
    pts = [(f"agent {i}'s start", p) for i, p in enumerate(problem.scenario.agents)]
    pts += [(name, p) for name, p in extra]
    for name, (x, y) in pts:
        if env.contains(float(x), float(y)) or env.distance_to_free([[x, y]])[0] <= env.tol:
            continue
        room = float(problem.env.clearance([[x, y]])[0]) - problem.env.delta
        raise OptionError(f"--delta-margin {robot.delta_margin:g}: {name} ({x:g}, {y:g}) is "
                          f"outside Q contracted by delta + {robot.agent_margin:g}, where the "
                          f"agents plan (it would never move); it allows a margin below "
                          f"{max(room, 0.0):.3g}")


# -- command-line options (one format, parsed here, as control.options does) -------------
def _delay(text):
    """``--delay`` as argparse reads it: its form and sign now (the ticks are converted
    with the scenario's dt later); returns the text."""
    import argparse

    try:
        parse_delay(text, dt=1.0, bounded=False)  # (the bound needs the scenario's dt)
    except OptionError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--delay: ")) from None
    return text


def _float(name: str, *, minimum: float | None = None, strict: bool = False):
    import argparse

    def parse(text):
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number, got {text!r}") from None
        if not math.isfinite(v) or (minimum is not None and (v <= minimum if strict else v < minimum)):
            rel = ">" if strict else ">="
            raise argparse.ArgumentTypeError(f"{name} must be a finite number {rel} "
                                             f"{minimum:g}, got {text!r}")
        return v
    return parse


def add_robot_arguments(ap, *, role: str = "all") -> None:
    """The robot options on a parser. ``role``: ``world`` (physics and sensing),
    ``agent`` (what an agent needs: the dynamics, lookahead and margin it plans with, and
    the network), ``simulate`` (physics and sensing) or ``all`` (``viscover run``)."""
    from .cliargs import nonnegative_int  # numpy's seeds are >= 0

    g = ap.add_argument_group("robots (default: point robots, no limits, no noise)")
    g.add_argument("--dynamics", choices=DYNAMICS, default="single",
                   help="single: dp/dt = u; unicycle: differential drive, the agent controls "
                        "the point --lookahead ahead of the axle (near-identity diffeomorphism)")
    g.add_argument("--lookahead", type=_float("--lookahead", minimum=0, strict=True),
                   default=None, metavar="L",
                   help=f"unicycle: distance l of the controlled point ahead of the axle "
                        f"(default {DEFAULT_LOOKAHEAD}); the agents plan in Q_(delta+l)")
    g.add_argument("--delta-margin", type=_float("--delta-margin", minimum=0), default=0.0,
                   metavar="M", help="the agents contract Q by delta + M (worldsim checks the "
                                     "true delta); see noise_margin() for sigma")
    if role in ("world", "simulate", "all"):
        g.add_argument("--vmax", type=_float("--vmax", minimum=0, strict=True), metavar="V",
                       help="speed limit |dp/dt| <= V (direction kept)")
        g.add_argument("--wmax", type=_float("--wmax", minimum=0, strict=True), metavar="W",
                       help="unicycle: turn-rate limit |omega| <= W rad/s")
        g.add_argument("--robot-radius", type=_float("--robot-radius", minimum=0, strict=True),
                       metavar="R", help="body radius: two robots closer than 2R touch "
                                         "(default delta)")
        g.add_argument("--safety", choices=SAFETY, default="none",
                       help="barrier: worldsim corrects commands (least change) so that no "
                            "two robots come closer than 2R, keeping each in Q_delta")
        g.add_argument("--barrier-gain", type=_float("--barrier-gain", minimum=0, strict=True),
                       default=None, metavar="G", help="barrier: h may shrink by at most this "
                                                        "fraction per step, in (0, 1] (default 0.5)")
        g.add_argument("--position-noise", type=_float("--position-noise", minimum=0),
                       default=0.0, metavar="SIGMA",
                       help="each robot localizes itself with N(0, SIGMA^2) per axis per tick")
        g.add_argument("--noise-seed", type=nonnegative_int, default=None,
                       help="seed of the position noise, >= 0 (default 0)")
    if role in ("agent", "all"):
        n = ap.add_argument_group("a lossy, late network (position messages between agents)")
        n.add_argument("--loss", type=_float("--loss", minimum=0), default=0.0, metavar="P",
                       help="each position message is lost with probability P")
        n.add_argument("--delay", default="0", metavar="MSms|TICKSt", type=_delay,
                       help="each position message is late by a uniform random time up to "
                            "this: 150ms, or 2t (ticks of the scenario's dt)")
        n.add_argument("--fault-seed", type=nonnegative_int, default=0,
                       help="seed of loss and delay, >= 0")
        n.add_argument("--tick-timeout", type=_float("--tick-timeout", minimum=0, strict=True),
                       metavar="S", help="lockstep: how long an agent waits for a contact's "
                                         "position (default 30 s; with --loss/--delay: the "
                                         "delay bound + one dt)")
        n.add_argument("--on-loss", choices=("query", "justified"), default="query",
                       help="after a tick timeout, a cell it cannot certify: query who is "
                            "there (default), or move only as far as what it knows justifies")


def robot_model_from_args(args) -> RobotModel:
    """The RobotModel of parsed options (OptionError on a bad combination, and on an
    option given where it does nothing: --lookahead without the unicycle, --barrier-gain
    without the barrier, --noise-seed without noise)."""
    safety = getattr(args, "safety", "none")
    noise = getattr(args, "position_noise", 0.0)
    gain = getattr(args, "barrier_gain", None)
    seed = getattr(args, "noise_seed", None)
    why = needless([("--lookahead", args.lookahead, args.dynamics == "unicycle",
                     "--dynamics unicycle"),
                    ("--barrier-gain", gain, safety == "barrier", "--safety barrier"),
                    ("--noise-seed", seed, bool(noise), "--position-noise")])
    if why:
        raise OptionError(why)
    lookahead = DEFAULT_LOOKAHEAD if args.lookahead is None else args.lookahead
    return check_robot_model(RobotModel(
        dynamics=args.dynamics, vmax=getattr(args, "vmax", None),
        wmax=getattr(args, "wmax", None), lookahead=lookahead,
        radius=getattr(args, "robot_radius", None), safety=safety,
        barrier_gain=0.5 if gain is None else gain, position_noise=noise,
        noise_seed=0 if seed is None else seed, delta_margin=args.delta_margin))


def faults_from_args(args, *, dt: float) -> NetFaults:
    return check_faults(NetFaults(loss=args.loss, delay=parse_delay(args.delay, dt=dt),
                                  seed=args.fault_seed))


def robot_cli_args(model: RobotModel, *, role: str) -> list[str]:
    """The daemon options that give a daemon ``model`` (empty for the default)."""
    out: list[str] = []
    d = RobotModel()
    if model.dynamics != d.dynamics:
        out += ["--dynamics", model.dynamics]
    if model.lookahead != d.lookahead:
        out += ["--lookahead", repr(model.lookahead)]
    if model.delta_margin:
        out += ["--delta-margin", repr(model.delta_margin)]
    if role == "world":
        for flag, v in (("--vmax", model.vmax), ("--wmax", model.wmax),
                        ("--robot-radius", model.radius)):
            if v is not None:
                out += [flag, repr(v)]
        if model.safety != d.safety:
            out += ["--safety", model.safety, "--barrier-gain", repr(model.barrier_gain)]
        if model.position_noise:
            out += ["--position-noise", repr(model.position_noise),
                    "--noise-seed", str(model.noise_seed)]
    return out
