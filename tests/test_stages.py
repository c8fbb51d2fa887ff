"""Known values of the PPD, threshold, observer and estimators, and the paper's gaps (D*)."""

import dataclasses

import numpy as np
import pytest

from mfdiag.datasets.plant import PlantParams, paper_fault, plant_step
from mfdiag.pipeline.dfosme import MFDFOSMEParams
from mfdiag.pipeline.dsmc import MFDSMCParams
from mfdiag.pipeline.observer import MFDSMO, MFDSMOParams
from mfdiag.pipeline.ppd import PPDParams, PPDState, ppd_init, ppd_step
from mfdiag.pipeline.ref28 import Ref28Params
from mfdiag.pipeline.threshold import FDTParams, fdt_sequence
from mfdiag.pipeline.topology import Topology


def test_fdt_first_values():
    assert fdt_sequence(FDTParams(), 5) == pytest.approx(
        [0.9, 0.93, 0.93497, 0.92172, 0.89554], abs=5e-6
    )
    assert fdt_sequence(FDTParams(), 151)[150] == pytest.approx(0.05, abs=5e-5)


def test_ppd_update_is_3():
    p = PPDParams()
    s = PPDState(np.array([1.5]), np.array([0.0]))
    s, _ = ppd_step(p, s, np.array([0.3]), np.array([0.1]))
    assert s.theta[0] == pytest.approx(1.5 + 0.1 / 1.01 * (0.3 - 0.15))


@pytest.mark.parametrize(
    ("theta", "dy", "du", "why"),
    [
        (1.5, 0.0, 1e-7, "tiny input increment"),
        (0.1, -2.0, 1.0, "sign flip"),
        (1.0, -0.0 + 0.5 * 1.0 * 0.0, 0.0, "zero increment"),
    ],
)
def test_ppd_reset(theta, dy, du, why):
    p = PPDParams(theta0=1.5, eps=1e-5)
    s = PPDState(np.array([theta]), np.array([0.0]))
    out, res = ppd_step(p, s, np.array([dy]), np.array([du]))
    assert out.theta[0] == 1.5, why
    assert res.reset[0]


def test_ppd_reset_near_zero_magnitude():
    p = PPDParams(theta0=1.5, eps=1e-2)
    # choose dy so that the update lands at |θ̂| < eps with the sign kept
    th, du = 1.0, 1.0
    target = 0.005
    dy = (target - th) * (1 + du * du) / du + th * du
    out, _ = ppd_step(p, PPDState(np.array([th]), np.array([0.0])), np.array([dy]), np.array([du]))
    assert out.theta[0] == 1.5


def test_ppd_first_sample_keeps_initial():
    s, _ = ppd_step(
        PPDParams(), ppd_init(PPDParams(), 2), np.array([5.0, -5.0]), np.array([1.0, 1.0])
    )
    assert s.theta.tolist() == [1.5, 1.5]


def test_plant_62_guard_and_value():
    p = PlantParams()
    o, u = np.array([-1.0, 1.0, 2.0]), np.array([0.5, 0.5, 0.5])
    # (62) with 1 + O^2: printed 1 - O^2 divides by zero at O = ±1 (D1)
    assert plant_step(p, o, u) == pytest.approx(u + o * u / (1 + o**2))
    odd = PlantParams(vartheta=(1.0,), beta=(3.0,))
    assert np.isfinite(plant_step(odd, np.array([-1.0]), np.array([1.0]))).all()


def test_paper_fault_67_statistics():
    f = paper_fault(401)
    assert not f[:151].any()
    seg = f[151:401]
    assert seg.min() == pytest.approx(-0.2208, abs=1e-3)
    assert seg.max() == pytest.approx(0.1365, abs=1e-3)
    assert np.sqrt(np.mean(seg**2)) == pytest.approx(0.100, abs=1e-3)


def _observer_error_trace(reach: float, n: int = 60) -> np.ndarray:
    """Perfect model y(k+1) = y(k) + θ Δu(k): the residual is the observer's own error."""
    obs = MFDSMO(MFDSMOParams(lam6=0.0, reach=reach), Topology.paper())
    y = np.zeros(3)
    rs = []
    theta = np.full(3, 1.5)
    for k in range(n):
        du = np.full(3, 0.1 * np.sin(0.3 * k))
        rs.append(obs.step(y, theta, du).residual)
        if k == 0:
            # an output step the observer did not predict
            obs.state = dataclasses.replace(obs.state, o_hat=obs.state.o_hat - 0.5)
        y = y + theta * du
    return np.array(rs)


def test_observer_residual_converges_D7():
    r = _observer_error_trace(reach=1.0)
    assert abs(r[1, 0]) == pytest.approx(0.5)
    # q(k+1) = -(λ4-λ5)/λ5 q(k): the factor of D7
    c = (0.84 - 0.47) / 0.47
    assert r[2, 0] / r[1, 0] == pytest.approx(-c)
    assert np.abs(r[-1]).max() < 1e-4


def test_paper_reaching_law_holds_error_D7():
    # reach -> 0 approaches the paper's σ(k+1) = σ(k): a unit root, the error never dies
    r = _observer_error_trace(reach=1e-9, n=200)
    assert np.abs(r[-20:]).max() > 0.1


def test_observer_switching_band_D7():
    # with λ6 > 0 and a perfect model the residual chatters in a band λ6 / (1 - c)
    obs = MFDSMO(MFDSMOParams(), Topology.paper())
    ys = [np.ones(3)] + [np.full(3, 1.01)] * 199
    r = [obs.step(y, np.full(3, 1.5), np.zeros(3)).residual for y in ys]
    c = (0.84 - 0.47) / 0.47
    assert np.abs(r[-1]) == pytest.approx(0.005 / (1 - c), rel=1e-3)


def test_observer_follows_params_swapped_while_running():
    """Tuning (rl.py) sets new λ4/λ5 on a running observer: the error recursion must use
    them at once, as a fresh observer with them does (c was cached in __init__: 0.787
    stayed in use against 0.667 from the new λ)."""
    old, new = MFDSMOParams(lam6=0.0), MFDSMOParams(lam4=0.75, lam5=0.45, lam6=0.0)
    swapped, fresh = MFDSMO(old, Topology.paper()), MFDSMO(new, Topology.paper())
    swapped.params = new
    ys = [np.ones(3), np.full(3, 1.5)] + [np.full(3, 1.5)] * 3
    for y in ys:
        a = swapped.step(y, np.full(3, 1.5), np.zeros(3)).residual
        b = fresh.step(y, np.full(3, 1.5), np.zeros(3)).residual
        np.testing.assert_array_equal(a, b)
    assert b[0] == pytest.approx(0.5 * (-(0.75 - 0.45) / 0.45) ** 3)


@pytest.mark.parametrize(
    ("factory", "kwargs", "name"),
    [
        (PPDParams, {"nu": 0.0}, "nu"),
        (PPDParams, {"rho": -1.0}, "rho"),
        (PPDParams, {"theta0": 0.0}, "theta0"),
        (FDTParams, {"gamma": 1.0}, "gamma"),
        (FDTParams, {"delta0": float("nan")}, "delta0"),
        (MFDSMCParams, {"lam1": 0.0}, "lam1"),
        (MFDSMCParams, {"reach": -0.1}, "reach"),  # 0: the graph's own (D14)
        (MFDSMOParams, {"lam4": 1.0}, "lam4"),
        (MFDSMOParams, {"lam6": -1.0}, "lam6"),
        (MFDFOSMEParams, {"alpha": 1.5}, "alpha"),
        (MFDFOSMEParams, {"memory": 0}, "memory"),
        (MFDFOSMEParams, {"anchor": 1.0}, "anchor"),
        (Ref28Params, {"ell": 0.0}, "ell"),
        (Ref28Params, {"warmup": 0}, "warmup"),
    ],
)
def test_invalid_parameters_name_themselves(factory, kwargs, name):
    with pytest.raises(ValueError, match=name):
        factory(**kwargs)


def test_parameters_are_frozen():
    p = MFDFOSMEParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.lam7 = 2.0  # type: ignore[misc]
