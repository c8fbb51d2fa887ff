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
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from foreign_fleet import AGENT, ONSET, N, mapping_text, mfdiag, replay, write_log

VARIANTS = {"delay2": (2, 0.0), "delay12": (12, 0.0), "coupled": (2, 0.08)}
#: the variants' PI controller (k_p, k_i): slower than foreign_fleet.py's, for the dead time
SLOW = (0.5, 0.03)
FAULTS = ("sens_bias", "act_bias")
KINDS = ("sens_gain", "sens_osc", "act_stuck", "sens_noise", "plant_gain", "spikes")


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
        run(d / name, name, args.steps, FAULTS, delay=delay, couple=couple, gains=SLOW)
    if args.kinds:  # foreign_fleet.py's own controller
        run(d / "kinds", "delay2, foreign_fleet.py's controller", args.steps, KINDS)
    print(f"\n(logs in {d})")


if __name__ == "__main__":
    main()
