"""Shared test data."""

from __future__ import annotations


def small_suite(*, seed: int, n_steps: int, extra_faults: str = "") -> str:
    """A one-base suite (paper graph, fault on agent 1, σ = 0.01) with a bias fault."""
    return f"""
name = "small"
noise_std = [0.01]
seed = {seed}
score_from = 101
[base.paper]
n_steps = {n_steps}
o0 = [-1.0, 1.0, 2.0]
fault_agents = [1]
[base.paper.topology]
preset = "paper"
[fault.bias]
kind = "bias"
onset = 151
magnitude = 0.1
{extra_faults}"""
