"""The reproduce figures (5, 6, 9-11 of the paper, and the real-flight one). Rendering only."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim.flight import Flight
from trajcast.errors import ModelError


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, out: Path) -> Path:
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=100)
    except OSError as err:
        raise ModelError(f"cannot write {out}: {err}") from err
    finally:
        _plt().close(fig)
    return out


def figure5(windows_T: Sequence[int], lstm_mse: Mapping[str, Sequence[float]], mlp_mse: Mapping[str, float], out: Path) -> Path:
    """MSE vs T for the LSTM against the standard NN, at p_h = 1 and p_h = N."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    for ax, mode, title in zip(axes, ("one-step", "open-loop"), ("a) p_h = 1", "b) p_h = N"), strict=True):
        ax.plot(windows_T, lstm_mse[mode], "o-", label="LSTM")
        ax.axhline(mlp_mse[mode], color="tab:orange", ls="--", label="standard NN")
        ax.set_xlabel("T (LSTM window, steps)")
        ax.set_ylabel("MSE [m^2]")
        ax.set_yscale("log")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("Figure 5: LSTM prediction error vs T, against the standard NN (test flight paper-fig4)")
    return _save(fig, out)


def trajectories(flight: Flight, preds: Mapping[str, NDArray[np.float64]], title: str, out: Path) -> Path:
    """x, y, z of desired, actual and each prediction, then each prediction's error beside the tracking error."""
    plt = _plt()
    t = flight.t_s - flight.t_s[0]
    fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True, constrained_layout=True)
    for i, (ax, label) in enumerate(zip(axes[:3], ("x (east)", "y (north)", "z (up)"), strict=True)):
        ax.plot(t, flight.pos_d_m[:, i], "--", color="tab:gray", label="desired")
        ax.plot(t, flight.pos_m[:, i], color="black", lw=1.5, label="actual")
        for name, p in preds.items():
            ax.plot(t, p[:, i], lw=1, label=name)
        ax.set_ylabel(f"{label} [m]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=7, ncol=2)
    axes[3].plot(t, flight.tracking_error_m(), "--", color="tab:gray", label="tracking error")
    for name, p in preds.items():
        axes[3].plot(t, np.linalg.norm(p - flight.pos_m, axis=1), lw=1, label=name)
    axes[3].set_yscale("log")
    axes[3].set_ylabel("error [m]")
    axes[3].set_xlabel("time [s]")
    axes[3].legend(loc="best", fontsize=7, ncol=2)
    axes[3].grid(alpha=0.3)
    fig.suptitle(title)
    return _save(fig, out)


def calibration_figure(flight: Flight, simulated_m: NDArray[np.float64], delayed_m: NDArray[np.float64], delay_s: float, title: str, out: Path) -> Path:
    """One calibration flight per axis: setpoint, measured, the calibrated simulation and the delayed setpoint."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True, constrained_layout=True)
    for i, (ax, axis) in enumerate(zip(axes, ("x (east)", "y (north)", "z (up)"), strict=True)):
        ax.plot(flight.t_s, flight.pos_d_m[:, i], color="0.6", lw=1, label="setpoint")
        ax.plot(flight.t_s, delayed_m[:, i], color="tab:orange", lw=1, ls="--", label=f"setpoint delayed {delay_s:.2f} s")
        ax.plot(flight.t_s, flight.pos_m[:, i], color="k", lw=1.2, label="measured")
        ax.plot(flight.t_s, simulated_m[:, i], color="tab:blue", lw=1.2, label="calibrated simulation")
        ax.set_ylabel(f"{axis} [m]")
        ax.grid(alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(loc="upper right", fontsize=8, ncol=4)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, out)
