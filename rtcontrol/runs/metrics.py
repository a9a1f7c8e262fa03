"""The run summary (summary.json): force response, position precision, timing and safety.

Definitions (t = time since the experiment started, the telemetry's t_s column: t = 0 at the first
RUNNING cycle, the run folder's one time base, docs/run-folder.md):

* contact.time_s — t of the first cycle whose measured force exceeds the contact threshold
  (the force law's contact_threshold_N); null if there was no contact.
* The *contact window* runs from first contact to the last cycle in contact (force above the
  threshold); force metrics are taken inside it, against the force reference of each cycle.
* The *force window* is the contact window, except for a run that leaves contact under way (Fig 17: the
  reference pose pulls the platform off the object, force control ends before contact does, and the
  force falls in one continuous contact to its loss before the run's end; a run that bounces, or that is
  still in contact out of the band when it ends, keeps the whole contact window): it then
  ends at the last cycle under force control (phase FORCE) with the force within the settling band,
  so that its settling and steady-state error are those of the regulation, not of the release. Without
  a FORCE cycle (never within the law's band) it is the contact window. force.window_end_s is its last t.
* force.overshoot_N — max(force - reference) over the force window, floored at 0.
* force.settling_time_s — time from first contact until the force enters and then stays within
  +-max(2 % of the reference, 0.1 N) of the reference for the rest of the force window; null if
  it never settles.
* force.steady_state_error_N — mean of |force - reference| over the last 0.5 s of the force window.
* force.settling_time_averaged_s — the settling time the force envelope is judged on
  (rtcontrol.lab.tuning.envelope SETTLING_RULE), beside settling_time_s, only where a caller asks for it
  (`summarize(..., settling_average_s=...)`: the envelope sweeps; a run's summary.json keeps the per-sample
  settling_time_s only, the stricter rule): the same band and the same rule, judged on the trailing mean of
  the force error over `settling_average_s` (SETTLING_AVERAGE_S = 5 ms, 5 samples at 1 kHz). Why: with the F/T
  noise tripled the 100 Hz-filtered force has sigma ~0.028 N of sensor noise alone, so the 0.1 N band floor is
  a 3.5-sigma excursion that a 0.5-0.8 s window meets by chance while the true contact force stays within
  +-0.04 N (docs/control-law.md, "The settling gap"). The 5 ms mean cuts that noise to 0.84x (a 4.3-sigma
  floor, ~16x fewer samples beyond it) and keeps any real motion the plate can make: a 25 Hz ringing (the leg
  mode) at 97.5 % of its amplitude, 35 Hz at 95 %, 50 Hz at 90 % (`mean_gain`). It lags by at most 4 ms, so a
  real late excursion beyond the band by more than those few per cent still ends the settling there.
* force.regulated — whether the force was regulated: a non-zero force reference somewhere in the contact
  window. A run without one (free space, teleoperation: force_N 0) touches an object under position
  control; overshoot, settling and steady-state error against a 0 N reference would only restate the
  contact force, so they are null there (`reference: "none"`), and max_N / mean_N say what the contact was.
* position.steady_state_error_um — mean over the last 0.5 s of the run of the Euclidean distance
  between the commanded position (the reference after the force law's modification) and the
  position from forward kinematics of the encoder readings.
* orientation.steady_state_error_udeg — same window, the largest of the three angle errors, in
  micro-degrees.
* timing.* — percentiles of the per-cycle wake-up latency (actual wake-up minus deadline) and
  compute time (wake-up to commands sent and record written); deadline_misses counts periods
  skipped because a cycle overran.
* whole_run.* — over every recorded cycle of the run (the stop, a fault and what followed included):
  force_max_N / force_min_N, the z range, the largest drive command, the cycles with a fault flagged
  and the states the run went through. The metrics above keep their RUNNING window (`metrics_window`).
"""

from __future__ import annotations

import math

import numpy as np

from rtcontrol.control.control_law import Phase
from rtcontrol.control.supervisor import State


def _pct(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "p50": round(float(np.percentile(values, 50)), 3),
        "p99": round(float(np.percentile(values, 99)), 3),
        "max": round(float(np.max(values)), 3),
    }


def _none_if_nan(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else x


SETTLING_AVERAGE_S = 0.005  # the averaged settling option's window (settling_time_averaged_s): 5 periods at 1 kHz


def settling_band(ref: np.ndarray) -> np.ndarray:
    """Half-width of the settling band around the force reference (N): +-max(2 % of it, 0.1 N)."""
    return np.maximum(0.02 * np.abs(ref), 0.1)


def trailing_mean(x: np.ndarray, n: int) -> np.ndarray:
    """Mean of each sample and the n - 1 before it (fewer at the start: what there is); n <= 1: x itself."""
    if n <= 1 or x.size == 0:
        return x
    c = np.cumsum(np.concatenate(([0.0], x)))
    k = np.arange(1, x.size + 1)
    lo = np.maximum(k - n, 0)
    return (c[k] - c[lo]) / (k - lo)


def mean_gain(frequency_hz: float, n: int, dt: float) -> float:
    """Amplitude a sinusoid keeps through an n-sample mean at period dt (1 at DC): what the option can hide."""
    x = math.pi * frequency_hz * dt
    return 1.0 if n <= 1 or x == 0 else abs(math.sin(n * x) / (n * math.sin(x)))


def settling_time(t: np.ndarray, err: np.ndarray, ref: np.ndarray, average_samples: int = 1) -> float | None:
    """Time from t[0] until err stays inside the settling band to the end (None: it ends outside); with
    average_samples > 1 judged on err's trailing mean over that many samples (the averaged option)."""
    e = trailing_mean(err, average_samples)
    outside = np.nonzero(np.abs(e) > settling_band(ref))[0]
    if outside.size == 0:
        return 0.0
    if outside[-1] < e.size - 1:
        return round(float(t[outside[-1] + 1] - t[0]), 6)
    return None


def _force_response(t: np.ndarray, err: np.ndarray, ref: np.ndarray, window_s: float,
                    average_samples: int | None = None) -> dict:
    """Overshoot, settling time and steady-state error over a contact window (t, force - reference, ref);
    with average_samples, also the averaged settling option (settling_time_averaged_s)."""
    out: dict = {"overshoot_N": round(max(0.0, float(np.max(err))), 6), "settling_time_s": settling_time(t, err, ref)}
    if average_samples is not None:
        out["settling_time_averaged_s"] = settling_time(t, err, ref, average_samples)
    tail = t >= t[-1] - window_s
    out["steady_state_error_N"] = round(float(np.mean(np.abs(err[tail]))), 6)
    return out


def summarize(cols: dict[str, np.ndarray], contact_threshold: float, window_s: float = 0.5, *,
              settling_average_s: float | None = None) -> dict:
    """The summary's metrics (module docstring). `settling_average_s`: also the averaged settling option,
    force.settling_time_averaged_s with its window force.settling_average_s (absent unless asked for)."""
    t = cols["t_s"]
    force = cols["force_N"]
    ref = cols["force_ref_N"]
    out: dict = {}
    in_contact = force > contact_threshold
    idx = np.nonzero(in_contact)[0]
    force_m: dict = {"overshoot_N": None, "settling_time_s": None, "steady_state_error_N": None}
    contact: dict = {"time_s": None}
    if idx.size:
        first, last = int(idx[0]), int(idx[-1])
        contact["time_s"] = round(float(t[first]), 6)
        contact["duration_s"] = round(float(t[last] - t[first]), 6)
        w = slice(first, last + 1)
        force_m["max_N"] = round(float(np.max(force[w])), 6)
        force_m["regulated"] = bool(np.any(np.abs(ref[w]) > 0))
        if force_m["regulated"]:
            phase = cols.get("phase")
            under_force = np.nonzero(phase[w] == int(Phase.FORCE))[0] if phase is not None else np.zeros(0, int)
            end = first + int(under_force[-1]) if under_force.size else last  # the release is not the regulation
            # it left contact for good before the run ended, in one continuous fall after force control (not a
            # run still bouncing, nor one out of the band at its end): the release begins where the force
            # last was within the band
            released = last < t.size - 1 and end < last and bool(np.all(in_contact[end:last + 1]))
            if not released:
                end = last
            else:
                err = force[first:end + 1] - ref[first:end + 1]
                inside = np.nonzero(np.abs(err) <= settling_band(ref[first:end + 1]))[0]
                end = first + int(inside[-1]) if inside.size else end
            f = slice(first, end + 1)
            n_avg = None
            if settling_average_s is not None:
                dt = float(np.median(np.diff(t))) if t.size > 1 else 1e-3
                n_avg = max(1, int(round(settling_average_s / dt)))
                force_m["settling_average_s"] = settling_average_s
            force_m.update(_force_response(t[f], force[f] - ref[f], ref[f], window_s, n_avg))
            force_m["window_end_s"] = round(float(t[end]), 6)
        else:  # position control in contact: no force response to measure
            force_m["mean_N"] = round(float(np.mean(force[w])), 6)
            force_m["reference"] = "none"
    out["force"] = force_m
    out["contact"] = contact

    tail = t >= t[-1] - window_s if t.size else np.zeros(0, bool)
    cmd = np.stack([cols["ref_x"], cols["ref_y"], cols["cmd_z"]], axis=1)
    meas = np.stack([cols["meas_x"], cols["meas_y"], cols["meas_z"]], axis=1)
    pos_err = np.linalg.norm(cmd[tail] - meas[tail], axis=1) * 1e6 if t.size else np.zeros(0)
    ang = np.stack([cols[f"ref_{a}"] - cols[f"meas_{a}"] for a in ("roll", "pitch", "yaw")], axis=1)
    ang_err = np.max(np.abs(ang[tail]), axis=1) * 180 / math.pi * 1e6 if t.size else np.zeros(0)
    out["position"] = {"steady_state_error_um": _none_if_nan(round(float(np.mean(pos_err)), 4)) if pos_err.size
                       else None}
    out["orientation"] = {"steady_state_error_udeg": _none_if_nan(round(float(np.mean(ang_err)), 3))
                          if ang_err.size else None}
    late = cols["wakeup_latency_us"]
    out["timing"] = {
        "wakeup_latency_us": _pct(late[np.isfinite(late)]),
        "compute_us": _pct(cols["compute_us"]),
        "deadline_misses": int(cols["missed_total"][-1]) if t.size else 0,
        "cycles": int(t.size),
    }
    return out


WINDOW_LABEL = ("force, contact, position, orientation, timing: the RUNNING cycles (t from the start); "
                "whole_run: every recorded cycle of the run, its stop and what followed included")


def whole_run(cols: dict[str, np.ndarray]) -> dict:
    """Peaks and safety figures over every row of the run's telemetry (summary.json `whole_run`).

    The metrics above look at the RUNNING cycles only; a fault, a stop or what the platform did after
    them (a force still rising with the brakes on) shows here.
    """
    t = cols["t_s"]
    if t.size == 0:
        return {"cycles": 0}
    force = cols["force_N"]
    finite = np.isfinite(force)
    volts = np.stack([cols[f"volt_{i}"] for i in range(1, 7)], axis=1)
    states = [State(v).name if v in State._value2member_map_ else str(v)
              for v in dict.fromkeys(cols["state"].astype(int).tolist())]
    faults = cols["fault"]

    def peak(values: np.ndarray, fn) -> float | None:  # noqa: ANN001 - np.max / np.min
        v = values[np.isfinite(values)]
        return round(float(fn(v)), 6) if v.size else None

    return {
        "cycles": int(t.size),
        "duration_s": round(float(t[-1] - t[0]), 6),
        "force_max_N": peak(force, np.max),
        "force_min_N": peak(force, np.min),
        "force_nonfinite_cycles": int(np.count_nonzero(~finite)),
        "z_min_mm": peak(cols["meas_z"] * 1e3, np.min),
        "z_max_mm": peak(cols["meas_z"] * 1e3, np.max),
        "volt_abs_max": peak(np.abs(volts).max(axis=1), np.max),
        "fault_cycles": int(np.count_nonzero(faults != 0)),
        "states": states,  # in the order first seen
    }
