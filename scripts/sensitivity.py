"""Print the sensitivity figures quoted in docs/paper.md ("Sensitivity", "Missed target").

Run: python scripts/sensitivity.py. Nothing here sets a default; it only measures.
"""

from __future__ import annotations

import dataclasses

from mfdiag.datasets.faults import Fault
from mfdiag.datasets.scenario import Scenario
from mfdiag.pipeline.dfosme import MFDFOSMEParams
from mfdiag.pipeline.monitor import MonitorParams
from mfdiag.pipeline.observer import MFDSMOParams
from mfdiag.pipeline.ref28 import Ref28Params
from mfdiag.reproduce import reproduce


def _estimation(anchor: float = 0.01, warmup: int = 10) -> str:
    mp = MonitorParams(
        mf_dfosme=MFDFOSMEParams(anchor=anchor, warmup=warmup),
        ref28=Ref28Params(anchor=anchor, warmup=warmup),
    )
    er = reproduce(monitor=mp).table["estimation_rmse"]
    return f"MF-DFOSME {er['mf_dfosme']:.4f}  [28] {er['ref28']:.4f}"


def main() -> None:
    for anchor in (0.0, 0.005, 0.01, 0.02, 0.05):
        print(f"anchor eta={anchor:<6} warm-up 10: {_estimation(anchor=anchor)}")
    for warmup in (1, 5, 10, 20):
        print(f"warm-up {warmup:<3} eta=0.01: {_estimation(warmup=warmup)}")
    det = reproduce(monitor=MonitorParams(observer=MFDSMOParams(lam6=0.0))).table["detection"]
    print(
        f"lambda6=0: first alarms {det['first_alarm_step']}, "
        f"alarms in [10, 150] {det['alarms_in_healthy_window']}"
    )
    t = reproduce(dataclasses.replace(Scenario.paper(), fault=Fault(entry="plant"))).table
    tr, er = t["tracking_rmse"], t["estimation_rmse"]
    print(
        f"plant-entry fault: tracking MF-DSMC {tr['mf_dsmc']:.4f} MFAC {tr['mfac']:.4f}; "
        f"estimation MF-DFOSME {er['mf_dfosme']:.4f} [28] {er['ref28']:.4f}; "
        f"first alarms {t['detection']['first_alarm_step']}"
    )


if __name__ == "__main__":
    main()
