"""plot.png of a run: force and z position against time with their references (paper Figs 9-10)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def load_csv(path: Path) -> dict[str, np.ndarray]:
    data = np.genfromtxt(path, delimiter=",", names=True, invalid_raise=False)
    if data.ndim == 0:
        data = data.reshape(1)
    return {name: np.asarray(data[name], dtype=float) for name in data.dtype.names}


def plot_run(cols: dict[str, np.ndarray], out: Path, title: str, home_z: float, object_z_mm: float | None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = cols["t_s"]
    fig, (ax_f, ax_z) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    # the paper's three tasks, from the record's phase column: free space (white), contact/impedance
    # (orange), force control (green)
    phase = cols.get("phase")
    if phase is not None and t.size:
        for value, color in ((1, "tab:orange"), (2, "tab:green")):
            on = np.concatenate([[False], phase == value, [False]])
            edges = np.flatnonzero(np.diff(on.astype(int)))
            for a, b in zip(edges[::2], edges[1::2], strict=True):
                for ax in (ax_f, ax_z):
                    ax.axvspan(t[a], t[b - 1], color=color, alpha=0.08, linewidth=0)
    ax_f.plot(t, cols["force_N"], label="measured force", color="tab:blue")
    ax_f.plot(t, cols["force_ref_N"], "--", label="reference force", color="k", linewidth=1)
    ax_f.set(ylabel="force (N)", title=title)
    ax_f.grid(True, alpha=0.3)
    ax_f.legend(loc="lower right")
    mm = 1000.0
    ax_z.plot(t, (cols["ref_z"] - home_z) * mm, "--", color="k", linewidth=1, label="desired position")
    ax_z.plot(t, (cols["cmd_z"] - home_z) * mm, color="tab:orange", label="modified position (force law)")
    ax_z.plot(t, (cols["meas_z"] - home_z) * mm, color="tab:blue", label="robot position (FK of encoders)")
    if object_z_mm is not None:
        ax_z.axhline(object_z_mm, color="tab:green", linestyle=":", label="object surface")
    ax_z.set(xlabel="time (s)", ylabel="z from home (mm)")
    ax_z.grid(True, alpha=0.3)
    ax_z.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
