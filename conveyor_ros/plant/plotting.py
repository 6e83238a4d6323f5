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


# ------------------------------------------------------------------ recorded runs (conveyorctl)
#: one colour per signal of a recorded run, the same in ``conveyorctl plot`` and the live scope
#: (hex: the scope's page uses them too)
SIGNAL_COLOURS = {'x_m': '#1f77b4', 'setpoint': '#7f7f7f', 'theta': '#1f77b4',
                  'voltage_applied': '#1f77b4', 'voltage_cmd': '#ff7f0e', 'current': '#2ca02c',
                  'torque': '#2ca02c'}
#: axis and legend labels of a recorded run's signals, with units
RUN_LABELS = {
    'x_m': LABELS['x_m'],
    'setpoint': 'setpoint [m]',
    'theta': LABELS['theta'],
    'voltage': LABELS['voltage'],
    'voltage_applied': 'applied [V]',
    'voltage_cmd': 'commanded [V]',
    'current': LABELS['i_a'],
    'torque': 'motor torque K_m i_a [N m]',
}


def recorded_run_figure(time, x_m, theta, voltage_applied, current=None, torque=None,
                        voltage_cmd=None, setpoint=None, title: str = ''):
    """A run recorded from the interface: load position (with the setpoint when there is one),
    motor angle, commanded and applied voltage, and the armature current (the motor torque
    when the torque constant is unknown), against time in s. ``voltage_cmd`` and ``setpoint``
    are (times, values) held from each time to the next, or None."""
    plt = _pyplot()
    figure, axes = plt.subplots(4, 1, figsize=(9, 9.5), sharex=True)
    c, label = SIGNAL_COLOURS, RUN_LABELS
    axes[0].plot(time, x_m, color=c['x_m'], label='load x_m')
    if setpoint is not None and len(setpoint[0]):
        axes[0].step(setpoint[0], setpoint[1], where='post', color=c['setpoint'],
                     linestyle='--', label='setpoint')
    axes[0].set_ylabel(label['x_m'])
    axes[1].plot(time, theta, color=c['theta'])
    axes[1].set_ylabel(label['theta'])
    axes[2].step(time, voltage_applied, where='pre', color=c['voltage_applied'],
                 label='applied')
    if voltage_cmd is not None and len(voltage_cmd[0]):
        axes[2].step(voltage_cmd[0], voltage_cmd[1], where='post', color=c['voltage_cmd'],
                     linestyle='--', label='commanded')
    axes[2].set_ylabel(label['voltage'])
    if current is not None:
        axes[3].plot(time, current, color=c['current'])
        axes[3].set_ylabel(label['current'])
    elif torque is not None:
        axes[3].plot(time, torque, color=c['torque'])
        axes[3].set_ylabel(label['torque'])
    axes[3].set_xlabel('time [s]')
    axes[0].set_title(title)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    figure.tight_layout(rect=(0.0, 0.0, 0.82, 1.0))
    for ax in (axes[0], axes[2]):
        handles, labels = ax.get_legend_handles_labels()
        if handles:
            ax.legend(handles, labels, loc='upper left', bbox_to_anchor=(1.01, 1.0),
                      borderaxespad=0.0)
    return figure


# ------------------------------------------------------------------ controlled steps
def step_responses_figure(cases, setpoint: float, band: float = 0.01, title: str = '',
                          columns: int = 4):
    """Closed-loop steps: for each case (title, runs) the load position (with the setpoint and
    its +-band) over the voltage; each run (label, time s, load position m, voltage V, colour,
    linestyle). Cases side by side, ``columns`` to a row."""
    plt = _pyplot()
    columns = max(1, min(columns, len(cases)))
    rows = -(-len(cases) // columns)
    figure = plt.figure(figsize=(3.6 * columns + 1.8, 4.6 * rows + 0.6))
    grid = figure.add_gridspec(2 * rows, columns, height_ratios=[1.6, 1.0] * rows)
    first = None
    for index, (case_title, runs) in enumerate(cases):
        row, column = divmod(index, columns)
        top = figure.add_subplot(grid[2 * row, column])
        bottom = figure.add_subplot(grid[2 * row + 1, column], sharex=top)
        top.axhspan(setpoint - band, setpoint + band, color='0.85', label=f'setpoint +-{band:g} m')
        for label, time, load, volts, colour, style in runs:
            top.plot(time, load, color=colour, linestyle=style, label=label)
            bottom.step(time, volts, where='post', color=colour, linestyle=style, label=label)
        top.set_title(case_title, fontsize=10)
        if column == 0:
            top.set_ylabel(LABELS['x_m'])
            bottom.set_ylabel(LABELS['voltage'])
        bottom.set_xlabel('time [s]')
        for ax in (top, bottom):
            ax.grid(True, alpha=0.3)
        first = first or top
    if title:
        figure.suptitle(title)
    figure.tight_layout(rect=(0.0, 0.0, 1.0 - 1.6 / (3.6 * columns + 1.8), 1.0))
    handles, labels = first.get_legend_handles_labels()
    figure.legend(handles, labels, loc='upper right', borderaxespad=0.3, fontsize=9)
    return figure
