"""The three neural networks: Gaussian policy, context-conditioned VAE, naive VAE."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_scene import build, random_arrays, transform
from torch.distributions import MultivariateNormal
from torch_geometric.data import Batch

from lasil_pyg.models import NETWORK_PRESETS, ContextConditionedVAE, GaussianPolicy, NaiveVAE
from lasil_pyg.scene import SceneConfig, scene_from_period

HIDDEN = 32


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Tiny graphs: intra-op threads only add contention on a loaded 2-core machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make(kind: str, conv: str = "egat", **kw):
    torch.manual_seed(0)
    cls = {"policy": GaussianPolicy, "vae": ContextConditionedVAE, "naive": NaiveVAE}[kind]
    return cls(hidden=HIDDEN, conv=conv, **kw).eval()


def outputs(model, data) -> list[torch.Tensor]:
    """Every deterministic output of a model on a scene (frame-relative quantities)."""
    with torch.no_grad():
        if isinstance(model, GaussianPolicy):
            return list(model(data))
        mu, logvar = model.encode(data)
        return [mu, logvar, *model.decode(mu, data)]


def random_tril(shape, g):
    L = torch.randn(*shape, 2, 2, generator=g, dtype=torch.float64).tril()
    d = torch.rand(*shape, 2, generator=g, dtype=torch.float64) + 0.2
    return L - torch.diag_embed(torch.diagonal(L, dim1=-2, dim2=-1)) + torch.diag_embed(d)


# ------------------------------------------------------------------------- the policy
def test_policy_nll_equals_multivariate_normal():
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(7, 10, 2, generator=g, dtype=torch.float64)
    L = random_tril((7, 10), g)
    target = mean + torch.randn(7, 10, 2, generator=g, dtype=torch.float64) * 2
    mask = torch.rand(7, 10, generator=g) > 0.3
    ref = -MultivariateNormal(mean, scale_tril=L).log_prob(target)[mask].mean()
    assert torch.allclose(GaussianPolicy.nll(mean, L, target, mask), ref, atol=1e-10)
    full = torch.ones(7, 10, dtype=torch.bool)
    ref_full = -MultivariateNormal(mean, scale_tril=L).log_prob(target).mean()
    assert torch.allclose(GaussianPolicy.nll(mean, L, target, full), ref_full, atol=1e-10)
    # masked targets (even NaN) are ignored; no valid pair -> 0
    junk = target.clone()
    junk[~mask] = float("nan")
    assert torch.allclose(GaussianPolicy.nll(mean, L, junk, mask), ref, atol=1e-10)
    assert GaussianPolicy.nll(mean, L, target, torch.zeros_like(mask)) == 0


def test_policy_outputs_and_sampling(toy):
    period, _ = toy
    data = scene_from_period(period, 120, SceneConfig())
    pol = make("policy", min_std=0.05)
    mean, L = pol(data)
    n = data.num_nodes
    assert mean.shape == (n, 10, 2) and L.shape == (n, 10, 2, 2)
    assert torch.all(L[..., 0, 1] == 0)
    assert torch.all(torch.diagonal(L, dim1=-2, dim2=-1) >= 0.05 - 1e-6)
    s = GaussianPolicy.sample(mean, L, 4, generator=torch.Generator().manual_seed(1))
    assert s.shape == (4, n, 10, 2)
    s2 = GaussianPolicy.sample(mean, L, 4, generator=torch.Generator().manual_seed(1))
    assert torch.equal(s, s2)
    # empirical moments of many samples match mean and L L^T
    m0, L0 = mean[:2, :3].detach().double(), L[:2, :3].detach().double()
    big = GaussianPolicy.sample(m0, L0, 40_000, generator=torch.Generator().manual_seed(2))
    assert torch.allclose(big.mean(0), m0, atol=0.05 * L0.abs().max().item() + 1e-3)
    d = big - m0
    cov = torch.einsum("k...i,k...j->...ij", d, d) / len(big)
    assert torch.allclose(cov, L0 @ L0.transpose(-1, -2), rtol=0.05, atol=0.03 * cov.abs().max())
    loss = GaussianPolicy.nll(mean, L, data.future, data.future_mask)
    loss.backward()
    assert torch.isfinite(loss)


# ------------------------------------------------------------------ shared properties
KINDS = [("policy", "egat"), ("vae", "egat"), ("naive", "egat"), ("policy", "gatv2"),
         ("vae", "transformer")]


@pytest.mark.parametrize("kind,conv", KINDS)
def test_rigid_motion_invariance_of_outputs(kind, conv):
    model = make(kind, conv)
    arr = random_arrays(40, seed=11)
    a = build(arr)
    b = build(transform(arr, -2.1, (3500.0, 1250.0)))
    for u, v in zip(outputs(model, a), outputs(model, b)):
        assert torch.allclose(u, v, atol=1e-3, rtol=1e-3)


@pytest.mark.parametrize("kind,conv", KINDS)
def test_permutation_equivariance_of_outputs(kind, conv):
    model = make(kind, conv)
    arr = random_arrays(40, seed=12)
    perm = np.random.default_rng(1).permutation(40)
    a = build(arr)
    b = build({k: v[perm] for k, v in arr.items()})
    for u, v in zip(outputs(model, a), outputs(model, b)):
        assert torch.allclose(u[perm], v, atol=1e-5)


@pytest.mark.parametrize("kind,conv", KINDS)
def test_batch_equals_scenes_alone(kind, conv):
    model = make(kind, conv)
    a, b = build(random_arrays(25, seed=13)), build(random_arrays(17, seed=14))
    batch = Batch.from_data_list([a, b])
    joint = outputs(model, batch)
    for u, sa, sb in zip(joint, outputs(model, a), outputs(model, b)):
        assert torch.allclose(u, torch.cat([sa, sb]), atol=1e-5)


@pytest.mark.parametrize("kind", ["policy", "vae", "naive"])
def test_masks_are_honoured(kind):
    model = make(kind)
    data = build(random_arrays(20, seed=15))
    assert not data.past_mask.all() and not data.future_mask.all()
    junk = data.clone()
    junk.past = data.past + 100.0 * (~data.past_mask).unsqueeze(-1)  # garbage where unobserved
    for u, v in zip(outputs(model, data), outputs(model, junk)):
        assert torch.allclose(u, v)
    if kind == "policy":
        mean, L = model(data)
        target = data.future + 50.0 * (~data.future_mask).unsqueeze(-1)
        assert torch.allclose(GaussianPolicy.nll(mean, L, target, data.future_mask),
                              GaussianPolicy.nll(mean, L, data.future, data.future_mask))
    else:
        torch.manual_seed(0)
        la = model.loss(data)
        torch.manual_seed(0)
        lb = model.loss(junk)
        for key in la:
            assert torch.allclose(la[key], lb[key]), key


def test_replacement_past_is_used():
    data = build(random_arrays(10, seed=16))
    pol = make("policy")
    other = data.past * 0.5
    assert not torch.allclose(pol(data)[0], pol(data, past=other)[0])
    shifted = data.clone()
    shifted.past = other
    assert torch.allclose(pol(data, past=other)[0], pol(shifted)[0])


# --------------------------------------------------------------------------- the VAEs
@pytest.mark.parametrize("kind", ["vae", "naive"])
def test_vae_loss_and_augment(kind, toy):
    period, _ = toy
    data = scene_from_period(period, 120, SceneConfig())
    vae = make(kind)
    mu, logvar = vae.encode(data)
    assert mu.shape == logvar.shape == (data.num_nodes, 8)
    mean, log_std = vae.decode(mu, data)
    assert mean.shape == log_std.shape == (data.num_nodes, 10, 2)
    losses = vae.loss(data)
    assert {"recon_nll", "kl"} <= set(losses) and all(v.dim() == 0 for v in losses.values())
    assert losses["kl"] >= 0
    (losses["recon_nll"] + losses["kl"]).backward()
    vae.train()
    aug = vae.augment(data, generator=torch.Generator().manual_seed(0))
    assert aug.shape == data.past.shape and not aug.requires_grad
    assert torch.all(aug[~data.past_mask] == 0)
    again = vae.augment(data, generator=torch.Generator().manual_seed(0))
    assert torch.equal(aug, again)
    other = vae.augment(data, generator=torch.Generator().manual_seed(1))
    assert not torch.equal(aug, other)
    assert vae.augment(data, sample_decoder=True).shape == aug.shape
    # explicit past / mask arguments
    m2 = data.past_mask.clone()
    m2[:, 0] = False
    l2 = vae.loss(data, past=data.past * 1.1, past_mask=m2)
    assert torch.isfinite(l2["recon_nll"])


def test_kl_matches_torch_distributions():
    from lasil_pyg.models.vae import kl_std_normal

    mu, logvar = torch.randn(6, 8, dtype=torch.float64), torch.randn(6, 8, dtype=torch.float64)
    q = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    p = torch.distributions.Normal(torch.zeros_like(mu), torch.ones_like(mu))
    ref = torch.distributions.kl_divergence(q, p).sum(-1)
    assert torch.allclose(kl_std_normal(mu, logvar), ref)


def test_empty_scene():
    empty = build({k: v[:0] for k, v in random_arrays(3).items()})
    pol, vae = make("policy"), make("vae")
    mean, L = pol(empty)
    assert mean.shape == (0, 10, 2) and L.shape == (0, 10, 2, 2)
    assert GaussianPolicy.nll(mean, L, empty.future, empty.future_mask) == 0
    assert vae.augment(empty).shape == (0, 10, 2)
    assert all(v == 0 for v in vae.loss(empty).values())


def test_presets():
    assert NETWORK_PRESETS["paper"] == {"hidden": 512, "num_layers": 1, "latent_dim": 8}
    cpu = NETWORK_PRESETS["cpu"]
    pol = GaussianPolicy(hidden=cpu["hidden"], num_layers=cpu["num_layers"])
    assert pol.net.hidden == 128


# --------------------------------------------------------------------- overfit smoke
@pytest.mark.slow
@pytest.mark.parametrize("kind,conv", [("policy", "egat"), ("vae", "egat"), ("naive", "egat"),
                                       ("policy", "gatv2")])
def test_overfit_tiny_set(kind, conv, toy):
    period, _ = toy
    cfg = SceneConfig(origin_noise_std=0.5)
    g = torch.Generator().manual_seed(0)
    batch = Batch.from_data_list([scene_from_period(period, s, cfg, generator=g)
                                  for s in (100, 130, 160)])
    model = make(kind, conv).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)

    def loss_fn():
        if kind == "policy":
            mean, L = model(batch)
            return GaussianPolicy.nll(mean, L, batch.future, batch.future_mask)
        parts = model.loss(batch, generator=torch.Generator().manual_seed(0))
        return parts["recon_nll"] + parts["kl"]

    first = loss_fn().item()
    for _ in range(150):
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
    last = loss_fn().item()
    assert last < first - 0.5 * abs(first) or last < first - 5.0, (first, last)
    if kind == "policy":  # the fitted mean approaches the targets (~3 m at the start)
        mean, _ = model(batch)
        err = (mean - batch.future).norm(dim=-1)[batch.future_mask].mean()
        assert err < 1.5, err
