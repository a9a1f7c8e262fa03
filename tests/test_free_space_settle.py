"""Free-space precision after pose steps (issue 18), in lockstep HIL with the shipped config.

Every step is commanded as a step (the shaping makes the move); 1.0-1.5 s after the shaped reference
stops, the position error (mean over that 0.5 s, as the run summary takes it) is <= 0.5 um and every
cycle's orientation error is within the encoder floor at that pose (rtcontrol.control.precision:
every leg within half a count of its reference).
"""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from rtcontrol.control.precision import encoder_floor
from rtcontrol.core.paths import CONFIG_DIR
from rtcontrol.model.platform import Platform
from rtcontrol.runs.plot import load_csv
from rtcontrol.runs.run import run_experiment

EXPERIMENTS = Path(__file__).resolve().parents[1] / "config" / "experiments"
POSE = ("x", "y", "z", "roll", "pitch", "yaw")
STEPS = 4  # free-space-edge-steps.yaml: the six-axis step, then z, x and yaw to the workspace edges


@pytest.fixture(scope="module")
def edge_steps(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, dict]:
    result = run_experiment(EXPERIMENTS / "free-space-edge-steps.yaml", tmp_path_factory.mktemp("free"))
    summary = json.loads((result.folder / "summary.json").read_text())
    cols = load_csv(result.folder / "telemetry.csv")
    running = cols["state"] == 3
    return summary, {k: v[running] for k, v in cols.items()}


def still_spans(cols: dict) -> list[tuple[int, int]]:
    """(first still cycle, first cycle of the next move) for each stretch where the shaped reference stands."""
    ref = np.stack([cols[f"ref_{a}"] for a in POSE], axis=1)
    moving = np.nonzero(np.any(np.diff(ref, axis=0) != 0.0, axis=1))[0] + 1  # cycles whose reference moved
    spans = []
    for j, i in enumerate(moving):
        nxt = int(moving[j + 1]) if j + 1 < moving.size else ref.shape[0]
        if nxt > i + 1:
            spans.append((int(i) + 1, nxt))
    return spans


def test_every_step_settles_to_the_encoder_floor_within_1_5_s(edge_steps: tuple[dict, dict]) -> None:
    summary, cols = edge_steps
    assert summary["safety"]["completed"] and summary["safety"]["events"] == [], summary["safety"]
    assert summary["contact"]["time_s"] is None
    platform = Platform.from_yaml(CONFIG_DIR / "platform.yaml")
    t = cols["t_s"]
    spans = still_spans(cols)
    assert len(spans) == STEPS, [(t[a], t[b - 1]) for a, b in spans]
    for first, end in spans:
        stop = t[first]
        window = (t >= stop + 1.0) & (t < stop + 1.5)
        window[end:] = False
        assert window.sum() >= 490, f"step stopping at {stop:.3f} s is held less than 1.5 s"
        pos = np.stack([cols["ref_x"] - cols["meas_x"], cols["ref_y"] - cols["meas_y"],
                        cols["cmd_z"] - cols["meas_z"]], axis=1)[window]
        pos_um = float(np.mean(np.linalg.norm(pos, axis=1))) * 1e6
        assert pos_um <= 0.5, f"step stopping at {stop:.3f} s: position error {pos_um:.3f} um"
        target = [float(cols[f"ref_{a}"][first]) for a in POSE]
        floor = encoder_floor(platform, target)
        for k, a in enumerate(("roll", "pitch", "yaw")):
            err = np.abs(cols[f"ref_{a}"][window] - cols[f"meas_{a}"][window])
            worst = float(np.max(err))
            assert worst <= floor.orientation_rad[k] * (1 + 1e-6), (
                f"step stopping at {stop:.3f} s: {a} error {math.degrees(worst) * 1e6:.1f} udeg above the floor "
                f"{math.degrees(floor.orientation_rad[k]) * 1e6:.1f} udeg")
