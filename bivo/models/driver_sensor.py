"""The DriverSensor: a discrete-latent CVAE that reads occupancy off a driver's motion.

"People as sensors" (Itkina et al., 2022) with the BiVO paper's change. A visible driver's
past states x (in its own frame at t) tell where obstacles ahead of it are likely to be: the
model reconstructs the driver's 20 x 30 occupancy grid M (1 m cells ahead of the front
bumper, see `bivo.data.grid.driver_grid`) through one categorical latent z of K classes:

- prior p(z | x): an LSTM over the past steps, flattened, a linear layer to K logits;
- posterior q(z | x, M): a strided convolutional encoder of M with residual blocks,
  concatenated with the prior's LSTM features, a linear layer to K logits;
- decoder p(M | z): one-hot z -> two linear layers -> transposed convolutions -> 20 x 30
  logits of independent Bernoulli cells.

Training decodes all K classes and weights the reconstruction by q exactly (no sampling).
The loss per sample, in nats (summed over cells):

    L = rec + beta * KL(q || p) - w_MI * MI_q(M; z) - w_H * (1 - beta) * H(mean_batch q)

with `rec = sum_k q_k * BCE(M, decoder(k))` (occupied cells weighted by `pos_weight`; 1 by
default so that probabilities stay calibrated for fusion, see the argument),
`MI_q = H(mean_batch q) - mean_batch H(q)`, and beta
annealed from 0 to 1 with a sigmoid. The paper writes the last term as
`+(1 - beta) H(q)` "calculated over the batch, that maximises the number of active discrete
latent classes in the beginning of training"; a loss that is minimised maximises that
entropy only with a minus sign, so bivo subtracts the entropy of the batch-averaged posterior
(see docs/models.md).

Inference (what `bivo fuse` uses) is the prior's expected grid, E_{p(z|x)}[p(M|z)], by default
(`inference="mixture"`); `inference="argmax"` decodes the prior's most likely class, as People
as Sensors do. On the synthetic data the mixture has the lower error (docs/models.md).
"""

from __future__ import annotations

import math

import lightning as L
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from bivo.errors import BivoError

# Input scaling: positions over 10 m, speeds over 10 m/s, accelerations over 3 m/s^2, so
# that the LSTM sees values of order one.
_STATE_SCALE = torch.tensor([10.0, 10.0, 1.0, 10.0, 10.0, 3.0, 3.0])


class _ResBlock(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.body = nn.Sequential(nn.ReLU(), nn.Conv2d(ch, ch, 3, padding=1), nn.ReLU(), nn.Conv2d(ch, ch, 1))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.body(x)


class DriverSensorNet(nn.Module):
    """The networks of the DriverSensor (no training logic). Grids are [B, 20, 30]."""

    def __init__(self, past_steps: int = 5, state_dim: int = 7, num_classes: int = 100, lstm_hidden: int = 32,
                 enc_channels: int = 32, dec_hidden: int = 400, grid_shape: tuple[int, int] = (20, 30)):
        super().__init__()
        self.num_classes = num_classes
        self.grid_shape = tuple(grid_shape)
        self.register_buffer("state_scale", _STATE_SCALE[:state_dim].clone())
        self.lstm = nn.LSTM(state_dim + 1, lstm_hidden, batch_first=True)
        feat = lstm_hidden * past_steps
        self.prior_head = nn.Linear(feat, num_classes)
        c = enc_channels
        self.ogm_enc = nn.Sequential(
            nn.Conv2d(1, c, 4, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c, c, 4, stride=2, padding=1), _ResBlock(c), _ResBlock(c), nn.ReLU(),
        )
        h, w = grid_shape
        enc_hw = (h // 4) * (w // 4)
        self.post_head = nn.Sequential(nn.Linear(c * enc_hw + feat, 256), nn.ReLU(), nn.Linear(256, num_classes))
        self._dec_hw = (math.ceil(h / 4), math.ceil(w / 4))
        self._dec_ch = c
        self.dec_fc = nn.Sequential(nn.Linear(num_classes, dec_hidden), nn.ReLU(), nn.Linear(dec_hidden, dec_hidden),
                                    nn.ReLU(), nn.Linear(dec_hidden, c * self._dec_hw[0] * self._dec_hw[1]))
        self.dec_conv = nn.Sequential(
            _ResBlock(c), nn.ReLU(),
            nn.ConvTranspose2d(c, c, 4, stride=2, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c, c // 2, 4, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c // 2, 1, 3, padding=1),
        )

    def past_features(self, past: Tensor, past_mask: Tensor) -> Tensor:
        """LSTM features [B, Tp * hidden] of the (scaled, masked) past states [B, Tp, 7]."""
        x = torch.where(past_mask[..., None], past / self.state_scale, torch.zeros_like(past))
        x = torch.cat([x, past_mask[..., None].to(x.dtype)], dim=-1)
        out, _ = self.lstm(x)
        return out.flatten(1)

    def prior_logits(self, past: Tensor, past_mask: Tensor) -> Tensor:
        return self.prior_head(self.past_features(past, past_mask))

    def posterior_logits(self, feats: Tensor, ogm: Tensor) -> Tensor:
        e = self.ogm_enc(ogm[:, None])
        return self.post_head(torch.cat([e.flatten(1), feats], dim=1))

    def decode_logits(self, onehot: Tensor) -> Tensor:
        """Cell logits [N, 20, 30] for latent codes [N, K] (one-hot or soft)."""
        x = self.dec_fc(onehot).view(-1, self._dec_ch, *self._dec_hw)
        y = self.dec_conv(x)[:, 0]
        h, w = self.grid_shape
        return y[:, :h, :w]

    def decode_all(self) -> Tensor:
        """Cell logits [K, 20, 30] of every class."""
        eye = torch.eye(self.num_classes, device=self.prior_head.weight.device)
        return self.decode_logits(eye)

    def forward(self, past: Tensor, past_mask: Tensor, mixture: bool = True) -> Tensor:
        """Occupancy probabilities [B, 20, 30] from the past (inference).

        mixture=True: the prior's expected grid, sum_k p(k | x) sigmoid(decoder(k)), which is
        calibrated; False: the grid of the prior's most likely class (People as Sensors).
        """
        logits = self.prior_logits(past, past_mask)
        dec = torch.sigmoid(self.decode_all())
        if mixture:
            return torch.einsum("bk,khw->bhw", torch.softmax(logits, dim=1), dec)
        return dec[logits.argmax(dim=1)]


def _entropy(p: Tensor, dim: int = -1) -> Tensor:
    return -(p * torch.log(p.clamp_min(1e-12))).sum(dim)


class DriverSensor(L.LightningModule):
    """LightningModule of the DriverSensor: the loss and its logs; `DriverSensorNet` holds the networks.

    Args:
        num_classes: K, the number of latent classes (100 in People as Sensors and BiVO).
        lr: Adam learning rate.
        pos_weight: weight of occupied cells in the reconstruction; 1 (the default) keeps the
            predicted probabilities calibrated, which evidential fusion needs; None = the
            free/occupied ratio of each batch, clipped to [1, 50] (People as Sensors' class
            balancing, which inflates P(occupied)).
        mi_weight: weight of the mutual-information term.
        entropy_weight: weight of the batch-entropy term (times 1 - beta). Both weights are
            relative to a reconstruction summed over the 600 cells: People as Sensors' 1.5
            on a cell-averaged reconstruction would be 900 here; smaller weights let the
            posterior collapse onto one class (tests/test_driver_sensor.py shows the cue
            being learnt with these defaults).
        beta_center: training fraction at which beta = 0.5 (sigmoid annealing 0 -> 1).
        beta_width: training fraction over which beta rises (sigmoid temperature).
        past_steps: input steps of the LSTM, the cache's `driver_steps`: the paper's x_{t-T:t},
            4 keyframes before t and the state at t by default (`drivers/past`).
        lstm_hidden, enc_channels, dec_hidden: network sizes.
        inference: "mixture" (the prior's expected grid, default) or "argmax" (its most
            likely class's grid) for `predict_ogm`, `bivo fuse` and the export.
    """

    def __init__(self, num_classes: int = 100, lr: float = 1e-3, pos_weight: float | None = 1.0,
                 mi_weight: float = 10.0, entropy_weight: float = 100.0, beta_center: float = 0.3,
                 beta_width: float = 0.05, past_steps: int = 5,
                 lstm_hidden: int = 32, enc_channels: int = 32, dec_hidden: int = 400, inference: str = "mixture"):
        super().__init__()
        if inference not in ("mixture", "argmax"):
            raise ValueError(f"inference must be mixture or argmax, got {inference!r}")
        self.save_hyperparameters()
        self.net = DriverSensorNet(past_steps=past_steps, num_classes=num_classes, lstm_hidden=lstm_hidden,
                                   enc_channels=enc_channels, dec_hidden=dec_hidden)

    # -- the math -------------------------------------------------------------------------
    def beta(self) -> float:
        """Annealing weight of the KL term, from 0 to 1 over training (sigmoid in progress)."""
        total = self.trainer.estimated_stepping_batches if self._trainer is not None else 1
        total = total if math.isfinite(total) and total > 0 else 1
        frac = self.global_step / total
        return float(torch.sigmoid(torch.tensor((frac - self.hparams.beta_center) / self.hparams.beta_width)))

    def losses(self, batch: dict[str, Tensor], beta: float) -> dict[str, Tensor]:
        past, mask, ogm = batch["past"], batch["past_mask"], batch["gt_ogm"].float()
        feats = self.net.past_features(past, mask)
        log_p = F.log_softmax(self.net.prior_head(feats), dim=1)
        log_q = F.log_softmax(self.net.posterior_logits(feats, ogm), dim=1)
        q = log_q.exp()
        dec = self.net.decode_all()  # [K, h, w]
        pw = self.hparams.pos_weight
        if pw is None:
            occ = ogm.sum()
            pw = float(((ogm.numel() - occ) / occ.clamp_min(1.0)).clamp(1.0, 50.0))
        # BCE of every sample against every class: [B, K], summed over cells.
        t = ogm.flatten(1)[:, None, :]
        lg = dec.flatten(1)[None, :, :]
        bce = -(pw * t * F.logsigmoid(lg) + (1 - t) * F.logsigmoid(-lg)).sum(-1)
        rec = (q * bce).sum(1).mean()
        kl = (q * (log_q - log_p)).sum(1).mean()
        q_bar = q.mean(0)
        h_batch = _entropy(q_bar)
        mi = h_batch - _entropy(q).mean()
        loss = rec + beta * kl - self.hparams.mi_weight * mi - self.hparams.entropy_weight * (1.0 - beta) * h_batch
        active = torch.unique(q.argmax(1)).numel()
        return {"loss": loss, "rec": rec, "kl": kl, "mi": mi, "h_batch": h_batch,
                "active_classes": torch.tensor(float(active)), "log_p": log_p, "dec": dec}

    def predict_ogm(self, past: Tensor, past_mask: Tensor) -> Tensor:
        """Occupancy probabilities [B, 20, 30] (see `inference`)."""
        return self.net(past, past_mask, mixture=self.hparams.get("inference", "mixture") == "mixture")

    # -- the Lightning hooks --------------------------------------------------------------
    def setup(self, stage: str) -> None:
        steps = getattr(getattr(self._trainer, "datamodule", None), "input_steps", None)
        if steps is not None and int(steps) != int(self.hparams.past_steps):
            raise BivoError(f"the DriverSensor reads {self.hparams.past_steps} input steps (model.past_steps), the "
                            f"cache's drivers/past has {steps} (attrs driver_steps): set --model.past_steps {steps}")

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        beta = self.beta()
        out = self.losses(batch, beta)
        bs = batch["past"].shape[0]
        self.log_dict({f"train/{k}": out[k] for k in ("loss", "rec", "kl", "mi", "h_batch", "active_classes")},
                      batch_size=bs, prog_bar=False)
        self.log("train/beta", beta, batch_size=bs)
        self.log("loss", out["loss"], prog_bar=True, batch_size=bs, logger=False)
        return out["loss"]

    def _eval_step(self, batch: dict[str, Tensor], stage: str) -> None:
        out = self.losses(batch, beta=1.0)
        bs = batch["past"].shape[0]
        dec = torch.sigmoid(out["dec"])
        if self.hparams.get("inference", "mixture") == "mixture":
            pred = torch.einsum("bk,khw->bhw", out["log_p"].exp(), dec)
        else:
            pred = dec[out["log_p"].argmax(1)]
        gt = batch["gt_ogm"].float()
        occ, free = gt > 0.5, gt < 0.5
        occ_acc = ((pred >= 0.6) & occ).sum() / occ.sum().clamp_min(1)
        free_acc = ((pred <= 0.4) & free).sum() / free.sum().clamp_min(1)
        self.log_dict({f"{stage}/loss": out["loss"], f"{stage}/rec": out["rec"], f"{stage}/kl": out["kl"],
                       f"{stage}/mi": out["mi"], f"{stage}/active_classes": out["active_classes"],
                       f"{stage}/occupied_acc": occ_acc, f"{stage}/free_acc": free_acc,
                       f"{stage}/mse": F.mse_loss(pred, gt)}, batch_size=bs, prog_bar=stage == "val")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._eval_step(batch, "val")

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._eval_step(batch, "test")

    def predict_step(self, batch: dict[str, Tensor], batch_idx: int, dataloader_idx: int = 0) -> dict[str, Tensor]:
        return {"row": batch["row"], "ogm": self.predict_ogm(batch["past"], batch["past_mask"])}

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr)
