"""Validation: replay a record's applied voltage through the model, from the record's own
initial state (its first sample, the unmeasured rest assumed as ``fit.initial_state`` says),
and score each measured signal as

    fit = 100 (1 - ||y - y_sim|| / ||y - mean(y)||)  %

(100 % is a perfect replay, 0 % no better than the signal's mean). The voltage reaches the
model the params file's ``actuation_delay`` periods late, as it reaches the simulator's plant
(``shifts``: per record, in its samples; ``simulator_shifts``). Also the plot of measured
against simulated that ``fit --plot`` draws.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from ..plant.parameters import PlantParameters
from .data import LABELS, SIGNALS, UNITS, Record, recorded_delay
from .fit import initial_state
from .replay import Replayer, make_plan, whole_records


@dataclasses.dataclass
class Replay:
    record: Record
    simulated: dict  # signal -> (K,) simulated values
    fit: dict  # signal -> percent


def simulator_shifts(records: list[Record], actuation_delay: int, rate_hz: float) -> list[int]:
    """Per record, the samples by which its plant acts after its recorded voltage in the
    simulator with ``actuation_delay`` of its periods (1 / ``rate_hz``); less what a
    simulator's record already carries (``data.recorded_delay``)."""
    return [int(round(actuation_delay / (rate_hz * r.period()))) - recorded_delay(r)
            for r in records]


def replay(records: list[Record], params: PlantParameters, model: str = 'nonlinear',
           step: float | None = None, alpha: float = 0.0, q: float = 0.5,
           starts: list | None = None, shifts: list[int] | None = None) -> list[Replay]:
    step = float(step or records[0].metadata.get('integration_step') or records[0].period())
    plan = make_plan(records, step, shifts)
    sim = Replayer(model, params, step, alpha, q)
    if starts is None:
        starts = [initial_state(r, params, sim.n_states) for r in records]
    outputs, _ = sim.run([params], np.array(starts)[None], plan, whole_records(plan))
    out = []
    for (lo, hi), record in zip(plan.bounds, records):
        simulated, fits = {}, {}
        for o, name in enumerate(SIGNALS):
            if name in record.signals:
                y, y_sim = record.signals[name], outputs[0, lo:hi, o]
                simulated[name] = y_sim
                fits[name] = fit_percent(y, y_sim)
        out.append(Replay(record, simulated, fits))
    return out


def fit_percent(y: np.ndarray, y_sim: np.ndarray) -> float:
    spread = float(np.linalg.norm(y - np.mean(y)))
    if not np.all(np.isfinite(y_sim)):
        return -np.inf
    return 100.0 * (1.0 - float(np.linalg.norm(y - y_sim)) / spread) if spread > 0 else np.nan


def plot(path: str, replays: list[Replay], title: str, before: list[Replay] | None = None
         ) -> None:
    """Per record and signal: measured vs simulated (and the start, if given), and the
    residual below it; the applied voltage at the bottom."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    rows = []
    for i, rp in enumerate(replays):
        for name in rp.simulated:
            rows.append((i, name))
    n = len(rows)
    ratios = [3, 1.2] * n + [1.5]
    figure, axes = plt.subplots(2 * n + 1, 1, figsize=(9, 2.3 * n + 2.5), sharex=False,
                                gridspec_kw={'height_ratios': ratios})
    for r, (i, name) in enumerate(rows):
        rp = replays[i]
        t = rp.record.time
        ax, res = axes[2 * r], axes[2 * r + 1]
        ax.plot(t, rp.record.signals[name], color='k', lw=1.0, label='measured')
        if before is not None:
            ax.plot(t, before[i].simulated[name], color='tab:gray', lw=0.8, ls='--',
                    label=f'start ({before[i].fit[name]:.1f} %)')
        ax.plot(t, rp.simulated[name], color='tab:red', lw=0.8,
                label=f'simulated ({rp.fit[name]:.2f} %)')
        ax.set_ylabel(f'{name} [{UNITS[name]}]')
        ax.set_title(f'{LABELS[name]}: {os.path.basename(rp.record.source)}', fontsize=9)
        ax.legend(fontsize=8, loc='best')
        res.plot(t, rp.record.signals[name] - rp.simulated[name], color='tab:blue', lw=0.6)
        res.set_ylabel(f'residual [{UNITS[name]}]', fontsize=8)
        for a in (ax, res):
            a.grid(True, alpha=0.3)
            a.set_xlim(t[0], t[-1])
    ax = axes[-1]
    for rp in replays:
        ax.step(rp.record.time, rp.record.voltage, where='post', lw=0.8,
                label=os.path.basename(rp.record.source))
    ax.set_ylabel('voltage [V]')
    ax.set_xlabel('time [s]')
    ax.set_xlim(0.0, max(rp.record.time[-1] for rp in replays))
    ax.grid(True, alpha=0.3)
    figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    plt.close(figure)
