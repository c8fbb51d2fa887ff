"""DDPG tuning as in the paper (optional extra ``mfdiag[rl]``: stable-baselines3, gymnasium,
torch CPU). ``mfdiag tune --method ddpg`` uses it; the CMA-ES default does not.

The environment (``TuningEnv``): one episode is one run of the stage over the scenario
(a closed loop for a controller, a pass over the recorded run for the observer or an
estimator). At every step the action is the λ vector, mapped linearly from [-1, 1] onto the
bounds of :data:`mfdiag.knobs.KNOBS`; the observation is the stage's error signals (its
error and the error's increment, per agent); the reward is -Σ_i |error_i(k)|, the paper's.
An episode is terminated, with reward -100, when an output leaves ±``BOUND``.

DDPG: one hidden layer of 156 neurons (actor and critic), discount 0.98, learning rate
0.014, Gaussian exploration noise σ = 0.1, trained once per episode with 100 gradient steps;
``budget`` episodes (the paper: at most 288).

**From actions to constant λ** (the paper does not say): after training, the deterministic
policy runs one more episode, and the final parameter set is the mean of its actions over
that episode. The constant set is then scored by the same objective as CMA-ES's points.
α (MF-DFOSME) and the Kalman filter's Q, R are set once per run, so they cannot be per-step
actions: DDPG keeps α at its base value and does not tune the Kalman filter.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mfdiag.datasets.scenario import BatchLoop, Scenario, SimResult
from mfdiag.knobs import KNOBS, ROLE, Knob, monitor_roles, values_of, with_values
from mfdiag.params import Params
from mfdiag.pipeline.monitor import Monitor
from mfdiag.pipeline.registry import methods

__all__ = ["BOUND", "ddpg_tune"]

BOUND = 10.0
#: the targets whose parameters act from step to step (the registry's ``per_step``)
PER_STEP = {m.name for m in methods() if m.knobs and m.per_step}


def _action_knobs(target: str) -> list[Knob]:
    return [k for k in KNOBS[target] if k.path[-1] != "alpha"]


def _make_env(target: str, scenario: Scenario, base: Params, data: SimResult | None) -> Any:
    import gymnasium as gym

    class TuningEnv(gym.Env):
        """See the module docstring."""

        def __init__(self) -> None:
            n = scenario.topology.n_agents
            self.knobs = _action_knobs(target)
            self.action_space = gym.spaces.Box(-1.0, 1.0, (len(self.knobs),), np.float32)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2 * n,), np.float32)
            self.episode_errors: list[float] = []

        def _params(self, action: Any) -> Params:
            x = (np.clip(np.asarray(action, dtype=np.float64), -1, 1) + 1) / 2
            return with_values(
                base, self.knobs, [k.value(v) for k, v in zip(self.knobs, x, strict=True)]
            )

        def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[Any, dict]:
            super().reset(seed=seed)
            self.k, self.total = 0, 0.0
            self.prev = np.zeros(scenario.topology.n_agents)
            if ROLE[target] == "controller":
                self.loop = BatchLoop([scenario], target)
                self.it = iter(self.loop)
            else:
                self.monitor = Monitor(monitor_roles(base.monitor, target), scenario.topology)
            return np.zeros(self.observation_space.shape, np.float32), {}

        def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
            try:
                p = self._params(action)
            except ValueError:  # a point the stage refuses (λ4 >= 2 λ5)
                return self._end(-100.0)
            if ROLE[target] == "controller":
                # the loop builds its controller at its first step, k = 0, which applies u0
                # and uses no λ; from k = 1 on the action's λ drive each step
                if hasattr(self.loop, "ctl"):
                    table = self.loop.method.tables[0]
                    self.loop.ctl.params = getattr(p, table) or self.loop.ctl.params
                s = next(self.it)
                err = s.reference - s.o[0]
                done = self.k + 1 >= scenario.n_steps
                bad = not np.all(np.abs(s.o[0]) < BOUND)
            else:
                assert data is not None
                mon = self.monitor
                mon.params = monitor_roles(p.monitor, target)  # the monitor's next step uses them
                with np.errstate(all="ignore"):
                    r = mon.step(self.k, data.u[self.k], data.y[self.k])
                is_det = ROLE[target] == "detector"
                err = r.residual if is_det else r.fault_estimate - data.fault[self.k]
                done = self.k + 1 >= len(data.u)
                bad = not np.all(np.abs(err) < BOUND)
            if bad:
                return self._end(-100.0)
            e = np.abs(err).sum()
            self.total += e
            obs = np.concatenate([err, err - self.prev]).astype(np.float32)
            self.prev, self.k = err, self.k + 1
            if done:
                self.episode_errors.append(self.total)
            return obs, -float(e), False, done, {}

        def _end(self, reward: float) -> tuple[Any, float, bool, bool, dict]:
            self.episode_errors.append(float("inf"))
            return np.zeros(self.observation_space.shape, np.float32), reward, True, False, {}

    return TuningEnv()


def ddpg_tune(
    target: str, scenario: Scenario, base: Params, data: SimResult | None, budget: int, seed: int
) -> tuple[list[float], list[float]]:
    """Train DDPG for ``budget`` episodes; (per-episode Σ|error|, the constant point in the
    unit cube of ``KNOBS[target]``)."""
    if target not in PER_STEP:
        raise ValueError(
            f"DDPG tunes per-step gains; {target}'s parameters are set once per run: use cmaes"
        )
    try:
        from stable_baselines3 import DDPG
        from stable_baselines3.common.noise import NormalActionNoise
    except ImportError:
        raise ValueError("--method ddpg needs the rl extra: pip install 'mfdiag[rl]'") from None
    import torch

    torch.set_num_threads(1)
    env = _make_env(target, scenario, base, data)
    d = env.action_space.shape[0]
    model = DDPG(
        "MlpPolicy", env, learning_rate=0.014, gamma=0.98, seed=seed, verbose=0,
        policy_kwargs={"net_arch": [156]}, train_freq=(1, "episode"), gradient_steps=100,
        action_noise=NormalActionNoise(np.zeros(d), 0.1 * np.ones(d)), learning_starts=0,
        buffer_size=200_000, device="cpu",
    )  # fmt: skip
    steps = scenario.n_steps if ROLE[target] == "controller" else len(data.u)  # type: ignore[union-attr]
    model.learn(total_timesteps=budget * steps)
    history = list(env.episode_errors[:budget])
    # the constant set: the mean action of the deterministic policy over one episode
    obs, _ = env.reset(seed=seed)
    actions = []
    for _ in range(steps):
        a, _ = model.predict(obs, deterministic=True)
        actions.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    mean = (np.mean(actions, axis=0) + 1) / 2
    x = dict(zip([k.name for k in env.knobs], mean, strict=True))
    base_x = [
        k.coordinate(v) for k, v in zip(KNOBS[target], values_of(base, KNOBS[target]), strict=True)
    ]
    point = [float(x.get(k.name, bx)) for k, bx in zip(KNOBS[target], base_x, strict=True)]
    return history, point
