"""A fleet mfdiag did not simulate, in logs mfdiag did not write: calibrate on fault-free runs,
then diagnose held-out healthy and faulty runs (docs/methods.md, "Outside the calibration
range").

The logs are written here with the plain ``mcap`` writer: five agents on a ring, agent 0
hearing the leader, one JSON topic per robot (``/robotI/state``: ``cmd``, ``meas``,
``fault_flag``) and ``/leader`` (``position``), 20 Hz with up to 2 ms of clock jitter per
step (mapped with ``--tolerance 0.005``). Each agent is a Hammerstein plant mfdiag has no
model of: v = g_i tanh(u) (a saturating actuator), x(k+1) = 0.85 x(k) + 0.1 x(k-1) +
0.25 v(k-2), y = x + 0.05 x² + noise (σ = 0.01), under a PI consensus controller. The gains
g_i are one system's (the same in every run); each run draws its own reference (three
sines of random amplitude, frequency and phase, plus a square wave), so runs cover
different ranges of u and y. Faulty runs: one of six faults on agent 2 from step 1500.

Run: python benchmarks/foreign_fleet.py [--steps 3000] [--lose 0.01] [--out DIR]. Prints,
for a calibration on 2 runs and on 5, each method's false-alarm rate on 8 held-out healthy
runs and its missed-detection rate and delay on the 6 faulty runs, and the alarm samples
that came near a step beyond the calibration's range (metrics.json ``envelope``); LFD
calibrated online instead; then LFD's figures (5-run calibration) on copies of the same
logs with a fraction ``--lose`` of the robots' messages removed at random, as a lossy link
would (docs/files.md: lost messages are filled), and with one robot silent for 200
steps (its messages stopped: the others go on, LFD restarts it when it is back). Prints
figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

N, AGENT, ONSET = 5, 2, 1500
FAULTS = ("act_bias", "act_loss", "sens_bias", "sens_drift", "stuck", "intermittent")
METHODS = ("lfd", "kf", "mf-dsmo-cal")
CALIBRATIONS = {"2 runs": (1, 2), "5 runs": (1, 2, 3, 4, 5)}
HELD_OUT = tuple(range(10, 18))


def write_log(path: Path, seed: int, steps: int, fault: str | None = None, delay: int = 2,
              couple: float = 0.0, gains: tuple[float, float] = (0.8, 0.05)) -> None:  # fmt: skip
    """One run of the fleet into an MCAP file, as another program would write it: the
    input acting ``delay`` steps late (v(k-D) in x(k+1)), each state pulled by ``couple``
    of its neighbours' (x_i(k+1) += c Σ_j (x_j - x_i)), a PI controller of ``gains``
    (k_p, k_i). ``fault``: one of FAULTS, or of ``foreign_variants.py``'s KINDS."""
    from mcap.writer import Writer

    rng = np.random.default_rng(seed)
    gain = 1.0 + 0.2 * np.random.default_rng(99).standard_normal(N)  # the system's own
    adj = np.zeros((N, N))
    for i in range(N):
        adj[i, (i - 1) % N] = adj[i, (i + 1) % N] = 1.0
    pin = np.eye(N)[0]
    x, v = np.zeros((N, 3)), np.zeros((N, delay + 1))
    integ, meas, stuck, held = np.zeros(N), np.zeros(N), math.nan, math.nan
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
            active = on and (fault != "intermittent" or (k // 100) % 2 == 0)
            u_eff, g = u.copy(), gain.copy()
            if active and fault == "act_bias":
                u_eff[AGENT] += 0.4
            if active and fault == "act_loss":
                u_eff[AGENT] *= 0.5
            if active and fault == "act_stuck":
                held = u_eff[AGENT] if math.isnan(held) else held
                u_eff[AGENT] = held
            if active and fault == "plant_gain":
                g[AGENT] *= 0.7
            v = np.roll(v, 1, axis=1)
            v[:, 0] = g * np.tanh(u_eff)
            x_next = 0.85 * x[:, 0] + 0.1 * x[:, 1] + 0.25 * v[:, delay]
            if couple:
                x_next += couple * (adj @ x[:, 0] - adj.sum(axis=1) * x[:, 0])
            x = np.roll(x, 1, axis=1)
            x[:, 0] = x_next
            noise = 0.01 * rng.standard_normal(N)
            if active and fault == "sens_noise":
                noise[AGENT] *= 5
            meas = x[:, 0] + 0.05 * x[:, 0] ** 2 + noise
            if active and fault in ("sens_bias", "intermittent"):
                meas[AGENT] += 0.3
            if active and fault == "sens_drift":
                meas[AGENT] += 0.002 * (k - ONSET)
            if active and fault == "sens_gain":
                meas[AGENT] *= 1.2
            if active and fault == "sens_osc":
                meas[AGENT] += 0.1 * math.sin(2 * math.pi * k / 50)
            if active and fault == "spikes" and rng.random() < 0.02:
                meas[AGENT] += 0.5
            if on and fault == "stuck":
                stuck = meas[AGENT] if math.isnan(stuck) else stuck
                meas[AGENT] = stuck
            t = 1_700_000_000_000_000_000 + k * 50_000_000 + int(rng.integers(0, 2_000_000))
            for i in range(N):
                flag = bool(i == AGENT and (active or (on and fault == "stuck")))
                msg = {"cmd": float(u[i]), "meas": float(meas[i]), "fault_flag": flag}
                w.add_message(robots[i], t, json.dumps(msg).encode(), t)
            w.add_message(leader, t, json.dumps({"position": ref}).encode(), t)
        w.finish()


def lose(src: Path, dst: Path, fraction: float, seed: int, outage: str = "") -> None:
    """A copy of the log ``src`` without a random ``fraction`` of the robots' messages and
    without the ``outage`` robot's messages of steps 1,000-1,199."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    rng = np.random.default_rng(seed)
    t0 = 1_700_000_000_000_000_000
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g)
        w.start()
        schema = w.register_schema("State", "jsonschema", b'{"type": "object"}')
        channels: dict[str, int] = {}
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            if ch.topic not in channels:
                channels[ch.topic] = w.register_channel(ch.topic, "json", schema)
            if ch.topic.startswith("/robot") and rng.random() < fraction:
                continue
            if ch.topic == outage and 1000 <= (m.log_time - t0) // 50_000_000 < 1200:
                continue
            w.add_message(channels[ch.topic], m.log_time, m.data, m.publish_time)
        w.finish()


def mapping_text() -> str:
    topics = [f'"/robot{i}/state' for i in range(N)]
    lap = [[(2.0 + (i == 0)) if i == j else (-1.0 if abs(i - j) in (1, N - 1) else 0.0)
            for j in range(N)] for i in range(N)]  # fmt: skip
    return f"""agents = {N}
[mcap]
u = [{", ".join(t + ':cmd"' for t in topics)}]
y = [{", ".join(t + ':meas"' for t in topics)}]
faulty = [{", ".join(t + ':fault_flag"' for t in topics)}]
reference = "/leader:position"
tolerance = 0.005
[topology]
laplacian = {lap}
"""


def mfdiag(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mfdiag", *args], capture_output=True,
                          text=True, check=True)  # fmt: skip


def replay(log: Path, mapping: Path, calib: Path | None, method: str, out: Path) -> dict:
    """metrics.json of ``mfdiag replay`` (calibrated online without ``calib``)."""
    params = ("--params", str(calib)) if calib else ()
    res = mfdiag("replay", str(log), "--mapping", str(mapping), *params, "--detector", method,
                 "--estimator", "lfd", "--out", str(out), "--quiet", "--json")  # fmt: skip
    return json.loads(res.stdout)


def _mean(values: list[float | None]) -> str:
    got = [v for v in values if v is not None]
    if not got:
        return "-"
    return f"{statistics.mean(got):.4f} [{min(got):.4f}-{max(got):.4f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lose", type=float, default=0.01, help="fraction of messages lost")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    d = args.out or Path(tempfile.mkdtemp(prefix="mfdiag-foreign-"))
    d.mkdir(parents=True, exist_ok=True)
    (d / "mapping.toml").write_text(mapping_text())
    seeds = sorted({s for c in CALIBRATIONS.values() for s in c} | set(HELD_OUT))
    for s in seeds:
        write_log(d / f"healthy{s}.mcap", s, args.steps)
    for j, kind in enumerate(FAULTS):
        write_log(d / f"{kind}.mcap", 20 + j, args.steps, kind)
    print(f"{N} agents, {args.steps} steps a run; held-out healthy runs: seeds {HELD_OUT[0]}-"
          f"{HELD_OUT[-1]}; faulty runs: seeds 20-25, agent {AGENT} from step {ONSET}")  # fmt: skip
    for label, cal_seeds in CALIBRATIONS.items():
        calib = d / f"calib-{len(cal_seeds)}.toml"
        mfdiag("calibrate", *(str(d / f"healthy{s}.mcap") for s in cal_seeds), "--mapping",
               str(d / "mapping.toml"), "--out", str(calib), "--far", "0.001")  # fmt: skip
        print(f"\ncalibrated on {label} (seeds {', '.join(map(str, cal_seeds))}), far 0.001")
        print("| method | false-alarm rate, held-out healthy (mean [range]) | alarm samples "
              "near the range's edge / all |")  # fmt: skip
        print("|---|---|---|")
        for method in METHODS:
            far, near, alarms = [], 0, 0
            for s in HELD_OUT:
                m = replay(d / f"healthy{s}.mcap", d / "mapping.toml", calib, method, d / "r")
                far.append(m["methods"][method]["false_alarm_rate"])
                near += sum(m["envelope"]["alarm_samples_outside"])
                alarms += m["methods"][method]["alarm_samples"]
            print(f"| {method} | {_mean(far)} | {near} / {alarms} |")
        print("\n| fault on agent 2 | " + " | ".join(f"{m}: missed / delay / false alarms"
                                                  for m in METHODS) + " |")  # fmt: skip
        print("|---|" + "---|" * len(METHODS))
        for kind in FAULTS:
            cells = []
            for method in METHODS:
                f = replay(d / f"{kind}.mcap", d / "mapping.toml", calib, method,
                           d / "r")["methods"][method]  # fmt: skip
                delay = f["detection_delay_steps"]
                cells.append(f"{f['missed_detection_rate']:.3f} / "
                             f"{'-' if delay is None else f'{delay:g}'} / "
                             f"{f['false_alarm_rate']:.4f}")  # fmt: skip
            print(f"| {kind} | " + " | ".join(cells) + " |")
    online = [replay(d / f"healthy{s}.mcap", d / "mapping.toml", None, "lfd", d / "r")
              for s in HELD_OUT]  # fmt: skip
    far = _mean([m["methods"]["lfd"]["false_alarm_rate"] for m in online])
    near = sum(sum(m["envelope"]["alarm_samples_outside"]) for m in online)
    alarms = sum(m["methods"]["lfd"]["alarm_samples"] for m in online)
    print("\nLFD calibrated online (no --params: the first 150 steps of each log), held-out "
          f"healthy runs: false-alarm rate {far}, alarm samples near the range's edge "
          f"{near} / {alarms}")  # fmt: skip
    calib = d / f"calib-{len(CALIBRATIONS['5 runs'])}.toml"
    print(f"\nLFD, calibrated on 5 runs, with {args.lose:.0%} of the robots' messages lost")
    print("| log | steps | filled / dropped messages | false-alarm rate | missed | delay |")
    print("|---|---|---|---|---|---|")
    for j, name in enumerate([f"healthy{s}" for s in HELD_OUT] + list(FAULTS)):
        lossy = d / f"lossy-{name}.mcap"
        lose(d / f"{name}.mcap", lossy, args.lose, seed=j)
        m = replay(lossy, d / "mapping.toml", calib, "lfd", d / "r")
        f = m["methods"]["lfd"]
        delay, missed = f["detection_delay_steps"], f["missed_detection_rate"]
        print(f"| {name} | {m['steps']} | {m['filled_messages']} / {m['unaligned_messages']} | "
              f"{f['false_alarm_rate']:.4f} | {'-' if missed is None else f'{missed:.3f}'} | "
              f"{'-' if delay is None else f'{delay:g}'} |")  # fmt: skip
    outage = d / "outage-healthy10.mcap"
    lose(d / "healthy10.mcap", outage, 0.0, seed=0, outage="/robot3/state")
    m = replay(outage, d / "mapping.toml", calib, "lfd", d / "r")
    print(f"\nan outage: robot 3 silent over steps 1,000-1,199 of healthy10: {m['steps']} "
          f"steps diagnosed, {m['gaps']} gaps, {m['silent_samples']} agent-samples silent "
          f"(not diagnosed), LFD (5 runs) false-alarm rate "
          f"{m['methods']['lfd']['false_alarm_rate']:.4f}, {m['methods']['lfd']['alarm_samples']} "
          "alarm samples")  # fmt: skip
    print(f"\n(logs in {d})")


if __name__ == "__main__":
    main()
