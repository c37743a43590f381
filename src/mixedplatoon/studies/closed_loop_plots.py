"""Figures of the closed loop: one run's three panels, and both controllers' HV gaps."""

from __future__ import annotations

import numpy as np
import pandas as pd

from mixedplatoon.core.plotting import save_figure, subplots


def plot_run(frame: pd.DataFrame, n_av: int, gap_m: float, title: str, stem):
    """Velocities, positions and gaps: the paper's three panels."""
    fig, axes = subplots(3, sharex=True)
    ax_v, ax_p, ax_g = axes[:, 0]
    t = frame["t"]
    ax_v.plot(t, frame["v_ref"], "k--", lw=1, label="reference")
    for i in range(n_av):
        ax_v.plot(t, frame[f"v_av{i + 1}"], lw=1, label=f"AV {i + 1}")
        ax_p.plot(t, frame[f"p_av{i + 1}"], lw=1, label=f"AV {i + 1}")
    ax_v.plot(t, frame["v_hv"], "k", lw=1.2, label="HV (ARX + GP)")
    ax_p.plot(t, frame["p_hv"], "k", lw=1.2, label="HV")
    for i in range(1, n_av):
        ax_g.plot(t, frame[f"p_av{i}"] - frame[f"p_av{i + 1}"], lw=1,
                  label=f"AV {i} - AV {i + 1}")
    ax_g.plot(t, frame["gap_hv"], "k", lw=1.2, label=f"AV {n_av} - HV")
    ax_g.axhline(gap_m, color="r", ls=":", lw=1, label="Delta")
    if np.nanmax(frame["tightening"]) > 0:
        ax_g.plot(t, gap_m + frame["tightening"], "r--", lw=0.8,
                  label="Delta + tightening (horizon end)")
    ax_v.set_ylabel("velocity (m/s)")
    ax_p.set_ylabel("position (m)")
    ax_g.set_ylabel("gap (m)")
    ax_g.set_xlabel("t (s)")
    ax_v.set_title(title, fontsize=9)
    for ax in axes[:, 0]:
        ax.legend(fontsize=6, ncol=3)
        ax.grid(alpha=0.3)
    return save_figure(fig, stem)


def plot_gap_overlay(frames: dict[str, pd.DataFrame], gap_m: float, title: str, stem):
    """HV gap of both controllers with Delta and the GP-MPC's tightened bound; the lower panel
    zooms in on the band just above Delta."""
    fig, axes = subplots(2, sharex=True)
    for ax in axes[:, 0]:
        for controller, frame in frames.items():
            ax.plot(frame["t"], frame["gap_hv"], lw=1.2,
                    label=f"{controller}: min {frame['gap_hv'].min():.2f} m")
        ax.axhline(gap_m, color="r", ls=":", lw=1, label="Delta")
        if "gpmpc" in frames:
            f = frames["gpmpc"]
            ax.plot(f["t"], gap_m + f["tightening"], "r--", lw=0.8,
                    label="GP-MPC: Delta + Phi^-1(p) sqrt(Sigma) (horizon end)")
        if "gpmpc_conformal" in frames:
            f = frames["gpmpc_conformal"]
            ax.plot(f["t"], gap_m + f["tightening"], "g--", lw=0.8,
                    label="conformal GP-MPC: Delta + q_N")
        ax.set_ylabel("last AV - HV gap (m)")
        ax.grid(alpha=0.3)
    low = min(min(float(f["gap_hv"].min()) for f in frames.values()), gap_m) - 2.0
    axes[1, 0].set_ylim(low, gap_m + 15.0)
    axes[0, 0].set_title(title, fontsize=9)
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].set_xlabel("t (s)")
    return save_figure(fig, stem)
