"""plot.png and the sweep heat maps: the artists each figure must hold (matplotlib objects, not pixels).

A lockstep Fig 9 run (force figure: phase legend, contact and settling markers, settling band) and the
free-space six-axis run (position figure: reference and FK per axis, the error per axis), and a small
sweep grid (titles inside the figure, colour bar with units, cell values, hatched failing cells).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after the backend
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from rtcontrol.control.control_law import Phase  # noqa: E402
from rtcontrol.control.supervisor import State  # noqa: E402
from rtcontrol.lab import tuning  # noqa: E402
from rtcontrol.lab.tuning import sweep  # noqa: E402
from rtcontrol.runs import plot  # noqa: E402
from rtcontrol.runs.run import run_experiment  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXPERIMENTS = ROOT / "config" / "experiments"
HOME_Z = 0.310  # config/platform.yaml home_height_m
THRESHOLD = 0.3  # config/controller.yaml force_law.contact_threshold_N


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[dict, dict[str, np.ndarray], Path]]:
    out = tmp_path_factory.mktemp("plot-runs")
    result = {}
    for name in ("fig9-sponge-5N", "free-space-precision"):
        r = run_experiment(EXPERIMENTS / f"{name}.yaml", out)  # draws plot.png through run.py's call
        summary = json.loads((r.folder / "summary.json").read_text())
        result[name] = (summary, plot.load_csv(r.folder / "telemetry.csv"), r.folder)
    return result


def _by_gid(fig: Figure, gid: str) -> list:
    return [a for a in fig.findobj() if a.get_gid() == gid]


def _inside(fig: Figure, artist) -> bool:  # noqa: ANN001 - any artist
    """The artist's extent lies within the figure (as laid out by the last draw)."""
    box = artist.get_window_extent(fig.canvas.get_renderer())
    return bool(box.x0 >= -1 and box.y0 >= -1 and box.x1 <= fig.bbox.width + 1 and box.y1 <= fig.bbox.height + 1)


def _running_t0(cols: dict[str, np.ndarray]) -> float:
    return float(cols["t_s"][cols["state"] == int(State.RUNNING)][0])


def test_force_run_has_phase_legend_markers_and_band(runs, tmp_path) -> None:  # noqa: ANN001
    summary, cols, folder = runs["fig9-sponge-5N"]
    assert (folder / "plot.png").stat().st_size > 10_000
    assert plot.run_kind(cols) == "force"
    fig = plot.figure_run(cols, "fig9", HOME_Z, 9.0)
    try:
        assert len(fig.axes) == 3  # force, force error against the band, z
        fig.canvas.draw()  # lay out, for the extents below
        (legend,) = _by_gid(fig, "phase-legend")
        texts = [t.get_text() for t in legend.get_texts()]
        assert texts == [label for label, _ in plot.PHASE_STYLE.values()] + [plot.NOT_RUNNING_LABEL]
        assert _inside(fig, legend) and _inside(fig, fig._suptitle)

        # summary.json's times count from the first RUNNING cycle; the markers sit on the plot's t_s
        t0 = _running_t0(cols)
        contact = summary["contact"]["time_s"] + t0
        settled = contact + summary["force"]["settling_time_s"]
        contacts, settles = _by_gid(fig, "contact-marker"), _by_gid(fig, "settling-marker")
        assert len(contacts) == 3 and len(settles) == 3  # one per panel
        for line in contacts:
            assert line.get_xdata()[0] == pytest.approx(contact, abs=1e-6)
        for line in settles:
            assert line.get_xdata()[0] == pytest.approx(settled, abs=1e-6)
        labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        assert any(s.startswith("contact, t = ") for s in labels) and any(s.startswith("settled") for s in labels)

        bands = [a for a in _by_gid(fig, "settling-band") if isinstance(a, PolyCollection)]
        assert len(bands) == 2  # around the reference, and around 0 on the error panel
        # the force stays in the drawn band from the settling marker to the end of the contact window
        figs = plot.run_figures(cols)
        t, force, ref = cols["t_s"], cols["force_N"], cols["force_ref_N"]
        after = figs.running & (t >= settled) & (t <= figs.contact_end_t)
        assert after.sum() > 100
        assert np.all(np.abs(force[after] - ref[after]) <= plot.settling_band(ref[after]))
        assert "contact force (N)" in fig.axes[0].get_ylabel() and "(mm)" in fig.axes[2].get_ylabel()
        assert fig.axes[2].get_xlabel() == "time t_s (s)"
    finally:
        plt.close(fig)
    # the law's phase column gives the same contact as the threshold passed in
    explicit = plot.run_figures(cols, THRESHOLD)
    assert (explicit.contact_t, explicit.settled_t) == (figs.contact_t, figs.settled_t)
    out = plot.plot_run(cols, tmp_path / "force.png", "fig9", HOME_Z, 9.0, contact_threshold=THRESHOLD)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_markers_follow_the_recorded_time_base(runs) -> None:  # noqa: ANN001
    """A recorder whose t_s is 0 at the experiment's start: the markers move with t_s, no offset assumed."""
    _, cols, _ = runs["fig9-sponge-5N"]
    shift = _running_t0(cols)
    rebased = dict(cols, t_s=cols["t_s"] - shift)
    a, b = plot.run_figures(cols), plot.run_figures(rebased)
    assert b.contact_t == pytest.approx(a.contact_t - shift, abs=1e-9)
    assert b.settled_t == pytest.approx(a.settled_t - shift, abs=1e-9)
    fig = plot.figure_run(rebased, "fig9", HOME_Z, 9.0)
    try:
        assert _by_gid(fig, "contact-marker")[0].get_xdata()[0] == pytest.approx(b.contact_t)
    finally:
        plt.close(fig)


def test_position_run_has_six_axes_and_their_errors(runs, tmp_path) -> None:  # noqa: ANN001
    summary, cols, folder = runs["free-space-precision"]
    assert (folder / "plot.png").stat().st_size > 10_000
    assert plot.run_kind(cols) == "position"
    fig = plot.figure_run(cols, "free space", HOME_Z, None)
    try:
        assert len(fig.axes) == 12  # no contact: no force panel
        assert len(_by_gid(fig, "phase-legend")) == 1
        for axis, scale in zip(plot.AXES, (1e3,) * 3 + (180 / math.pi,) * 3, strict=True):
            (value,) = _by_gid(fig, f"value-{axis}")
            (error,) = _by_gid(fig, f"error-{axis}")
            unit, err_unit = ("mm", "um") if axis in ("x", "y", "z") else ("deg", "udeg")
            assert value.get_ylabel().endswith(f"({unit})") and error.get_ylabel().endswith(f"({err_unit})")
            offset = HOME_Z if axis == "z" else 0.0
            lines = {line.get_label(): line for line in value.get_lines()}
            np.testing.assert_allclose(lines["reference"].get_ydata(), (cols[f"ref_{axis}"] - offset) * scale)
            np.testing.assert_allclose(lines["FK of encoders"].get_ydata(), (cols[f"meas_{axis}"] - offset) * scale)
            assert error.get_yscale() == "symlog" and len(error.get_lines()) >= 1
            assert "mean |error| over the last 0.5 s" in error.get_title()
        # the summary's steady-state figures are in the title
        assert f"{summary['position']['steady_state_error_um']:.4g} um" in fig._suptitle.get_text()
        assert _by_gid(fig, "contact-marker") == []
    finally:
        plt.close(fig)
    # forced back to the force figure when asked
    fig = plot.figure_run(cols, "free space", HOME_Z, None, kind="force")
    assert len(fig.axes) == 3
    plt.close(fig)
    assert plot.plot_run(cols, tmp_path / "pos.png", "free space", HOME_Z, None).stat().st_size > 10_000


def test_position_run_with_contact_adds_the_force_panel(runs) -> None:  # noqa: ANN001
    """Teleoperation: the pose moves in x and z and touches an object with no force reference."""
    _, cols, _ = runs["free-space-precision"]
    cols = dict(cols)
    running = cols["state"] == int(State.RUNNING)
    touch = running & (cols["t_s"] > cols["t_s"][running][0] + 2.0) & (cols["t_s"] < cols["t_s"][running][0] + 2.5)
    cols["force_N"] = np.where(touch, 4.0, cols["force_N"])
    cols["phase"] = np.where(touch, float(Phase.IMPACT), 0.0)
    fig = plot.figure_run(cols, "touch", HOME_Z, 9.0)
    try:
        assert len(fig.axes) == 14  # the force and the force law's z modification under the two columns
        (force_ax,) = _by_gid(fig, "force")
        (law_ax,) = _by_gid(fig, "force-law")
        markers = _by_gid(fig, "contact-marker")
        assert {m.axes for m in markers} == {force_ax, law_ax}
        for marker in markers:
            assert marker.get_xdata()[0] == pytest.approx(float(cols["t_s"][touch][0]))
        assert any(t.get_text().startswith("contact, t = ") for t in force_ax.get_legend().get_texts())
    finally:
        plt.close(fig)


def test_sweep_heatmaps_are_readable(tmp_path, monkeypatch) -> None:  # noqa: ANN001
    cfg = tuning.TuningConfig.from_yaml(ROOT / "config" / "tuning.yaml")
    rows = []
    for k in (1000.0, 4700.0):
        for f in (5.0, 20.0):
            ok = not (k == 1000.0 and f == 20.0)
            rows.append({"stiffness_N_per_m": k, "force_N": f, "overshoot_N": 0.1,
                         "settling_time_s": 0.05 if ok else None, "steady_state_error_N": 0.01, "pass": ok})
    result = sweep.SweepResult(np.array([1000.0, 4700.0]), np.array([5.0, 20.0]), rows)
    figures: list[Figure] = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: figures.append(fig))  # keep them to inspect
    paths = sweep.plot_heatmaps(result, tmp_path, "fig9-sponge-5N-with-a-long-name sweep", cfg)
    assert [p.name for p in paths] == ["heatmap-overshoot_N.png", "heatmap-settling_time_s.png",
                                       "heatmap-steady_state_error_N.png"]
    assert len(figures) == 3 and all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)
    try:
        for fig, unit in zip(figures, ("(N)", "(s)", "(N)"), strict=True):
            ax, cbar = fig.axes  # the map and its colour bar
            fig.canvas.draw()
            assert cbar.get_ylabel().endswith(unit)
            assert _inside(fig, ax.title)  # the title is not clipped
            for label in ax.get_xticklabels() + ax.get_yticklabels():
                assert _inside(fig, label)
            assert [t.get_text() for t in ax.get_xticklabels()] == ["1000", "4700"]
            cells = [t.get_text() for t in ax.texts]
            assert len(cells) == 4  # every cell annotated on a small grid
            hatched = [p for p in ax.patches if p.get_hatch()]
            assert len(hatched) == 1  # the failing cell
        assert "- x" in [t.get_text() for t in figures[1].axes[0].texts]  # no settling value, failing
    finally:
        for fig in figures:
            close(fig)
