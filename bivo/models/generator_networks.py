"""The networks of the trajectory generator, without training logic: `GeneratorNet` and its parts.

`GeneratorNet` holds the two levels, "where" (`StartHead`) and "how" (`ContextEncoder`, the
trajectory encoder, the code prior, the decoder, all `SplitMLP`s, and the codebook); the map's
input channels (`map_channels`, `observed_map`); and `GeneratorSampler`, sampling as a function
of uniforms, which is what `bivo export` traces. `bivo.models.generator` trains them.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from bivo.data.grid import GridSpec
from bivo.data.grid import ego_grid as default_ego_grid
from bivo.data.trajectories import ROAD_USER_CLASSES

TRAJ_STEPS = 11
POS_SCALE = 20.0  # metres: network inputs are positions / POS_SCALE
# Scale (Laplace b or Gaussian sigma) of a step's displacement, metres. The floor is about the
# positional noise of nuScenes boxes: finer than that, the bound rewards fitting annotation
# noise and is dominated by the rare trajectory the decoder misses (with a 0.05 m Gaussian
# floor one demo seed's test -ELBO was +28 nats against -17 for the others).
LOG_SIGMA_MIN, LOG_SIGMA_MAX = math.log(0.2), math.log(20.0)
MAX_STEP_M = 7.0  # per axis per 0.5 s step: at most ~20 m/s along a diagonal
UNIFORMS = 4  # random numbers per sample (cell, offset x, offset y, code)
# The start head's logits are scaled up (its weights start at zero: a uniform start): Adam moves
# a weight by about lr per step, and at lr 3e-4 an unscaled log-linear head over 6400 cells
# would need thousands of steps to become a few nats sharper.
START_LOGIT_SCALE = 30.0


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class SplitMLP(nn.Module):
    """An MLP over [local, context] whose first layer takes the two parts separately.

    forward(local [B, N, a], context [B, b]) -> [B, N, out]: the context's share of the first
    layer is computed once per context, not once per sample (what makes 1000 samples of a frame
    cheap); the function is the same as a plain MLP over the concatenation.
    """

    def __init__(self, n_local: int, n_context: int, sizes: list[int]):
        super().__init__()
        self.local = nn.Linear(n_local, sizes[0])
        self.context = nn.Linear(n_context, sizes[0], bias=False)
        self.rest = _mlp(sizes)

    def forward(self, local: Tensor, context: Tensor) -> Tensor:
        return self.rest(F.relu(self.local(local) + self.context(context)[:, None, :]))


MAP_CHANNELS = 4


def map_channels(cond: Tensor) -> Tensor:
    """[B, 1, H, W] occupancy probabilities M -> [B, 4, H, W], functions of M alone:

    M; unknown = [0 < M < 1] (the cells the ego does not see); covered = unknown and M != 0.5
    (cells some driver informs: fusion leaves uncovered cells exactly 0.5); and the log-odds of M
    in unknown cells (0 elsewhere). The start head is log-linear, and in that form a probability
    map enters naturally as log-odds: p(start) proportional to odds(M)^a. For M_obs the last two
    channels are zero.
    """
    unknown = (cond > 0) & (cond < 1)
    covered = unknown & (cond != 0.5)
    p = cond.clamp(1e-3, 1 - 1e-3)
    log_odds = torch.where(unknown, torch.log(p) - torch.log1p(-p), torch.zeros_like(cond))
    return torch.cat([cond, unknown.to(cond.dtype), covered.to(cond.dtype), log_odds], 1)


def observed_map(cond: Tensor) -> Tensor:
    """The ego's own observation in a map M [B, 1, H, W]: seen cells keep 0 or 1, unknown cells
    (0 < M < 1) become 0.5. For M_obs this is M_obs itself; for M_ego it is M_obs too (fusion
    changes only the cells the ego does not see), so both map models' motion levels read the
    same input."""
    return torch.where((cond > 0) & (cond < 1), torch.full_like(cond, 0.5), cond)


MOTION_MAPS = ("observed", "full")


class ContextEncoder(nn.Module):
    """The "how" level's context: [B, C, H, W] rasters -> (c [B, feat], maps).

    c is a global feature (strided convolutions keep where things are); maps are the stride-2
    and stride-4 feature maps, which give each start cell its local feature (`cell_features`).
    """

    def __init__(self, in_channels: int, feat: int = 256, grid_shape: tuple[int, int] = (80, 80)):
        super().__init__()
        ch = [in_channels, 16, 32, 32, 64]  # light: the CNN is most of a training step on a CPU
        self.down = nn.ModuleList(nn.Conv2d(a, b, 3, stride=2, padding=1) for a, b in zip(ch[:-1], ch[1:]))
        h, w = grid_shape
        for _ in self.down:
            h, w = (h + 1) // 2, (w + 1) // 2
        self.fc = nn.Sequential(nn.Linear(64 * h * w, feat), nn.ReLU())

    def forward(self, x: Tensor) -> tuple[Tensor, list[Tensor]]:
        f = [x]
        for conv in self.down:
            f.append(F.relu(conv(f[-1])))
        return self.fc(f[-1].flatten(1)), f[1:3]


class StartHead(nn.Module):
    """The "where" level: [B, C, H, W] rasters -> joint start logits [B, classes * H*W] over
    (road-user class, cell): index = class * H*W + row-major cell.

    A sum of a 3x3 convolution of the rasters themselves (is this cell occluded, on a road, how
    likely occupied) and of 1x1 convolutions of its own stride-2 and stride-4 feature maps,
    upsampled (behind which car, along which lane): log-linear, so "occluded and on a road" is
    a product of factors, learnt in a few steps. Its weights start at zero (a uniform start).
    It shares no parameter with the "how" level, so what it learns from the map's occluded
    cells cannot disturb the motion model (docs/models.md, "Two levels, two inputs").
    """

    def __init__(self, in_channels: int, classes: int = 1):
        super().__init__()
        self.down = nn.ModuleList([nn.Conv2d(in_channels, 16, 3, stride=2, padding=1),
                                   nn.Conv2d(16, 32, 3, stride=2, padding=1)])
        self.start_local = nn.Conv2d(in_channels, classes, 3, padding=1)
        self.start_maps = nn.ModuleList([nn.Conv2d(16, classes, 1), nn.Conv2d(32, classes, 1)])
        for conv in (self.start_local, *self.start_maps):
            nn.init.zeros_(conv.weight)
            nn.init.zeros_(conv.bias)

    def forward(self, x: Tensor) -> Tensor:
        size = x.shape[-2:]
        logits = self.start_local(x)
        f = x
        for conv, head in zip(self.down, self.start_maps):
            f = F.relu(conv(f))
            logits = logits + F.interpolate(head(f), size=size, mode="nearest")
        return START_LOGIT_SCALE * logits.flatten(1)


class GeneratorNet(nn.Module):
    """Networks of the trajectory VQ-VAE (van den Oord et al., 2017) with a learned conditional
    prior, in two levels, "where" and "how", which share no parameter (no training logic):

    - start ("where", `StartHead`): a categorical over (class, cell) pairs, the H x W ego cells
      times the classes, p(y, cell | R, M) = p(cell | R, M) p(y | cell, R, M), and a uniform
      position inside the cell, so the start density is p(y, cell) / cell area (m^-2);
    - context encoder ("how", `ContextEncoder`): strided convolutions over [R, M] (or, with
      `motion_map="observed"`, [R, M_seen], `observed_map`) -> a global feature c, and feature
      maps at strides 2 and 4 that give each cell a local feature h(cell);
    - trajectory encoder q: four linear layers over [x, h(start), y, c] -> z_e; the posterior is
      the one-hot nearest codebook entry k* (`quantize`);
    - prior p(k | c, h(start), start, y): a categorical over the K codebook entries;
    - decoder p(motion | z_k, c, h(start), start, y): four linear layers -> the mean and scale
      of each of the 10 per-step displacements (bounded steps, so decoded paths move like road
      users; `decode`).

    R is the road raster, M the occupancy map as four channels (`map_channels`). `grid` is the
    ego grid the start cells index (row 0 at y_max, column 0 at x_min, metres).
    """

    CELL_CHANNELS = 16 + 32  # the stride-2 and stride-4 feature maps at a start cell

    def __init__(self, road_channels: int = 8, use_map: bool = True, codes: int = 64, code_dim: int = 16,
                 hidden: int = 256, feat: int = 256, grid: GridSpec | None = None, motion_map: str = "full"):
        super().__init__()
        if motion_map not in MOTION_MAPS:
            raise ValueError(f"motion_map must be one of {', '.join(MOTION_MAPS)}, got {motion_map!r}")
        self.use_map = use_map
        self.motion_map = motion_map
        self.grid = grid or default_ego_grid()
        in_channels = road_channels + (MAP_CHANNELS if use_map else 0)
        # The "how" level first, so that its initial weights depend on the seed and the shapes
        # alone (the same for BiVO and the Trajectory CVAE), then the "where" level.
        self.context = ContextEncoder(in_channels, feat, self.grid.shape)
        d = TRAJ_STEPS * 2
        cell = self.CELL_CHANNELS
        self.classes = len(ROAD_USER_CLASSES)
        local = cell + 2 + self.classes  # h(start), start / POS_SCALE, one-hot class; with c [feat] per context
        # Four linear layers each (the first split in two, see SplitMLP).
        self.encoder = SplitMLP(d + cell + self.classes, feat, [hidden, hidden, hidden, code_dim])
        self.decoder = SplitMLP(code_dim + local, feat, [hidden, hidden, hidden, 2 * 2 * (TRAJ_STEPS - 1)])
        self.prior = SplitMLP(local, feat, [hidden, codes])
        self.codebook = nn.Parameter(torch.randn(codes, code_dim) * 0.5)
        self.start = StartHead(in_channels, self.classes)

    def features(self, road: Tensor, cond: Tensor | None) -> tuple[Tensor, list[Tensor], Tensor]:
        """(c [B, feat], feature maps, joint start logits [B, classes * H*W]) of a context:
        road [B, C, H, W], cond [B, 1, H, W] (ignored without a map).

        The start logits ("where") read the road and the whole map M; c and the feature maps
        ("how": the code prior, the encoder and the decoder) read the road and, with
        `motion_map="full"` (default, as in the paper), the whole map too, or with "observed"
        only the ego's own observation in M (`observed_map`).
        """
        if not self.use_map:
            c, maps = self.context(road)
            return c, maps, self.start(road)
        where = torch.cat([road, map_channels(cond)], 1)
        how = where if self.motion_map == "full" else torch.cat([road, map_channels(observed_map(cond))], 1)
        c, maps = self.context(how)
        return c, maps, self.start(where)

    def cells_of(self, xy: Tensor) -> Tensor:
        """Row-major ego cell index [...] of points xy [..., 2] (metres), clamped onto the grid."""
        g = self.grid
        h, w = g.shape
        col = torch.floor((xy[..., 0] - g.x_min) / g.resolution_m).long().clamp(0, w - 1)
        row = torch.floor((g.y_max - xy[..., 1]) / g.resolution_m).long().clamp(0, h - 1)
        return row * w + col

    def cell_features(self, maps: list[Tensor], cells: Tensor) -> Tensor:
        """The feature maps at ego cells [B, N] (row-major) -> [B, N, CELL_CHANNELS]."""
        w = self.grid.shape[1]
        row, col = torch.div(cells, w, rounding_mode="floor"), cells % w
        out = []
        for level, m in enumerate(maps, start=1):
            s = 2**level
            idx = torch.div(row, s, rounding_mode="floor") * m.shape[-1] + torch.div(col, s, rounding_mode="floor")
            flat = m.flatten(2)  # [B, D, h*w]
            out.append(flat.gather(2, idx[:, None, :].expand(-1, flat.shape[1], -1)).transpose(1, 2))
        return torch.cat(out, -1)

    def local(self, hs: Tensor, start: Tensor, cls: Tensor) -> Tensor:
        """Per-sample inputs of the prior and decoder [B, N, D + 2 + classes]: h(start),
        start / POS_SCALE and the one-hot road-user class (cls [B, N] long)."""
        return torch.cat([hs, start / POS_SCALE, self.one_hot(cls, hs.dtype)], -1)

    def one_hot(self, cls: Tensor, dtype: torch.dtype) -> Tensor:
        """[..., classes] one-hot rows of class codes cls [...] (a comparison: vmap-safe, unlike F.one_hot)."""
        return (cls[..., None] == torch.arange(self.classes, device=cls.device)).to(dtype)

    def decode(self, z: Tensor, local: Tensor, c: Tensor, start: Tensor) -> tuple[Tensor, Tensor]:
        """Mean positions [B, N, 11, 2] (the start, then bounded accumulated steps) and log-sigma of
        each step's displacement [B, N, 10, 2], metres, for code vectors z [B, N, code_dim]."""
        out = self.decoder(torch.cat([z, local], -1), c).view(*z.shape[:-1], TRAJ_STEPS - 1, 2, 2)
        # Small initial steps (x 0.1): an untrained decoder should stand still, not zig-zag.
        steps = torch.tanh(0.1 * out[..., 0]) * MAX_STEP_M
        mu = torch.cat([start[..., None, :], start[..., None, :] + torch.cumsum(steps, dim=-2)], dim=-2)
        return mu, out[..., 1].clamp(LOG_SIGMA_MIN, LOG_SIGMA_MAX)

    def quantize(self, z_e: Tensor) -> tuple[Tensor, Tensor]:
        """Nearest codebook index [..] and vector [.., D]."""
        flat = z_e.reshape(-1, z_e.shape[-1])
        k = torch.cdist(flat, self.codebook).argmin(1).view(z_e.shape[:-1])
        return k, self.codebook[k]


def _inverse_cdf(log_p: Tensor, u: Tensor) -> Tensor:
    """Indices [.., N] drawn from categoricals log_p [.., M] by uniforms u [.., N] in [0, 1)."""
    cdf = torch.cumsum(log_p.exp(), -1)
    return torch.searchsorted(cdf, (u * cdf[..., -1:]).contiguous(), right=True).clamp(max=log_p.shape[-1] - 1)


class GeneratorSampler(nn.Module):
    """Export-friendly sampling: a deterministic function of the uniforms u, given as an input (so
    the artifact needs no random state and equals the LightningModule exactly).

    u_0 picks (class, start cell) by inverse CDF, u_1, u_2 the position inside it, u_3 the code
    from the prior at that start; the sample is the code's decoded mean motion (per-step noise
    would break every dynamic limit). `bivo.data.trajectories.sample` then filters the samples
    (start in an occluded cell, the dynamic limits of the sample's class).

    forward(road [B, C, H, W], cond [B, 1, H, W], u [B, N, 4] in [0, 1)) -> (traj [B, N, 11, 2]
    positions in metres, ego frame at t; log_prob [B, N]: log p(class, start cell) +
    log p(code | start, class), natural log; cls [B, N] int64, the road-user class, codes into
    `bivo.data.trajectories.ROAD_USER_CLASSES`). `cond` is ignored by the Simple CVAE.
    """

    def __init__(self, net: GeneratorNet):
        super().__init__()
        self.net = net

    def forward(self, road: Tensor, cond: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        net, g = self.net, self.net.grid
        c, maps, logits = net.features(road, cond)
        log_start = F.log_softmax(logits, -1)  # [B, classes * HW]: (class, cell) jointly
        idx = _inverse_cdf(log_start, u[..., 0])  # [B, N]
        h, w = g.shape
        cls = torch.div(idx, h * w, rounding_mode="floor")
        cells = idx - cls * (h * w)
        row, col = torch.div(cells, w, rounding_mode="floor"), cells % w
        start = torch.stack([g.x_min + (col.to(u.dtype) + u[..., 1]) * g.resolution_m,
                             g.y_max - (row.to(u.dtype) + u[..., 2]) * g.resolution_m], -1)  # [B, N, 2]
        local = net.local(net.cell_features(maps, cells), start, cls)
        log_code = F.log_softmax(net.prior(local, c), -1)  # [B, N, K]
        k = _inverse_cdf(log_code, u[..., 3:4])  # [B, N, 1]
        mu, _ = net.decode(net.codebook[k[..., 0]], local, c, start)
        log_prob = log_start.gather(1, idx) + log_code.gather(2, k)[..., 0]
        return mu, log_prob, cls
