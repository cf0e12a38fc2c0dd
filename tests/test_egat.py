"""EGATConv and the EGAT network (mirrors the structure of PyG's own conv tests)."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
import torch_geometric.typing
from torch_geometric.nn import GATv2Conv, TransformerConv
from torch_geometric.utils import scatter

from lasil_pyg.models.egat import EGAT, EGATConv, resolve_conv


def tiny_graph(n: int = 5, e_dim: int = 3, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    src = torch.tensor([0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 2, 0])
    dst = torch.tensor([0, 1, 2, 3, 4, 1, 2, 3, 4, 0, 0, 3])
    ei = torch.stack([src, dst])
    x = torch.randn(n, 8, generator=g, dtype=dtype)
    ea = torch.randn(ei.shape[1], e_dim, generator=g, dtype=dtype)
    return x, ei, ea


@pytest.mark.parametrize("heads,concat", [(1, True), (3, True), (3, False)])
@pytest.mark.parametrize("residual", [False, True])
def test_egatconv_shapes_and_attention(heads, concat, residual):
    x, ei, ea = tiny_graph()
    conv = EGATConv(8, 4, edge_dim=3, heads=heads, concat=concat, residual=residual)
    assert str(conv) == f"EGATConv(8, 4, edge_dim=3, heads={heads})"
    out = conv(x, ei, ea)
    assert out.shape == (5, 4 * heads if concat else 4)
    out2, (ei_out, alpha) = conv(x, ei, ea, return_attention_weights=True)
    assert torch.allclose(out, out2)
    assert torch.equal(ei_out, ei) and alpha.shape == (ei.shape[1], heads)
    assert (alpha >= 0).all()
    sums = scatter(alpha, ei[1], dim=0, dim_size=5, reduce="sum")
    assert torch.allclose(sums, torch.ones(5, heads), atol=1e-6)


def test_egatconv_matches_the_formula():
    """Literal evaluation of h_i' = sum_j alpha_ij W [h_i || e_ij || h_j]."""
    x, ei, ea = tiny_graph(dtype=torch.float64)
    H, C = 2, 4
    conv = EGATConv(8, C, edge_dim=3, heads=H, negative_slope=0.1).double()
    with torch.no_grad():
        conv.bias.normal_()
    out = conv(x, ei, ea)
    ref = torch.zeros(5, H, C, dtype=torch.float64)
    for h in range(H):
        rows = slice(h * C, (h + 1) * C)
        W = torch.cat([conv.lin_dst.weight[rows], conv.lin_edge.weight[rows],
                       conv.lin_src.weight[rows]], dim=1)  # [C, 8 + 3 + 8]
        a = torch.cat([conv.att_dst[0, h], conv.att_edge[0, h], conv.att_src[0, h]])
        for i in range(5):
            incoming = [k for k in range(ei.shape[1]) if ei[1, k] == i]
            z = [torch.cat([x[i], ea[k], x[ei[0, k]]]) for k in incoming]
            logits = torch.stack([F.leaky_relu(a @ zk, 0.1) for zk in z])
            alpha = torch.softmax(logits, 0)
            ref[i, h] = sum(alpha[m] * (W @ z[m]) for m in range(len(z)))
    assert torch.allclose(out, ref.reshape(5, H * C) + conv.bias, atol=1e-10)


def test_egatconv_hand_computed_numbers():
    # 2 nodes, edges 0 -> 1 (e = 3) and 1 -> 1 (self, e = 0); W = [1, 1, 1]
    conv = EGATConv(1, 1, edge_dim=1, bias=False)
    with torch.no_grad():
        for lin in (conv.lin_dst, conv.lin_src, conv.lin_edge):
            lin.weight.fill_(1.0)
        conv.att_dst.zero_()
        conv.att_src.zero_()
        conv.att_edge.zero_()
    x = torch.tensor([[1.0], [2.0]])
    ei = torch.tensor([[0, 1], [1, 1]])
    ea = torch.tensor([[3.0], [0.0]])
    # uniform attention: h_1 = 0.5 (2 + 3 + 1) + 0.5 (2 + 0 + 2) = 5, node 0 receives nothing
    assert torch.allclose(conv(x, ei, ea), torch.tensor([[0.0], [5.0]]))
    with torch.no_grad():
        conv.att_edge.fill_(1.0)  # logits 3 and 0 -> alpha = (e^3, 1) / (e^3 + 1)
    a = math.exp(3) / (math.exp(3) + 1)
    assert torch.allclose(conv(x, ei, ea)[1], torch.tensor([a * 6 + (1 - a) * 4]))


def test_egatconv_gradcheck():
    x, ei, ea = tiny_graph(dtype=torch.float64)
    conv = EGATConv(8, 3, edge_dim=3, heads=2, residual=True).double()
    x.requires_grad_()
    ea.requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: conv(a, ei, b), (x, ea))


def test_egatconv_options():
    x, ei, ea = tiny_graph()
    # no edge features
    conv = EGATConv(8, 4, edge_dim=None)
    assert conv(x, ei).shape == (5, 4)
    with pytest.raises(ValueError, match="edge_attr"):
        EGATConv(8, 4, edge_dim=3)(x, ei)
    # added self loops replace existing ones
    conv = EGATConv(8, 4, edge_dim=3, add_self_loops=True, fill_value=0.0)
    keep = ei[0] != ei[1]
    out_a, (ei_a, alpha) = conv(x, ei[:, keep], ea[keep], return_attention_weights=True)
    assert ei_a.shape[1] == int(keep.sum()) + 5
    assert torch.allclose(scatter(alpha, ei_a[1], 0, dim_size=5), torch.ones(5, 1), atol=1e-6)
    # attention dropout: active in training only
    conv = EGATConv(8, 4, edge_dim=3, dropout=0.5)
    conv.eval()
    assert torch.equal(conv(x, ei, ea), conv(x, ei, ea))
    conv.train()
    torch.manual_seed(0)
    _, (_, alpha) = conv(x, ei, ea, return_attention_weights=True)
    assert (alpha == 0).any()
    # bipartite input
    conv = EGATConv((8, 6), 4, edge_dim=3)
    out = conv((x, torch.randn(5, 6)), ei, ea)
    assert out.shape == (5, 4)
    # reset_parameters re-draws the weights
    w = conv.lin_src.weight.clone()
    conv.reset_parameters()
    assert not torch.equal(w, conv.lin_src.weight)


def test_egatconv_without_torch_scatter(monkeypatch):
    """torch_scatter is optional: the native torch scatter path gives the same result."""
    x, ei, ea = tiny_graph()
    conv = EGATConv(8, 4, edge_dim=3, heads=2)
    ref = conv(x, ei, ea)
    monkeypatch.setattr(torch_geometric.typing, "WITH_TORCH_SCATTER", False)
    assert torch.allclose(conv(x, ei, ea), ref, atol=1e-6)


def test_egatconv_torchscript():
    x, ei, ea = tiny_graph()
    conv = EGATConv(8, 4, edge_dim=3, heads=2)
    scripted = torch.jit.script(conv)
    assert torch.allclose(scripted(x, ei, ea), conv(x, ei, ea), atol=1e-6)


def test_resolve_conv():
    assert resolve_conv("egat") is EGATConv
    assert resolve_conv("EGATConv") is EGATConv
    assert resolve_conv("gatv2") is GATv2Conv
    assert resolve_conv("GATv2Conv") is GATv2Conv
    assert resolve_conv("transformer") is TransformerConv
    assert resolve_conv("torch_geometric.nn.GATv2Conv") is GATv2Conv
    assert resolve_conv("lasil_pyg.models.egat.EGATConv") is EGATConv
    assert resolve_conv(GATv2Conv) is GATv2Conv
    for bad in ("nope", "torch_geometric.nn.NoSuchConv", "math.pi"):
        with pytest.raises(ValueError, match="conv"):
            resolve_conv(bad)


@pytest.mark.parametrize("conv,kwargs", [("egat", {}), ("egat", {"heads": 4}),
                                         ("gatv2", {"heads": 2}), ("transformer", {}),
                                         ("torch_geometric.nn.GATv2Conv", {"concat": False,
                                                                            "heads": 2})])
def test_egat_network(conv, kwargs):
    x, ei, ea = tiny_graph()
    net = EGAT(8, 16, 5, edge_dim=3, num_layers=2, conv=conv, conv_kwargs=kwargs, norm=True)
    out = net(x, ei, ea)
    assert out.shape == (5, 5)
    out.sum().backward()
    assert all(p.grad is not None for p in net.parameters() if p.requires_grad)
    assert "num_layers=2" in repr(net)


def test_egat_network_errors_and_mlp_only():
    with pytest.raises(ValueError, match="divisible"):
        EGAT(8, 10, 5, edge_dim=3, conv_kwargs={"heads": 3})
    x, ei, ea = tiny_graph()
    net = EGAT(8, 16, 5, edge_dim=3, num_layers=0)
    assert torch.allclose(net(x, ei, ea)[:2], net(x[:2], ei[:, :0], ea[:0]))


@pytest.mark.parametrize("heads", [1, 2])
def test_fused_aggregation_matches_propagate(heads):
    """The fused node-level path equals PyG's edge-level propagate/message path."""
    x, ei, ea = tiny_graph()
    order = torch.argsort(ei[1], stable=True)  # scene graphs are sorted by target
    ei, ea = ei[:, order], ea[order]
    conv = EGATConv(8, 4, edge_dim=3, heads=heads)
    x.requires_grad_(True)
    fused = conv(x, ei, ea)
    (g_fused,) = torch.autograd.grad(fused.sum(), x)
    conv.fused = False
    ref = conv(x, ei, ea)
    (g_ref,) = torch.autograd.grad(ref.sum(), x)
    assert torch.allclose(fused, ref, atol=1e-5)
    assert torch.allclose(g_fused, g_ref, atol=1e-5)
    conv.fused = True
    with torch.inference_mode():
        assert torch.allclose(conv(x.detach(), ei, ea), ref.detach(), atol=1e-5)


def test_egatconv_gradcheck_sorted_single_head():
    """The CSR aggregation (single head, target-sorted edges) has its own backward."""
    x, ei, ea = tiny_graph(dtype=torch.float64)
    order = torch.argsort(ei[1], stable=True)
    ei, ea = ei[:, order], ea[order]
    conv = EGATConv(8, 3, edge_dim=3, heads=1).double()
    x.requires_grad_()
    ea.requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: conv(a, ei, b), (x, ea))
