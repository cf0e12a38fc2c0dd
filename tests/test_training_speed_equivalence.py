"""The training-speed rewrites compute what the straightforward code computes (issue 14).

- ``EGATConv``'s merged matmul is split in one ``split`` (not four slices) and the VAE
  decoder's output in one ``split``: a full LASIL training loss (VAE on expert + learner
  scenes, augmentation, policy) and every parameter's gradient equal those of the same
  module with every convolution on PyG's literal ``propagate``/``message`` path and a
  decoder whose output is sliced block by block;
- ``EGATConv`` skips the product by the attention-weight sum when every target has an
  in-edge (the sum is 1) and keeps it otherwise; its CSR backward writes into uninitialised
  outputs (``beta=0``);
- Adam runs its fused kernel: the same parameters as the single-tensor Adam after a few
  steps, the flag survives an optimizer state saved without it, and it is off under a
  gradient scaler (fp16 AMP).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch
from torch_geometric.data import Batch

from lasil_pyg.features import POS_SCALE_M
from lasil_pyg.models.egat_conv import EGATConv
from lasil_pyg.models.lasil_module import LASILModule, _fused_adam_applies
from lasil_pyg.scene import SceneConfig, scene_from_period

SMALL = dict(hidden=24, latent_dim=4, buffer_capacity=10, learner_batch_size=2)


@pytest.fixture
def batches(toy):
    period, _ = toy
    cfg = SceneConfig()
    expert = Batch.from_data_list([scene_from_period(period, s, cfg) for s in (60, 90)])
    learner = Batch.from_data_list([scene_from_period(period, s, cfg) for s in (70, 110)])
    return expert, learner


def _sliced_decode(vae, z, data, past_mask=None):
    """The decoder's (mean, log_std) sliced block by block (the code before the split)."""
    out = vae._decode_raw(z, data, data.past_mask if past_mask is None else past_mask)
    P = vae.layout.n_past
    mean = out[:, : 2 * P].reshape(-1, P, 2)
    log_std = out[:, 2 * P: 4 * P].reshape(-1, P, 2).clamp(-6.0, 3.0)
    return mean * POS_SCALE_M, log_std + math.log(POS_SCALE_M)


def _loss_and_grads(m, expert, learner, seed):
    m.zero_grad(set_to_none=True)
    g = torch.Generator().manual_seed(seed)
    out = m.compute_losses(expert, learner, generator=g, diagnostics=True)
    out["loss"].backward()
    grads = {k: p.grad.clone() for k, p in m.named_parameters() if p.grad is not None}
    return {k: v.detach() for k, v in out.items()}, grads


@pytest.mark.parametrize("variant", ["lasil", "naive_vae", "bc"])
def test_training_loss_and_gradients_match_the_reference(batches, variant):
    expert, learner = batches
    torch.manual_seed(0)
    m = LASILModule(variant=variant, **SMALL)
    convs = [c for c in m.modules() if isinstance(c, EGATConv)]
    assert convs and all(c.fused and c.csr for c in convs)
    fast, g_fast = _loss_and_grads(m, expert, learner, seed=3)

    for c in convs:
        c.fused = False  # PyG's propagate/message: the EGAT formula edge by edge
    if m.vae is not None:
        m.vae.decode = lambda z, data, past_mask=None: _sliced_decode(m.vae, z, data, past_mask)
    ref, g_ref = _loss_and_grads(m, expert, learner, seed=3)

    assert set(fast) == set(ref) and set(g_fast) == set(g_ref)
    assert len(g_fast) == len(list(m.parameters()))  # every parameter gets a gradient
    # float32: equal up to summation order
    for k in ref:
        torch.testing.assert_close(fast[k], ref[k], rtol=1e-5, atol=1e-5, msg=k)
    for k in g_ref:
        err = float((g_fast[k] - g_ref[k]).norm())
        assert err <= 1e-4 * float(g_ref[k].norm()) + 1e-6, (k, err, float(g_ref[k].norm()))


def test_split_keeps_the_decoder_outputs_and_state_dict(batches):
    expert, _ = batches
    torch.manual_seed(0)
    m = LASILModule(variant="lasil", **SMALL)
    z = torch.randn(expert.num_nodes, 4)
    for a, b in zip(m.vae.decode(z, expert), _sliced_decode(m.vae, z, expert)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    keys = set(m.state_dict())
    assert "vae.encoder.convs.0.lin_src.weight" in keys and "policy.net.convs.0.att_dst" in keys


def test_fused_adam_matches_the_single_tensor_adam(batches):
    expert, learner = batches
    torch.manual_seed(0)
    m = LASILModule(variant="lasil", weight_decay=1e-4, **SMALL)
    ref = LASILModule(variant="lasil", weight_decay=1e-4, **SMALL)
    ref.load_state_dict(m.state_dict())
    opt = m.configure_optimizers()
    assert opt.param_groups[0]["fused"] is True
    opt_ref = torch.optim.Adam(ref.parameters(), lr=3e-4, weight_decay=1e-4, foreach=False)
    for step in range(4):
        for mod, o in ((m, opt), (ref, opt_ref)):
            o.zero_grad()
            g = torch.Generator().manual_seed(step)
            mod.compute_losses(expert, learner, generator=g)["loss"].backward()
            o.step()
    for (k, p), q in zip(m.named_parameters(), ref.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=k)


def test_fused_flag_survives_an_old_optimizer_state_and_not_under_a_scaler():
    m = LASILModule(variant="lasil", **SMALL)
    opt = m.configure_optimizers()
    old = torch.optim.Adam(m.parameters(), lr=3e-4)  # a state saved without the kernel
    old.step()
    opt.load_state_dict(old.state_dict())
    assert all(g["fused"] is True for g in opt.param_groups)
    params = list(m.parameters())
    assert _fused_adam_applies(params)
    scaled = SimpleNamespace(precision_plugin=SimpleNamespace(scaler=object()))
    assert not _fused_adam_applies(params, scaled)
    assert not _fused_adam_applies([torch.zeros(2, dtype=torch.long)])


@pytest.mark.parametrize("self_loops", [True, False])
def test_target_term_without_the_weight_sum_matches_propagate(self_loops):
    """With an in-edge at every target the fused path skips ``(sum_j alpha_ij) W_t x_i``'s
    product (the sum is 1); a target without in-edges takes the weighted path (its sum is 0).
    Both equal PyG's propagate, gradients included."""
    torch.manual_seed(0)
    n, e = 30, 90
    ei = torch.randint(0, n - 3, (2, e))  # the last 3 nodes have no in-edge ...
    if self_loops:  # ... unless every node gets its self loop
        ei = torch.cat([ei, torch.arange(n).repeat(2, 1)], dim=1)
    ei = ei[:, torch.argsort(ei[1], stable=True)]
    conv = EGATConv(8, 8, edge_dim=3)
    assert conv._weights_sum_to_one(ei[1], n) == self_loops
    x = torch.randn(n, 8, requires_grad=True)
    ea = torch.randn(ei.shape[1], 3)
    out = conv(x, ei, ea)
    grads = torch.autograd.grad(out.square().sum(), [x, *conv.parameters()])
    conv.fused = False
    ref = conv(x, ei, ea)
    ref_grads = torch.autograd.grad(ref.square().sum(), [x, *conv.parameters()])
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)
    drop = EGATConv(8, 8, edge_dim=3, dropout=0.5).eval()
    assert drop._weights_sum_to_one(ei[1], n) == self_loops  # eval: no dropout
    drop.train()
    assert not drop._weights_sum_to_one(ei[1], n)
