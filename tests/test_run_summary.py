"""summary.json's whole-run figures (issue 17 item 12): the peaks cover every recorded cycle, the fault and
what followed included, while the RUNNING-window metrics keep their meaning; and an interrupted folder
is summarized from what its telemetry holds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.runs import metrics
from rtcontrol.runs.folder import INCOMPLETE, incomplete_owner, mark_complete, mark_incomplete
from rtcontrol.runs.run import summarize_interrupted
from rtcontrol.runtime.telemetry import FIELDS, format_row


def _rows(n_run: int = 200, n_after: int = 100) -> list[tuple[float, ...]]:
    """A run that presses to 29 N while RUNNING, trips, and then holds 48.5 N with the brakes on."""
    rows = []
    for i in range(n_run + n_after):
        r = dict.fromkeys(FIELDS, 0.0)
        r["cycle"], r["t_s"] = float(i), i * 0.004
        running = i < n_run
        r["state"] = float(State.RUNNING if running else State.FAULT)
        r["force_N"] = 29.0 * i / n_run if running else 48.5
        r["force_ref_N"] = 25.0
        r["fault"] = 0.0 if running else float(FaultKind.CONTACT_FORCE)
        r["meas_z"] = 0.31
        rows.append(tuple(r[k] for k in FIELDS))
    return rows


def _cols(rows: list[tuple[float, ...]]) -> dict[str, np.ndarray]:
    a = np.array(rows)
    return {k: a[:, i] for i, k in enumerate(FIELDS)}


def test_whole_run_peaks_include_the_fault_and_after_the_window_metrics_do_not() -> None:
    cols = _cols(_rows())
    running = cols["state"] == int(State.RUNNING)
    window = metrics.summarize({k: v[running] for k, v in cols.items()}, 0.5)
    whole = metrics.whole_run(cols)
    assert window["force"]["max_N"] < 29.1  # the RUNNING window, as before
    assert whole["force_max_N"] == 48.5 and whole["cycles"] == 300
    assert whole["states"] == ["RUNNING", "FAULT"] and whole["fault_cycles"] == 100
    assert "RUNNING" in metrics.WINDOW_LABEL


def test_an_interrupted_folder_is_summarized_from_its_telemetry(tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "config").mkdir(parents=True)
    mark_incomplete(run, "started")
    assert incomplete_owner(run) is not None
    text = ",".join(FIELDS) + "\n" + "\n".join(format_row(r) for r in _rows()) + "\n"
    (run / "telemetry.csv").write_text(text + "299,1.19,5,0,0")  # a row cut by SIGKILL
    s = summarize_interrupted(run, contact_threshold=0.5)
    assert s["rows"] == 300 and s["whole_run"]["force_max_N"] == 48.5
    assert s["safety"]["completed"] is False and s["safety"]["end_reason"].startswith("interrupted")
    assert s["safety"]["final_state"] == "FAULT" and s["safety"]["events"][0]["kind"] == "CONTACT_FORCE"
    assert json.loads((run / "summary.json").read_text()) == s
    assert not (run / INCOMPLETE).exists()
    mark_complete(run)  # idempotent


def test_a_run_without_a_force_reference_reports_the_contact_not_a_force_response(capsys) -> None:  # noqa: ANN001
    """Teleoperation touches the sponge under position control (force reference 0 N): overshoot, settling
    and steady-state error against 0 N would restate the contact force, so they are null, and said so."""
    from rtcontrol.cli.summary import print_summary

    rows = _rows(n_after=0)
    cols = _cols(rows)
    cols["force_ref_N"] = np.zeros_like(cols["force_ref_N"])
    s = metrics.summarize(cols, 0.5)
    f = s["force"]
    assert f["regulated"] is False and f["reference"] == "none"
    assert f["overshoot_N"] is None and f["settling_time_s"] is None and f["steady_state_error_N"] is None
    assert f["max_N"] == round(float(cols["force_N"].max()), 6)
    touching = cols["force_N"] > 0.5
    assert f["mean_N"] == round(float(cols["force_N"][touching].mean()), 6)
    assert s["contact"]["time_s"] == round(float(cols["t_s"][touching][0]), 6)

    regulated = metrics.summarize(_cols(rows), 0.5)["force"]  # the same run pressing to a 25 N reference
    assert regulated["regulated"] is True and abs(regulated["overshoot_N"] - (29.0 * 199 / 200 - 25.0)) < 1e-6

    full = {**s, "name": "tele", "safety": {"final_state": "DISABLED", "events": []}}
    full["timing"]["mode"] = "lockstep"
    print_summary(full, Path("/nonexistent"), as_json=False)
    out = capsys.readouterr().out
    assert "no force reference (position control)" in out and "overshoot" not in out.replace("no force overshoot", "")


def _leave_contact(with_phase: bool) -> dict[str, np.ndarray]:
    """10 N reached in 0.1 s and held within the band under force control, then the platform is pulled off
    the object while the reference stays 10 N (Fig 17): the force falls through the band to contact loss."""
    from rtcontrol.control.control_law import Phase

    dt, n = 0.001, 1400
    rows = []
    for i in range(n):
        r = dict.fromkeys(FIELDS, 0.0)
        t = i * dt
        r["cycle"], r["t_s"], r["state"], r["force_ref_N"] = float(i), t, float(State.RUNNING), 10.0
        if t < 0.1:
            f = 100.0 * t
        elif t < 1.0:
            f = 10.0 + 0.05 * np.sin(200 * t)  # regulated: within +-0.2 N
        else:
            f = max(0.0, 10.0 - 40.0 * (t - 1.0))  # the release: 0 N after 0.25 s
        r["force_N"] = f
        if with_phase:
            r["phase"] = float(Phase.FORCE if abs(f - 10.0) < 1.0 else Phase.IMPACT if f > 0.3 else Phase.FREE_SPACE)
        rows.append(tuple(r[k] for k in FIELDS))
    return _cols(rows)


def test_a_run_that_leaves_contact_is_judged_on_its_regulation_not_its_release() -> None:
    f = metrics.summarize(_leave_contact(with_phase=True), 0.3)["force"]
    assert f["window_end_s"] < 1.01  # where the force was last within the band under force control
    assert f["settling_time_s"] is not None and 0.09 < f["settling_time_s"] < 0.1
    assert f["steady_state_error_N"] < 0.05  # the regulation's, not the fall's
    # never under force control (no FORCE cycle): the window is the whole contact, the release in it
    old = metrics.summarize(_leave_contact(with_phase=False), 0.3)["force"]
    assert old["settling_time_s"] is None and old["steady_state_error_N"] > 1.0


def test_a_run_still_in_contact_out_of_the_band_at_its_end_is_not_settled() -> None:
    """Only a release (contact lost for good, in one fall) shortens the window: a run that ends oscillating out
    of the band, in contact, is judged on its whole contact (tuning must not credit it)."""
    from rtcontrol.control.control_law import Phase

    cols = _leave_contact(with_phase=True)
    late = cols["t_s"] >= 1.0
    cols["force_N"][late] = 10.0 + 1.5 * np.sin(60 * cols["t_s"][late])  # in contact, in and out of the band
    cols["phase"][late] = np.where(np.abs(cols["force_N"][late] - 10.0) < 1.0, float(Phase.FORCE), float(Phase.IMPACT))
    f = metrics.summarize(cols, 0.3)["force"]
    assert f["settling_time_s"] is None and f["window_end_s"] == round(float(cols["t_s"][-1]), 6)
