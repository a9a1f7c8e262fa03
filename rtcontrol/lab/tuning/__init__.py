"""Gain tuning by particle swarm optimisation on the lockstep simulator (the paper's method), and sweeps.

Every candidate gain set is scored by running scenarios through `rtcontrol.runs.session.SimSession`:
the real drivers and control loop against the embedded simulator over the real wire protocols, in
lockstep, so a score depends only on the gains and the config files (the simulated sensor noise
has its own fixed seed in platform.yaml `simulation.ft_sensor.seed`). The swarm's random numbers
come from one seeded numpy Generator and results are gathered in submission order, so a tuning
run is reproducible from its seed whatever the number of workers.

The cost (lower is better, `cost`):

* servo scenarios (a step and a trajectory in free space, config/tuning.yaml `scenarios`):
  the paper's measure, the RMS over every RUNNING cycle and all six legs of
  (leg reference - measured leg length), in um; the mean over the scenarios;
* force scenarios (only when force gains are tuned, `force.scenarios`): per experiment
  overshoot / bound + settling time / bound + steady-state error / bound with the Fig 9 bounds
  (rtcontrol.runs.metrics definitions, as in summary.json), times `force.weight_um`, averaged;
* a scenario that does not complete (a fault, no contact, never settles) adds `penalty_um`.

`evaluate(gains, scenario, paths)` is a plain top-level function of picklable arguments, so any
executor can run it: a local process pool by default, or Ray / Dask across machines.

Modules: `config` (tuning.yaml, scenarios), `controller` (the controller file as data, candidate
gains), `simulate` (one scenario in lockstep), `cost`, `swarm` (the PSO), `executors`, `progress`,
`tuner` (a tuning run, a gain set's score), `gains_file` (the tuned controller file and its record),
`sweep` (an experiment over a stiffness x force grid; imported as rtcontrol.lab.tuning.sweep).
"""

from rtcontrol.lab.tuning.config import (
    Bounds,
    Param,
    Paths,
    Scenario,
    TuningConfig,
    TuningError,
    experiment_scenario,
)
from rtcontrol.lab.tuning.controller import load_controller, with_gains
from rtcontrol.lab.tuning.cost import force_cost, servo_cost, total_cost
from rtcontrol.lab.tuning.executors import Executor
from rtcontrol.lab.tuning.gains_file import record, write_gains
from rtcontrol.lab.tuning.progress import Progress
from rtcontrol.lab.tuning.simulate import build_setup, evaluate, simulate
from rtcontrol.lab.tuning.swarm import pso, quantize
from rtcontrol.lab.tuning.tuner import TuneResult, score, tune

__all__ = [
    "Bounds", "Executor", "Param", "Paths", "Progress", "Scenario", "TuneResult", "TuningConfig", "TuningError",
    "build_setup", "evaluate", "experiment_scenario", "force_cost", "load_controller", "pso", "quantize", "record",
    "score", "servo_cost", "simulate", "total_cost", "tune", "with_gains", "write_gains",
]
