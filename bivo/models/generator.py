"""The occluded-trajectory generator (BiVO) and its two baselines, one latent, one likelihood.

A trajectory x is the agent's position at t (where in occluded space it is) followed by its
10 future positions (5 s at 0.5 s), in the ego frame at t, metres: [11, 2]. The context is
the road raster R (8 channels) and, depending on the model, one occupancy map M:

- `generator` (BiVO): M = M_ego, the fused DriverSensor map (`fused/ego_ogm`);
- `traj-cvae` (Trajectory CVAE): M = M_obs, the observed map with {0, 1, 0.5} codes;
- `simple-cvae` (Simple CVAE): no occupancy input at all (R only).

The model is a VQ-VAE (van den Oord et al., 2017) with a learned conditional prior:

- context encoder: strided convolutions over [R, M] -> a 256-d feature c;
- trajectory encoder q: four linear layers over [x, c] -> z_e; the posterior is the one-hot
  nearest codebook entry k* (straight-through gradients, codebook and commitment losses);
- prior p(k | c): a categorical over the K codebook entries from c;
- decoder p(x | z_k, c): four linear layers -> a diagonal Gaussian over the start point and
  the 10 per-step displacements (a density over the 22 coordinates: unit Jacobian).

With a one-hot posterior, KL(q || p) = -log p(k* | c), so the bound, in nats per trajectory
and identical for the three models, is

    -ELBO(x) = -log N(x; mu(z_k*, c), sigma(z_k*, c)) - log p(k* | c)  >=  -log p(x | c).

Sampling (`GeneratorSampler`, what `bivo export` writes) decodes every code once per context;
samples draw codes from the prior and take the code's decoded mean trajectory (the
per-coordinate Gaussian noise is independent across steps, so noisy draws would break every
dynamic limit), then are filtered (start in an occluded cell, dynamic limits), see
`bivo.data.trajectories`.
"""

from __future__ import annotations

import math

import lightning as L
import torch
from torch import Tensor, nn
from torch.nn import functional as F

TRAJ_STEPS = 11
POS_SCALE = 20.0  # metres: network inputs and outputs are positions / POS_SCALE
LOG_SIGMA_MIN, LOG_SIGMA_MAX = math.log(0.05), math.log(20.0)  # metres
MAX_STEP_M = 7.0  # per axis per 0.5 s step: at most ~20 m/s along a diagonal


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class ContextEncoder(nn.Module):
    """[B, C, 80, 80] rasters -> [B, feat] (strided convolutions keep where things are)."""

    def __init__(self, in_channels: int, feat: int = 256, grid_shape: tuple[int, int] = (80, 80)):
        super().__init__()
        ch = [in_channels, 16, 32, 32, 64]  # light: the CNN is most of a training step on a CPU
        convs: list[nn.Module] = []
        for a, b in zip(ch[:-1], ch[1:]):
            convs += [nn.Conv2d(a, b, 3, stride=2, padding=1), nn.ReLU()]
        self.convs = nn.Sequential(*convs)
        h, w = (math.ceil(s / 16) for s in grid_shape)
        self.fc = nn.Sequential(nn.Linear(64 * h * w, feat), nn.ReLU())

    def forward(self, x: Tensor) -> Tensor:
        return self.fc(self.convs(x).flatten(1))


class GeneratorNet(nn.Module):
    """Networks of the trajectory VQ-VAE (no training logic)."""

    def __init__(self, road_channels: int = 8, use_map: bool = True, codes: int = 64, code_dim: int = 16,
                 hidden: int = 256, feat: int = 256, grid_shape: tuple[int, int] = (80, 80)):
        super().__init__()
        self.use_map = use_map
        self.context = ContextEncoder(road_channels + (1 if use_map else 0), feat, grid_shape)
        d = TRAJ_STEPS * 2
        self.encoder = _mlp([d + feat, hidden, hidden, hidden, code_dim])  # four linear layers
        self.decoder = _mlp([code_dim + feat, hidden, hidden, hidden, 2 * d])  # four linear layers
        self.prior = nn.Linear(feat, codes)
        self.codebook = nn.Parameter(torch.randn(codes, code_dim) * 0.5)

    def features(self, road: Tensor, cond: Tensor | None) -> Tensor:
        x = torch.cat([road, cond], 1) if self.use_map else road
        return self.context(x)

    def decode(self, z: Tensor, c: Tensor) -> tuple[Tensor, Tensor]:
        """Gaussian mean and log-sigma [.., 11, 2] in metres for code vectors z and features c.

        The mean is a start point plus accumulated steps, each step bounded per axis by
        MAX_STEP_M (tanh), so decoded trajectories move like road users, not like noise.
        """
        out = self.decoder(torch.cat([z, c], -1)).view(*z.shape[:-1], TRAJ_STEPS, 2, 2)
        start = out[..., :1, :, 0] * POS_SCALE
        # Small initial steps (x 0.1): an untrained decoder should stand still, not zig-zag.
        steps = torch.tanh(0.1 * out[..., 1:, :, 0]) * MAX_STEP_M
        mu = torch.cat([start, start + torch.cumsum(steps, dim=-2)], dim=-2)
        log_sigma = out[..., 1].clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX)
        return mu, log_sigma

    def quantize(self, z_e: Tensor) -> tuple[Tensor, Tensor]:
        """Nearest codebook index [B] and vector [B, D]."""
        k = torch.cdist(z_e, self.codebook).argmin(1)
        return k, self.codebook[k]


class GeneratorSampler(nn.Module):
    """Export-friendly inference: every code decoded for each context (no randomness inside).

    forward(road [B, C, H, W], cond [B, 1, H, W]) -> (mu [B, K, 11, 2] positions, log_sigma
    [B, K, 11, 2] of the start point and of each step's displacement, log_prior [B, K]); metres
    in the ego frame. `cond` is ignored by the Simple CVAE.
    """

    def __init__(self, net: GeneratorNet):
        super().__init__()
        self.net = net

    def forward(self, road: Tensor, cond: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        c = self.net.features(road, cond)
        K = self.net.codebook.shape[0]
        cc = c[:, None, :].expand(-1, K, -1)
        zz = self.net.codebook[None].expand(c.shape[0], -1, -1)
        mu, log_sigma = self.net.decode(zz, cc)
        return mu, log_sigma, F.log_softmax(self.net.prior(c), -1)


def to_increments(x: Tensor) -> Tensor:
    """[.., 11, 2] positions -> start point and the 10 per-step displacements (unit Jacobian)."""
    return torch.cat([x[..., :1, :], torch.diff(x, dim=-2)], dim=-2)


def gaussian_nll(x: Tensor, mu: Tensor, log_sigma: Tensor) -> Tensor:
    """-log N over a trajectory [.., 11, 2] (nats): independent Gaussians on the start point and
    on each step's displacement, with `log_sigma` [.., 11, 2] their scales.

    Positions and (start, displacements) are related by a linear map of determinant 1, so this
    is a density over the positions themselves: the bound stays in nats per trajectory. It lets
    the start point be uncertain by metres while the motion is precise to centimetres, which a
    Gaussian on positions cannot (its large start variance starves the motion's gradient).
    """
    d = to_increments(x) - to_increments(mu)
    return (0.5 * (d / log_sigma.exp()) ** 2 + log_sigma + 0.5 * math.log(2 * math.pi)).sum((-1, -2))


class TrajectoryGenerator(L.LightningModule):
    """The trajectory VQ-VAE; `conditioning` says which occupancy map it sees.

    Args:
        conditioning: "fused" (BiVO, M_ego), "obs" (Trajectory CVAE, M_obs) or "none" (Simple CVAE).
        codes, code_dim: codebook size K and code dimension.
        hidden, feat: widths of the linear layers and of the context feature.
        lr: Adam learning rate (3e-4 in the paper).
        commitment: VQ-VAE commitment weight (beta of van den Oord et al.).
        road_channels: channels of the road raster (8 in schema 1).
    """

    def __init__(self, conditioning: str = "fused", codes: int = 64, code_dim: int = 16, hidden: int = 256,
                 feat: int = 256, lr: float = 3e-4, commitment: float = 0.25, road_channels: int = 8):
        super().__init__()
        if conditioning not in ("fused", "obs", "none"):
            raise ValueError(f"conditioning must be fused, obs or none, got {conditioning!r}")
        self.save_hyperparameters()
        self.net = GeneratorNet(road_channels, use_map=conditioning != "none", codes=codes, code_dim=code_dim,
                                hidden=hidden, feat=feat)

    # -- the math -------------------------------------------------------------------------
    def losses(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        x = batch["traj"]
        c = self.net.features(batch["road"], batch["cond"])
        z_e = self.net.encoder(torch.cat([x.flatten(1) / POS_SCALE, c], 1))
        k, z_q = self.net.quantize(z_e)
        z_st = z_e + (z_q - z_e).detach()  # straight-through
        mu, log_sigma = self.net.decode(z_st, c)
        nll = gaussian_nll(x, mu, log_sigma)
        log_prior = F.log_softmax(self.net.prior(c), -1)
        prior_nll = -log_prior.gather(1, k[:, None])[:, 0]
        vq = F.mse_loss(z_q, z_e.detach()) + self.hparams.commitment * F.mse_loss(z_e, z_q.detach())
        neg_elbo = nll + prior_nll
        loss = neg_elbo.mean() + vq
        return {"loss": loss, "neg_elbo": neg_elbo.mean(), "nll": nll.mean(), "prior_nll": prior_nll.mean(),
                "vq": vq, "codes_used": torch.tensor(float(torch.unique(k).numel())), "k": k, "z_e": z_e}

    @torch.no_grad()
    def neg_elbo(self, batch: dict[str, Tensor]) -> Tensor:
        """-ELBO per trajectory [B] (nats)."""
        out = self.losses(batch)
        x = batch["traj"]
        c = self.net.features(batch["road"], batch["cond"])
        mu, log_sigma = self.net.decode(self.net.codebook[out["k"]], c)
        return gaussian_nll(x, mu, log_sigma) - F.log_softmax(self.net.prior(c), -1).gather(1, out["k"][:, None])[:, 0]

    def sampler(self) -> GeneratorSampler:
        return GeneratorSampler(self.net)

    def sample(self, context: dict[str, Tensor], n: int, cell_to_frame: Tensor,
               generator: torch.Generator | None = None):
        """n trajectories per context with their probabilities, impossible ones dropped.

        `context` holds `road`, `cond` and `obs` of a batch (as the DataModule gives them).
        Returns (traj [B, n, 11, 2], accepted [B, n], prob [B, n], acceptance rate).
        """
        return sample_from_model(self, context["road"], context["cond"], context["obs"], cell_to_frame, n,
                                 generator=generator)

    # -- the Lightning hooks --------------------------------------------------------------
    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        out = self.losses(batch)
        bs = batch["traj"].shape[0]
        self.log_dict({f"train/{k}": out[k] for k in ("loss", "neg_elbo", "nll", "prior_nll", "vq", "codes_used")},
                      batch_size=bs)
        self.log("elbo", out["neg_elbo"], prog_bar=True, batch_size=bs, logger=False)
        if batch_idx == 0:
            self._restart_dead_codes(out["k"], out["z_e"])
        return out["loss"]

    @torch.no_grad()
    def _restart_dead_codes(self, k: Tensor, z_e: Tensor) -> None:
        """Moves codes no sample chose onto random encoder outputs (keeps the codebook alive)."""
        used = torch.zeros(self.net.codebook.shape[0], dtype=torch.bool, device=k.device)
        used[k] = True
        dead = torch.nonzero(~used)[:, 0]
        if len(dead) and len(z_e):
            pick = torch.randint(len(z_e), (len(dead),), device=z_e.device)
            self.net.codebook.data[dead] = z_e[pick].detach() + 0.01 * torch.randn_like(z_e[pick])

    def _eval(self, batch: dict[str, Tensor], stage: str) -> None:
        out = self.losses(batch)
        bs = batch["traj"].shape[0]
        self.log_dict({f"{stage}/neg_elbo": out["neg_elbo"], f"{stage}/nll": out["nll"],
                       f"{stage}/prior_nll": out["prior_nll"], f"{stage}/codes_used": out["codes_used"]},
                      batch_size=bs, prog_bar=stage == "val")

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._eval(batch, "val")

    def test_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        self._eval(batch, "test")

    def configure_optimizers(self):
        return torch.optim.Adam(self.parameters(), lr=self.hparams.lr)


class BiVOGenerator(TrajectoryGenerator):
    """BiVO's generator: conditioned on the road raster and the fused occupancy map M_ego."""

    def __init__(self, codes: int = 64, code_dim: int = 16, hidden: int = 256, feat: int = 256, lr: float = 3e-4,
                 commitment: float = 0.25, road_channels: int = 8):
        super().__init__("fused", codes, code_dim, hidden, feat, lr, commitment, road_channels)


class TrajectoryCVAE(TrajectoryGenerator):
    """Baseline: the same model conditioned on the observed map M_obs ({0, 1, 0.5}) instead of M_ego."""

    def __init__(self, codes: int = 64, code_dim: int = 16, hidden: int = 256, feat: int = 256, lr: float = 3e-4,
                 commitment: float = 0.25, road_channels: int = 8):
        super().__init__("obs", codes, code_dim, hidden, feat, lr, commitment, road_channels)


class SimpleCVAE(TrajectoryGenerator):
    """Baseline: the same model without any occupancy input (road raster only)."""

    def __init__(self, codes: int = 64, code_dim: int = 16, hidden: int = 256, feat: int = 256, lr: float = 3e-4,
                 commitment: float = 0.25, road_channels: int = 8):
        super().__init__("none", codes, code_dim, hidden, feat, lr, commitment, road_channels)


def sample_from_model(model: TrajectoryGenerator, road: Tensor, cond: Tensor, obs: Tensor, cell_to_frame: Tensor,
                      n: int, limits=None, generator: torch.Generator | None = None):
    """`bivo.data.trajectories.sample` on a LightningModule's own networks (see that function)."""
    from bivo.data.trajectories import VEHICLE_LIMITS, sample

    with torch.no_grad():
        mu, log_sigma, log_prior = model.sampler()(road, cond)
    return sample(mu, log_sigma, log_prior, obs, cell_to_frame, n, limits or VEHICLE_LIMITS, generator=generator)
