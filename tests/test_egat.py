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


# ------------------------------------------------------------------ PyG-grade behaviour
def sorted_graph(n: int = 40, e: int = 200, seed: int = 0, dtype=torch.float32):
    """A random graph with edges sorted by target, as scene graphs are (the CSR path)."""
    g = torch.Generator().manual_seed(seed)
    dst = torch.sort(torch.randint(0, n, (e,), generator=g)).values
    src = torch.randint(0, n, (e,), generator=g)
    x = torch.randn(n, 8, generator=g, dtype=dtype)
    ea = torch.randn(e, 3, generator=g, dtype=dtype)
    return x, torch.stack([src, dst]), ea


def test_egatconv_lives_in_its_own_module():
    from lasil_pyg.models import EGATConv as exported
    from lasil_pyg.models.egat_conv import EGATConv as own

    assert EGATConv is own is exported
    assert EGATConv.__module__ == "lasil_pyg.models.egat_conv"


def test_egatconv_state_dict_layout_unchanged():
    """Same parameter names and shapes as before the move: old checkpoints load strictly."""
    conv = EGATConv(8, 4, edge_dim=3, heads=2, residual=True)
    old_layout = {"att_dst": (1, 2, 8), "att_src": (1, 2, 8), "att_edge": (1, 2, 3),
                  "bias": (8,), "lin_dst.weight": (8, 8), "lin_src.weight": (8, 8),
                  "lin_edge.weight": (8, 3), "res.weight": (8, 8)}
    assert {k: tuple(v.shape) for k, v in conv.state_dict().items()} == old_layout
    g = torch.Generator().manual_seed(1)
    old_state = {k: torch.randn(shape, generator=g) for k, shape in old_layout.items()}
    conv.load_state_dict(old_state, strict=True)
    x, ei, ea = tiny_graph()
    fresh = EGATConv(8, 4, edge_dim=3, heads=2, residual=True)
    fresh.load_state_dict(old_state, strict=True)
    assert torch.equal(conv(x, ei, ea), fresh(x, ei, ea))


@pytest.mark.parametrize("heads", [1, 2])
@pytest.mark.parametrize("sort", [True, False])
def test_fused_and_csr_match_propagate_with_gradients(heads, sort):
    """Default path (node-level rewrite, CSR product for one head on sorted edges), the
    scatter variant (csr=False) and PyG's propagate (fused=False): same outputs, same
    gradients w.r.t. inputs, edge features and every parameter."""
    x, ei, ea = sorted_graph(dtype=torch.float64)
    if not sort:
        perm = torch.randperm(ei.size(1), generator=torch.Generator().manual_seed(3))
        ei, ea = ei[:, perm], ea[perm]
    ref = EGATConv(8, 4, edge_dim=3, heads=heads, residual=True).double()
    results = []
    for kw in ({}, {"csr": False}, {"fused": False}):
        conv = EGATConv(8, 4, edge_dim=3, heads=heads, residual=True, **kw).double()
        conv.load_state_dict(ref.state_dict())
        xg, eag = x.clone().requires_grad_(), ea.clone().requires_grad_()
        out = conv(xg, ei, eag)
        grads = torch.autograd.grad((out ** 2).sum(), [xg, eag, *conv.parameters()])
        results.append((out, grads))
    for out, grads in results[1:]:
        assert torch.allclose(out, results[0][0], atol=1e-10)
        for g, g0 in zip(grads, results[0][1]):
            assert torch.allclose(g, g0, atol=1e-9)


def test_egatconv_gradcheck_single_head_unsorted():
    """One head on edges not sorted by target: the scatter fallback of the CSR path."""
    x, ei, ea = tiny_graph(dtype=torch.float64)
    assert not bool((ei[1, 1:] >= ei[1, :-1]).all())
    conv = EGATConv(8, 3, edge_dim=3).double()
    x.requires_grad_()
    ea.requires_grad_()
    assert torch.autograd.gradcheck(lambda a, b: conv(a, ei, b), (x, ea))


def test_egatconv_reset_parameters():
    conv = EGATConv(8, 4, edge_dim=3, heads=2, residual=True)
    with torch.no_grad():
        conv.bias.fill_(1.0)
    before = {k: v.clone() for k, v in conv.state_dict().items()}
    conv.reset_parameters()
    for k, v in conv.state_dict().items():
        if k == "bias":
            assert torch.equal(v, torch.zeros_like(v))
        else:
            assert not torch.equal(v, before[k]), k
    lazy = EGATConv(-1, 4, edge_dim=-1)
    lazy.reset_parameters()  # nothing to draw yet: no error
    x, ei, ea = tiny_graph()
    lazy(x, ei, ea)
    w = lazy.att_src.clone()
    lazy.reset_parameters()
    assert lazy.att_src.shape == (1, 1, 8) and not torch.equal(w, lazy.att_src)


def test_egatconv_lazy_channels():
    """-1 input channels / edge_dim are sized by the first call; results equal the sized
    layer with the same weights; a state dict loads into a lazy layer."""
    x, ei, ea = tiny_graph()
    lazy = EGATConv(-1, 4, edge_dim=-1, heads=2, residual=True)
    assert str(lazy) == "EGATConv(-1, 4, edge_dim=-1, heads=2)"
    out = lazy(x, ei, edge_attr=ea)
    assert out.shape == (5, 8) and lazy.att_src.shape == (1, 2, 8)
    assert lazy.att_edge.shape == (1, 2, 3) and lazy.lin_edge.weight.shape == (8, 3)
    assert len(lazy._forward_pre_hooks) == 0  # the sizing hook removed itself
    sized = EGATConv(8, 4, edge_dim=3, heads=2, residual=True)
    sized.load_state_dict(lazy.state_dict())
    assert torch.equal(sized(x, ei, ea), out)
    reloaded = EGATConv(-1, 4, edge_dim=-1, heads=2, residual=True)
    reloaded.load_state_dict(sized.state_dict())
    assert torch.equal(reloaded(x, ei, ea), out)
    # bipartite, lazily sized per side
    bip = EGATConv((-1, -1), 4, edge_dim=3)
    assert bip((x, torch.randn(5, 6)), ei, ea).shape == (5, 4)
    assert bip.att_src.shape == (1, 1, 8) and bip.att_dst.shape == (1, 1, 6)


def test_egatconv_to_hetero():
    """torch_geometric.nn.to_hetero: one lazily sized EGATConv per edge type, summed."""
    from torch_geometric.data import HeteroData
    from torch_geometric.nn import to_hetero

    class OneLayer(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = EGATConv((-1, -1), 16, edge_dim=2)

        def forward(self, x, edge_index, edge_attr):
            return self.conv(x, edge_index, edge_attr)

    class TwoLayers(OneLayer):
        def __init__(self):
            super().__init__()
            self.conv2 = EGATConv((-1, -1), 4, edge_dim=2, heads=2, concat=False)

        def forward(self, x, edge_index, edge_attr):
            return self.conv2(self.conv(x, edge_index, edge_attr).relu(), edge_index, edge_attr)

    g = torch.Generator().manual_seed(0)
    data = HeteroData()
    data["car"].x = torch.randn(6, 5, generator=g)
    data["ped"].x = torch.randn(4, 3, generator=g)
    sizes = {("car", "near", "car"): (6, 6), ("ped", "near", "car"): (4, 6),
             ("car", "near", "ped"): (6, 4)}
    for et, (ns, nd) in sizes.items():
        data[et].edge_index = torch.stack([torch.randint(0, ns, (12,), generator=g),
                                           torch.randint(0, nd, (12,), generator=g)])
        data[et].edge_attr = torch.randn(12, 2, generator=g)
    x, ei, ea = data.x_dict, data.edge_index_dict, data.edge_attr_dict

    torch.manual_seed(0)
    model = to_hetero(TwoLayers(), data.metadata(), aggr="sum")
    out = model(x, ei, ea)
    assert out["car"].shape == (6, 4) and out["ped"].shape == (4, 4)
    sum(o.sum() for o in out.values()).backward()
    assert all(p.grad is not None for p in model.parameters())

    model = to_hetero(OneLayer(), data.metadata(), aggr="sum")
    out = model(x, ei, ea)
    convs = model.conv
    assert convs["car__near__car"].att_src.shape == (1, 1, 5)
    assert convs["ped__near__car"].att_src.shape == (1, 1, 3)
    cc, pc = ("car", "near", "car"), ("ped", "near", "car")
    expect = (convs["car__near__car"]((x["car"], x["car"]), ei[cc], ea[cc])
              + convs["ped__near__car"]((x["ped"], x["car"]), ei[pc], ea[pc]))
    assert torch.allclose(out["car"], expect, atol=1e-6)


def compiled_vs_eager(backend: str, heads: int):
    x, ei, ea = sorted_graph()
    torch.manual_seed(0)
    conv = EGATConv(8, 4, edge_dim=3, heads=heads)
    compiled = torch.compile(conv, fullgraph=True, backend=backend)
    xe, xc = x.clone().requires_grad_(), x.clone().requires_grad_()
    out_e, out_c = conv(xe, ei, ea), compiled(xc, ei, ea)
    assert torch.allclose(out_c, out_e, atol=1e-5)
    (g_e,), (g_c,) = (torch.autograd.grad(o.square().sum(), v)
                      for o, v in ((out_e, xe), (out_c, xc)))
    assert torch.allclose(g_c, g_e, atol=1e-4)


@pytest.mark.parametrize("heads", [1, 2])
def test_egatconv_torch_compile_fullgraph_capture(heads):
    """fullgraph=True: no graph break (the CSR path's data-dependent sortedness test is
    skipped while compiling); aot_eager traces forward and backward without inductor."""
    torch._dynamo.reset()
    compiled_vs_eager("aot_eager", heads)


@pytest.mark.slow
def test_egatconv_torch_compile_inductor():
    """The default backend (inductor, ~1 min on a loaded 2-core CPU): equal to eager."""
    torch._dynamo.reset()
    compiled_vs_eager("inductor", 1)


def test_egatconv_writes_no_template_file(tmp_path):
    """PyG writes a generated ``propagate``/``edge_updater`` source file to the temporary
    folder for every MessagePassing class, once per process, and never deletes it;
    EGATConv defines both methods, so nothing is written (TorchScript alone writes them).
    Run in a fresh process with its own temporary folder."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import copy, os, pickle, tempfile
        import torch
        from lasil_pyg.models.egat import EGATConv
        tmp = tempfile.gettempdir()
        x, ei, ea = torch.randn(5, 8), torch.tensor([[0, 1, 2], [1, 2, 0]]), torch.randn(3, 3)
        for kw in ({}, {"fused": False}, {"heads": 2}):
            conv = EGATConv(8, 4, edge_dim=3, **kw)
            conv(x, ei, ea).sum().backward()
            copy.deepcopy(conv)(x, ei, ea)
            pickle.loads(pickle.dumps(conv))(x, ei, ea)
        print("EGAT", sorted(os.listdir(tmp)))
        from torch_geometric.nn import GATv2Conv
        GATv2Conv(8, 4)  # control: a PyG layer without the methods writes its files
        print("GATv2", sorted(os.listdir(tmp)))
    """)
    env = {**__import__("os").environ, "TMPDIR": str(tmp_path)}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                         text=True, timeout=300, check=True)
    lines = dict(line.split(" ", 1) for line in res.stdout.splitlines() if " " in line)
    assert lines["EGAT"] == "[]"
    assert "GATv2Conv_propagate" in lines["GATv2"]


def test_egatconv_torchscript_single_head_and_mean():
    """Scripting goes through ``__prepare_scriptable__`` (PyG's generated methods); the
    eager module keeps its own (so it still writes no file)."""
    x, ei, ea = tiny_graph()
    for conv in (EGATConv(8, 4, edge_dim=3), EGATConv(8, 4, edge_dim=3, heads=3, concat=False)):
        scripted = torch.jit.script(conv)
        assert torch.allclose(scripted(x, ei, ea), conv(x, ei, ea), atol=1e-6)
        assert "propagate" in type(conv).__dict__


def test_egatconv_seeded_initialisation_order():
    """Seeded runs reproduce: each Linear draws once when built (lin_dst, lin_src, lin_edge,
    res), then reset_parameters draws lin_dst, lin_src, att_dst, att_src, lin_edge,
    att_edge, res (as before the layer moved to its own module)."""
    from torch_geometric.nn.inits import glorot

    torch.manual_seed(0)
    conv = EGATConv(8, 4, edge_dim=3, heads=2, residual=True)
    torch.manual_seed(0)
    order = ["lin_dst.weight", "lin_src.weight", "lin_edge.weight", "res.weight",
             "lin_dst.weight", "lin_src.weight", "att_dst", "att_src", "lin_edge.weight",
             "att_edge", "res.weight"]
    expect = {}
    for name in order:
        expect[name] = torch.empty(conv.get_parameter(name).shape)
        glorot(expect[name])
    for name, value in expect.items():
        assert torch.equal(conv.get_parameter(name), value), name
