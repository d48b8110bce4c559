"""Train a small occupancy model of your own on a bivo cache with Lightning.

The model predicts the true occupancy (gt_ogm) of the cells the ego cannot see from the road
raster and the observed grid: a three-layer CNN, per-cell binary cross-entropy on hidden cells.

    python examples/train_occupancy.py CACHE.zarr [--epochs 1] [--max-batches 20]
"""

from __future__ import annotations

import argparse

import lightning as L
import torch
from torch import nn
from torch.nn import functional as F
from torch.utils.data import DataLoader

from bivo.data.datasets import ChunkBlockSampler, FrameDataset, collate


class HiddenOccupancy(L.LightningModule):
    def __init__(self, road_channels: int, lr: float = 1e-3) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.net = nn.Sequential(nn.Conv2d(road_channels + 2, 16, 3, padding=1), nn.ReLU(),
                                 nn.Conv2d(16, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 1, 1))

    def forward(self, batch: dict) -> torch.Tensor:
        obs = batch["obs_ogm"]
        x = torch.cat([batch["road"].float(), (obs == 1).float()[:, None], (obs == 2).float()[:, None]], 1)
        return self.net(x)[:, 0]

    def _loss(self, batch: dict) -> torch.Tensor:
        hidden = batch["obs_ogm"] == 2
        return F.binary_cross_entropy_with_logits(self(batch)[hidden], batch["gt_ogm"][hidden].float())

    def training_step(self, batch: dict, _: int) -> torch.Tensor:
        loss = self._loss(batch)
        self.log("train_bce", loss, prog_bar=True, batch_size=len(batch["obs_ogm"]))
        return loss

    def validation_step(self, batch: dict, _: int) -> None:
        self.log("val_bce", self._loss(batch), prog_bar=True, batch_size=len(batch["obs_ogm"]))

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cache")
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--max-batches", type=int, default=20, help="training batches per epoch (0: all)")
    ap.add_argument("--out", default="runs/example-occupancy")
    args = ap.parse_args()

    fields = ["obs_ogm", "gt_ogm", "road"]
    train = FrameDataset(args.cache, split="train", fields=fields)
    val = FrameDataset(args.cache, split="val", fields=fields)
    loaders = [DataLoader(train, batch_size=32, sampler=ChunkBlockSampler(train.block_ids(), seed=0),
                          collate_fn=collate),
               DataLoader(val, batch_size=32, collate_fn=collate)]
    model = HiddenOccupancy(len(train.road_channels))
    trainer = L.Trainer(max_epochs=args.epochs, limit_train_batches=args.max_batches or 1.0,
                        limit_val_batches=max(1, args.max_batches // 4) if args.max_batches else 1.0,
                        default_root_dir=args.out, accelerator="auto", devices=1, enable_model_summary=False)
    trainer.fit(model, *loaders)
    print(f"val_bce {trainer.callback_metrics['val_bce']:.4f}; logs and checkpoints under {trainer.log_dir}")


if __name__ == "__main__":
    main()
