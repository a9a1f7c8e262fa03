"""The controller and `hil-sim serve` as two processes (CAN over drivers.canbus_local on this
host, which has no SocketCAN; tests/vcan repeats this over real vcan in a VM): the Fig 9
experiment in lockstep gives the same summary and the same telemetry, cycle for cycle, as the
in-process run, since both are deterministic."""

from __future__ import annotations

from pathlib import Path

import pytest
from two_process_support import compare_runs, short_fig9

from hil_sim.spawn import local_config
from rtcontrol.core.paths import CONFIG_DIR


@pytest.mark.timeout(300)
def test_fig9_across_processes_equals_the_in_process_run(tmp_path: Path) -> None:
    config = local_config(CONFIG_DIR, tmp_path / "config")
    local, remote, diff = compare_runs(config, tmp_path, 1.4)
    assert local["safety"]["completed"] and remote["safety"]["completed"]
    # contact (at ~1.13 s: the 5 N approach is ~8 mm/s) and force control happened within the 1.4 s
    assert local["contact"]["time_s"] is not None
    assert remote["timing"]["cycles"] == local["timing"]["cycles"]
    for section in ("force", "contact", "position", "orientation", "safety"):
        assert remote[section] == local[section], section
    assert diff is None, diff


@pytest.mark.timeout(300)
def test_a_lockstep_cycle_never_goes_on_without_the_simulator_processes_answer(tmp_path: Path, monkeypatch) -> None:  # noqa: ANN001
    """The simulator process is frozen (SIGSTOP) once the drives hold: the run fails with the cause, it does
    not carry on with stale feedback (which silently made a different run)."""
    import os
    import signal

    from hil_sim.spawn import SimulatorChild
    from rtcontrol.core.errors import RtControlError
    from rtcontrol.runs import run, session

    config = local_config(CONFIG_DIR, tmp_path / "config")
    exp = short_fig9(config, tmp_path, 0.6)
    monkeypatch.setattr(session, "REMOTE_ANSWER_S", 0.5)
    with SimulatorChild(config, exp, lockstep=True) as sim:
        pid = sim.proc.pid

        def freeze(text: str) -> None:
            if text.startswith("HOLD: drives enabled"):
                os.kill(pid, signal.SIGSTOP)

        try:
            with pytest.raises(RtControlError, match=r"lockstep cycle \d+: every TPDO of this SYNC not in after 0.5 s"):
                run.run_experiment(exp, tmp_path / "remote", plot=False, config_dir=config, sim_info=sim.info,
                                   progress=freeze)
        finally:
            os.kill(pid, signal.SIGCONT)
