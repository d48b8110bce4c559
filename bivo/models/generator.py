"""The occluded-trajectory generator (BiVO) and its two baselines: one LightningModule, `TrajectoryGenerator`.

Its `conditioning` says which occupancy map M it reads besides the road raster R (`VARIANTS`
names the three as `bivo fit --model` does): `generator` (BiVO, "fused": M_ego, the fused
DriverSensor map), `traj-cvae` (Trajectory CVAE, "obs": M_obs with {0, 1, 0.5} codes) and
`simple-cvae` (Simple CVAE, "none": R only). Also here: its losses (the motion likelihoods, the
codebook's dead-code restarts), `grid_dict` and `sample_from_model`. Its networks are in
`bivo.models.generator_networks` (re-exported here); docs/models.md describes the model.
"""

from __future__ import annotations

import math

import lightning as L
import torch
from torch import Tensor
from torch.nn import functional as F

from bivo.data.encoding import CONDITIONINGS
from bivo.data.grid import GridSpec
from bivo.data.grid import ego_grid as default_ego_grid
from bivo.data.trajectories import Samples, sample
from bivo.errors import BivoError

# The networks, importable from here as before they had their own module.
from bivo.models.generator_networks import LOG_SIGMA_MAX as LOG_SIGMA_MAX
from bivo.models.generator_networks import LOG_SIGMA_MIN as LOG_SIGMA_MIN
from bivo.models.generator_networks import MAP_CHANNELS as MAP_CHANNELS
from bivo.models.generator_networks import MAX_STEP_M as MAX_STEP_M
from bivo.models.generator_networks import MOTION_MAPS as MOTION_MAPS
from bivo.models.generator_networks import POS_SCALE, GeneratorNet, GeneratorSampler
from bivo.models.generator_networks import START_LOGIT_SCALE as START_LOGIT_SCALE
from bivo.models.generator_networks import TRAJ_STEPS as TRAJ_STEPS
from bivo.models.generator_networks import UNIFORMS as UNIFORMS
from bivo.models.generator_networks import ContextEncoder as ContextEncoder
from bivo.models.generator_networks import SplitMLP as SplitMLP
from bivo.models.generator_networks import StartHead as StartHead
from bivo.models.generator_networks import map_channels as map_channels
from bivo.models.generator_networks import observed_map as observed_map

#: The paper's three models by their `bivo fit --model` name (and `bivo export` kind): the
#: conditioning of the `TrajectoryGenerator` each is.
VARIANTS: dict[str, str] = {"generator": "fused", "traj-cvae": "obs", "simple-cvae": "none"}


def gaussian_nll(x: Tensor, mu: Tensor, log_sigma: Tensor) -> Tensor:
    """-log N of a trajectory's motion (nats): independent Gaussians on each step's displacement.

    x, mu [.., 11, 2] positions (metres); log_sigma [.., 10, 2] the scales of the displacements
    x[t+1] - x[t]. Given the start, (start, displacements) -> positions has unit Jacobian, so
    this plus the start's density is a density over the positions themselves.
    """
    d = torch.diff(x, dim=-2) - torch.diff(mu, dim=-2)
    return (0.5 * (d / log_sigma.exp()) ** 2 + log_sigma + 0.5 * math.log(2 * math.pi)).sum((-1, -2))


def laplace_nll(x: Tensor, mu: Tensor, log_b: Tensor) -> Tensor:
    """-log Laplace of a trajectory's motion (nats), as `gaussian_nll` with scales b = exp(log_b):
    |d| / b + log(2 b) per displacement coordinate. Linear tails: a trajectory the decoder
    misses costs nats in proportion to the miss, not to its square (HiVT and QCNet train their
    trajectory heads with the same likelihood)."""
    d = torch.diff(x, dim=-2) - torch.diff(mu, dim=-2)
    return (d.abs() / log_b.exp() + log_b + math.log(2.0)).sum((-1, -2))


MOTION_NLL = {"gaussian": gaussian_nll, "laplace": laplace_nll}


@torch.no_grad()
def restart_dead_codes(codebook: Tensor, k: Tensor, z_e: Tensor, rng: torch.Generator) -> None:
    """Moves the rows of `codebook` [K, D] (in place) that no code in k chose onto random rows
    of the encoder outputs z_e [B, D] plus noise of 0.01, drawn from the CPU generator `rng`."""
    used = torch.zeros(codebook.shape[0], dtype=torch.bool, device=k.device)
    used[k] = True
    dead = torch.nonzero(~used)[:, 0]
    if len(dead) and len(z_e):
        pick = torch.randint(len(z_e), (len(dead),), generator=rng).to(z_e.device)
        noise = torch.randn((len(dead), z_e.shape[1]), generator=rng, dtype=z_e.dtype).to(z_e.device)
        codebook[dead] = z_e[pick].detach() + 0.01 * noise


def codes_used(k: Tensor) -> Tensor:
    """How many distinct codebook entries the codes k chose (a float tensor, for logging)."""
    return torch.tensor(float(torch.unique(k).numel()))


LR_SCHEDULES = ("constant", "cosine")


class TrajectoryGenerator(L.LightningModule):
    """The trajectory VQ-VAE; `conditioning` says which occupancy map it sees (BiVO or a baseline).

    A sample is a road user's class y (vehicle, cyclist or pedestrian:
    `bivo.data.trajectories.ROAD_USER_CLASSES`) and its trajectory x: the position at t (where in
    occluded space it is) followed by its 10 future positions (5 s at 0.5 s), in the ego frame at
    t, metres: [11, 2]. The networks are
    `GeneratorNet`'s; sampling is `GeneratorSampler`'s (`sampler`, what `bivo export` writes).

    Args:
        conditioning: "fused" (BiVO, M_ego), "obs" (Trajectory CVAE, M_obs) or "none" (Simple CVAE);
            it must be the DataModule's (`bivo fit` links it from `--data.conditioning`).
        codes, code_dim: codebook size K and code dimension.
        hidden, feat: widths of the linear layers and of the context feature.
        lr: Adam learning rate (3e-4 in the paper).
        commitment: VQ-VAE commitment weight (beta of van den Oord et al.).
        road_channels: channels of the road raster (8 in schema 1; `bivo fit` links it from the data).
        ego_grid: the ego grid's resolution_m, x_min, x_max, y_min, y_max (metres), the cache's
            (`bivo fit` links it from the DataModule's `ego_grid`). Default: `bivo.data.grid.ego_grid()`.
        motion_likelihood: "laplace" or "gaussian": the family of each step displacement's density.
        lr_schedule: "constant" (the paper's Adam) or "cosine" (annealed to 0 over the fit, per step).
        motion_map: what of the map the "how" level (code prior, encoder, decoder) reads:
            "full" (default, as in the paper: M_ego informs how a hidden agent moves too) or
            "observed" (the ego's own observation in it, `observed_map`; the drivers' evidence
            then informs only where a hidden agent starts). docs/models.md has the measurement.
    """

    def __init__(self, conditioning: str = "fused", codes: int = 64, code_dim: int = 16, hidden: int = 256,
                 feat: int = 256, lr: float = 3e-4, commitment: float = 0.25, road_channels: int = 8,
                 ego_grid: dict[str, float] | None = None, motion_likelihood: str = "laplace",
                 lr_schedule: str = "constant", motion_map: str = "full"):
        super().__init__()
        if conditioning not in CONDITIONINGS:
            raise ValueError(f"conditioning must be one of {', '.join(CONDITIONINGS)}, got {conditioning!r}")
        if motion_likelihood not in MOTION_NLL:
            raise ValueError(f"motion_likelihood must be one of {', '.join(MOTION_NLL)}, got {motion_likelihood!r}")
        if lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {lr_schedule!r}")
        grid = GridSpec(**ego_grid) if ego_grid else default_ego_grid()
        self.save_hyperparameters()
        self.hparams["ego_grid"] = grid_dict(grid)  # recorded in full in every checkpoint
        self.net = GeneratorNet(road_channels, use_map=conditioning != "none", codes=codes, code_dim=code_dim,
                                hidden=hidden, feat=feat, grid=grid, motion_map=motion_map)
        #: The dead-code restarts' own random numbers, seeded from torch's seed when the model is
        #: made (the seed of its initial weights): a training is a function of that seed and the
        #: batches alone, whatever else draws from torch's global generator meanwhile (so a
        #: seed trained alone equals the same seed trained in an ensemble, bivo.models.ensemble).
        self.restart_rng = torch.Generator().manual_seed(torch.initial_seed())

    # -- the math -------------------------------------------------------------------------
    def losses(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The loss and the bound's terms of a batch (`GeneratorDataModule`'s: `traj`, `road`,
        `cond` and `cls`, the road-user class codes; a batch without `cls` is all vehicles).

        Positions and (start, displacements) are related by a linear map of determinant 1, so with
        a one-hot posterior (KL(q || p) = -log p(k* | .)) the bound, in nats per trajectory and
        identical for the three models, is

            -ELBO(y, x) = -log p(cell(x_0) | c) + log(cell area) - log p(y | cell(x_0), c)
                          - log p(steps | mu, b) - log p(k* | .)  >=  -log p(y, x | c),

        a density over positions (m^-2 per point) times a probability over the class. The loss adds
        the VQ-VAE's codebook and commitment terms (straight-through gradients to the encoder).
        """
        net = self.net
        x = batch["traj"]
        cls = batch.get("cls")
        cls = torch.zeros(len(x), dtype=torch.long, device=x.device) if cls is None else cls
        c, maps, logits = net.features(batch["road"], batch["cond"])
        cell = net.cells_of(x[:, 0])  # [B]
        hw = logits.shape[-1] // net.classes
        log_joint = F.log_softmax(logits, -1)  # [B, classes * HW]
        log_cell = torch.logsumexp(log_joint.view(len(x), net.classes, hw), 1).gather(1, cell[:, None])[:, 0]
        # "where": -log p(cell) + log(cell area) (uniform inside the cell, m^-2); "which": -log p(class | cell)
        start_nll = -log_cell + 2.0 * math.log(net.grid.resolution_m)
        class_nll = log_cell - log_joint.gather(1, (cls * hw + cell)[:, None])[:, 0]
        hs = net.cell_features(maps, cell[:, None])  # [B, 1, D]: one sample per context
        onehot = net.one_hot(cls, x.dtype)[:, None]
        z_e = net.encoder(torch.cat([x.flatten(1)[:, None] / POS_SCALE, hs, onehot], -1), c)[:, 0]
        k, z_q = net.quantize(z_e)
        z_st = z_e + (z_q - z_e).detach()  # straight-through
        start = x[:, None, 0]
        local = net.local(hs, start, cls[:, None])
        mu, log_sigma = net.decode(z_st[:, None], local, c, start)
        motion_nll = MOTION_NLL[self.hparams.motion_likelihood](x, mu[:, 0], log_sigma[:, 0])
        prior_nll = -F.log_softmax(net.prior(local, c)[:, 0], -1).gather(1, k[:, None])[:, 0]
        vq = F.mse_loss(z_q, z_e.detach()) + self.hparams.commitment * F.mse_loss(z_e, z_q.detach())
        neg_elbo = start_nll + class_nll + motion_nll + prior_nll
        loss = neg_elbo.mean() + vq
        return {"loss": loss, "neg_elbo": neg_elbo.mean(), "start_nll": start_nll.mean(),
                "class_nll": class_nll.mean(), "motion_nll": motion_nll.mean(), "prior_nll": prior_nll.mean(),
                "vq": vq, "k": k, "z_e": z_e, "per_sample": neg_elbo.detach(),
                "per_sample_start": start_nll.detach(), "per_sample_class": class_nll.detach()}

    @torch.no_grad()
    def neg_elbo(self, batch: dict[str, Tensor]) -> Tensor:
        """-ELBO per trajectory [B] (nats); the straight-through code equals the codebook entry."""
        return self.losses(batch)["per_sample"]

    def sampler(self) -> GeneratorSampler:
        return GeneratorSampler(self.net)

    def sample(self, context: dict[str, Tensor], n: int, cell_to_frame: Tensor,
               generator: torch.Generator | None = None):
        """n trajectories per context with their probabilities, impossible ones dropped.

        `context` holds `road`, `cond` and `obs` of a batch (as the DataModule gives them).
        Returns `bivo.data.trajectories.Samples` (traj [B, n, 11, 2], accepted [B, n], prob [B, n],
        acceptance rate, cls [B, n]).
        """
        return sample_from_model(self, context["road"], context["cond"], context["obs"], cell_to_frame, n,
                                 generator=generator)

    # -- the Lightning hooks --------------------------------------------------------------
    def setup(self, stage: str) -> None:
        """Refuses a DataModule whose conditioning or ego grid is not the model's (`bivo fit` links
        both from the DataModule, so there they agree; this is for a model and a DataModule made
        in Python). The DataModule reads its cache; the model opens none."""
        dm = self.trainer.datamodule if self._trainer is not None else None
        cond = getattr(dm, "conditioning", None)
        if cond is not None and cond != self.hparams.conditioning:
            raise BivoError(f"the DataModule's conditioning {cond!r} differs from the model's "
                            f"{self.hparams.conditioning!r}")
        grid = getattr(dm, "ego_grid", None)
        if isinstance(grid, GridSpec) and grid_dict(grid) != self.hparams["ego_grid"]:
            raise BivoError(f"{dm.cache}: ego grid {grid_dict(grid)} differs from the model's "
                            f"{self.hparams['ego_grid']} (make the model with ego_grid=grid_dict(dm.ego_grid))")

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        out = self.losses(batch)
        bs = batch["traj"].shape[0]
        keys = ("loss", "neg_elbo", "start_nll", "class_nll", "motion_nll", "prior_nll", "vq")
        self.log_dict({f"train/{k}": out[k] for k in keys} | {"train/codes_used": codes_used(out["k"])},
                      batch_size=bs)
        self.log("elbo", out["neg_elbo"], prog_bar=True, batch_size=bs, logger=False)
        if batch_idx == 0:
            self._restart_dead_codes(out["k"], out["z_e"])
        return out["loss"]

    @torch.no_grad()
    def _restart_dead_codes(self, k: Tensor, z_e: Tensor) -> None:
        """Moves codes no sample chose onto random encoder outputs (keeps the codebook alive)."""
        restart_dead_codes(self.net.codebook.data, k, z_e, self.restart_rng)

    def _eval(self, batch: dict[str, Tensor], stage: str) -> None:
        out = self.losses(batch)
        bs = batch["traj"].shape[0]
        keys = ("neg_elbo", "start_nll", "class_nll", "motion_nll", "prior_nll")
        self.log_dict({f"{stage}/{k}": out[k] for k in keys} | {f"{stage}/codes_used": codes_used(out["k"])},
                      batch_size=bs, prog_bar=stage == "val")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._eval(batch, "val")

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._eval(batch, "test")

    def configure_optimizers(self):
        opt = torch.optim.Adam(self.parameters(), lr=self.hparams.lr)
        if self.hparams.get("lr_schedule", "constant") == "constant":
            return opt
        total = self.trainer.estimated_stepping_batches
        if not math.isfinite(total) or total < 1:
            raise ValueError("lr_schedule 'cosine' needs a known number of steps (set --trainer.max_epochs "
                             "or --trainer.max_steps)")
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total)))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def grid_dict(g: GridSpec) -> dict[str, float]:
    """The extent of a grid as the generators record it (`ego_grid` hyperparameter), metres."""
    return {k: float(getattr(g, k)) for k in ("resolution_m", "x_min", "x_max", "y_min", "y_max")}


def sample_from_model(model: TrajectoryGenerator, road: Tensor, cond: Tensor, obs: Tensor, cell_to_frame: Tensor,
                      n: int, generator: torch.Generator | None = None) -> Samples:
    """`bivo.data.trajectories.sample` on a LightningModule's own networks (see that function):
    each sample is held to its own class's limits."""
    with torch.no_grad():
        return sample(model.sampler(), road, cond, obs, cell_to_frame, n, generator=generator)
