"""Figures of a run (PNG at print resolution, or SVG / PDF), matching the paper's (fig. 6-26), drawn from a run log.

Works on any :class:`gcs.runlog.RunLog`, so ``mavswarm simulate`` and a live
``mavswarm demo --log-dir`` run give the same figures.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from gcs.runlog import RunLog

__all__ = ["draw_all", "FORMATS", "PRINT_DPI"]

_XYZ = ("x", "y", "z")
FORMATS = ("png", "svg", "pdf")
PRINT_DPI = 300  # PNG pixels per inch: sharp in print (SVG and PDF are vector)


def _save(fig, out_dir: Path, stem: str, fmt: str) -> Path:
    path = out_dir / f"{stem}.{fmt}"
    fig.tight_layout()
    fig.savefig(path, dpi=PRINT_DPI)
    plt.close(fig)
    return path


def draw_all(log: RunLog, out_dir: Path, omega_max_rad_s: float = 600.0, title: str = "",
             fmt: str = "png") -> list[Path]:
    """Draw every figure into ``out_dir`` as ``fmt`` (one of FORMATS); returns the files written."""
    if fmt not in FORMATS:
        raise ValueError(f"figure format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lead_id = log.leader_sysid
    lead = log.vehicles[lead_id]
    paths = []

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    ax.plot(lead["target_x_m"], lead["target_y_m"], lead["target_z_m"], "k--", lw=1, label="reference")
    for sysid, cols in sorted(log.vehicles.items()):
        ax.plot(cols["x_m"], cols["y_m"], cols["z_m"], lw=1.5,
                label=f"{'leader' if sysid == lead_id else 'follower'} {sysid}")
    ax.set_xlabel("x east [m]"), ax.set_ylabel("y north [m]"), ax.set_zlabel("z up [m]")
    ax.set_title(f"Trajectories {title}".strip())
    ax.legend(fontsize=7)
    paths.append(_save(fig, out_dir, "trajectories_3d", fmt))

    t = lead["t_s"]
    fig, axs = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for c in _XYZ:
        axs[0].plot(t, lead[f"{c}_m"] - lead[f"target_{c}_m"], label=f"e_{c}")
    axs[0].set_ylabel("position error [m]"), axs[0].legend(), axs[0].grid(alpha=0.3)
    for name in ("roll", "pitch", "yaw"):
        axs[1].plot(t, lead[f"{name}_rad"] - lead[f"target_{name}_rad"], label=f"e_{name}")
    axs[1].set_ylabel("attitude error [rad]"), axs[1].set_xlabel("t [s]"), axs[1].legend(), axs[1].grid(alpha=0.3)
    axs[0].set_title("Leader tracking error")
    paths.append(_save(fig, out_dir, "leader_tracking_error", fmt))

    for sysid, cols in sorted(log.vehicles.items()):
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for i in range(1, 5):
            ax.plot(cols["t_s"], cols[f"omega{i}_rad_s"], lw=1, label=f"rotor {i}")
        ax.axhline(omega_max_rad_s, color="r", ls="--", lw=1, label="limit")
        ax.axhline(0.0, color="r", ls="--", lw=1)
        ax.set_xlabel("t [s]"), ax.set_ylabel("rotor speed [rad/s]"), ax.legend(fontsize=7, ncol=5)
        ax.set_title(f"Rotor speeds, {'leader' if sysid == lead_id else 'follower'} {sysid}")
        ax.grid(alpha=0.3)
        paths.append(_save(fig, out_dir, f"rotors_{sysid}", fmt))

    for sysid in log.follower_sysids:
        cols = log.vehicles[sysid]
        n = min(len(cols["t_s"]), len(t))
        fig, axs = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
        for c in _XYZ:
            rel = cols[f"{c}_m"][:n] - lead[f"{c}_m"][:n]
            want = cols[f"target_{c}_m"][:n] - lead[f"{c}_m"][:n]
            line, = axs[0].plot(cols["t_s"][:n], rel, label=f"{c}_i - {c}_l")
            axs[0].plot(cols["t_s"][:n], want, ls=":", color=line.get_color())
        axs[0].set_ylabel("relative position [m]"), axs[0].legend(fontsize=7), axs[0].grid(alpha=0.3)
        axs[1].plot(cols["t_s"], cols["error_m"])
        axs[1].set_yscale("log"), axs[1].set_ylabel("formation error [m]"), axs[1].grid(alpha=0.3)
        for name in ("roll", "pitch", "yaw"):
            axs[2].plot(cols["t_s"][:n], cols[f"{name}_rad"][:n] - lead[f"{name}_rad"][:n], label=name)
        axs[2].set_ylabel("relative attitude [rad]"), axs[2].set_xlabel("t [s]"), axs[2].legend(fontsize=7)
        axs[2].grid(alpha=0.3)
        axs[0].set_title(f"Follower {sysid} relative to the leader (dotted: desired)")
        paths.append(_save(fig, out_dir, f"follower_{sysid}_relative", fmt))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for sysid, cols in sorted(log.vehicles.items()):
        ax.plot(cols["t_s"], cols["solve_ms"], lw=1,
                label=f"{'P1 leader' if sysid == lead_id else 'P2/P3 follower'} {sysid}")
        if sysid != lead_id and np.isfinite(cols["lower_solve_ms"]).any():
            ax.plot(cols["t_s"], cols["lower_solve_ms"], lw=0.8, ls=":", label=f"P4 follower {sysid}")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("solve time [ms]")
    ax.set_title("Computation time per controller")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out_dir, "solve_times", fmt))
    return paths
