"""benchmarks/bench_training.py's matmul FLOP count (``--count-flops``) counts what a step
multiplies: dense products as 2 m k n, a sparse operand by its non-zeros, only in the step it
was asked for."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import lightning.pytorch as pl
import torch
from torch.utils.data import DataLoader, TensorDataset

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("bench_training",
                                                  ROOT / "benchmarks" / "bench_training.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _TwoLinears(pl.LightningModule):
    """x [B, 8] -> Linear(8, 6) -> sparse [B, B] aggregation -> Linear(6, 3)."""

    def __init__(self, adjacency: torch.Tensor):
        super().__init__()
        self.a = torch.nn.Linear(8, 6)
        self.b = torch.nn.Linear(6, 3)
        self.adjacency = adjacency

    def training_step(self, batch, batch_idx):
        (x,) = batch
        h = torch.sparse.mm(self.adjacency, self.a(x))
        return self.b(h).square().mean()

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_matmul_flops_of_one_step(tmp_path):
    bt = _load()
    B = 16
    dense_adj = torch.eye(B) + torch.diag(torch.ones(B - 1), 1)  # 2B - 1 non-zeros
    model = _TwoLinears(dense_adj.to_sparse_csr())
    counter = bt.MatmulFlops(at_step=1)
    loader = DataLoader(TensorDataset(torch.randn(3 * B, 8)), batch_size=B)
    trainer = pl.Trainer(max_steps=3, accelerator="cpu", logger=False,
                         enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, callbacks=[counter],
                         default_root_dir=tmp_path)
    trainer.fit(model, loader)
    # forward: a (B x 8 x 6), b (B x 6 x 3); backward: both weight grads, b's input grad
    # (a's input, the data, needs none)
    dense = 2 * B * (8 * 6 + 6 * 3) + 2 * B * (8 * 6 + 6 * 3) + 2 * B * 3 * 6
    assert counter.dense == dense
    # the aggregation forward, and its backward towards a's output: 2 nnz n each
    assert counter.sparse == 2 * (2 * B - 1) * 6 * 2
    assert counter._mode is not None  # it counted (one step, then left the mode)


def test_sgemm_rate_is_positive_and_finite():
    rate = _load().sgemm_gflops(threads=1, m=64, k=32, n=32, repeats=3)
    assert 0 < rate < 1e6
