"""Training the seeds of one generator together, as one batched ensemble in one process.

`train_ensemble` makes one `TrajectoryGenerator` per seed, with the DataModule's conditioning,
ego grid and road channels as `bivo fit` links them (torch seeded with the seed first, so each
starts from the weights a training of that seed alone starts from), stacks their parameters
(`torch.func.stack_module_state`) and trains them as one: every step takes each seed's own
next batch (one `GeneratorDataModule` per seed, shuffled by its seed), evaluates every
member's loss (one after the other on its slice of the stacked parameters, or all at once
with `torch.func.vmap` over (parameters, batch): `vectorize`), and steps one Adam over the
stacked parameters (Adam is elementwise, so that is one Adam per member). Dead-code
restarts run per member, on the member's own generator (`TrajectoryGenerator.restart_rng`).
Member s therefore does the arithmetic of `TrajectoryGenerator` trained alone by Lightning
on seed s (`Trainer.fit`, automatic optimisation), up to the rounding of the batched
kernels when vectorized; `tests/test_generator.py` checks the two agree, and
docs/models.md has the measured times.

Each member is saved as a Lightning checkpoint (`save_checkpoint`) that
`TrajectoryGenerator.load_from_checkpoint` and `bivo export` read like one of `Trainer`.
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor, nn
from torch.func import functional_call, stack_module_state, vmap
from tqdm.auto import tqdm

from bivo.data.datamodules import GeneratorDataModule
from bivo.data.paths import atomic_file
from bivo.models.generator import TrajectoryGenerator, grid_dict, restart_dead_codes

#: What a step reads of a batch (stacked over members) and what it reports per member.
BATCH_KEYS = ("traj", "road", "cond", "cls")
LOGGED = ("loss", "neg_elbo", "start_nll", "class_nll", "motion_nll", "prior_nll", "vq")


class _Losses(nn.Module):
    """forward(batch) -> the tensors of `TrajectoryGenerator.losses` a step needs (for functional_call)."""

    def __init__(self, model: TrajectoryGenerator) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        out = self.model.losses(batch)
        return {k: out[k] for k in (*LOGGED, "k", "z_e")}


def train_ensemble(seeds: Sequence[int], cache: str, conditioning: str, max_epochs: int, batch_size: int = 128,
                   progress: bool = True, log_dir: Path | None = None, vectorize: bool = False,
                   **model_kwargs: Any) -> tuple[list[TrajectoryGenerator], dict[str, Any]]:
    """Trains one `TrajectoryGenerator(conditioning, **model_kwargs)` per seed, all in one
    ensemble (module docstring); the ego grid and road channels are the cache's.

    `vectorize=True` evaluates the members at once with `torch.func.vmap` (batched matrix
    products, grouped convolutions); `False` (default) evaluates them one after the other on
    their slices of the stacked parameters, which is the arithmetic of a training alone
    exactly. On a CPU the grouped convolutions' backward pass made a vmapped step of three
    members 7.6 times slower than one member's step (docs/models.md), so the default loops.

    Returns the trained models (eval mode, CPU, in `seeds` order) and a record: steps,
    wall time, per-member mean training losses per epoch (also written to
    `log_dir/seed<seed>/metrics.csv` when given).
    """
    if not seeds:
        raise ValueError("train_ensemble needs at least one seed")
    dms = [GeneratorDataModule(cache, batch_size=batch_size, conditioning=conditioning, seed=s) for s in seeds]
    kwargs = _linked_model_kwargs(dms[0], conditioning, model_kwargs)
    members = _seeded_members(seeds, kwargs)
    loaders = [dm.loader("train") for dm in dms]
    steps_per_epoch = len(loaders[0])
    if any(len(ld) != steps_per_epoch for ld in loaders):
        raise RuntimeError("the seeds' training loaders disagree on the number of batches")
    stacked = _StackedMembers(members, kwargs)
    hp = members[0].hparams
    opt, sched = _optimizer(stacked.params, hp.lr, hp.get("lr_schedule", "constant"), max_epochs * steps_per_epoch)
    history: list[dict[str, list[float]]] = [{k: [] for k in LOGGED} for _ in seeds]
    t0 = time.perf_counter()
    bar = tqdm(total=max_epochs * steps_per_epoch, disable=not progress, unit="step",
               desc=f"generator ({conditioning}) seeds {list(seeds)}")
    for epoch in range(max_epochs):
        sums, n = _train_epoch(epoch, loaders, stacked, opt, sched, vectorize, bar)
        for s in range(len(seeds)):
            for j, k in enumerate(LOGGED):
                history[s][k].append(float(sums[s, j] / max(n, 1)))
    bar.close()
    wall = time.perf_counter() - t0
    stacked.unstack()
    record = {"seeds": list(seeds), "members": len(seeds), "epochs": max_epochs, "steps": max_epochs * steps_per_epoch,
              "wall_s": wall, "vectorize": vectorize, "history": history}
    if log_dir is not None:
        for s, h in zip(seeds, history):
            _write_metrics(Path(log_dir) / f"seed{s}" / "metrics.csv", h)
    return [m.eval() for m in members], record


def _linked_model_kwargs(dm: GeneratorDataModule, conditioning: str, model_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The model's arguments as LightningCLI's links give a `bivo fit` of the DataModule `dm` (cli/train.py)."""
    return {"conditioning": conditioning, "ego_grid": grid_dict(dm.ego_grid),
            "road_channels": len(dm.road_channels), **model_kwargs}


def _seeded_members(seeds: Sequence[int], kwargs: dict[str, Any]) -> list[TrajectoryGenerator]:
    """One `TrajectoryGenerator(**kwargs)` per seed, each made right after seeding with its seed."""
    members = []
    for s in seeds:
        L.seed_everything(s, workers=True, verbose=False)  # what a training of this seed alone starts with
        members.append(TrajectoryGenerator(**kwargs))
    return members


class _StackedMembers:
    """The members' parameters and buffers stacked along a first dimension, one row per member
    (`torch.func.stack_module_state`), and the members' losses evaluated on them."""

    def __init__(self, members: list[TrajectoryGenerator], kwargs: dict[str, Any]) -> None:
        self.members = members
        self.wrappers = [_Losses(m).train() for m in members]
        self.params, self.buffers = stack_module_state(self.wrappers)
        self.base = _Losses(TrajectoryGenerator(**kwargs)).to("meta")  # the structure functional_call runs on
        self.step_all = vmap(self.member_loss)

    def member_loss(self, p: dict[str, Tensor], b: dict[str, Tensor], batch: dict[str, Tensor]) -> dict[str, Tensor]:
        return functional_call(self.base, (p, b), (batch,))

    def losses(self, batches: Sequence[dict[str, Tensor]], vectorize: bool) -> dict[str, Tensor]:
        """Every member's `_Losses` on its own batch (`batches[s]` for member s), stacked [members, ...]."""
        params, buffers = self.params, self.buffers
        if vectorize:
            return self.step_all(params, buffers, {k: torch.stack([b[k] for b in batches]) for k in BATCH_KEYS})
        outs = [self.member_loss({k: v[s] for k, v in params.items()}, {k: v[s] for k, v in buffers.items()},
                                 {k: b[k] for k in BATCH_KEYS}) for s, b in enumerate(batches)]
        return {k: torch.stack([o[k] for o in outs]) for k in outs[0]}

    def restart_dead_codes(self, out: dict[str, Tensor]) -> None:
        """Each member's dead-code restart on its slice of the stacked codebook, with its own generator."""
        codebook = self.params["model.net.codebook"]
        for s, m in enumerate(self.members):
            restart_dead_codes(codebook.data[s], out["k"][s], out["z_e"][s].detach(), m.restart_rng)

    def unstack(self) -> None:
        """Copies each member's slice of the stacked parameters back into the member."""
        with torch.no_grad():
            for s, w in enumerate(self.wrappers):
                w.load_state_dict({k: v[s].detach().clone() for k, v in self.params.items()})


def _optimizer(params: dict[str, Tensor], lr: float, lr_schedule: str,
               total: int) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR | None]:
    """One Adam over the stacked parameters and, for `lr_schedule="cosine"`, its per-step schedule
    over `total` steps (as `TrajectoryGenerator.configure_optimizers`)."""
    opt = torch.optim.Adam(list(params.values()), lr=lr)
    sched = None
    if lr_schedule == "cosine":
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: 0.5 * (1.0 + math.cos(math.pi * min(step, total) / total)))
    return opt, sched


def _train_epoch(epoch: int, loaders: Sequence[Any], stacked: _StackedMembers, opt: torch.optim.Optimizer,
                 sched: torch.optim.lr_scheduler.LambdaLR | None, vectorize: bool, bar: tqdm) -> tuple[Tensor, int]:
    """One epoch of steps; returns the per-member sums of the `LOGGED` losses over the epoch's rows
    [members, len(LOGGED)] (float64) and the number of rows per member."""
    sums = torch.zeros(len(stacked.members), len(LOGGED), dtype=torch.float64)
    n = 0
    for ld in loaders:
        ld.sampler.set_epoch(epoch)  # as Lightning does every epoch
    for i, batches in enumerate(zip(*loaders, strict=True)):
        out = stacked.losses(batches, vectorize)
        if i == 0:  # as TrajectoryGenerator.training_step: before the backward pass, per member
            stacked.restart_dead_codes(out)
        opt.zero_grad(set_to_none=True)
        out["loss"].sum().backward()
        opt.step()
        if sched is not None:
            sched.step()
        rows = len(batches[0]["traj"])
        sums += rows * torch.stack([out[k].detach().double() for k in LOGGED], 1)
        n += rows
        bar.update(1)
    return sums, n


def _write_metrics(path: Path, history: dict[str, list[float]]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["epoch", *(f"train/{k}" for k in history)])
        for e in range(len(next(iter(history.values())))):
            w.writerow([e, *(history[k][e] for k in history)])


def save_checkpoint(model: TrajectoryGenerator, path: Path, epochs: int, steps: int,
                    datamodule_hparams: dict[str, Any] | None = None) -> Path:
    """Writes `model` as a Lightning checkpoint (what `Trainer.save_checkpoint` writes for it:
    state_dict, hyper_parameters, epoch, global_step), atomically (temp file, rename)."""
    ckpt = {"epoch": epochs, "global_step": steps, "pytorch-lightning_version": L.__version__,
            "state_dict": model.state_dict(), "hyper_parameters": dict(model.hparams),
            "datamodule_hyper_parameters": dict(datamodule_hparams or {})}
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path, "wb") as f:
        torch.save(ckpt, f)
    return path
