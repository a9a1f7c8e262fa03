"""plot.png of a run, drawn from its telemetry columns.

Two figures, chosen from the run itself (`run_kind`):

* force runs (paper Figs 9-10, 17-19): force against its reference, the paper's three phases shaded
  (with a legend), the contact and settling markers and the settling band of the summary's metric; z
  with its reference, the force law's modified position, the FK of the encoders and the object surface.
* position runs (no force reference, or more than z moves: free-space precision, teleoperation): six
  axes, reference and commanded against FK (x, y, z in mm; roll, pitch, yaw in deg), and the error
  per axis (um / udeg), with the steady-state window; the force below when there was a contact.

Times are the telemetry's `t_s` as recorded, and every marker is taken from the same column, so the
plot follows whatever time base the recorder writes. The contact and settling figures come from
`rtcontrol.runs.metrics.summarize` over the RUNNING cycles, as summary.json's do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from rtcontrol.control.control_law import Phase
from rtcontrol.control.supervisor import State
from rtcontrol.runs import metrics

if TYPE_CHECKING:  # matplotlib is imported only when a figure is drawn
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

RunKind = Literal["auto", "force", "position"]

# the paper's three tasks (Phase) and the cycles outside the experiment
PHASE_STYLE: dict[Phase, tuple[str, str]] = {
    Phase.FREE_SPACE: ("free space: position control", "white"),
    Phase.IMPACT: ("contact: impedance control", "tab:orange"),
    Phase.FORCE: ("force control (within the force band)", "tab:green"),
}
NOT_RUNNING_LABEL = "not RUNNING (before start, after stop)"
AXES = ("x", "y", "z", "roll", "pitch", "yaw")
MOVING_M, MOVING_RAD = 1e-7, 1e-7  # a reference range above these: that axis moves
MM, UM = 1e3, 1e6
DEG, UDEG = 180.0 / math.pi, 180.0 / math.pi * 1e6


def load_csv(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True, invalid_raise=False)
    if data.ndim == 0:
        data = data.reshape(1)
    return {name: np.asarray(data[name], dtype=float) for name in data.dtype.names or ()}


def settling_band(force_ref: np.ndarray) -> np.ndarray:
    """Half-width of the settling band around the force reference (N): metrics.summarize's definition,
    +-max(2 % of the reference, 0.1 N)."""
    return np.maximum(0.02 * np.abs(force_ref), 0.1)


@dataclass
class RunFigures:
    """The summary's figures on the plot's time base (t_s as recorded)."""

    running: np.ndarray  # bool per row: state RUNNING (the metrics' window)
    contact_threshold: float | None
    contact_t: float | None  # t_s of first contact
    contact_end_t: float | None  # t_s of the last RUNNING cycle in contact
    settled_t: float | None  # t_s from which the force stays in the band
    summary: dict[str, Any]  # metrics.summarize over the RUNNING rows, t_s not rebased (contact.time_s on t_s)


def _running(cols: dict[str, np.ndarray]) -> np.ndarray:
    state = cols.get("state")
    if state is None or not np.any(state == int(State.RUNNING)):
        return np.ones(cols["t_s"].size, dtype=bool)  # as the summaries: no RUNNING cycle, every row
    return state == int(State.RUNNING)


def _threshold_from_phase(cols: dict[str, np.ndarray], running: np.ndarray) -> float | None:
    """The law's phase is FREE_SPACE exactly when its force is at or below the contact threshold, so the
    largest such force gives metrics.summarize the law's own contact mask (None: no phase column)."""
    phase = cols.get("phase")
    if phase is None:
        return None
    free = cols["force_N"][running & (phase == int(Phase.FREE_SPACE))]
    free = free[np.isfinite(free)]
    return float(np.max(free)) if free.size else -math.inf


def run_figures(cols: dict[str, np.ndarray], contact_threshold: float | None = None) -> RunFigures:
    """Contact and settling times of the run on the telemetry's own t_s.

    `contact_threshold`: the force law's (N); None takes the law's contact decision from the phase column.
    """
    running = _running(cols)
    threshold = contact_threshold if contact_threshold is not None else _threshold_from_phase(cols, running)
    none = RunFigures(running, threshold, None, None, None, {})
    if threshold is None or not running.any():
        return none
    # t_s is not rebased: contact.time_s comes out on the plot's time base, the settling time is a duration
    sel = {k: v[running] for k, v in cols.items()}
    try:
        summary = metrics.summarize(sel, threshold)
    except KeyError:  # telemetry without the timing or pose columns: no markers rather than no plot
        return none
    t_contact = summary["contact"]["time_s"]
    if t_contact is None:
        return RunFigures(running, threshold, None, None, None, summary)
    settling = summary["force"]["settling_time_s"]
    return RunFigures(running, threshold, float(t_contact), float(t_contact) + summary["contact"]["duration_s"],
                      None if settling is None else float(t_contact) + float(settling), summary)


def run_kind(cols: dict[str, np.ndarray]) -> Literal["force", "position"]:
    """"position" when the experiment has no force reference or more than z moves, else "force"."""
    running = _running(cols)
    force_ref = cols.get("force_ref_N")
    if force_ref is None or not np.any(np.abs(force_ref[running]) > 0):
        return "position"
    for axis in ("x", "y", "roll", "pitch", "yaw"):
        ref = cols.get(f"ref_{axis}")
        if ref is not None and np.ptp(ref[running]) > (MOVING_M if axis in ("x", "y") else MOVING_RAD):
            return "position"
    return "force"


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """[first, last] row indices of each run of True."""
    on = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(on.astype(int)))
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def _shade(axes: list[Axes], cols: dict[str, np.ndarray], running: np.ndarray) -> list[Any]:
    """Phase shading over the RUNNING cycles (the phase column is stale outside them), grey outside;
    returns the legend handles of the phases and of the grey."""
    from matplotlib.patches import Patch

    t = cols["t_s"]
    phase = cols.get("phase")
    if t.size:
        dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
        for a, b in _spans(~running):
            for ax in axes:
                ax.axvspan(t[a], t[b] + dt, color="0.5", alpha=0.12, linewidth=0)
        if phase is not None:
            for value in (Phase.IMPACT, Phase.FORCE):
                for a, b in _spans(running & (phase == int(value))):
                    for ax in axes:
                        ax.axvspan(t[a], t[b] + dt, color=PHASE_STYLE[value][1], alpha=0.12, linewidth=0)
    handles = [Patch(facecolor=color, edgecolor="0.6", alpha=1.0 if value is Phase.FREE_SPACE else 0.25,
                     label=label) for value, (label, color) in PHASE_STYLE.items()]
    handles.append(Patch(facecolor="0.5", alpha=0.25, label=NOT_RUNNING_LABEL))
    return handles


def _phase_legend(fig: Figure, handles: list[Any]) -> None:
    legend = fig.legend(handles=handles, loc="outside lower center", ncols=len(handles), fontsize=8, frameon=False)
    legend.set_gid("phase-legend")


def _mark(ax: Axes, t: float | None, color: str, label: str | None, gid: str) -> None:
    if t is None:
        return
    line = ax.axvline(t, color=color, linestyle="-." if gid.startswith("settl") else "--", linewidth=1.2,
                      label=label)
    line.set_gid(gid)


def _min_span(ax: Axes, span: float) -> None:
    lo, hi = ax.get_ylim()
    if hi - lo < span:
        mid = 0.5 * (lo + hi)
        ax.set_ylim(mid - span / 2, mid + span / 2)


def _fmt(x: float | None, unit: str, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}g} {unit}"


def _force_figure(cols: dict[str, np.ndarray], title: str, home_z: float, object_z_mm: float | None,
                  fig_data: RunFigures) -> Figure:
    import matplotlib.pyplot as plt

    t = cols["t_s"]
    fig, (ax_f, ax_e, ax_z) = plt.subplots(3, 1, figsize=(10, 10), sharex=True, layout="constrained",
                                           height_ratios=(3, 1.6, 3))
    fig.suptitle(title)
    _phase_legend(fig, _shade([ax_f, ax_e, ax_z], cols, fig_data.running))

    force, ref = cols["force_N"], cols["force_ref_N"]
    if fig_data.contact_t is not None and fig_data.contact_end_t is not None:
        # the band is where the metric judges settling: the contact window of the RUNNING cycles
        w = fig_data.running & (t >= fig_data.contact_t) & (t <= fig_data.contact_end_t)
        band = settling_band(ref[w])
        ax_f.fill_between(t[w], ref[w] - band, ref[w] + band, color="0.3", alpha=0.2, linewidth=0,
                          label="settling band +-max(2 %, 0.1 N)").set_gid("settling-band")
        # the band is 0.1 N on a 5-10 N axis: the error against it, zoomed, shows the settling itself
        ax_e.fill_between(t[w], -band, band, color="0.3", alpha=0.2, linewidth=0,
                          label="settling band").set_gid("settling-band")
        ax_e.plot(t[w], force[w] - ref[w], color="tab:blue", linewidth=1, label="force - reference")
        lim = 4.0 * float(np.max(band)) if band.size else 1.0
        ax_e.set_ylim(-lim, lim)
        ax_e.legend(loc="upper right", fontsize=8)
    else:
        ax_e.text(0.5, 0.5, "no contact: no settling to judge", transform=ax_e.transAxes, ha="center",
                  va="center", color="0.4")
    ax_e.set_ylabel("force error (N)\nin contact")
    ax_e.grid(True, alpha=0.3)
    ax_f.plot(t, force, label="measured force", color="tab:blue")
    ax_f.plot(t, ref, "--", label="reference force", color="k", linewidth=1)
    contact_label = None if fig_data.contact_t is None else f"contact, t = {fig_data.contact_t:.3f} s"
    settled_label = None if fig_data.settled_t is None else f"settled, t = {fig_data.settled_t:.3f} s"
    _mark(ax_f, fig_data.contact_t, "tab:red", contact_label, "contact-marker")
    _mark(ax_f, fig_data.settled_t, "tab:purple", settled_label, "settling-marker")
    _mark(ax_e, fig_data.contact_t, "tab:red", None, "contact-marker")
    _mark(ax_e, fig_data.settled_t, "tab:purple", None, "settling-marker")
    f = fig_data.summary.get("force", {})
    if fig_data.summary:
        if fig_data.contact_t is None:
            line = "no contact"
        else:
            settling = ("never within the contact window" if fig_data.settled_t is None
                        else f"{_fmt(f.get('settling_time_s'), 's')} after contact")
            line = (f"settling {settling}, overshoot {_fmt(f.get('overshoot_N'), 'N')}, "
                    f"steady-state error {_fmt(f.get('steady_state_error_N'), 'N')}")
        ax_f.set_title(line, fontsize=9)
    ax_f.set_ylabel("contact force (N)")
    ax_f.grid(True, alpha=0.3)
    ax_f.legend(loc="best", fontsize=8)

    ax_z.plot(t, (cols["ref_z"] - home_z) * MM, "--", color="k", linewidth=1, label="desired position (reference)")
    ax_z.plot(t, (cols["cmd_z"] - home_z) * MM, color="tab:orange", label="modified position (force law)")
    ax_z.plot(t, (cols["meas_z"] - home_z) * MM, color="tab:blue", label="robot position (FK of encoders)")
    if object_z_mm is not None:
        ax_z.axhline(object_z_mm, color="tab:green", linestyle=":", label=f"object surface ({object_z_mm:g} mm)")
    _mark(ax_z, fig_data.contact_t, "tab:red", None, "contact-marker")
    _mark(ax_z, fig_data.settled_t, "tab:purple", None, "settling-marker")
    ax_z.set(xlabel="time t_s (s)", ylabel="z from home (mm)")
    ax_z.grid(True, alpha=0.3)
    ax_z.legend(loc="best", fontsize=8)
    return fig


def _position_figure(cols: dict[str, np.ndarray], title: str, home_z: float, object_z_mm: float | None,
                     fig_data: RunFigures) -> Figure:
    import matplotlib.pyplot as plt

    t = cols["t_s"]
    contact = fig_data.contact_t is not None
    rows = len(AXES) + (1 if contact else 0)
    fig = plt.figure(figsize=(13, 2.0 * rows + 1.2), layout="constrained")
    fig.suptitle(title)
    grid = fig.add_gridspec(rows, 2)
    first = fig.add_subplot(grid[0, 0])
    value_axes = [first] + [fig.add_subplot(grid[i, 0], sharex=first) for i in range(1, len(AXES))]
    error_axes = [fig.add_subplot(grid[i, 1], sharex=first) for i in range(len(AXES))]
    # in contact: the force under the pose column, the force law's z modification under the errors
    force_ax = fig.add_subplot(grid[len(AXES), 0], sharex=first) if contact else None
    law_ax = fig.add_subplot(grid[len(AXES), 1], sharex=first) if contact else None
    shaded = value_axes + error_axes + [ax for ax in (force_ax, law_ax) if ax is not None]
    _phase_legend(fig, _shade(shaded, cols, fig_data.running))

    # the steady-state window of summary.json: the last 0.5 s of the RUNNING cycles
    run_t = t[fig_data.running]
    window = (run_t[-1] - 0.5, run_t[-1]) if run_t.size else None
    for axis, ax_v, ax_e in zip(AXES, value_axes, error_axes, strict=True):
        linear = axis in ("x", "y", "z")
        scale, err_scale = (MM, UM) if linear else (DEG, UDEG)
        unit, err_unit = ("mm", "um") if linear else ("deg", "udeg")
        offset = home_z if axis == "z" else 0.0
        ref = cols[f"ref_{axis}"]
        # the metric's commanded pose: the reference after the force law (which moves z only)
        cmd = cols["cmd_z"] if axis == "z" else ref
        meas = cols[f"meas_{axis}"]
        ax_v.plot(t, (ref - offset) * scale, "--", color="k", linewidth=1, label="reference")
        if axis == "z" and np.any(np.abs(cmd - ref) > MOVING_M):
            ax_v.plot(t, (cmd - offset) * scale, color="tab:orange", linewidth=1, label="commanded (force law)")
        ax_v.plot(t, (meas - offset) * scale, color="tab:blue", linewidth=1, label="FK of encoders")
        if axis == "z" and object_z_mm is not None:
            ax_v.axhline(object_z_mm, color="tab:green", linestyle=":", label="object surface")
        ax_v.set_ylabel(f"{axis}{' from home' if axis == 'z' else ''} ({unit})")
        ax_v.grid(True, alpha=0.3)
        if axis in ("x", "z"):  # the same entries on every panel; z may add the force law and the object
            ax_v.legend(loc="best", fontsize=7)
        _min_span(ax_v, 0.01)  # an axis that does not move shows float noise (1e-13 mm) otherwise
        ax_v.set_gid(f"value-{axis}")

        err = (cmd - meas) * err_scale
        ax_e.plot(t, err, color="tab:red", linewidth=1)
        # symlog: the move's transient (tens of um, thousands of udeg) and the sub-um hold on one panel
        ax_e.set_yscale("symlog", linthresh=1.0)
        ax_e.axhline(0.0, color="0.4", linewidth=0.6)
        if window is not None:
            ax_e.axvspan(*window, color="tab:blue", alpha=0.08, linewidth=0)
            tail = fig_data.running & (t >= window[0])
            mean = float(np.mean(np.abs(err[tail]))) if np.any(tail) else math.nan
            ax_e.set_title(f"{axis}: mean |error| over the last 0.5 s: {mean:.3g} {err_unit}", fontsize=8)
        ax_e.set_ylabel(f"commanded - FK ({err_unit})")
        _min_span(ax_e, 2.0)  # at least the symlog's linear part
        ax_e.grid(True, alpha=0.3)
        ax_e.set_gid(f"error-{axis}")
    for ax in value_axes[:-1] + error_axes[:-1] + ([value_axes[-1], error_axes[-1]] if contact else []):
        ax.tick_params(labelbottom=False)
    value_axes[0].set_title("reference and commanded pose against FK of the encoders", fontsize=9)
    pos, ori = fig_data.summary.get("position", {}), fig_data.summary.get("orientation", {})
    if pos or ori:  # the phase legend sits below the panels: the summary goes under the title
        fig.suptitle(f"{title}\nsteady-state error (summary.json, last 0.5 s of the run, shaded blue): position "
                     f"{_fmt(pos.get('steady_state_error_um'), 'um', 4)}, orientation "
                     f"{_fmt(ori.get('steady_state_error_udeg'), 'udeg', 4)}")
    bottom = [force_ax, law_ax] if force_ax is not None else [value_axes[-1], error_axes[-1]]
    for ax in bottom:
        ax.set_xlabel("time t_s (s)")
    if force_ax is not None:
        force_ax.plot(t, cols["force_N"], color="tab:blue", label="measured force")
        force_ax.plot(t, cols["force_ref_N"], "--", color="k", linewidth=1, label="reference force")
        contact_label = f"contact, t = {fig_data.contact_t:.3f} s"
        _mark(force_ax, fig_data.contact_t, "tab:red", contact_label, "contact-marker")
        force_ax.set_ylabel("contact force (N)")
        force_ax.grid(True, alpha=0.3)
        force_ax.legend(loc="best", fontsize=7)
        force_ax.set_gid("force")
    if law_ax is not None:
        law_ax.plot(t, (cols["cmd_z"] - cols["ref_z"]) * UM, color="tab:orange", linewidth=1)
        _mark(law_ax, fig_data.contact_t, "tab:red", None, "contact-marker")
        law_ax.set_ylabel("force law: z cmd - ref (um)")
        law_ax.grid(True, alpha=0.3)
        law_ax.set_gid("force-law")
    return fig


def figure_run(cols: dict[str, np.ndarray], title: str, home_z: float, object_z_mm: float | None, *,
               contact_threshold: float | None = None, kind: RunKind = "auto") -> Figure:
    """The run's figure (not saved); `kind` "auto" picks force or position from the run (`run_kind`)."""
    import matplotlib

    matplotlib.use("Agg")
    fig_data = run_figures(cols, contact_threshold)
    chosen = run_kind(cols) if kind == "auto" else kind
    draw = _force_figure if chosen == "force" else _position_figure
    return draw(cols, title, home_z, object_z_mm, fig_data)


def plot_run(cols: dict[str, np.ndarray], out: Path, title: str, home_z: float, object_z_mm: float | None, *,
             contact_threshold: float | None = None, kind: RunKind = "auto") -> Path:
    """Write the run's plot.png (`figure_run`) to `out`."""
    fig = figure_run(cols, title, home_z, object_z_mm, contact_threshold=contact_threshold, kind=kind)
    import matplotlib.pyplot as plt  # after figure_run chose the Agg backend

    try:
        fig.savefig(out, dpi=110)
    finally:
        plt.close(fig)
    return out
