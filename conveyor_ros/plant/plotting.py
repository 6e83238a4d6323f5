"""Figures of conveyor runs, shared by every tool that draws one (``conveyor-model simulate`` and
``paper``, the fit's comparison plots, ``conveyorctl plot``).

One colour per model in every figure, legends outside the data, units on every axis, and no
panel for a signal that is zero throughout. matplotlib is imported here only, on first use,
with the Agg backend (no display needed).
"""
from __future__ import annotations

import numpy as np

#: the same colour for a model in every figure (matplotlib's default cycle, fixed per name)
MODEL_COLOURS = {'nonlinear': 'C0', 'linearized': 'C1', 'linear': 'C2',
                 'measured': 'k', 'simulated': 'C3'}
#: axis labels with units, by signal name
LABELS = {
    'x_m': 'load position x_m [m]',
    'theta': 'motor angle theta [rad]',
    'omega': 'motor velocity omega [rad/s]',
    'i_a': 'armature current i_a [A]',
    'voltage': 'voltage V [V]',
}


def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def colour_of(name: str, index: int = 0) -> str:
    return MODEL_COLOURS.get(name, f'C{(index + 4) % 10}')


def trajectory_figure(trajectories, title: str):
    """Load position and motor angle of each model, and the voltage when it is not all zero.

    Returns the matplotlib Figure (the caller saves or inspects it)."""
    plt = _pyplot()
    voltage = trajectories[0].voltage
    show_voltage = bool(np.any(np.asarray(voltage) != 0.0))
    rows = 3 if show_voltage else 2
    figure, axes = plt.subplots(rows, 1, figsize=(9, 2.3 * rows + 0.7), sharex=True,
                                squeeze=False)
    axes = axes[:, 0]
    for index, tr in enumerate(trajectories):
        colour = colour_of(tr.model, index)
        axes[0].plot(tr.time, tr.column('x_m'), color=colour, label=tr.model)
        axes[1].plot(tr.time, tr.column('theta'), color=colour, label=tr.model)
    axes[0].set_ylabel(LABELS['x_m'])
    axes[1].set_ylabel(LABELS['theta'])
    if show_voltage:
        axes[2].plot(trajectories[0].time, voltage, color='k', drawstyle='steps-post')
        axes[2].set_ylabel(LABELS['voltage'])
    axes[-1].set_xlabel('time [s]')
    axes[0].set_title(title)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    place_legend(figure, axes[0])
    return figure


def place_legend(figure, ax) -> None:
    """The legend to the right of the axes, outside every panel's data area."""
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return
    figure.tight_layout(rect=(0.0, 0.0, 0.82, 1.0))
    ax.legend(handles, labels, loc='upper left', bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def save(figure, path: str, dpi: int = 110) -> None:
    plt = _pyplot()
    figure.savefig(path, dpi=dpi)
    plt.close(figure)


def plot_trajectories(path: str, trajectories, title: str) -> None:
    save(trajectory_figure(trajectories, title), path)
