"""Several closed-loop rollouts stepped together, with ONE policy forward per step.

Rollouts that share the network are cheaper as episodes of ONE simulator state
(:meth:`Simulator.run_episodes`, which the training refills and the evaluation use; replicas
of one start: :meth:`Simulator.run_replicas`): one scene graph, projection and LQR per step
as well. This function keeps for simulators that differ in more than their period, start
and seed (their own ``SimConfig`` or surface). Here each :class:`Simulator` keeps its own state
and random generator; at every step the scenes of all unfinished simulators are joined into
one disjoint :class:`torch_geometric.data.Batch`, the policy network runs once on it, and each
simulator gets its slice of the output back. Sampling draws from each simulator's own
generator in the order an unbatched run draws (scene noise, then the plan sample), so a
batched rollout reproduces the unbatched one up to floating-point summation order in the
network.

No per-vehicle Python loop: the only loop is over the simulators (a handful), per step.
"""

from __future__ import annotations

import torch
from torch_geometric.data import Batch

from lasil_pyg.scene import frame_to_world
from lasil_pyg.sim.policies import LearnedPolicy, sample_plans
from lasil_pyg.sim.simulator import Rollout, Simulator


def run_batched(sims: list[Simulator], policy: LearnedPolicy, start_step: int | list[int],
                n_steps: int) -> list[Rollout]:
    """Run every simulator in ``sims`` from ``start_step`` for ``n_steps`` steps, the
    learned ``policy`` planning for all of them in one forward per step.

    Args:
        sims: simulators (any periods; typically one period and different seeds), each
            built with ``policy`` as its policy so their post-processing switches apply.
        policy: the :class:`LearnedPolicy` (network, scene config, sampling, device).
        start_step: one start for all, or one per simulator.

    Returns:
        one :class:`Rollout` per simulator, as :meth:`Simulator.run` returns it.
    """
    cfg = policy.scene_cfg
    starts = ([int(start_step)] * len(sims) if isinstance(start_step, int)
              else [int(s) for s in start_step])
    if len(starts) != len(sims):
        raise ValueError(f"run_batched: {len(starts)} start steps for {len(sims)} simulators")
    states = [sim.reset(s, int(n_steps)) for sim, s in zip(sims, starts)]
    net = policy.policy
    while not all(st.done for st in states):
        acting = [i for i, st in enumerate(states) if not st.done and st.obs is not None]
        plans: dict[int, torch.Tensor] = {}
        if acting:
            scenes = [states[i].obs.scene(cfg) for i in acting]  # origin noise: each sim's gen
            batch = Batch.from_data_list(scenes).to(policy.device)
            with torch.inference_mode():
                mean, scale_tril = net(batch)
            bounds = torch.cumsum(torch.tensor([0] + [s.num_nodes for s in scenes]), 0).tolist()
            for j, i in enumerate(acting):
                obs = states[i].obs
                lo, hi = bounds[j], bounds[j + 1]
                sample = obs.sample if policy.sample is None else policy.sample
                with torch.inference_mode():
                    m, tril = mean[lo:hi], scale_tril[lo:hi]
                    xy = sample_plans(type(net), m, tril, obs, policy.generator) if sample else m
                    world = frame_to_world(xy, batch.origin[lo:hi], batch.heading[lo:hi])
                plans[i] = world.clone().to(obs.device)
        for i, st in enumerate(states):
            if not st.done:
                states[i] = sims[i].step(st, plans.get(i))
    return [sim.rollout() for sim in sims]
