"""Figures (matplotlib, headless Agg backend)."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["plot_landscape"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_landscape(rows: list, path, *, title: str = "") -> None:
    """Fig. 3 style: normalised total and bending energy against the reached chi.

    ``rows``: dicts with ``chi, E_total_norm, E_bending_norm, converged``.
    Converged windows are filled markers, the others open (flagged).
    """
    plt = _plt()
    rows = sorted(rows, key=lambda r: r["chi"])
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, key, lab in ((axes[0], "E_total_norm", r"$E_{total}/8\pi\kappa_b$"),
                         (axes[1], "E_bending_norm", r"$E_b/8\pi\kappa_b$")):
        chi = np.array([r["chi"] for r in rows])
        e = np.array([r[key] for r in rows])
        ok = np.array([bool(r["converged"]) for r in rows])
        ax.plot(chi, e, "-", color="0.6", lw=1)
        ax.plot(chi[ok], e[ok], "o", color="tab:blue", label="converged")
        ax.plot(chi[~ok], e[~ok], "o", mfc="none", color="tab:red", label="not converged")
        ax.set_xlabel(r"$\chi_{eff}$")
        ax.set_ylabel(lab)
        ax.set_xlim(0, 1)
    axes[1].axhline(1.0, ls=":", color="0.5")
    axes[1].axhline(2.0, ls=":", color="0.5")
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    root, ext = os.path.splitext(os.fspath(path))
    tmp = f"{root}.partial{ext}"
    fig.savefig(tmp, dpi=120)
    plt.close(fig)
    os.replace(tmp, path)
