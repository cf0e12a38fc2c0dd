"""The policy stage's faster inference code computes what the code it replaced computed.

Each replaced function is kept here verbatim (renamed ``_old_*``) as the reference, and the
new code is compared with it on random scenes (``test_scene.random_arrays``) and on a seeded
closed-loop run:

- bit-equal (``torch.equal`` on the float bits), because the float operations on every
  element are the same ones, only grouped into fewer, contiguous tensor ops:
  ``FeatureLayout.normalise_ctx`` (one division by a per-column divisor row, 1 for the
  one-hot columns, exact; the signed log on a gathered block), ``normalise_edges``,
  ``node_inputs`` (one concatenation), ``GaussianPolicy.forward``'s Cholesky factor (one
  softplus over both diagonal entries, one stack), ``GaussianPolicy.sample`` (closed-form
  ``L eps``: the batched matmul's kernel forms the same products and adds them without FMA,
  in the same order; only a ``-0.0`` product could come out ``+0.0``, which no sum sees), and
  ``EGATConv``'s inference path (1-D softmax with the same ``scatter_add_`` sums, a segment
  maximum, exact in any order, the same ``addmm`` calls) against its general fused path;
- the seeded samples draw the same random numbers (same ``randn`` call, same generator
  state afterwards), so the simulator's seeded rollouts are unchanged (checked bit-equal).

No comparison here needs a tolerance: no summation order changed.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

# autouse fixture: one torch thread (elementwise kernels split their work at thread ends)
from test_neural_nets import _one_thread  # noqa: F401
from test_scene import build, random_arrays

from lasil_pyg.constants import LIGHT_CODES, POS_SCALE_M, TIME_SCALE_S, WIDTH_SCALE_M
from lasil_pyg.models.egat import EGATConv, scene_edge_inputs
from lasil_pyg.models.policy import GaussianPolicy, constant_velocity
from lasil_pyg.scene import SceneConfig
from lasil_pyg.scene.kernel import scene_kernel_built
from lasil_pyg.scene.layout import LAYOUT, FeatureLayout, _signed_log
from lasil_pyg.scene.transforms import node_inputs
from lasil_pyg.sim.policies import LearnedPolicy
from lasil_pyg.sim.simulator import SimConfig, Simulator


# ------------------------------------------------------------- references (verbatim)
def _old_normalise_past(self, past, past_mask):
    m = past_mask.to(past.dtype)
    xy = past / POS_SCALE_M * m.unsqueeze(-1)
    return torch.cat([xy.flatten(1), m], dim=1)


def _old_normalise_ctx(self, ctx):
    b = self.unpack_ctx(ctx)
    wp, light = b["waypoints"], b["light"]
    return self.pack_ctx(
        type=b["type"],
        waypoints=torch.cat([_signed_log(wp[..., :2], POS_SCALE_M),
                             wp[..., 2:] / WIDTH_SCALE_M], dim=-1),
        light=torch.cat([light[:, :LIGHT_CODES], light[:, LIGHT_CODES:] / TIME_SCALE_S], 1),
        destination=_signed_log(b["destination"], POS_SCALE_M))


def _old_normalise_edges(self, edge_attr):
    return torch.cat([edge_attr[:, :2] / POS_SCALE_M, edge_attr[:, 2:]], dim=1)


def _old_node_inputs(data, layout=None, past=None, past_mask=None):
    lay = FeatureLayout.of_scene(data) if layout is None else layout
    past = data.past if past is None else past
    past_mask = data.past_mask if past_mask is None else past_mask
    return torch.cat([_old_normalise_past(lay, past, past_mask),
                      _old_normalise_ctx(lay, data.ctx)], dim=1)


class _OldPolicy(GaussianPolicy):
    """``GaussianPolicy`` with the replaced ``forward`` / ``sample`` (and input helpers)."""

    def forward(self, data, past=None):
        x = _old_node_inputs(data, self.layout, past=past)
        out = self.net(x, data.edge_index, _old_normalise_edges(self.layout, data.edge_attr))
        out = out.view(-1, self.layout.n_future, 5)
        mean = out[..., :2] * POS_SCALE_M
        if self.cv_residual:
            mean = mean + constant_velocity(data.past if past is None else past,
                                            data.past_mask, self.layout.n_future)
        floor = self.min_std / POS_SCALE_M
        d0 = F.softplus(out[..., 2] + -3.0) + floor
        d1 = F.softplus(out[..., 3] + -3.0) + floor
        zero = torch.zeros_like(d0)
        tril = torch.stack([torch.stack([d0, zero], -1), torch.stack([out[..., 4], d1], -1)], -2)
        return mean, tril * POS_SCALE_M

    @staticmethod
    def sample(mean, scale_tril, k, generator=None):
        eps = torch.randn((k, *mean.shape), generator=generator, device=mean.device,
                          dtype=mean.dtype)
        return mean.unsqueeze(0) + (scale_tril.unsqueeze(0) @ eps.unsqueeze(-1)).squeeze(-1)


def bits_equal(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Same shape, dtype and float bits (NaN payloads and the sign of zero included)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    ints = {torch.float32: torch.int32, torch.float64: torch.int64}[a.dtype]
    return torch.equal(a.contiguous().view(ints), b.contiguous().view(ints))


def scene(n: int, seed: int, cfg: SceneConfig | None = None):
    return build(random_arrays(n, seed=seed, cfg=cfg, extent=60.0), cfg)


# ------------------------------------------------------------------------- inputs
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("edge_heading", [False, True])
def test_node_and_edge_inputs_bit_equal(seed, edge_heading):
    cfg = SceneConfig(edge_heading=edge_heading)
    d = scene(40, seed, cfg)
    lay = cfg.layout
    # zeros of both signs and exact scale multiples in the signed-log and scaled columns
    d.ctx[:3, :] = 0.0
    d.ctx[3, :] = -0.0
    d.ctx[4, lay.ctx_slices["destination"]] = torch.tensor([-POS_SCALE_M, 1e-30])
    assert bits_equal(node_inputs(d, lay), _old_node_inputs(d, lay))
    assert bits_equal(node_inputs(d), _old_node_inputs(d))  # layout read from the scene
    assert bits_equal(lay.normalise_ctx(d.ctx), _old_normalise_ctx(lay, d.ctx))
    assert bits_equal(lay.normalise_past(d.past, d.past_mask),
                      _old_normalise_past(lay, d.past, d.past_mask))
    assert bits_equal(lay.normalise_edges(d.edge_attr), _old_normalise_edges(lay, d.edge_attr))
    assert bits_equal(scene_edge_inputs(d.edge_attr), _old_normalise_edges(lay, d.edge_attr))
    dd = d.ctx.double()
    assert bits_equal(lay.normalise_ctx(dd), _old_normalise_ctx(lay, dd))
    with pytest.raises(ValueError, match="unpack_ctx"):
        lay.normalise_ctx(d.ctx[:, :-1])


@pytest.mark.parametrize("n", [1, 40, 1000])
def test_node_inputs_kernel_bit_equal(monkeypatch, count_kernel_calls, n):
    """The compiled node inputs (no gradient, float32 CPU) = the replaced torch ops: masked
    past points, zeros of both signs, scale multiples, tiny and huge values; a non-finite
    signed-log value hands over to the torch ops (NaN in, NaN out as before)."""
    from lasil_pyg.scene.gathers import PURE_SCENE_ENV

    monkeypatch.delenv(PURE_SCENE_ENV, raising=False)  # the kernel's variant, where built
    lay = LAYOUT
    d = scene(n, n)
    d.past_mask[: n // 2, :3] = False
    d.ctx[0, :] = -0.0
    d.ctx[-1, lay.ctx_slices["destination"]] = torch.tensor([-POS_SCALE_M, 1e-30])
    d.ctx[:, lay.ctx_slices["waypoints"]][: n // 3] *= 1e6
    calls = count_kernel_calls(monkeypatch, "node_inputs")
    with torch.inference_mode():
        assert bits_equal(node_inputs(d, lay), _old_node_inputs(d, lay))
        d.ctx[0, lay.ctx_slices["destination"].start] = float("nan")
        assert bits_equal(node_inputs(d, lay), _old_node_inputs(d, lay))
    assert len(calls) == (2 if scene_kernel_built() else 0)


def test_node_inputs_gradient_equal():
    """Training differentiates through the inputs (a VAE-augmented past): same gradients."""
    d = scene(30, 4)
    past = d.past.clone().requires_grad_(True)
    ctx = d.ctx.clone().requires_grad_(True)
    w = torch.randn(LAYOUT.past_dim + LAYOUT.ctx_dim, generator=torch.Generator().manual_seed(0))
    grads = []
    for fn in (node_inputs, _old_node_inputs):
        d.ctx = ctx
        (fn(d, LAYOUT, past=past) * w).sum().backward()
        grads.append((past.grad.clone(), ctx.grad.clone()))
        past.grad = ctx.grad = None
    assert all(bits_equal(a, b) for a, b in zip(*grads))


# ------------------------------------------------------------------------- EGATConv
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("edge_dim", [2, 4, 6, None])
def test_egatconv_inference_path_bit_equal(monkeypatch, count_kernel_calls, seed, edge_dim):
    """The inference path (its compiled edge work for up to 4 edge features, else torch's
    ops; none without edge features) = the general fused path, bit for bit."""
    from lasil_pyg.scene.gathers import PURE_SCENE_ENV

    monkeypatch.delenv(PURE_SCENE_ENV, raising=False)  # the kernel's variant, where built
    kernel_calls = count_kernel_calls(monkeypatch, "attention_logits")
    d = scene(60, seed)
    g = torch.Generator().manual_seed(seed)
    conv = EGATConv(16, 8, edge_dim=edge_dim).eval()
    with torch.no_grad():
        conv.bias.normal_(generator=g)
    x = torch.randn(d.num_nodes, 16, generator=g)
    ea = None if edge_dim is None else torch.randn(d.edge_index.shape[1], edge_dim, generator=g)
    calls = []
    orig = conv._inference_aggregate
    conv._inference_aggregate = lambda *a: calls.append(1) or orig(*a)
    ref, (_, ref_alpha) = conv(x, d.edge_index, ea, return_attention_weights=True)  # grad on
    assert not calls
    for ctx in (torch.no_grad, torch.inference_mode):
        with ctx():
            out, (_, alpha) = conv(x, d.edge_index, ea, return_attention_weights=True)
        assert bits_equal(out, ref.detach()) and bits_equal(alpha, ref_alpha.detach())
    assert len(calls) == 2  # the inference path did run
    compiled = scene_kernel_built() and (edge_dim or 0) <= 4
    assert len(kernel_calls) == (2 if compiled else 0)
    if compiled:  # a non-finite logit: the kernel declines, the torch ops give NaN as before
        x[3] = float("inf")
        with torch.no_grad():
            out = conv(x, d.edge_index, ea)
        ref = conv(x, d.edge_index, ea)  # gradients on: the general path
        assert len(kernel_calls) == 3 and out.isnan().any()
        assert bits_equal(out, ref.detach())


def test_egatconv_inference_path_falls_back():
    """Unsorted edges, a target without in-edges, several heads, training dropout: the
    general path runs (and gives its own result)."""
    d = scene(30, 3)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(d.num_nodes, 8, generator=g)
    ea = torch.randn(d.edge_index.shape[1], 2, generator=g)
    conv = EGATConv(8, 4, edge_dim=2).eval()
    perm = torch.randperm(d.edge_index.shape[1], generator=g)
    keep = d.edge_index[1] != 0  # node 0 loses its in-edges
    with torch.no_grad():
        for ei, e in ((d.edge_index[:, perm], ea[perm]), (d.edge_index[:, keep], ea[keep])):
            assert conv._inference_aggregate(ei, *_conv_parts(conv, x), e) is None
            with torch.enable_grad():
                ref = conv(x, ei, e)
            assert torch.allclose(conv(x, ei, e), ref, rtol=1e-6, atol=1e-6)
        assert not EGATConv(8, 4, edge_dim=2, heads=2)._inference_applies(x, ea)
        drop = EGATConv(8, 4, edge_dim=2, dropout=0.5).train()
        assert not drop._inference_applies(x, ea)
    assert not conv._inference_applies(x, ea)  # grad enabled


def _conv_parts(conv: EGATConv, x: torch.Tensor):
    """(h_src, h_dst, a_src, a_dst) as EGATConv.forward's merged matmul splits them."""
    C = conv.out_channels
    y = x @ torch.cat([conv.lin_src.weight, conv.lin_dst.weight, conv.att_src.view(1, -1),
                       conv.att_dst.view(1, -1)]).t()
    return y[:, :C].view(-1, 1, C), y[:, C:2 * C].view(-1, 1, C), y[:, 2 * C:2 * C + 1], \
        y[:, 2 * C + 1:]


# ------------------------------------------------------------------------- policy
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_policy_forward_and_samples_bit_equal(seed):
    torch.manual_seed(seed)
    new = GaussianPolicy(hidden=32).eval()
    old = _OldPolicy(hidden=32).eval()
    old.load_state_dict(new.state_dict())
    assert list(new.state_dict()) == list(old.state_dict())
    d = scene(50, seed)
    with torch.inference_mode():
        (m_new, l_new), (m_old, l_old) = new(d), old(d)
        assert bits_equal(m_new, m_old) and bits_equal(l_new, l_old)
        for k in (1, 3):
            g_new, g_old = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
            s_new = GaussianPolicy.sample(m_new, l_new, k, g_new)
            s_old = _OldPolicy.sample(m_old, l_old, k, g_old)
            assert bits_equal(s_new, s_old)
            assert torch.equal(g_new.get_state(), g_old.get_state())  # same numbers drawn
    # training: same outputs and gradients with autograd on
    new.train()
    old.train()
    outs = []
    for model in (new, old):
        model.zero_grad()
        mean, tril = model(d)
        (mean.square().mean() + tril.sum()).backward()
        outs.append([mean.detach(), tril.detach()]
                    + [p.grad.clone() for p in model.parameters()])
    assert all(bits_equal(a, b) for a, b in zip(*outs))


def test_sample_random_factors_bit_equal():
    """Closed-form sampling = the batched matmul on arbitrary factors (negative, tiny)."""
    g = torch.Generator().manual_seed(0)
    for shape in [(7, 10), (1000, 10), (3, 4, 5)]:
        mean = torch.randn(*shape, 2, generator=g) * 30
        tril = torch.randn(*shape, 2, 2, generator=g) * torch.tensor([1.0, 0.0, 1.0, 1e-20]) \
            .view(2, 2)
        for dtype in (torch.float32, torch.float64):
            a = GaussianPolicy.sample(mean.to(dtype), tril.to(dtype), 2,
                                      torch.Generator().manual_seed(1))
            b = _OldPolicy.sample(mean.to(dtype), tril.to(dtype), 2,
                                  torch.Generator().manual_seed(1))
            assert bits_equal(a, b)


def test_seeded_rollout_unchanged(toy):
    """A seeded closed-loop rollout with the learned policy: the same positions as with the
    replaced forward / sampler."""
    _assert_same_rollouts(toy, lambda sim: [sim.run(10, 30)])


def _assert_same_rollouts(toy, run) -> None:
    """``run(simulator) -> [Rollout]`` with GaussianPolicy and with _OldPolicy (the replaced
    forward / sampler, planned through the old path): the same activity and positions."""
    period, road = toy
    cfg = SceneConfig()
    rolls = []
    for cls in (GaussianPolicy, _OldPolicy):
        torch.manual_seed(0)
        pol = LearnedPolicy(cls(hidden=32), cfg)
        rolls.append(run(Simulator(period, road, pol, SimConfig(seed=5, memory_every=0), cfg)))
    for new, old in zip(*rolls):
        assert np.array_equal(new.active, old.active)
        assert np.array_equal(new.pos, old.pos, equal_nan=True)


# ------------------------------------------------------------------- world plan
def _plain_world_plan(net, d, noise):
    """The simulator's plan before ``world_plan``: forward, ``sample``'s closed form on the
    given noise, ``frame_to_world``."""
    from lasil_pyg.scene import frame_to_world

    mean, tril = GaussianPolicy.forward(net, d)
    xy = mean if noise is None else GaussianPolicy.add_noise(mean, tril, noise[None])[0]
    return frame_to_world(xy, d.origin, d.heading)


@pytest.mark.parametrize("cv_residual", [True, False])
@pytest.mark.parametrize("pure", ["0", "1"])
def test_world_plan_bit_equal(monkeypatch, count_kernel_calls, cv_residual, pure):
    """world_plan (the compiled pass, or with LASIL_PYG_PURE_SCENE=1 the torch ops) = the
    forward + sample + frame_to_world it replaced in the simulator, bit for bit: sampled and
    mean plans, agents with one or two observed points, headings with signed zeros."""
    from lasil_pyg.scene.gathers import PURE_SCENE_ENV

    monkeypatch.setenv(PURE_SCENE_ENV, pure)
    calls = count_kernel_calls(monkeypatch, "plan_world")
    for seed in range(3):
        torch.manual_seed(seed)
        net = GaussianPolicy(hidden=32, cv_residual=cv_residual).eval()
        d = scene(60, seed)
        d.past_mask[:5, :-1] = False  # just entered: no velocity
        d.past_mask[5:8, :-2] = False
        d.past[~d.past_mask] = 0.0
        d.heading[:2] = torch.tensor([[-0.0, 1.0], [1.0, -0.0]])
        noise = torch.randn(60, net.layout.n_future, 2, generator=torch.Generator()
                            .manual_seed(seed))
        with torch.inference_mode():
            for z in (noise, None):
                assert bits_equal(net.world_plan(d, z), _plain_world_plan(net, d, z))
    assert len(calls) == (6 if pure == "0" and scene_kernel_built() else 0)


def test_world_plan_with_gradients_and_subclasses():
    """With autograd on, the torch ops (and gradients flow); a subclass with its own sampler
    or forward is not planned through world_plan by the simulator."""
    net = GaussianPolicy(hidden=16)
    d = scene(20, 0)
    plan = net.world_plan(d, torch.zeros(20, net.layout.n_future, 2))
    assert plan.requires_grad
    plan.sum().backward()
    assert net.net.head[0].weight.grad is not None
    assert GaussianPolicy(hidden=8).world_plan_applies()
    assert not _OldPolicy(hidden=8).world_plan_applies()


def test_plan_noise_draws_what_sample_plans_draws(toy):
    """The simulator's noise for world_plan = the numbers sample_plans draws through
    GaussianPolicy.sample: one generator, and per-replica generators (a replicas run with
    the fused plan equal to one through the old forward)."""
    _assert_same_rollouts(toy, lambda sim: sim.run_replicas(10, 20, [3, 4, 5]))
