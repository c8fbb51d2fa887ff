"""Variants of the foreign fleet of ``foreign_fleet.py`` that LFD's data model does not cover
(docs/methods.md, "Input delay" and "Where LFD loses"): a dead time beyond the 8 input lags,
plants coupled physically, and faults that move slowly or scale the signal.

Each agent is the Hammerstein plant of ``foreign_fleet.py`` (v = g_i tanh(u), x(k+1) =
0.85 x(k) + 0.1 x(k-1) + 0.25 v(k-D), y = x + 0.05 x² + noise, σ = 0.01), here under a
slower PI consensus controller (0.5 e + 0.03 Σ e, stable with the longer dead times), in
the same MCAP layout and mapping. The variants:
- ``delay2``: D = 2 (the input acts at lag 3, within the lags);
- ``delay12``: D = 12 (lag 13, beyond them);
- ``coupled``: D = 2, and each plant's state also pulled by 0.08 of its ring neighbours',
  x_i(k+1) += 0.08 Σ_j (x_j - x_i).
Each is calibrated (``mfdiag calibrate``) on 5 healthy runs (seeds 1-5) and replayed on 3
held-out healthy runs (seeds 10-12) and on a sensor bias (+0.3) and an actuator bias
(+0.4) of agent 2 from step 1,500 (seed 20). ``--kinds`` adds, on ``delay2`` with the
faster controller of ``foreign_fleet.py``, six more fault kinds on agent 2: sensor gain
×1.2, sensor oscillation (0.1 at a period of 50 steps), actuator stuck at its last value,
fivefold sensor noise, plant gain ×0.7 and sensor spikes (+0.5 on 2 % of samples).

Run: python benchmarks/foreign_variants.py [--kinds] [--steps 3000] [--out DIR]. Prints,
per variant, the input delays and s the calibration found, LFD's false-alarm rate on each
held-out run and, per fault, its missed-detection rate and delay and the alarm rate of
each agent after the onset (isolation). Against another version of mfdiag, run it with
that version first on PYTHONPATH, from outside this checkout (it calls ``python -m
mfdiag``, which looks in the working directory first). Prints figures;
asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from foreign_fleet import AGENT, ONSET, N, mapping_text, mfdiag, replay

VARIANTS = {"delay2": (2, 0.0), "delay12": (12, 0.0), "coupled": (2, 0.08)}
FAULTS = ("sens_bias", "act_bias")
KINDS = ("sens_gain", "sens_osc", "act_stuck", "sens_noise", "plant_gain", "spikes")


def write_log(path: Path, seed: int, steps: int, fault: str | None = None, delay: int = 2,
              couple: float = 0.0, gains: tuple[float, float] = (0.5, 0.03)) -> None:  # fmt: skip
    """One run of the fleet into an MCAP file, as another program would write it."""
    from mcap.writer import Writer

    rng = np.random.default_rng(seed)
    gain = 1.0 + 0.2 * np.random.default_rng(99).standard_normal(N)  # the system's own
    adj = np.zeros((N, N))
    for i in range(N):
        adj[i, (i - 1) % N] = adj[i, (i + 1) % N] = 1.0
    pin = np.eye(N)[0]
    x, v = np.zeros((N, 3)), np.zeros((N, delay + 1))
    integ, meas, held = np.zeros(N), np.zeros(N), math.nan
    amp, freq, phase = rng.uniform(0.5, 1.5, 3), rng.uniform(0.002, 0.01, 3), rng.uniform(0, 6, 3)
    kp, ki = gains
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        schema = w.register_schema("State", "jsonschema", b'{"type": "object"}')
        robots = [w.register_channel(f"/robot{i}/state", "json", schema) for i in range(N)]
        leader = w.register_channel("/leader", "json", schema)
        for k in range(steps):
            ref = float(np.sum(amp * np.sin(2 * math.pi * freq * k + phase)))
            ref += 0.5 * ((k // 400) % 2)
            e = adj @ meas - adj.sum(axis=1) * meas + pin * (ref - meas)
            integ = np.clip(integ + ki * e, -5, 5)
            u = np.clip(kp * e + integ, -3, 3)
            on = fault is not None and k >= ONSET
            u_eff, g = u.copy(), gain.copy()
            if on and fault == "act_bias":
                u_eff[AGENT] += 0.4
            if on and fault == "act_stuck":
                held = u_eff[AGENT] if math.isnan(held) else held
                u_eff[AGENT] = held
            if on and fault == "plant_gain":
                g[AGENT] *= 0.7
            v = np.roll(v, 1, axis=1)
            v[:, 0] = g * np.tanh(u_eff)
            xc = x[:, 0]
            x_next = 0.85 * xc + 0.1 * x[:, 1] + 0.25 * v[:, delay]
            x_next += couple * (adj @ xc - adj.sum(axis=1) * xc)
            x = np.roll(x, 1, axis=1)
            x[:, 0] = x_next
            noise = 0.01 * rng.standard_normal(N)
            if on and fault == "sens_noise":
                noise[AGENT] *= 5
            meas = x[:, 0] + 0.05 * x[:, 0] ** 2 + noise
            if on and fault == "sens_bias":
                meas[AGENT] += 0.3
            if on and fault == "sens_gain":
                meas[AGENT] *= 1.2
            if on and fault == "sens_osc":
                meas[AGENT] += 0.1 * math.sin(2 * math.pi * k / 50)
            if on and fault == "spikes" and rng.random() < 0.02:
                meas[AGENT] += 0.5
            t = 1_700_000_000_000_000_000 + k * 50_000_000 + int(rng.integers(0, 2_000_000))
            for i in range(N):
                msg = {"cmd": float(u[i]), "meas": float(meas[i]),
                       "fault_flag": bool(i == AGENT and on)}  # fmt: skip
                w.add_message(robots[i], t, json.dumps(msg).encode(), t)
            w.add_message(leader, t, json.dumps({"position": ref}).encode(), t)
        w.finish()


def per_agent_alarms(out: Path) -> list[float]:
    """Each agent's alarm rate after the onset, from a replay's estimates.parquet."""
    import pyarrow.parquet as pq

    t = pq.read_table(out / "estimates.parquet", columns=["k", "agent", "alarm"]).to_pandas()
    after = t[t.k >= ONSET]
    return [round(float(v), 3) for v in after.groupby("agent").alarm.mean().tolist()]


def run(d: Path, name: str, steps: int, faults: tuple[str, ...], **plant: object) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / "mapping.toml").write_text(mapping_text())
    for s in (1, 2, 3, 4, 5, 10, 11, 12):
        write_log(d / f"healthy{s}.mcap", s, steps, **plant)  # type: ignore[arg-type]
    calib = d / "calib.toml"
    res = mfdiag("calibrate", *(str(d / f"healthy{s}.mcap") for s in range(1, 6)), "--mapping",
                 str(d / "mapping.toml"), "--out", str(calib), "--json")  # fmt: skip
    summary = json.loads(res.stdout)
    delays = summary.get("input_delay", "(none: this mfdiag looks for no delay)")
    print(f"\n{name}: input delays {delays}, s {summary['scale']}")
    print("| run | false-alarm rate | missed | delay | alarm rate after the onset, per agent |")
    print("|---|---|---|---|---|")
    for s in (10, 11, 12):
        m = replay(d / f"healthy{s}.mcap", d / "mapping.toml", calib, "lfd", d / "r")
        print(f"| healthy{s} | {m['methods']['lfd']['false_alarm_rate']:.4f} | - | - | - |")
    for kind in faults:
        write_log(d / f"{kind}.mcap", 20, steps, kind, **plant)  # type: ignore[arg-type]
        f = replay(d / f"{kind}.mcap", d / "mapping.toml", calib, "lfd", d / "r")
        lfd = f["methods"]["lfd"]
        delay = lfd["detection_delay_steps"]
        print(
            f"| {kind} | {lfd['false_alarm_rate']:.4f} | {lfd['missed_detection_rate']:.3f} | "
            f"{'-' if delay is None else f'{delay:g}'} | {per_agent_alarms(d / 'r')} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--kinds", action="store_true", help="six more fault kinds on delay2")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    d = args.out or Path(tempfile.mkdtemp(prefix="mfdiag-variants-"))
    print(f"{N} agents, {args.steps} steps a run, 5 calibration runs, faults on agent {AGENT} "
          f"from step {ONSET}; LFD, far 0.001")  # fmt: skip
    for name, (delay, couple) in VARIANTS.items():
        run(d / name, name, args.steps, FAULTS, delay=delay, couple=couple)
    if args.kinds:  # foreign_fleet.py's own controller
        run(d / "kinds", "delay2, foreign_fleet.py's controller", args.steps, KINDS,
            gains=(0.8, 0.05))  # fmt: skip
    print(f"\n(logs in {d})")


if __name__ == "__main__":
    main()
