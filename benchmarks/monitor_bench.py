"""Section j of ``make bench``: structural health monitoring (issue 13).

* False alarms of :class:`msd_casadi.monitoring.ChangeDetector` over an hour
  of unchanged 6-DOF data (10 kHz, sigma = 1e-5 m, 0.5 s windows), simulated
  continuously in 30 s chunks (``Record.state_end``) and monitored chunk by
  chunk (:class:`Monitor`): the count at the default setting (target: none)
  and, on the same window estimates, at higher settings where the measured
  rate can be compared with the setting.
* Detection of a 5 % loss of one mass, one damper and one spring (m3, c3,
  k3) 50.3 windows into the record (after the baseline), windows of 0.25,
  0.5 and 1 s: the delay, the element
  named, the size; and the smallest change the test can see per element,
  ``h s_i sqrt(1/L + 1/B) / mu_i`` from the baseline each run learnt (L = 1:
  one window; L = 8: the longest run).

    python benchmarks/monitor_bench.py [--quick]
"""

from __future__ import annotations

import sys
import time

import numpy as np

SETTINGS_PER_HOUR = (0.01, 1.0, 100.0, 1000.0)
GROUPS = {"m": slice(0, 6), "c": slice(6, 12), "k": slice(12, 19)}


def unchanged_hours(minutes, log=print):
    """Window estimates of ``minutes`` of unchanged benchmark data."""
    import msd_casadi as msd
    from msd_casadi.monitoring import Monitor

    model, theta = msd.chain(6), msd.BENCHMARK_THETA
    chunk, dt = 30.0, 1e-4
    steps = int(round(chunk / dt))
    local = np.arange(steps + 1) * dt  # each chunk on its own clock: uniform to 1e-9
    mon = Monitor(0.5)
    x0 = msd.benchmark_record(duration=2 * dt, oversample=1).x0
    t0 = time.perf_counter()
    for c in range(int(round(minutes * 60 / chunk))):
        start = c * chunk

        def force(tt, start=start):  # the multisine at the record's time
            return msd.multisine(tt + start, 6, seed=0)

        rec = msd.simulate(model, theta, local, force, x0=x0, noise_y=1e-5, seed=1000 + c)
        x0 = rec.state_end
        mon.feed(start + rec.t, rec.y, rec.u)
        if c % 20 == 19:
            log(f"monitor: {(c + 1) * chunk / 60:.0f} min of unchanged data")
    return mon.result(), time.perf_counter() - t0


def false_alarms(res, settings=SETTINGS_PER_HOUR):
    """Events per setting on the same window estimates."""
    from msd_casadi.monitoring import ChangeDetector, DetectorSettings

    out = {}
    for rate in settings:
        det = ChangeDetector(res.names, 0.5, DetectorSettings(false_alarms_per_hour=rate))
        events = 0
        for w in res.windows:
            theta = np.array([w["parameters"][n] for n in res.names])
            events += det.step(w["t_start"], w["t_end"], theta, usable=w["used"]) is not None
        out[rate] = events
    return out


def detection(window, element, baseline=40):
    """Monitor a 5 % loss of ``element`` after the baseline and ten more
    windows: (event or None, result, time of the change)."""
    at = (baseline + 10) * window + 0.3 * window  # mid-window
    duration = at + 15 * window
    import msd_casadi as msd
    from msd_casadi.monitoring import monitor
    from msd_casadi.plant import Change

    rec = msd.benchmark_record(
        duration=duration, noise_y=1e-5, oversample=1, changes=[Change(element, -0.05, at=at)]
    )
    res = monitor(rec.t, rec.y, rec.u, window=window)
    return (res.events[0] if res.events else None), res, at


def smallest_change(res, B=40, longest=8):
    """Relative change detectable by one window and by the longest run, per
    parameter, from the first baseline the run learnt."""
    base = next(w for w in res.windows if w["std"] is not None)
    mu = np.array([base["mean"][n] for n in res.names])
    sd = np.array([base["std"][n] for n in res.names])
    one = res.threshold * sd * np.sqrt(1 + 1 / B) / mu
    run = res.threshold * sd * np.sqrt(1 / longest + 1 / B) / mu
    return one, run


def monitor_figures(tab, results, quick, log=print):
    """Section j of the benchmark table."""
    minutes = 2.0 if quick else 60.0
    res, wall = unchanged_hours(minutes, log=log)
    counts = false_alarms(res)
    hours = minutes / 60
    used = sum(w["used"] for w in res.windows)
    out = results.setdefault("monitoring", {})
    out["unchanged"] = dict(
        minutes=minutes, windows=len(res.windows), used=used, seconds=wall, events=counts
    )
    tab.add(
        "j",
        f"false alarms over {minutes:g} min of unchanged 6-DOF data (10 kHz, 1e-5 m, 0.5 s "
        f"windows, {len(res.windows)} windows, {used} used), default setting 0.01 per hour",
        f"{counts[0.01]} ({wall:.0f} s to simulate and monitor)",
        "none in 1 h" if not quick else "",
        (counts[0.01] == 0) if not quick else None,
    )
    tab.add(
        "j",
        "false alarms per hour measured / set, the same windows, settings 1 / 100 / 1000 per h",
        " / ".join(f"{counts[r] / hours:.3g} of {r:g}" for r in SETTINGS_PER_HOUR[1:]),
        "measured <= set",
        all(counts[r] / hours <= r for r in SETTINGS_PER_HOUR[1:]) if not quick else None,
    )
    windows = (0.5,) if quick else (0.25, 0.5, 1.0)
    out["detection"] = []
    for W in windows:
        row = []
        for element in ("m3", "c3", "k3"):
            ev, r, at = detection(W, element)
            ok = (
                ev is not None
                and list(ev.parameters) == [element]
                and ev.t_detect - at <= 1.5
                and abs(100 * ev.parameters[element] + 5) <= 2
            )
            one, run = smallest_change(r)
            rec = dict(
                window=W,
                element=element,
                at=at,
                delay=None if ev is None else ev.t_detect - at,
                named=None if ev is None else list(ev.parameters),
                size=None if ev is None else ev.parameters.get(element),
                smallest_one={g: float(np.max(one[s])) for g, s in GROUPS.items()},
                smallest_run={g: float(np.max(run[s])) for g, s in GROUPS.items()},
                ok=ok,
            )
            out["detection"].append(rec)
            row.append(rec)
            log(f"monitor: window {W:g} s, {element}: {rec}")
        desc = "; ".join(
            f"{r['element']} "
            + (
                "missed"
                if r["delay"] is None
                else f"{r['delay']:.2f} s, {'+'.join(r['named'])} {100 * r['size']:+.2f} %"
            )
            for r in row
        )
        tab.add(
            "j",
            f"5 % loss at {row[0]['at']:g} s, window {W:g} s: delay, element named, size",
            desc,
            "<= 1.5 s, right element, +-2 pp" if W == 0.5 else "",
            all(r["ok"] for r in row) if W == 0.5 else None,
        )
        worst = row[-1]
        tab.add(
            "j",
            f"smallest detectable change, window {W:g} s, worst element of m / c / k: one "
            f"window; run of 8",
            " / ".join(f"{100 * worst['smallest_one'][g]:.2f}" for g in GROUPS)
            + " %; "
            + " / ".join(f"{100 * worst['smallest_run'][g]:.2f}" for g in GROUPS)
            + " %",
        )


if __name__ == "__main__":
    sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
    from run import Table

    tab, results = Table(), {}
    monitor_figures(tab, results, "--quick" in sys.argv)
    print(tab.render())
