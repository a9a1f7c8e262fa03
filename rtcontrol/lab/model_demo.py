"""Demo of the platform model: the impedance filter's responses (paper Fig 7) and the fuzzy
controller's surface (Fig 8 / the Table), written as PNGs. Superseded by the closed-loop demo
once the control loop runs against the simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtcontrol.control.fuzzy import FuzzyController
from rtcontrol.control.impedance import ImpedanceFilter
from rtcontrol.core.config import load_yaml
from rtcontrol.model.platform import Platform


def filter_responses(config_dir: Path, seconds: float = 0.03) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    controller = load_yaml(config_dir / "controller.yaml")
    dt = 1.0 / controller.number("rate_hz")
    steps = int(round(seconds / dt))
    f = ImpedanceFilter.from_section(controller.section("impedance"), dt)
    step = np.array([f.step(1.0) for _ in range(steps)])
    f.reset()
    impulse = np.array([f.step(1.0 / dt if k == 0 else 0.0) for k in range(steps)])
    return np.arange(1, steps + 1) * dt, step, impulse


def main(out: Path, config_dir: Path) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    t, step, impulse = filter_responses(config_dir)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    axes[0].plot(t * 1000, step * 1e6, ".-")
    axes[0].set(title="Impedance filter: unit step (1 N)", xlabel="time (ms)", ylabel="z_out (um)")
    axes[1].plot(t * 1000, impulse * 1e6, ".-", color="tab:orange")
    axes[1].set(title="Impedance filter: unit impulse (1 N s)", xlabel="time (ms)", ylabel="z_out (um)")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    filter_png = out / "impedance_filter.png"
    fig.savefig(filter_png, dpi=110)
    plt.close(fig)

    fc = FuzzyController.from_yaml(config_dir / "controller.yaml")
    e = np.linspace(*fc.force_error.universe, 201)
    r = np.linspace(*fc.force_rate.universe, 201)
    surface = fc.surface(e, r)
    fig, ax = plt.subplots(figsize=(6.5, 5))
    mesh = ax.pcolormesh(r, e, surface, shading="auto", cmap="coolwarm", vmin=-1, vmax=1)
    fig.colorbar(mesh, label="filter gain u_fz")
    ax.set(title="Fuzzy impedance/force controller surface", xlabel="df/dt (N/s)", ylabel="force error f_r - f (N)")
    fig.tight_layout()
    fuzzy_png = out / "fuzzy_surface.png"
    fig.savefig(fuzzy_png, dpi=110)
    plt.close(fig)

    platform = Platform.from_yaml(config_dir / "platform.yaml")
    settle = t[np.nonzero(np.abs(step - step[-1]) > 0.02 * step[-1])[0][-1] + 1]
    print(f"platform: home legs {platform.inverse(platform.home)[0] * 1000:.2f} mm")
    print(f"impedance filter: DC gain {step[-1] * 1e6:.2f} um/N, 2 % settling {settle * 1000:.0f} ms")
    print(f"fuzzy surface: {surface.min():+.3f} .. {surface.max():+.3f}")
    print(f"wrote {filter_png}")
    print(f"wrote {fuzzy_png}")
    return 0
