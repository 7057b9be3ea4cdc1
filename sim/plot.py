"""Figure 4 of the paper for any flight: desired vs actual x, y, z, tracking error, wind."""

from __future__ import annotations

from pathlib import Path

from sim.flight import Flight
from trajcast.errors import DatasetError


def plot_flight(flight: Flight, out_png: str | Path, title: str | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_png)
    t = flight.t_s
    fig, axes = plt.subplots(5, 1, figsize=(8, 11), sharex=True, constrained_layout=True)
    for i, (ax, label) in enumerate(zip(axes[:3], ("x (east)", "y (north)", "z (up)"), strict=True)):
        ax.plot(t, flight.pos_d_m[:, i], "--", color="tab:gray", label="desired")
        ax.plot(t, flight.pos_m[:, i], color="tab:blue", label="actual")
        ax.set_ylabel(f"{label} [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best")
    axes[3].plot(t, flight.tracking_error_m(), color="tab:red")
    axes[3].set_ylabel("tracking error\n||Y - Y_d|| [m]")
    axes[3].grid(alpha=0.3)
    for i, label in enumerate(("w_x", "w_y", "w_z")):
        axes[4].plot(t, flight.wind_m_s[:, i], label=label)
    axes[4].set_ylabel("wind [m/s]")
    axes[4].set_xlabel("time [s]")
    axes[4].legend(loc="best")
    axes[4].grid(alpha=0.3)
    fig.suptitle(title or "Desired vs actual trajectory, tracking error and wind (cf. the paper's Figure 4)")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
    except OSError as err:
        raise DatasetError(f"cannot write {out}: {err}") from err
    finally:
        plt.close(fig)
    return out
