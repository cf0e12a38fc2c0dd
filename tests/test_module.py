"""LASILModule: the three variants' losses, overfitting, determinism, checkpoint checks."""

from __future__ import annotations

import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import Callback

from lasil_pyg.datamodules.pneuma import PneumaDataModule, make_toy_cache
from lasil_pyg.models.lasil_module import LASILModule

TINY = dict(hidden=32, buffer_capacity=50, learner_batch_size=2)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return make_toy_cache(tmp_path_factory.mktemp("cache"), n_train=1, n_test=1, n_vehicles=20,
                          n_total_steps=100)


def _batch(cache_dir, module, n=3, seed=0):
    torch.manual_seed(seed)
    dm = PneumaDataModule(str(cache_dir), batch_size=n, crop_radius=40.0, max_agents=12)
    dm.scene_cfg = module.scene_cfg
    dm.setup("fit")
    return next(iter(dm.train_dataloader())), dm


@pytest.mark.parametrize("variant", ["lasil", "bc", "naive_vae"])
def test_variants_loss_finite_and_overfits(cache_dir, variant):
    torch.manual_seed(0)
    m = LASILModule(variant=variant, lr=3e-3, **TINY)
    batch, _ = _batch(cache_dir, m)
    assert (m.vae is None) == (variant == "bc")
    # learner term: a learner batch built from expert scenes (the buffer stores no future)
    m.learner_buffer.add(batch.to_data_list())
    learner = m.learner_buffer.sample(2, torch.Generator().manual_seed(0))
    opt = m.configure_optimizers()
    first = None
    for _ in range(30):
        out = m.compute_losses(batch, learner if m.uses_learner else None)
        assert torch.isfinite(out["loss"]), out
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        first = float(out["loss"].detach()) if first is None else first
    last = float(m.compute_losses(batch, learner if m.uses_learner else None)["loss"])
    assert last < first
    if variant != "bc":
        assert {"vae_expert_recon", "vae_expert_kl", "vae_learner_recon",
                "vae_learner_kl"} <= set(out)
    # the policy only sees detached augmented pasts: policy loss gives no VAE gradient
    if m.vae is not None:
        m.zero_grad()
        m.compute_losses(batch)["policy_nll"].backward()
        assert all(p.grad is None or not p.grad.any() for p in m.vae.parameters())


def test_policy_input_augments_and_reperturbs(cache_dir):
    torch.manual_seed(0)
    m = LASILModule(variant="lasil", origin_noise_std=1.0, **TINY)
    batch, _ = _batch(cache_dir, m)
    x = m.policy_input(batch)
    assert not torch.allclose(x.origin, batch.origin)
    assert not torch.allclose(x.past, batch.past)
    clean = m.policy_input(batch, augment=False, noise=False)
    assert clean is batch
    bc = LASILModule(variant="bc", origin_noise_std=0.0, **TINY)
    assert bc.policy_input(batch) is batch


class _Losses(Callback):
    def __init__(self):
        self.losses = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append(float(outputs["loss"]))


def _fit_losses(cache_dir, seed, steps=6):
    pl.seed_everything(seed, workers=True)
    m = LASILModule(variant="bc", **TINY)
    dm = PneumaDataModule(str(cache_dir), batch_size=2, crop_radius=40.0, max_agents=10,
                          val_max_scenes=2)
    rec = _Losses()
    t = pl.Trainer(max_steps=steps, accelerator="cpu", logger=False, enable_checkpointing=False,
                   callbacks=[rec], limit_val_batches=0, enable_progress_bar=False,
                   enable_model_summary=False)
    t.fit(m, dm)
    return rec.losses


def test_same_seed_same_first_losses(cache_dir):
    a = _fit_losses(cache_dir, 7)
    b = _fit_losses(cache_dir, 7)
    assert len(a) == 6 and a == b
    assert _fit_losses(cache_dir, 8) != a


def test_checkpoint_round_trip_and_mismatch(cache_dir, tmp_path):
    m = LASILModule(variant="lasil", project=False, lqr=True, sample=False, **TINY)
    batch, _ = _batch(cache_dir, m)
    m.learner_buffer.add(batch.to_data_list())
    t = pl.Trainer(accelerator="cpu", logger=False, max_steps=0, enable_progress_bar=False,
                   enable_model_summary=False)
    t.strategy.connect(m)
    path = tmp_path / "m.ckpt"
    t.save_checkpoint(path)
    loaded = LASILModule.load_from_checkpoint(path, map_location="cpu")
    assert loaded.variant == "lasil" and loaded.scene_cfg == m.scene_cfg
    assert loaded.sim_cfg.project is False and loaded.sim_cfg.sample is False
    assert len(loaded.learner_buffer) == len(m.learner_buffer)
    for a, b in zip(loaded.policy.parameters(), m.policy.parameters()):
        assert torch.equal(a, b)
    ckpt = torch.load(path, weights_only=True)
    assert ckpt["lasil_pyg"]["feature_layout"]["version"] >= 1
    other = LASILModule(variant="bc", **TINY)
    with pytest.raises(ValueError, match="variant 'lasil'.*variant 'bc'"):
        other.on_load_checkpoint(ckpt)
    wide = LASILModule(variant="lasil", hidden=48, buffer_capacity=5)
    with pytest.raises(ValueError, match="hidden"):
        wide.on_load_checkpoint(ckpt)
    ckpt["lasil_pyg"]["feature_layout"]["version"] = 99
    with pytest.raises(ValueError, match="feature layout mismatch"):
        m.on_load_checkpoint(ckpt)
    with pytest.raises(ValueError, match="not a lasil-pyg"):
        m.on_load_checkpoint({})


def test_bad_hparams():
    with pytest.raises(ValueError, match="variant"):
        LASILModule(variant="gail")
    with pytest.raises(ValueError, match="origin_noise_std"):
        LASILModule(variant="bc", origin_noise_std=-1.0)


def test_augment_prob_zero_gives_recorded_past():
    """augment_prob=0: the policy sees the recorded past (only the origin is re-drawn)."""
    from lasil_pyg.data.toy import make_toy_period
    from lasil_pyg.scene import SceneConfig, scene_from_period

    period, _ = make_toy_period(n_vehicles=12, n_total_steps=80)
    scene = scene_from_period(period, 40, SceneConfig())
    torch.manual_seed(0)
    none = LASILModule(variant="lasil", hidden=16, origin_noise_std=0.0, augment_prob=0.0)
    out = none.policy_input(scene)
    assert torch.equal(out.past, scene.past)
    full = LASILModule(variant="lasil", hidden=16, origin_noise_std=0.0, augment_prob=1.0)
    assert not torch.allclose(full.policy_input(scene).past, scene.past)
    with pytest.raises(ValueError, match="augment_prob"):
        LASILModule(variant="lasil", hidden=16, augment_prob=1.5)


def test_variants_are_a_registry():
    from lasil_pyg.models.lasil_module import VARIANTS, Variant, register_variant
    from lasil_pyg.models.vae import ContextConditionedVAE, NaiveVAE

    assert VARIANTS["lasil"].vae is ContextConditionedVAE and VARIANTS["bc"].vae is None
    assert VARIANTS["naive_vae"].vae is NaiveVAE
    register_variant("lasil_copy", Variant(ContextConditionedVAE, label="copy"))
    try:
        m = LASILModule(variant="lasil_copy", hidden=16)
        assert isinstance(m.vae, ContextConditionedVAE) and m.uses_learner
        assert m.variant == "lasil_copy" and m.variant_spec.label == "copy"
    finally:
        VARIANTS.pop("lasil_copy")
    with pytest.raises(ValueError, match="already registered"):
        register_variant("bc", Variant(NaiveVAE))
    with pytest.raises(ValueError, match="model.variant must be one of"):
        LASILModule(variant="lasil_copy")


def test_checkpoint_names_its_module_and_refuses_another(tmp_path):
    m = LASILModule(variant="bc", **TINY)
    ckpt = {"hyper_parameters": dict(m.hparams)}
    m.on_save_checkpoint(ckpt)
    meta = ckpt["lasil_pyg"]
    assert meta["module"] == "lasil" and meta["variant"] == "bc"
    assert meta["class_path"] == "lasil_pyg.models.lasil_module.LASILModule"
    m.on_load_checkpoint(ckpt)
    meta["module"] = "rl"
    with pytest.raises(ValueError, match="another training module"):
        m.on_load_checkpoint(ckpt)


def test_fit_refuses_a_data_module_with_other_scene_settings(cache_dir):
    m = LASILModule(variant="bc", n_past=8, **TINY)
    dm = PneumaDataModule(str(cache_dir), batch_size=2, crop_radius=40.0, max_agents=10)
    t = pl.Trainer(accelerator="cpu", logger=False, max_steps=1, enable_progress_bar=False,
                   enable_model_summary=False, enable_checkpointing=False)
    with pytest.raises(ValueError, match="n_past: data 10 vs model 8"):
        t.fit(m, datamodule=dm)


@pytest.mark.parametrize("precision", ["bf16-mixed", "bf16-true", "32-true"])
def test_bf16_on_a_cpu_without_native_bfloat16_warns(monkeypatch, recwarn, precision):
    """A bf16 precision on a CPU whose bfloat16 matmuls are emulated (~100x slower than
    float32 on an AVX2 machine) warns at setup; float32, or a CPU with native bf16, does not."""
    from lasil_pyg.models import lasil_module

    trainer = pl.Trainer(accelerator="cpu", precision=precision, logger=False,
                         enable_checkpointing=False, enable_progress_bar=False)
    for native in (False, True):
        monkeypatch.setattr(lasil_module, "_cpu_has_native_bf16", lambda native=native: native)
        recwarn.clear()
        lasil_module.warn_slow_precision(trainer)
        slow = [w for w in recwarn if "bfloat16 matmuls" in str(w.message)]
        assert len(slow) == (1 if precision.startswith("bf16") and not native else 0)
    monkeypatch.setattr(lasil_module, "_cpu_has_native_bf16", lambda: False)
    model = LASILModule(variant="bc", hidden=16)
    monkeypatch.setattr(LASILModule, "trainer", property(lambda self: trainer))
    recwarn.clear()
    model.setup("fit")  # no data module: only the precision check has anything to say
    assert sum("bfloat16 matmuls" in str(w.message) for w in recwarn) == (
        1 if precision.startswith("bf16") else 0)
