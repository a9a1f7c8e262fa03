"""Stewart platform dynamics with DC-motor/ball-screw leg actuators, end stops and contact (eq 10-14).

Model (docs/plant.md has the derivation and the choices):

* Moving plate: one rigid body (moving_mass: mass, COM, inertia about the COM in plate axes).
  State: origin position ``p`` and rotation matrix ``R`` (base frame), twist ``xi = [v, omega]``
  (velocity of the plate origin and angular velocity, both base frame -- rtcontrol's eq 8 twist).
* Legs: ``ldot = J xi`` with J the eq 8 rows ``[n_i, (R T_i) x n_i]``; leg forces act on the plate
  as ``J^T f`` (eq 9). Each motor is rigidly coupled through its ball screw (pitch p), so
  ``theta = (2 pi / p)(l - l0)``: the rotor inertia and the leg's moving mass appear as a mass
  ``m_a = J_m (2 pi/p)^2 + m_leg`` along each leg, giving the eq 14 mass matrix
  ``M = M_plate + J^T m_a J`` and the velocity term ``J^T m_a Jdot xi``.
* Leg force: ``f = (2 pi/p)(Kt i - B_m theta_dot - tau_friction) + f_stop + f_direct``, with
  ``tau_friction = (1 - eta)|Kt i| sat(theta_dot / w_s)`` (the screw's efficiency as a load-
  dependent Coulomb loss that always opposes motion, ramped in linearly over +-w_s), ``f_stop``
  the one-sided spring-damper end stops at legs.length_min_m / length_max_m and ``f_direct`` an
  optional force input (tests and the MuJoCo cross-check drive the legs with it, amplifiers off).
* Armature (eq 11): ``L di/dt = V - R i - Kb theta_dot`` integrated exactly over each sub-step
  with theta_dot held (exponential update), current clamped at the amplifier limit, voltage
  saturated at the supply; a disabled amplifier leaves the armature open (i = 0).
* External wrench ``F_e``: contact objects (hil_sim.contact) on the tool point plus an optional
  wrench input at the tool point; gravity on the plate and on the legs' moving mass (lumped at
  the top joints).

Integrator: semi-implicit (symplectic) Euler at ``simulation.physics_rate_hz`` (default 5 kHz);
the Jacobian, mass matrix and its LU factorisation are refreshed every ``mass_matrix_refresh_hz``
(default 1 kHz, i.e. once per control period) and held across the sub-steps in between, while
forces, currents, contact and Coriolis terms are evaluated every sub-step. No I/O anywhere.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from hil_sim import plant_kernel as kernel
from hil_sim.contact import ContactObject, ContactSet
from hil_sim.sensors import FtMountModel, FtSampler
from rtcontrol.core.config import Section, load_yaml
from rtcontrol.core.errors import ConfigError
from rtcontrol.core.linalg import lu_factor6, lu_solve6, rotation_rpy, rpy_from_rotation
from rtcontrol.model.platform import Platform

TWO_PI = 2.0 * math.pi


def _generate_gram() -> Callable:
    """Straight-line ``P + s * J^T J`` for 6x6 (J given as rows), generated once: ~3x a loop."""
    lines = ["def plus_scaled_gram(p, s, j):", "    " + ", ".join(f"j{i}" for i in range(6)) + " = j"]
    for a in range(6):
        for b in range(a, 6):
            dot = " + ".join(f"j{i}[{a}] * j{i}[{b}]" for i in range(6))
            lines.append(f"    m{a}{b} = s * ({dot})")
    rows = []
    for a in range(6):
        rows.append("[" + ", ".join(f"p[{a}][{b}] + m{min(a, b)}{max(a, b)}" for b in range(6)) + "]")
    lines.append("    return [" + ", ".join(rows) + "]")
    namespace: dict = {}
    exec("\n".join(lines), namespace)  # noqa: S102 - our own generated code
    return namespace["plus_scaled_gram"]


_plus_scaled_gram = _generate_gram()


def _generate_ldl() -> tuple[Callable, Callable]:
    """Straight-line LDL^T factorisation and solve of a symmetric positive definite 6x6 (the mass
    matrix): no pivoting needed, half the work of a general LU."""
    n = 6
    f = ["def ldl_factor6(m):"]
    for j in range(n):
        f.append(f"    d{j} = m[{j}][{j}]" + "".join(f" - l{j}{k} * l{j}{k} * d{k}" for k in range(j)))
        f.append(f"    u{j} = 1.0 / d{j}")
        for i in range(j + 1, n):
            terms = "".join(f" - l{i}{k} * l{j}{k} * d{k}" for k in range(j))
            f.append(f"    l{i}{j} = (m[{i}][{j}]{terms}) * u{j}")
    names = [f"l{i}{j}" for i in range(n) for j in range(i)]
    f.append("    return (" + ", ".join(names) + "), (" + ", ".join(f"u{j}" for j in range(n)) + ")")
    inv = ", ".join(f"u{j}" for j in range(n))
    s = ["def ldl_solve6(fac, b):", "    (" + ", ".join(names) + f"), ({inv}) = fac"]
    for i in range(n):
        s.append(f"    y{i} = b[{i}]" + "".join(f" - l{i}{j} * y{j}" for j in range(i)))
    for i in reversed(range(n)):
        s.append(f"    x{i} = y{i} * u{i}" + "".join(f" - l{j}{i} * x{j}" for j in range(i + 1, n)))
    s.append("    return [" + ", ".join(f"x{i}" for i in range(n)) + "]")
    namespace: dict = {}
    exec("\n".join(f) + "\n\n" + "\n".join(s), namespace)  # noqa: S102 - our own generated code
    return namespace["ldl_factor6"], namespace["ldl_solve6"]


ldl_factor6, ldl_solve6 = _generate_ldl()


def _generate_block() -> Callable:
    """Straight-line code for one block of sub-steps, generated once at import.

    Same arithmetic as ``StewartPlant._substeps_reference`` (which the tests compare it with), but
    with the six legs unrolled and the held Jacobian, LU factors and the whole state in local
    variables for the duration of the block: CPython's local access is several times cheaper
    than list indexing, which is what brings one 1 ms period (5 sub-steps) under ~50 us.
    """
    legs = range(6)
    src = ["def block(pl, h, decay, count):"]
    add = src.append
    add("    " + ", ".join("(" + ", ".join(f"j{k}{c}" for c in legs) + ")" for k in legs) + " = pl._rows")
    lnames = [f"m{i}{j}" for i in legs for j in range(i)]
    add("    (" + ", ".join(lnames) + "), (" + ", ".join(f"u{i}" for i in legs) + ") = pl._ldl")
    for name, attr in (("l", "_lengths"), ("d", "_ldot"), ("i", "_i"), ("e", "_enabled"), ("g", "_direct"),
                       ("w", "_wconst"), ("bl", "_brake_at")):  # fmt: skip
        add("    " + ", ".join(f"{name}{k}" for k in legs) + f" = pl.{attr}")
    add("    ra = pl.R_a")
    add("    " + ", ".join(f"vr{k}" for k in legs) + " = [v / ra for v in pl._volts]")
    add("    v0, v1, v2, v3, v4, v5 = pl._xi")
    add("    px, py, pz = pl._p")
    add("    kf, kr, bd, ilim = pl.force_per_amp, pl.emf_per_speed / ra, pl.leg_damping, pl.i_limit")
    add("    loss, gws = pl.friction_loss, pl.gear / pl.sim.friction_smoothing")
    add("    kb, cb = pl.sim.brake_stiffness, pl.sim.brake_damping")
    add("    lmin, lmax, ks, cs = pl.length_min, pl.length_max, pl.sim.end_stop_stiffness, pl.sim.end_stop_damping")
    add("    gdec = 1.0 - decay")
    add("    contacts = pl.contacts if len(pl.contacts) else None")
    add("    ext = pl._ext")
    add("    has_ext = any(ext)")
    add("    r = pl._R")
    add("    tx, ty, tz = pl.tool")
    add("    phx = phy = phz = 0.0")
    add("    for _ in range(count):")
    for k in legs:
        add(f"        if e{k}:")
        add(f"            i{k} = i{k} * decay + (vr{k} - kr * d{k}) * gdec")
        add(f"            if i{k} > ilim:")
        add(f"                i{k} = ilim")
        add(f"            elif i{k} < -ilim:")
        add(f"                i{k} = -ilim")
        add(f"            fm = kf * i{k}")
        add("            if loss > 0.0:")
        add(f"                x = d{k} * gws")
        add("                x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)")
        add("                fm -= loss * (fm if fm > 0.0 else -fm) * x")
        add(f"            f{k} = fm - bd * d{k} + g{k}")
        add("        else:")
        add(f"            f{k} = g{k} - bd * d{k} - kb * (l{k} - bl{k}) - cb * d{k}")
        add(f"        if l{k} < lmin:")
        add(f"            stop = ks * (lmin - l{k}) - cs * d{k}")
        add("            if stop > 0.0:")
        add(f"                f{k} += stop")
        add(f"        elif l{k} > lmax:")
        add(f"            stop = -ks * (l{k} - lmax) - cs * d{k}")
        add("            if stop < 0.0:")
        add(f"                f{k} += stop")
    for c in legs:
        add(f"        r{c} = w{c} + " + " + ".join(f"j{k}{c} * f{k}" for k in legs))
    add("        if contacts is not None:")
    add("            cf, ctx, cty = contacts.evaluate(px, py, pz, r, (v0, v1, v2, v3, v4, v5), phx, phy, phz)")
    add("            r2 += cf")
    add("            r3 += ctx")
    add("            r4 += cty")
    add("        if has_ext:")
    add("            ax = r[0] * tx + r[1] * ty + r[2] * tz")
    add("            ay = r[3] * tx + r[4] * ty + r[5] * tz")
    add("            az = r[6] * tx + r[7] * ty + r[8] * tz")
    add("            ax, ay, az = ax + phy * az - phz * ay, ay + phz * ax - phx * az, az + phx * ay - phy * ax")
    add("            ex, ey, ez = ext[0], ext[1], ext[2]")
    add("            r0 += ex")
    add("            r1 += ey")
    add("            r2 += ez")
    add("            r3 += ext[3] + ay * ez - az * ey")
    add("            r4 += ext[4] + az * ex - ax * ez")
    add("            r5 += ext[5] + ax * ey - ay * ex")
    for i in legs:  # L y = r, then x = D^-1 y - L^T x
        add(f"        y{i} = r{i}" + "".join(f" - m{i}{j} * y{j}" for j in range(i)))
    for i in reversed(legs):
        add(f"        x{i} = y{i} * u{i}" + "".join(f" - m{j}{i} * x{j}" for j in range(i + 1, 6)))
    for c in legs:
        add(f"        v{c} += h * x{c}")
    add("        px += h * v0")
    add("        py += h * v1")
    add("        pz += h * v2")
    add("        phx += h * v3")
    add("        phy += h * v4")
    add("        phz += h * v5")
    for k in legs:
        add(f"        d{k} = " + " + ".join(f"j{k}{c} * v{c}" for c in legs))
        add(f"        l{k} += h * d{k}")
    for name, attr in (("l", "_lengths"), ("d", "_ldot"), ("i", "_i"), ("f", "_forces"), ("v", "_xi")):
        add(f"    pl.{attr}[:] = (" + ", ".join(f"{name}{k}" for k in legs) + ")")
    add("    pl._p[:] = (px, py, pz)")
    add("    pl._rotate(phx, phy, phz)")
    namespace: dict = {}
    exec("\n".join(src), namespace)  # noqa: S102 - our own generated code
    return namespace["block"]


_block = _generate_block()


@dataclass(frozen=True)
class SimulationParams:
    """The ``simulation:`` section of config/platform.yaml (all keys optional)."""

    physics_rate_hz: float = 5000.0
    mass_matrix_refresh_hz: float = 1000.0
    end_stop_stiffness: float = 1.0e7  # N/m
    end_stop_damping: float = 4.0e4  # N s/m
    friction_smoothing: float = 2.0  # rad/s of motor speed over which the screw friction builds up
    brake_stiffness: float = 0.0  # N/m: a disabled amplifier engages the leg's holding brake (0: no brake)
    brake_damping: float = 0.0  # N s/m

    @classmethod
    def from_section(cls, s: Section) -> SimulationParams:
        s.reject_unknown({
            "physics_rate_hz", "mass_matrix_refresh_hz", "end_stop_stiffness_N_per_m",
            "end_stop_damping_N_s_per_m", "friction_smoothing_rad_per_s", "ft_sensor",
            "brake_stiffness_N_per_m", "brake_damping_N_s_per_m",
        })  # fmt: skip
        rate = s.number("physics_rate_hz", 5000.0, ge=1000.0)
        return cls(
            physics_rate_hz=rate,
            mass_matrix_refresh_hz=s.number("mass_matrix_refresh_hz", 1000.0, gt=0, le=rate),
            end_stop_stiffness=s.number("end_stop_stiffness_N_per_m", 1.0e7, gt=0),
            end_stop_damping=s.number("end_stop_damping_N_s_per_m", 4.0e4, ge=0),
            friction_smoothing=s.number("friction_smoothing_rad_per_s", 2.0, gt=0),
            brake_stiffness=s.number("brake_stiffness_N_per_m", 0.0, ge=0),
            brake_damping=s.number("brake_damping_N_s_per_m", 0.0, ge=0),
        )


def load_simulation(path: str | Path) -> tuple[Platform, SimulationParams, Section]:
    """Platform, physics parameters and the raw ``simulation`` section of a platform YAML."""
    top = load_yaml(path)
    sim = top.section("simulation", {})
    platform_keys = {k: v for k, v in top.data.items() if k != "simulation"}
    platform = Platform.from_section(Section(platform_keys, top.file, ""))
    return platform, SimulationParams.from_section(sim), sim


def _held(name: str) -> property:
    """A term J, M, LDL^T, ... held between refreshes: the compiled plant keeps it in its state array
    and Python's copy is brought up to date on first use; a Python write marks the array stale."""

    def get(self: StewartPlant) -> object:
        if self._held_stale:
            self._unpack_held()
        return self.__dict__[name]

    def put(self: StewartPlant, value: object) -> None:
        if self._held_stale:
            self._unpack_held()
        self.__dict__[name] = value
        self._buffer_stale = True

    return property(get, put)


class StewartPlant:
    """The HIL plant: implements hil_sim.interfaces.LegPlant and WrenchSource.

    Start-up state: home pose at rest, amplifiers disabled (a drive powers up disabled, and a
    disabled, back-drivable leg lets the plate sink under gravity), zero voltages and currents.
    """

    def __init__(
        self,
        platform: Platform,
        sim: SimulationParams | None = None,
        objects: Sequence[ContactObject] = (),
    ) -> None:
        if platform.legs is None or platform.moving_mass is None or platform.actuator is None:
            raise ConfigError("platform", "<top level>", "the plant needs the legs, moving_mass and actuator sections")
        self.platform = platform
        self.sim = sim or SimulationParams()
        legs, mm, act = platform.legs, platform.moving_mass, platform.actuator
        mot = act.motor
        self.gear = TWO_PI / act.pitch  # rad of motor per m of leg
        g2 = self.gear * self.gear
        self.leg_mass = mot.J * g2 + act.leg_moving_mass  # reflected inertia along each leg (kg)
        self.leg_damping = mot.B * g2  # N s/m
        self.force_per_amp = mot.Kt * self.gear  # N/A
        self.emf_per_speed = mot.Kb * self.gear  # V/(m/s)
        self.R_a, self.L_a = mot.R, mot.L
        self.supply = act.supply_V
        self.i_limit = act.current_limit_A
        self.friction_loss = 1.0 - act.screw_efficiency
        self.length_min, self.length_max = legs.length_min, legs.length_max
        self.mass = mm.mass
        self.gravity = mm.gravity
        self.leg_weight = act.leg_moving_mass * mm.gravity
        self.inertia = mm.inertia
        self.com = mm.com
        self._top = [tuple(float(v) for v in t) for t in platform.top_joints]
        self._base = [tuple(float(v) for v in b) for b in platform.base_joints]
        self._top_sum = tuple(sum(t[k] for t in self._top) for k in range(3))
        self.tool = tuple(float(v) for v in platform.geometry.tool_point)
        home = platform.home
        self.contacts = ContactSet(tuple(objects), self.tool, float(home[2]) + self.tool[2])
        self.ft_mount = FtMountModel(platform.ft_sensor, mm.gravity) if platform.ft_sensor is not None else None
        # state
        self.time = 0.0
        self._p = [float(home[0]), float(home[1]), float(home[2])]
        self._R = list(rotation_rpy(float(home[3]), float(home[4]), float(home[5])))
        self._xi = [0.0] * 6
        self._i = [0.0] * 6
        self._volts = [0.0] * 6
        self._enabled = [False] * 6
        self._brake_at = [0.0] * 6  # leg length where each brake engaged (amplifier disabled)
        self._direct = [0.0] * 6
        self._ext = (0.0,) * 6  # wrench at the tool point, base frame
        self._forces = [0.0] * 6  # last applied leg forces (N)
        self._lengths = [0.0] * 6
        self._ldot = [0.0] * 6
        self._refreshes = 0
        self._step_cache: dict[float, tuple[float, float, int, int]] = {}
        self._refresh()
        self._engage_brakes()
        # Compiled advance (hil-sim[fast], hil_sim.plant_kernel: the same arithmetic bit for bit);
        # HIL_SIM_PLANT=python keeps the pure-Python one (the tests compare the two).
        self.compiled = kernel.AVAILABLE and os.environ.get("HIL_SIM_PLANT", "") != "python"
        if self.compiled:
            self._setup_kernel()

    _held_stale = False  # the compiled state array holds newer J, M, LDL^T, ... than the attributes
    _buffer_stale = True  # the attributes hold newer ones than the array
    _rows = _held("_rows")
    _ldl = _held("_ldl")
    _wconst = _held("_wconst")
    _m = _held("_m")
    _arms = _held("_arms")
    _refreshes = _held("_refreshes")

    def _setup_kernel(self) -> None:
        import numpy as np

        sim = self.sim
        const = [
            *(v for t in self._top for v in t), *(v for b in self._base for v in b), self.mass, *self.com,
            *self.inertia, self.leg_mass, self.leg_weight, self.gravity, *self._top_sum, *self.tool, self.R_a,
            self.force_per_amp, self.emf_per_speed, self.leg_damping, self.i_limit, self.friction_loss, self.gear,
            sim.friction_smoothing, sim.brake_stiffness, sim.brake_damping, self.length_min, self.length_max,
            sim.end_stop_stiffness, sim.end_stop_damping,
        ]  # fmt: skip
        assert len(const) == kernel.CONST_SIZE
        self._const = np.array(const, dtype=np.float64)
        items = self.contacts._items
        self._objs = np.array([[*pt, z, k, c] for pt, z, k, c in items], dtype=np.float64).reshape(len(items), 6)
        self._state = np.zeros(kernel.STATE_SIZE)
        self._lower = np.array([kernel.LDL + 6 * i + j for i in range(6) for j in range(i)])

    def _advance_compiled(self, h: float, decay: float, n: int, every: int) -> None:
        s = self._state
        s[: kernel.ROWS] = [
            *self._p, *self._R, *self._xi, *self._i, *self._volts, *self._enabled, *self._brake_at, *self._direct,
            *self._ext, *self._lengths, *self._ldot, *self._forces,
        ]  # fmt: skip
        if self._buffer_stale:  # Python refreshed J, M (set_state): the buffer takes its held terms
            d = self.__dict__
            r = d["_rows"]
            s[kernel.ROWS : kernel.LDL] = [*r[0], *r[1], *r[2], *r[3], *r[4], *r[5]]
            lower, inv = d["_ldl"]
            s[self._lower] = lower
            s[kernel.U : kernel.M] = [*inv, *d["_wconst"]]
            s[kernel.NREF] = d["_refreshes"]
            self._buffer_stale = False
        kernel.advance(s, self._const, self._objs, h, decay, n, every)
        self._held_stale = True  # J, M, LDL, ... now live in the buffer; unpacked when Python asks
        t = s[: kernel.ROWS].tolist()
        self._p[:] = t[0:3]
        self._R[:] = t[3:12]
        self._xi[:] = t[12:18]
        self._i[:] = t[18:24]
        self._lengths = t[54:60]
        self._ldot = t[60:66]
        self._forces[:] = t[66:72]

    def _unpack_held(self) -> None:
        t = self._state.tolist()
        d = self.__dict__
        d["_rows"] = [tuple(t[k : k + 6]) for k in range(kernel.ROWS, kernel.LDL, 6)]
        d["_ldl"] = (tuple(t[k] for k in self._lower.tolist()), tuple(t[kernel.U : kernel.WC]))
        d["_wconst"] = t[kernel.WC : kernel.M]
        d["_m"] = [t[k : k + 6] for k in range(kernel.M, kernel.ARMS, 6)]
        d["_arms"] = [tuple(t[k : k + 3]) for k in range(kernel.ARMS, kernel.NREF, 3)]
        d["_refreshes"] = int(t[kernel.NREF])
        self._held_stale = False

    @classmethod
    def from_yaml(cls, path: str | Path, objects: Sequence[ContactObject] = ()) -> StewartPlant:
        platform, sim, _ = load_simulation(path)
        return cls(platform, sim, objects)

    # --- inputs (LegPlant) --------------------------------------------------------------------
    def set_voltages(self, volts: Sequence[float]) -> None:
        s = self.supply
        v = self._volts
        for k in range(6):
            x = float(volts[k])
            v[k] = s if x > s else (-s if x < -s else x)

    def _engage_brakes(self) -> None:
        """Disabled legs hold where they are now (start-up, set_state)."""
        for k in range(6):
            if not self._enabled[k]:
                self._brake_at[k] = self._lengths[k]

    def set_amplifier_enabled(self, leg: int, enabled: bool) -> None:
        if self._enabled[leg] and not enabled:
            self._brake_at[leg] = self._lengths[leg]  # the brake bites where the leg is now
        self._enabled[leg] = bool(enabled)
        if not enabled:
            self._i[leg] = 0.0

    def set_all_enabled(self, enabled: bool) -> None:
        for k in range(6):
            self.set_amplifier_enabled(k, enabled)

    def step(self, volts: Sequence[float], dt: float) -> None:
        """One control period: latch the six amplifier voltages, then advance dt seconds."""
        self.set_voltages(volts)
        self.advance(dt)

    def ft_sampler(self, sim_section: Section | None = None) -> FtSampler:
        """An F/T sampler (rate, noise, bias, range) from ``simulation.ft_sensor`` and the mount's range."""
        section = sim_section.section("ft_sensor", {}) if sim_section is not None else Section({}, "<defaults>", "")
        return FtSampler.from_section(section, self.platform.ft_sensor)

    def set_leg_forces(self, forces: Sequence[float]) -> None:
        """Direct leg force input (N, + extends) added to the actuators' force; held until changed."""
        for k in range(6):
            self._direct[k] = float(forces[k])

    def set_external_wrench(self, wrench: Sequence[float]) -> None:
        """Extra wrench on the tool point ([F; torque about the tool point], base frame, N and N m).

        It is felt by the F/T sensor like a contact (e.g. force-spike events).
        """
        self._ext = tuple(float(w) for w in wrench)

    def set_state(
        self,
        pose: Sequence[float],
        twist: Sequence[float] | None = None,
        currents: Sequence[float] | None = None,
    ) -> None:
        """Place the plate at a pose [x, y, z, roll, pitch, yaw] with a twist [v, omega] (base frame).

        ``currents`` (A) sets the armature currents too, e.g. to start in a steady state.
        """
        self._p = [float(pose[0]), float(pose[1]), float(pose[2])]
        self._R = list(rotation_rpy(float(pose[3]), float(pose[4]), float(pose[5])))
        self._xi = [0.0] * 6 if twist is None else [float(t) for t in twist]
        if currents is not None:
            self._i = [float(c) for c in currents]
        self._refresh()
        self._engage_brakes()

    # --- outputs ------------------------------------------------------------------------------
    def leg_lengths(self) -> list[float]:
        return list(self._lengths)

    def leg_velocities(self) -> list[float]:
        return list(self._ldot)

    def currents(self) -> list[float]:
        """Armature currents (A)."""
        return list(self._i)

    def voltages(self) -> list[float]:
        """Armature voltages being applied (V, after saturation at the supply; 0 when disabled)."""
        return [v if on else 0.0 for v, on in zip(self._volts, self._enabled, strict=True)]

    def leg_wrench(self, forces: Sequence[float]) -> list[float]:
        """J^T f: the wrench about the plate origin (base frame) that leg forces put on the plate."""
        rows = self._rows
        return [sum(rows[i][k] * float(forces[i]) for i in range(6)) for k in range(6)]

    def leg_forces(self) -> list[float]:
        """Leg forces applied to the plate in the last sub-step (N, + pushes the plate away from the base)."""
        return list(self._forces)

    def pose(self) -> list[float]:
        """[x, y, z, roll, pitch, yaw] (m, rad; rtcontrol's convention)."""
        return [*self._p, *rpy_from_rotation(tuple(self._R))]

    def twist(self) -> list[float]:
        return list(self._xi)

    def rotation(self) -> list[float]:
        return list(self._R)

    def tool_position(self) -> list[float]:
        r, (tx, ty, tz), p = self._R, self.tool, self._p
        return [
            p[0] + r[0] * tx + r[1] * ty + r[2] * tz,
            p[1] + r[3] * tx + r[4] * ty + r[5] * tz,
            p[2] + r[6] * tx + r[7] * ty + r[8] * tz,
        ]

    def contact_force(self) -> float:
        """Total z force of the objects on the tool (N, <= 0: they push the plate down)."""
        self.contacts.evaluate(self._p[0], self._p[1], self._p[2], self._R, self._xi)
        return sum(self.contacts.forces)

    def sensor_wrench(self) -> list[float]:
        """WrenchSource: sensor-frame wrench from contact, external wrench and the tool's weight."""
        if self.ft_mount is None:
            raise ConfigError("platform", "ft_sensor", "no F/T sensor mount configured")
        self.contacts.evaluate(self._p[0], self._p[1], self._p[2], self._R, self._xi)
        pairs = [
            (pt, (0.0, 0.0, f)) for pt, f in zip(self.contacts.points, self.contacts.forces, strict=True) if f != 0.0
        ]
        r, (tx, ty, tz) = self._R, self.tool
        tool = (r[0] * tx + r[1] * ty + r[2] * tz, r[3] * tx + r[4] * ty + r[5] * tz, r[6] * tx + r[7] * ty + r[8] * tz)
        return self.ft_mount.wrench(r, pairs, self._ext, tool)

    def holding_voltages(self) -> list[float]:
        """Voltages that hold the current pose at rest against gravity and the present contact."""
        wg = self._gravity_wrench()
        fz, tx, ty = self.contacts.evaluate(self._p[0], self._p[1], self._p[2], self._R, [0.0] * 6)
        w = [wg[0], wg[1], wg[2] + fz, wg[3] + tx, wg[4] + ty, wg[5]]
        forces = self.static_leg_forces(w)
        return [f / self.force_per_amp * self.R_a for f in forces]

    def static_leg_forces(self, wrench: Sequence[float]) -> list[float]:
        """Leg forces f with J^T f + wrench = 0 at the current pose (wrench about the plate origin)."""
        jt = [[self._rows[i][k] for i in range(6)] for k in range(6)]
        return lu_solve6(lu_factor6(jt), [-float(w) for w in wrench])

    def energy(self) -> float:
        """Mechanical energy (J): plate and reflected leg kinetic energy, gravity, end-stop and contact springs."""
        m, xi = self._m, self._xi
        kin = 0.5 * sum(xi[a] * m[a][b] * xi[b] for a in range(6) for b in range(6))
        r, p = self._R, self._p
        cx, cy, cz = self.com
        zc = p[2] + r[6] * cx + r[7] * cy + r[8] * cz
        tsx, tsy, tsz = self._top_sum
        pot = self.mass * self.gravity * zc + self.leg_weight * (6 * p[2] + r[6] * tsx + r[7] * tsy + r[8] * tsz)
        k = self.sim.end_stop_stiffness
        for length in self._lengths:
            if length < self.length_min:
                pot += 0.5 * k * (self.length_min - length) ** 2
            elif length > self.length_max:
                pot += 0.5 * k * (length - self.length_max) ** 2
        return kin + pot + self.contacts.potential(p[2], r)

    # --- dynamics -----------------------------------------------------------------------------
    def _gravity_wrench(self) -> list[float]:
        r = self._R
        cx, cy, cz = self.com
        tsx, tsy, tsz = self._top_sum
        mg, lw = self.mass * self.gravity, self.leg_weight
        # moment arm of the total weight: m g R c + m_leg g R sum(T_i), torque = arm x (0, 0, -1)
        ax = mg * (r[0] * cx + r[1] * cy + r[2] * cz) + lw * (r[0] * tsx + r[1] * tsy + r[2] * tsz)
        ay = mg * (r[3] * cx + r[4] * cy + r[5] * cz) + lw * (r[3] * tsx + r[4] * tsy + r[5] * tsz)
        return [0.0, 0.0, -(mg + 6.0 * lw), -ay, ax, 0.0]

    def _refresh(self) -> None:
        """Exact leg lengths, Jacobian, mass matrix (and LU) and leg rates at the current state."""
        self._refreshes += 1
        if self._refreshes % 64 == 0:
            self._orthonormalise()
        self._refresh_rest()

    def _orthonormalise(self) -> None:
        """Gram-Schmidt on R's columns: Rodrigues updates keep R orthonormal only to rounding."""
        r = self._R
        c0 = [r[0], r[3], r[6]]
        n0 = 1.0 / math.sqrt(c0[0] ** 2 + c0[1] ** 2 + c0[2] ** 2)
        c0 = [c0[0] * n0, c0[1] * n0, c0[2] * n0]
        c1 = [r[1], r[4], r[7]]
        d = c0[0] * c1[0] + c0[1] * c1[1] + c0[2] * c1[2]
        c1 = [c1[0] - d * c0[0], c1[1] - d * c0[1], c1[2] - d * c0[2]]
        n1 = 1.0 / math.sqrt(c1[0] ** 2 + c1[1] ** 2 + c1[2] ** 2)
        c1 = [c1[0] * n1, c1[1] * n1, c1[2] * n1]
        c2 = [c0[1] * c1[2] - c0[2] * c1[1], c0[2] * c1[0] - c0[0] * c1[2], c0[0] * c1[1] - c0[1] * c1[0]]
        r[:] = [c0[0], c1[0], c2[0], c0[1], c1[1], c2[1], c0[2], c1[2], c2[2]]

    def _refresh_rest(self) -> None:
        r, p = self._R, self._p
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
        px, py, pz = p
        vx, vy, vz, wx, wy, wz = self._xi
        ww = wx * wx + wy * wy + wz * wz
        ma = self.leg_mass
        rows, lengths, arms, ldot = [], [], [], []
        # per leg: eq 7 vector, eq 8 row, rate, and the reflected leg inertia's velocity term
        # m_a (Jdot xi)_i with Jdot xi = n.(w x (w x a)) + (|Ldot|^2 - ldot^2) / l, held over the block
        s0 = s1 = s2 = s3 = s4 = s5 = 0.0
        for (tx, ty, tz), (bx, by, bz) in zip(self._top, self._base, strict=True):
            ax = r0 * tx + r1 * ty + r2 * tz
            ay = r3 * tx + r4 * ty + r5 * tz
            az = r6 * tx + r7 * ty + r8 * tz
            lx, ly, lz = ax + px - bx, ay + py - by, az + pz - bz
            length = math.sqrt(lx * lx + ly * ly + lz * lz)
            inv = 1.0 / length
            nx, ny, nz = lx * inv, ly * inv, lz * inv
            mx, my, mz = ay * nz - az * ny, az * nx - ax * nz, ax * ny - ay * nx
            ld = nx * vx + ny * vy + nz * vz + mx * wx + my * wy + mz * wz
            lengths.append(length)
            arms.append((ax, ay, az))
            rows.append((nx, ny, nz, mx, my, mz))
            ldot.append(ld)
            sx, sy, sz = vx + wy * az - wz * ay, vy + wz * ax - wx * az, vz + wx * ay - wy * ax  # Ldot
            f = ma * (
                (nx * wx + ny * wy + nz * wz) * (wx * ax + wy * ay + wz * az) - ww * (nx * ax + ny * ay + nz * az)
                + (sx * sx + sy * sy + sz * sz - ld * ld) * inv
            )  # fmt: skip
            s0 += f * nx
            s1 += f * ny
            s2 += f * nz
            s3 += f * mx
            s4 += f * my
            s5 += f * mz
        self._rows, self._arms, self._lengths, self._ldot = rows, arms, lengths, ldot
        # plate mass matrix about the origin: [[m I, -m [c]x], [m [c]x, I_w - m [c]x [c]x]],
        # with [c]x [c]x = c c^T - |c|^2 I; plus the legs' reflected inertia m_a J^T J (eq 14)
        m = self.mass
        cx, cy, cz = self.com
        c0, c1, c2 = r0 * cx + r1 * cy + r2 * cz, r3 * cx + r4 * cy + r5 * cz, r6 * cx + r7 * cy + r8 * cz
        i1, i2, i3 = self.inertia
        iw = (
            r0 * r0 * i1 + r1 * r1 * i2 + r2 * r2 * i3, r0 * r3 * i1 + r1 * r4 * i2 + r2 * r5 * i3,
            r0 * r6 * i1 + r1 * r7 * i2 + r2 * r8 * i3, r3 * r0 * i1 + r4 * r1 * i2 + r5 * r2 * i3,
            r3 * r3 * i1 + r4 * r4 * i2 + r5 * r5 * i3, r3 * r6 * i1 + r4 * r7 * i2 + r5 * r8 * i3,
            r6 * r0 * i1 + r7 * r1 * i2 + r8 * r2 * i3, r6 * r3 * i1 + r7 * r4 * i2 + r8 * r5 * i3,
            r6 * r6 * i1 + r7 * r7 * i2 + r8 * r8 * i3,
        )  # fmt: skip
        cc = c0 * c0 + c1 * c1 + c2 * c2
        mc0, mc1, mc2 = m * c0, m * c1, m * c2
        plate = (
            (m, 0.0, 0.0, 0.0, mc2, -mc1),
            (0.0, m, 0.0, -mc2, 0.0, mc0),
            (0.0, 0.0, m, mc1, -mc0, 0.0),
            (0.0, -mc2, mc1, iw[0] - mc0 * c0 + m * cc, iw[1] - mc0 * c1, iw[2] - mc0 * c2),
            (mc2, 0.0, -mc0, iw[3] - mc1 * c0, iw[4] - mc1 * c1 + m * cc, iw[5] - mc1 * c2),
            (-mc1, mc0, 0.0, iw[6] - mc2 * c0, iw[7] - mc2 * c1, iw[8] - mc2 * c2 + m * cc),
        )
        mat = _plus_scaled_gram(plate, ma, rows)
        self._m = mat
        self._ldl = ldl_factor6(mat)
        # plate velocity terms m w x (w x c) and w x I_w w + c x that; with gravity and the leg
        # terms above, the wrench held constant over the block
        ux, uy, uz = wy * c2 - wz * c1, wz * c0 - wx * c2, wx * c1 - wy * c0
        qx, qy, qz = m * (wy * uz - wz * uy), m * (wz * ux - wx * uz), m * (wx * uy - wy * ux)
        hx = iw[0] * wx + iw[1] * wy + iw[2] * wz
        hy = iw[3] * wx + iw[4] * wy + iw[5] * wz
        hz = iw[6] * wx + iw[7] * wy + iw[8] * wz
        g = self._gravity_wrench()
        self._wconst = [
            g[0] - qx - s0, g[1] - qy - s1, g[2] - qz - s2,
            g[3] - (wy * hz - wz * hy + c1 * qz - c2 * qy) - s3,
            g[4] - (wz * hx - wx * hz + c2 * qx - c0 * qz) - s4,
            g[5] - (wx * hy - wy * hx + c0 * qy - c1 * qx) - s5,
        ]  # fmt: skip

    def advance(self, dt: float) -> None:
        """Integrate dt seconds: ceil(dt * physics_rate) equal sub-steps, refreshing M and J as configured."""
        if dt <= 0.0:
            return
        cached = self._step_cache.get(dt)
        if cached is None:
            n = max(1, math.ceil(dt * self.sim.physics_rate_hz - 1e-9))
            every = max(1, round(self.sim.physics_rate_hz / self.sim.mass_matrix_refresh_hz))
            decay = math.exp(-self.R_a * (dt / n) / self.L_a)  # exact armature decay over one sub-step
            cached = (decay, dt / n, n, every)
            if len(self._step_cache) < 16:
                self._step_cache[dt] = cached
        decay, h, n, every = cached
        if self.compiled:
            self._advance_compiled(h, decay, n, every)
            self.time += dt
            return
        done = 0
        while done < n:
            block = min(every, n - done)
            _block(self, h, decay, block)
            done += block
            self._refresh()
        self.time += dt

    def _substeps_reference(self, h: float, decay: float, count: int) -> None:
        """``count`` semi-implicit Euler sub-steps of length h with the held J, M and velocity terms.

        The readable form of the generated ``_block`` that ``advance`` runs (tests compare them).
        """
        rows, ldl = self._rows, self._ldl
        lengths, ldot, cur, volts, enabled, direct, forces = (
            self._lengths, self._ldot, self._i, self._volts, self._enabled, self._direct, self._forces,
        )  # fmt: skip
        p, r, xi = self._p, self._R, self._xi
        wc = self._wconst
        bd, kf, ke, ra = self.leg_damping, self.force_per_amp, self.emf_per_speed, self.R_a
        gear, ilim, loss, ws = self.gear, self.i_limit, self.friction_loss, self.sim.friction_smoothing
        kb, cb, brake_at = self.sim.brake_stiffness, self.sim.brake_damping, self._brake_at
        lmin, lmax, ks, cs = self.length_min, self.length_max, self.sim.end_stop_stiffness, self.sim.end_stop_damping
        contacts = self.contacts
        has_contacts = len(contacts) > 0
        ext = self._ext
        tool = self.tool
        gws = gear / ws
        phx = phy = phz = 0.0  # rotation accumulated over the block (rad, base frame)
        for _ in range(count):
            vx, vy, vz, wx, wy, wz = xi
            wx_, wy_, wz_ = 0.0, 0.0, 0.0  # leg-force wrench accumulators (torque part)
            fx_ = fy_ = fz_ = 0.0
            for k in range(6):
                ld = ldot[k]
                if enabled[k]:
                    i_ss = (volts[k] - ke * ld) / ra
                    i = i_ss + (cur[k] - i_ss) * decay
                    if i > ilim:
                        i = ilim
                    elif i < -ilim:
                        i = -ilim
                    cur[k] = i
                    fm = kf * i  # motor force on the leg
                    if loss > 0.0:  # screw losses: (1 - eta) of it, opposing motion, built up over ws
                        x = ld * gws
                        x = 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)
                        fm -= loss * (fm if fm > 0.0 else -fm) * x
                    f = fm - bd * ld + direct[k]
                else:  # amplifier off: only the holding brake (a stiff spring-damper at the engage point)
                    f = direct[k] - bd * ld - kb * (lengths[k] - brake_at[k]) - cb * ld
                length = lengths[k]
                if length < lmin:
                    stop = ks * (lmin - length) - cs * ld
                    if stop > 0.0:
                        f += stop
                elif length > lmax:
                    stop = -ks * (length - lmax) - cs * ld
                    if stop < 0.0:
                        f += stop
                row = rows[k]
                forces[k] = f
                fx_ += f * row[0]
                fy_ += f * row[1]
                fz_ += f * row[2]
                wx_ += f * row[3]
                wy_ += f * row[4]
                wz_ += f * row[5]
            rhs = [
                fx_ + wc[0], fy_ + wc[1], fz_ + wc[2], wx_ + wc[3], wy_ + wc[4], wz_ + wc[5],
            ]  # fmt: skip
            if has_contacts:
                cf, ct_x, ct_y = contacts.evaluate(p[0], p[1], p[2], r, xi, phx, phy, phz)
                rhs[2] += cf
                rhs[3] += ct_x
                rhs[4] += ct_y
            if ext[0] or ext[1] or ext[2] or ext[3] or ext[4] or ext[5]:
                tx, ty, tz = tool
                ax = r[0] * tx + r[1] * ty + r[2] * tz
                ay = r[3] * tx + r[4] * ty + r[5] * tz
                az = r[6] * tx + r[7] * ty + r[8] * tz
                ax, ay, az = ax + phy * az - phz * ay, ay + phz * ax - phx * az, az + phx * ay - phy * ax
                ex, ey, ez = ext[0], ext[1], ext[2]
                rhs[0] += ex
                rhs[1] += ey
                rhs[2] += ez
                rhs[3] += ext[3] + ay * ez - az * ey
                rhs[4] += ext[4] + az * ex - ax * ez
                rhs[5] += ext[5] + ax * ey - ay * ex
            acc = ldl_solve6(ldl, rhs)
            vx += h * acc[0]
            vy += h * acc[1]
            vz += h * acc[2]
            wx += h * acc[3]
            wy += h * acc[4]
            wz += h * acc[5]
            xi[0], xi[1], xi[2], xi[3], xi[4], xi[5] = vx, vy, vz, wx, wy, wz
            p[0] += h * vx
            p[1] += h * vy
            p[2] += h * vz
            phx += h * wx
            phy += h * wy
            phz += h * wz
            for k in range(6):
                row = rows[k]
                ld = row[0] * vx + row[1] * vy + row[2] * vz + row[3] * wx + row[4] * wy + row[5] * wz
                ldot[k] = ld
                lengths[k] += h * ld
        self._rotate(phx, phy, phz)

    def _rotate(self, phx: float, phy: float, phz: float) -> None:
        """R <- exp([phi]x) R (Rodrigues): the block's rotation, applied once at its end.

        Within a block (<= 1 ms, |phi| <~ 1e-3 rad) the sub-steps' rotations commute to O(|phi|^2).
        """
        th2 = phx * phx + phy * phy + phz * phz
        if th2 < 1e-30:
            return
        th = math.sqrt(th2)
        s = math.sin(th) / th
        q = (1.0 - math.cos(th)) / th2
        r = self._R
        e0 = 1.0 - q * (phy * phy + phz * phz)
        e4 = 1.0 - q * (phx * phx + phz * phz)
        e8 = 1.0 - q * (phx * phx + phy * phy)
        e1 = -s * phz + q * phx * phy
        e3 = s * phz + q * phx * phy
        e2 = s * phy + q * phx * phz
        e6 = -s * phy + q * phx * phz
        e5 = -s * phx + q * phy * phz
        e7 = s * phx + q * phy * phz
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
        r[0] = e0 * r0 + e1 * r3 + e2 * r6
        r[1] = e0 * r1 + e1 * r4 + e2 * r7
        r[2] = e0 * r2 + e1 * r5 + e2 * r8
        r[3] = e3 * r0 + e4 * r3 + e5 * r6
        r[4] = e3 * r1 + e4 * r4 + e5 * r7
        r[5] = e3 * r2 + e4 * r5 + e5 * r8
        r[6] = e6 * r0 + e7 * r3 + e8 * r6
        r[7] = e6 * r1 + e7 * r4 + e8 * r7
        r[8] = e6 * r2 + e7 * r5 + e8 * r8
