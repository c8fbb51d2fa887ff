"""One contract battery over every streaming stage and every registered method.

reset restores the initial state, the same inputs give the same outputs, nothing looks
ahead, and renumbering the agents renumbers the outputs. Every method of the registry
(``mfdiag methods``) is in the battery through its own init/step, with no entry to add.
"""

from collections.abc import Callable
from dataclasses import fields, is_dataclass
from typing import Any

import numpy as np
import pytest

from mfdiag.pipeline.controller import ControlSample
from mfdiag.pipeline.dfosme import MFDFOSME, MFDFOSMEParams
from mfdiag.pipeline.dsmc import MFDSMC, MFDSMCParams
from mfdiag.pipeline.fractional import GLDifference
from mfdiag.pipeline.kalman import KFParams
from mfdiag.pipeline.lfd import LFD, MIN_SAMPLES, LFDParams
from mfdiag.pipeline.mfac import MFAC, MFACParams
from mfdiag.pipeline.monitor import Monitor, MonitorParams
from mfdiag.pipeline.observer import MFDSMO, MFDSMOParams
from mfdiag.pipeline.observercal import MFDSMOCalParams
from mfdiag.pipeline.ppd import PPD, PPDParams
from mfdiag.pipeline.ref28 import Ref28, Ref28Params
from mfdiag.pipeline.registry import Method, Sample, methods
from mfdiag.pipeline.topology import Topology

N_STEPS = 100
N = 4


def _topology() -> Topology:
    a = np.array([[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]], dtype=float)
    return Topology(a, [1.0, 0.0, 0.0, 0.5])


def _signals(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    k = np.arange(N_STEPS)[:, None]
    return {
        "y": 0.5 + 0.3 * np.sin(0.2 * k + np.arange(N)) + 0.05 * rng.standard_normal((N_STEPS, N)),
        "u": np.cumsum(0.1 * rng.standard_normal((N_STEPS, N)), axis=0),
        "theta": 1.0 + 0.5 * rng.random((N_STEPS, N)),
        "ref": 0.5 + 0.2 * np.cos(0.1 * np.arange(N_STEPS + 1)),
    }


# each entry: build(topology) -> stage, and call(stage, signals, k) -> output
Stage = tuple[Callable[[Topology], Any], Callable[[Any, dict[str, np.ndarray], int], Any]]


def _du(s: dict[str, np.ndarray], k: int) -> np.ndarray:
    return s["u"][k] - (s["u"][k - 1] if k else 0.0)


STAGES: dict[str, Stage] = {
    "ppd": (
        lambda t: PPD(PPDParams(), t.n_agents),
        lambda st, s, k: st.step(s["y"][k], _du(s, k - 1) if k else np.zeros(N)),
    ),
    "gl": (
        lambda t: GLDifference(0.14, 10, t.n_agents),
        lambda st, s, k: st.step(s["y"][k]),
    ),
    "mf-dsmo": (
        lambda t: MFDSMO(MFDSMOParams(), t),
        lambda st, s, k: st.step(s["y"][k], s["theta"][k], _du(s, k)),
    ),
    "mf-dfosme": (
        lambda t: MFDFOSME(MFDFOSMEParams(warmup=3), t),
        lambda st, s, k: st.step(s["y"][k], s["theta"][k], _du(s, k)),
    ),
    "ref28": (
        lambda t: Ref28(Ref28Params(warmup=3), t),
        lambda st, s, k: st.step(s["y"][k], s["theta"][k], _du(s, k)),
    ),
    "mf-dsmc": (
        lambda t: MFDSMC(MFDSMCParams(), t),
        lambda st, s, k: st.step(s["y"][k], float(s["ref"][k]), float(s["ref"][k + 1])),
    ),
    "mfac": (
        lambda t: MFAC(MFACParams(), t),
        lambda st, s, k: st.step(s["y"][k], float(s["ref"][k]), float(s["ref"][k + 1])),
    ),
    # LFD calibrates itself on steps 0-79 and diagnoses from step 80 on
    "lfd": (
        lambda t: LFD(LFDParams(skip=0, warmup=MIN_SAMPLES), t.n_agents),
        lambda st, s, k: st.step(s["u"][k], s["y"][k]),
    ),
    "monitor-lfd": (
        lambda t: Monitor(
            MonitorParams(
                detector="lfd", estimator="lfd", lfd=LFDParams(skip=0, warmup=MIN_SAMPLES)
            ),
            t,
        ),
        lambda st, s, k: st.step(k, s["u"][k], s["y"][k]),
    ),
    "monitor": (
        lambda t: Monitor(MonitorParams(), t),
        lambda st, s, k: st.step(k, s["u"][k], s["y"][k]),
    ),
    "monitor-ref28": (
        lambda t: Monitor(MonitorParams(estimator="ref28"), t),
        lambda st, s, k: st.step(k, s["u"][k], s["y"][k]),
    ),
}


# settings that let a method give its output within N_STEPS (the defaults wait longer)
QUICK: dict[str, Any] = {
    "lfd": LFDParams(skip=0, warmup=MIN_SAMPLES),
    "mf_dsmo_cal": MFDSMOCalParams(skip=1, warmup=10),
    "kf": KFParams(skip=1, window=20),
    "mf_dfosme": MFDFOSMEParams(warmup=3),
    "ref28": Ref28Params(warmup=3),
}


class _Registered:
    """A registered method as a stage: its init for reset, its step and read per sample."""

    def __init__(self, method: Method, topology: Topology) -> None:
        self.method, self.topology = method, topology
        self.params = tuple(
            QUICK.get(t, cls()) for t, cls in zip(method.tables, method.params, strict=True)
        )
        self.reset()

    def reset(self) -> None:
        self.state = self.method.init(self.params, self.topology)

    def step(self, sample: Any) -> Any:
        self.state, out = self.method.step(self.params, self.state, sample)
        return self.method.read(out)


def _sample(s: dict[str, np.ndarray], k: int) -> Any:
    return Sample(
        k, s["u"][k], s["y"][k], _du(s, k), _du(s, k - 1) if k else np.zeros(N), s["theta"][k]
    )


def _control(s: dict[str, np.ndarray], k: int) -> ControlSample:
    return ControlSample(s["y"][k], float(s["ref"][k]), float(s["ref"][k + 1]))


for _m in methods():
    STAGES[f"{_m.role}:{_m.name}"] = (
        lambda t, m=_m: _Registered(m, t),
        (lambda st, s, k: st.step(_control(s, k)))
        if _m.role == "controller"
        else (lambda st, s, k: st.step(_sample(s, k))),
    )


def test_every_registered_table_is_a_parameter_file_table():
    from dataclasses import fields as dc_fields

    from mfdiag.params import Params

    monitor = {f.name: f.type for f in dc_fields(MonitorParams)}
    top = {f.name for f in dc_fields(Params)}
    for m in methods():
        for table, cls in zip(m.tables, m.params, strict=True):
            if m.role == "controller":
                assert table in top, (m.name, table)
            else:
                assert table in monitor and cls.__name__ in str(monitor[table]), (m.name, table)


def test_every_registered_method_is_in_the_battery():
    names = {f"{m.role}:{m.name}" for m in methods()}
    assert names <= set(STAGES)
    assert {"detector:kf", "estimator:kf", "detector:lfd", "controller:mfac"} <= names


def test_the_loads_a_pool_parent_calls_come_from_the_registry_once_each():
    """LFD's detector and estimator share one load (its compiled kernels); the methods of
    plain numpy declare none."""
    from mfdiag.pipeline import lfd
    from mfdiag.pipeline.registry import loads

    assert loads([("detector", "lfd"), ("estimator", "lfd")]) == (lfd.preload,)
    assert loads([("detector", "kf"), ("estimator", "mf-dfosme")]) == ()
    assert loads([("detector", "mf-dsmo"), ("estimator", "lfd")]) == (lfd.preload,)


def _per_agent(out: Any) -> np.ndarray:
    """Stack every per-agent field of a result (or the array itself) into (fields, N)."""
    if is_dataclass(out):
        cols = [np.asarray(getattr(out, f.name), dtype=float) for f in fields(out)]
        return np.array([c for c in cols if c.shape == (N,)])
    return np.atleast_2d(np.asarray(out, dtype=float))


def _run(name: str, topo: Topology, sig: dict[str, np.ndarray], stage: Any = None) -> np.ndarray:
    build, call = STAGES[name]
    st = stage if stage is not None else build(topo)
    return np.array([_per_agent(call(st, sig, k)) for k in range(N_STEPS)])


@pytest.fixture(params=sorted(STAGES))
def name(request: pytest.FixtureRequest) -> str:
    return request.param


def test_reset_restores_initial_state(name):
    topo, sig = _topology(), _signals(1)
    stage = STAGES[name][0](topo)
    first = _run(name, topo, sig, stage)
    stage.reset()
    np.testing.assert_array_equal(_run(name, topo, sig, stage), first)


def test_deterministic(name):
    topo = _topology()
    np.testing.assert_array_equal(_run(name, topo, _signals(2)), _run(name, topo, _signals(2)))


@pytest.mark.parametrize("cut", [5, 17, 30])
def test_no_look_ahead(name, cut):
    topo, sig = _topology(), _signals(3)
    changed = {key: v.copy() for key, v in sig.items()}
    rng = np.random.default_rng(99)
    for key in ("y", "u", "theta"):
        changed[key][cut + 1 :] += rng.standard_normal(changed[key][cut + 1 :].shape)
    changed["ref"][cut + 2 :] += 1.0  # O_d(k+1) is used at step k
    a, b = _run(name, topo, sig), _run(name, topo, changed)
    np.testing.assert_array_equal(a[: cut + 1], b[: cut + 1])
    assert not np.array_equal(a[cut + 1 :], b[cut + 1 :]), "later inputs must matter"


def test_agent_permutation_equivariance(name):
    topo, sig = _topology(), _signals(4)
    perm = np.array([2, 0, 3, 1])
    psig = {key: (v[:, perm] if v.ndim == 2 else v) for key, v in sig.items()}
    base = _run(name, topo, sig)
    permuted = _run(name, topo.permuted(perm), psig)
    np.testing.assert_allclose(permuted, base[:, :, perm], rtol=1e-12, atol=1e-12)


def test_monitor_rejects_skipped_step():
    mon = Monitor(MonitorParams(), _topology())
    mon.step(0, np.zeros(N), np.zeros(N))
    with pytest.raises(ValueError, match="expected step k=1"):
        mon.step(2, np.zeros(N), np.zeros(N))
